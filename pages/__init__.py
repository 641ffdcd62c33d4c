"""The dashboard's pages (``pages/views/*.py``, listed by ``st.navigation`` in ``app.py``) and what they share:
the sidebar's choices, cached models, the solver lock, error and CSV helpers.

The page scripts sit one folder down because Streamlit runs top-level ``pages/*.py`` files as a legacy
multipage app, without the frame; this ``__init__.py`` is skipped by that discovery. Everything cached with ``st.cache_resource`` is
shared by all browser sessions and never mutated; every controller a page runs is a fresh object.
"""
from __future__ import annotations

import contextlib
import os
import threading

import streamlit as st


def seed() -> int:
    """The sidebar's seed (0 when a page runs on its own)."""
    return int(st.session_state.get("seed", 0))


def checkpoint_path() -> str | None:
    """The sidebar's controller checkpoint, or None when there is none."""
    return st.session_state.get("checkpoint_path")


@st.cache_resource(show_spinner="Loading the contextual controller…", max_entries=8)
def _contextual_model(path: str, mtime: float):
    """(model, meta) of a checkpoint file; keyed on its modification time so a rewritten file reloads."""
    from ctxctrl.controllers import contextual

    return contextual.load_model(path)


def checkpoint_meta(path: str) -> dict:
    """Metadata of a controller checkpoint (stage, iteration, validation M-RMSE …), loading it once per file
    version into the shared cache; raises FileNotFoundError or ValueError (naming the file) if invalid."""
    if not path or not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint {path} does not exist; choose another one in the sidebar")
    return dict(_contextual_model(path, os.path.getmtime(path))[1])


@st.cache_resource
def solver_lock() -> threading.Lock:
    """One lock per server around IPOPT solves and identifications (their solvers are shared, not re-entrant)."""
    return threading.Lock()


@contextlib.contextmanager
def solver_turn(controllers, bar):
    """Hold :func:`solver_lock` while ``controllers`` (names) include an NMPC; say so on ``bar`` while waiting."""
    needed = any(str(c).startswith("nmpc") for c in controllers)
    lock = solver_lock()
    if needed and not lock.acquire(blocking=False):
        bar.progress(0.0, text="waiting for another session's NMPC to finish…")
        lock.acquire()
    try:
        yield
    finally:
        if needed:
            lock.release()


def error(what: str, exc: BaseException) -> None:
    """Show a user error as ``st.error``: what failed and the library's message (which says what to change)."""
    st.error(f"**{what}:** {exc}")


def csv_download(label: str, frame, file_name: str, key: str) -> None:
    """A download button for a DataFrame as CSV (no index)."""
    st.download_button(label, frame.to_csv(index=False).encode(), file_name=file_name, mime="text/csv",
                       key=key, icon=":material/download:")


def previous_plants():
    """The plants last sampled on the Plants page in this session, as (PlantBatch, description), or None."""
    entry = st.session_state.get("sampled_plants")
    return (entry["plants"], entry["label"]) if entry else None


__all__ = ["seed", "checkpoint_path", "checkpoint_meta", "solver_lock", "error", "csv_download", "solver_turn",
           "previous_plants"]
