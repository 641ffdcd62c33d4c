"""The dashboard's pages (``pages/views/*.py``, listed by ``st.navigation`` in ``app.py``) and what they share:
the sidebar's choices, cached models, the solver lock, error and CSV helpers.

The page scripts sit one folder down because Streamlit runs top-level ``pages/*.py`` files as a legacy
multipage app, without the frame; this ``__init__.py`` is skipped by that discovery. Everything cached with
``st.cache_resource`` is
shared by all browser sessions and never mutated; every controller a page runs is a fresh object.
"""

from __future__ import annotations

import contextlib
import datetime
import math
import os
import re
import threading

import streamlit as st

from ctxctrl.controllers.registry import parse_controller_name
from ctxctrl.sim.trajectory import style_figure

_KEPT = "_kept_widget_keys"  # the widget keys whose values outlive a visit to another page
_STORE = "_kept_values"  # {bucket: {key: value}}: the kept values, per plant class ("*": every class)
_PLANT = "plant_name"  # the sidebar's plant class (its name), set by the frame
SHARED = {"sidebar_seed", "sidebar_plant", "train_watch_select"}  # kept keys that are the same for every class
#: Session values that are per plant class but no widget's (results, the editors' tables, a preset).
PER_CLASS = ("sampled_plants", "cl_results", "bench_result", "cl_disturbance_rows")
_EDITORS = "_editor_keys"  # the data editors' keys (their tables are per class too)
#: ``persist_state`` of every widget whose key is given to :func:`remember`: Streamlit then keeps the value while the
#: widget is not drawn (another page, a fragment's rerun), see :func:`remember`
PERSIST = "session"


def plant():
    """The sidebar's plant class (:class:`ctxctrl.plants.PlantClass`; the default class when a page runs
    on its own)."""
    from ctxctrl import plants

    name = st.session_state.get(_PLANT)
    return plants.get(name if name in plants.names() else None)


def _bucket(key: str) -> str:
    return "*" if key in SHARED else plant().name


def switch_plant(name: str) -> None:
    """Make ``name`` the session's plant class: every per-class input, table and result of the previous class
    is put aside and the new class's come back (or, the first time, the pages' defaults for it)."""
    ss = st.session_state
    old = ss.get(_PLANT)
    if old == name:
        return
    store = ss.setdefault(_STORE, {})
    editors = ss.get(_EDITORS, set())
    scoped = [k for k in ss.get(_KEPT, ()) if k not in SHARED]
    inner = [f"_{e}_{part}" for e in editors for part in ("base", "value")]
    if old is not None:
        mine = store.setdefault(old, {})
        for key in scoped:
            if key in ss:
                mine[key] = ss[key]
        for key in (*PER_CLASS, *inner):
            if key in ss:
                mine[key] = ss[key]
            else:
                mine.pop(key, None)
    theirs = store.get(name, {})
    for key in (*scoped, *PER_CLASS, *inner):
        if key in theirs:
            ss[key] = theirs[key]
        elif key in ss:
            del ss[key]
    for key in editors:  # an editor starts again from its class's table (editor_data)
        if key in ss:
            del ss[key]
    ss[_PLANT] = name


def key(name: str) -> str:
    """A widget key that is per plant class by its own name (a chart, a download button)."""
    return f"{name}_{plant().name}"


def seed() -> int:
    """The sidebar's seed (0 when a page runs on its own)."""
    return int(st.session_state.get("seed", 0))


def checkpoint_path() -> str | None:
    """The sidebar's controller checkpoint, or None when there is none."""
    return st.session_state.get("checkpoint_path")


#: models kept loaded: the sidebar reads every listed checkpoint's class on each script run, so fewer entries than
#: checkpoints would reload them all every run (each model is a few hundred kB)
MODEL_CACHE_ENTRIES = 128


@st.cache_resource(show_spinner="Loading the contextual controller…", max_entries=MODEL_CACHE_ENTRIES)
def _contextual_model(path: str, mtime: float):
    """(model, meta) of a checkpoint file; keyed on its modification time so a rewritten file reloads."""
    from ctxctrl.controllers import contextual

    return contextual.load_model(path)


def checkpoint_meta(path: str) -> dict:
    """Metadata of a controller checkpoint (stage, iteration, validation M-RMSE …, and ``plant``, the class
    it was trained for), loading it once per file version into the shared cache; raises FileNotFoundError or
    ValueError (naming the file) if invalid."""
    from ctxctrl.apps.dashboard.checkpoints import checkpoint_class

    if not path or not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint {path} does not exist; choose another one in the sidebar")
    model, meta = _contextual_model(path, os.path.getmtime(path))
    return {**meta, "plant": checkpoint_class(model, meta)}


@st.cache_data(max_entries=64, show_spinner=False)
def _training_record(path: str, mtime: float) -> dict:
    from ctxctrl.apps.dashboard.checkpoints import training_record

    return training_record(path)


@st.cache_data(max_entries=16, show_spinner=False)
def _held_out(plant_name: str) -> str | None:
    from ctxctrl.apps.dashboard.results import held_out_figure

    return held_out_figure(plant_name)


def checkpoint_caption(meta: dict, path: str | None = None) -> str:
    """The sidebar's line under a checkpoint (:func:`ctxctrl.apps.dashboard.checkpoints.checkpoint_caption`): stage,
    iteration, validation M-RMSE and on which validation set; with ``path``, the training date from the run's log
    and, for a shipped checkpoint, the committed held-out figure."""
    from ctxctrl.apps.dashboard.checkpoints import checkpoint_caption as caption

    record, held_out = {}, None
    if path:
        log = os.path.join(os.path.dirname(path), "log.jsonl")
        record = _training_record(path, os.path.getmtime(log) if os.path.isfile(log) else 0.0)
        from ctxctrl import plants
        from ctxctrl.model.checkpoint import shipped_checkpoint

        try:  # the edge: the checkpoint's class name (none: the format's default class) resolved here
            shipped = os.path.realpath(path) == os.path.realpath(shipped_checkpoint(plants.get(meta.get("plant"))))
        except ValueError:
            shipped = False
        held_out = _held_out(meta.get("plant")) if shipped else None
    return caption(meta, record, held_out)


@st.cache_resource
def solver_lock() -> threading.Lock:
    """One lock per server around IPOPT solves and identifications (their solvers are shared, not re-entrant)."""
    return threading.Lock()


@contextlib.contextmanager
def solver_turn(controllers, bar):
    """Hold :func:`solver_lock` while ``controllers`` (names) include an NMPC; say so on ``bar`` while waiting."""
    needed = any(parse_controller_name(str(c))[0].startswith("nmpc") for c in controllers)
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


def csv_download(label: str, frame, file_name: str, key: str, scenario: dict | None = None) -> None:
    """A download button for a DataFrame as CSV (no index); with ``scenario``, the CSV starts with it as
    ``# key: value`` lines (:func:`ctxctrl.apps.dashboard.downloads.csv_with_scenario`)."""
    from ctxctrl.apps.dashboard.downloads import csv_with_scenario

    text = frame.to_csv(index=False) if scenario is None else csv_with_scenario(frame, scenario)
    st.download_button(label, text.encode(), file_name=file_name, mime="text/csv", key=key, icon=":material/download:")


def remember(**defaults) -> None:
    """Give these widget keys their defaults once, and keep their values while the user is on other pages.

    Streamlit forgets a widget's value when a script run does not draw it (another page, or a fragment's
    own rerun, as the Training page's monitor does every few seconds); worse, the first value set here before
    the widget existed stays in Streamlit's state under the bare key and comes back once a fragment's rerun has
    dropped the widget's own entry (issue 35: Closed loop's level and plants were reset after 10 s on
    Training). Widgets of these keys are therefore created with ``persist_state=PERSIST`` (Streamlit copies
    the value onto the key when the widget stops being drawn) and without ``value``/``index``/``default``:
    their state is the value. The values are also kept per plant class (:func:`switch_plant`) in a plain dict
    of the session that Streamlit never clears.
    """
    ss = st.session_state
    kept = ss.setdefault(_KEPT, set())
    store = ss.setdefault(_STORE, {})
    for key, value in defaults.items():
        kept.add(key)
        mine = store.setdefault(_bucket(key), {})
        if key in ss:
            mine[key] = ss[key]
        else:
            ss[key] = mine.get(key, value)
            mine[key] = ss[key]


def keep_widget_state() -> None:
    """Put back every key registered with :func:`remember` (the frame calls it before the page runs): the
    value Streamlit still holds is kept (and recorded), else the kept one is put back.

    A value Streamlit holds is never written back: a widget whose value is set through ``st.session_state`` is
    redrawn with it, which threw away a form's unsubmitted edits whenever an input outside the form changed
    (issue 35)."""
    ss = st.session_state
    store = ss.setdefault(_STORE, {})
    for key in ss.get(_KEPT, ()):
        mine = store.setdefault(_bucket(key), {})
        if key in ss:
            mine[key] = ss[key]
        elif key in mine:
            ss[key] = mine[key]


def valid_choice(key: str, options, multi: bool = False) -> None:
    """Drop a remembered choice of ``key`` that is no longer among ``options`` (e.g. a deleted checkpoint)."""
    options = list(options)
    if key not in st.session_state:
        return
    value = st.session_state[key]
    if multi:
        st.session_state[key] = [v for v in (value or []) if v in options]
    elif value not in options and options:
        st.session_state[key] = options[0]


def editor_data(key: str, default):
    """The data to give ``st.data_editor(key=key)``: its last edited table after a visit to another page.

    Streamlit keeps an editor's edits relative to the data it was created with; when that state was
    forgotten (another page ran), the editor starts again from the table it last produced.
    """
    base_key, value_key = f"_{key}_base", f"_{key}_value"
    st.session_state.setdefault(_EDITORS, set()).add(key)
    if key not in st.session_state or base_key not in st.session_state:
        # a plain 0, 1, … index: rows a user added carry another, which an editor cannot hide (it warns)
        st.session_state[base_key] = st.session_state.get(value_key, default).reset_index(drop=True)
    return st.session_state[base_key]


def editor_result(key: str, frame) -> None:
    """Record what ``st.data_editor(key=key)`` returned, for :func:`editor_data`."""
    st.session_state[f"_{key}_value"] = frame


def set_editor(key: str, frame) -> None:
    """Make ``frame`` the table of ``st.data_editor(key=key)`` from the next time it is drawn (a loaded
    scenario); call it before the editor is drawn."""
    ss = st.session_state
    ss[f"_{key}_value"] = frame
    for k in (key, f"_{key}_base"):
        ss.pop(k, None)


_CHECKPOINTS = "_class_checkpoints"  # {label: path} of the sidebar's class, every one offered (also unloadable)
_URL_SEEN = "_url_seen"  # the query parameters last applied or written: each link is applied once
_SCENARIO = "_pending_scenario"  # (page's url path, ScenarioReading) to apply before the page's widgets
_PAGE = "_url_page"  # the url path of the page this script run draws


def share_checkpoints(offered: dict) -> None:
    """The frame: the class's checkpoints as the sidebar offers them (``{label: path}``), for the pages."""
    st.session_state[_CHECKPOINTS] = dict(offered)


def class_checkpoints() -> dict:
    """``{label: path}``: the sidebar class's checkpoints (shipped, then runs), as the sidebar lists them."""
    return dict(st.session_state.get(_CHECKPOINTS, {}))


def portable_path(path) -> str:
    """A checkpoint path as a link or a scenario file records it: relative to the working folder when inside it
    (``checkpoints/evaporator/controller.pt``), else as it is."""
    path = str(path)
    try:
        rel = os.path.relpath(path)
    except ValueError:
        return path
    return rel if not rel.startswith("..") and not os.path.isabs(rel) else path


def checkpoint_label_of(path, offered: dict) -> str | None:
    """The label of ``offered`` (``{label: path}``) whose file is ``path`` (relative or not), None if none is."""
    want = os.path.realpath(str(path))
    return next((label for label, p in offered.items() if os.path.realpath(str(p)) == want), None)


def pending_scenario(page: str):
    """The frame, before any widget: the scenario a new query string gives (a reload, a shared link), read
    with the page's own form (:data:`ctxctrl.apps.dashboard.scenario.SCENARIO_FORMS`; a page without one reads
    none), or that a page's file upload left for this run; None when there is none. ``page``: the url path of the
    page it is for (a scenario for another page is dropped)."""
    from ctxctrl.apps.dashboard.scenario import SCENARIO_FORMS, scenario_from_params

    ss = st.session_state
    ss[_PAGE] = page
    query = st.query_params.to_dict()
    if query and query != ss.get(_URL_SEEN) and page in SCENARIO_FORMS:
        ss[_URL_SEEN] = query
        ss[_SCENARIO] = (page, scenario_from_params(query, plant(), page))
    held = ss.get(_SCENARIO)
    if held is not None and held[0] != page:
        ss.pop(_SCENARIO)
        return None
    return held[1] if held else None


def hold_scenario(reading) -> None:
    """Keep a scenario read from a file (in a widget's callback) for the frame and this page's next run."""
    st.session_state[_SCENARIO] = (st.session_state.get(_PAGE), reading)


def take_scenario():
    """The page, before its widgets: the pending scenario (:func:`pending_scenario`), once."""
    held = st.session_state.pop(_SCENARIO, None)
    return held[1] if held else None


def write_url(params: dict) -> None:
    """Put a page's scenario into the URL's query parameters (a reload or a shared link restores it)."""
    params = {k: str(v) for k, v in params.items()}
    if st.query_params.to_dict() != params:
        st.query_params.from_dict(params)
    st.session_state[_URL_SEEN] = params


def apply_scenario(reading, keys: dict, offered: dict, checkpoints_key: str) -> list[str]:
    """A page, before its widgets: put a scenario's valid fields into its inputs; returns what was refused.

    ``keys``: field -> (session key, type) of the fields that are one input each; ``checkpoints`` (file
    paths) become the labels of ``offered`` (``{label: path}``) in ``checkpoints_key``, a path that is not one
    of them refused. The page sets its other fields itself from ``reading.values``.
    """
    ss, values, errors = st.session_state, reading.values, list(reading.errors)
    for field, (key, kind) in keys.items():
        if field in values:
            ss[key] = kind(values[field])
    if "checkpoints" in values:
        labels = {p: checkpoint_label_of(p, offered) for p in values["checkpoints"]}
        unknown = [p for p, label in labels.items() if label is None]
        if unknown:
            errors.append(
                f"checkpoints (the other checkpoints compared): {', '.join(unknown)} "
                f"{'is not a checkpoint' if len(unknown) == 1 else 'are not checkpoints'} of the {plant().name} "
                f"here; allowed: {', '.join(portable_path(p) for p in offered.values()) or 'none'}"
            )
        ss[checkpoints_key] = [label for label in labels.values() if label]
    return errors


def scenario_refused(refused: list[str]) -> None:
    """Say which fields of a link's or a file's scenario were not applied (each message names its field)."""
    if refused:
        st.error(
            "**Not all of the scenario was applied** (the other inputs are as they were): " + "; ".join(refused) + "."
        )


def _load_scenario_file(page: str, key: str) -> None:
    """A scenario uploader's callback: the file's scenario is applied on the next run (class and seed by the
    frame)."""
    from ctxctrl.apps.dashboard.scenario import scenario_from_json

    upload = st.session_state.get(key)
    if upload is not None:
        hold_scenario(scenario_from_json(upload.getvalue(), plant(), page))


def scenario_controls(page: str, scenario: dict, prefix: str, help: str) -> None:
    """A page's scenario (fields of :data:`ctxctrl.apps.dashboard.scenario.SCENARIO_FORMS` ``[page]``) into the URL, a
    button that saves it as a JSON file and an uploader that loads one (widget keys ``<prefix>_scenario_json`` and
    ``<prefix>_scenario_file``)."""
    from ctxctrl.apps.dashboard.scenario import scenario_to_json, scenario_to_params

    write_url(scenario_to_params(scenario, page))  # a reload or a shared link restores these inputs
    c1, c2 = st.columns(2)
    c1.download_button(
        "Save this scenario (JSON)",
        scenario_to_json(scenario, page),
        file_name=download_name(f"{page}_scenario", plant().name, ext="json"),
        mime="application/json",
        key=f"{prefix}_scenario_json",
        icon=":material/download:",
        help=help,
    )
    c2.file_uploader(
        "Load a scenario (JSON)",
        type=["json"],
        key=f"{prefix}_scenario_file",
        on_change=_load_scenario_file,
        args=(page, f"{prefix}_scenario_file"),
    )


def out_of_range(checks) -> list[str]:
    """Messages for the ``(label, value, low, high)`` entries whose value is missing or outside ``[low, high]``.

    The dashboard's number inputs have no min/max of their own (the browser would silently keep the last
    valid value); their values are checked here and the action is refused with these messages.
    """
    bad = []
    for label, value, low, high in checks:
        if value is None:
            bad.append(f"{label} is empty; give a value in [{_number(low)}, {_number(high)}]")
        elif not isinstance(value, (int, float)) or not math.isfinite(value) or not low <= value <= high:
            bad.append(
                f"{label} must lie in [{_number(low)}, {_number(high)}]; got "
                + (_number(value) if isinstance(value, (int, float)) else "nothing")
            )
    return bad


def _number(v) -> str:
    return str(int(v)) if isinstance(v, int) or (math.isfinite(v) and float(v).is_integer()) else f"{v:g}"


def results_state(entry: dict | None, inputs: dict) -> None:
    """Say which inputs made the results below, and warn when the inputs above have changed since."""
    if not entry:
        return
    made = entry.get("inputs", {})
    changed = [k for k in inputs if made.get(k) != inputs[k]]
    if changed:
        st.warning(
            "These results are stale: "
            + ", ".join(_was(k, made.get(k)) for k in changed)
            + " when they were made. Run again to update them.",
            icon=":material/history:",
        )
    st.caption("made with " + " · ".join(f"{k} {_show(v)}" for k, v in made.items()))


def _was(key: str, value) -> str:
    """``"length [s] was 80"``; ``"there were no disturbances"`` for an empty list."""
    shown = _show(value)
    return f"there were no {key}" if shown == "none" else f"{key} was {shown}"


def _show(value) -> str:
    if isinstance(value, (list, tuple)):
        return ", ".join(map(str, value)) or "none"
    if isinstance(value, dict):
        return ", ".join(f"{k} {v}" for k, v in value.items()) or "none"
    if isinstance(value, float):
        return f"{value:g}"  # 100, not 100.0
    return "–" if value is None else str(value)


def checkpoint_input(path=None) -> str | None:
    """A checkpoint (default the sidebar's) as results and CSV headers record it: its portable path
    (:func:`portable_path`) and the date its training log ends, e.g. ``checkpoints/cstr/controller.pt (trained
    2026-12-14)``; never the machine's absolute path or the file's modification time."""
    path = checkpoint_path() if path is None else str(path)
    if not path:
        return None
    log = os.path.join(os.path.dirname(path), "log.jsonl")
    date = _training_record(path, os.path.getmtime(log) if os.path.isfile(log) else 0.0).get("date")
    return portable_path(path) + (f" (trained {date})" if date else "")


def download_name(page: str, *parts, scenario: dict | None = None, ext: str = "csv") -> str:
    """A download's file name from the page, what made it, a short hash of its whole scenario and today's
    date, e.g. ``closed_loop_trajectories_evaporator_nominal_noisy_pid+nmpc-oracle-10_seed0_3fa2c1d0_2026-12-14.csv``
    (two runs that differ in anything get different names)."""
    from ctxctrl.apps.dashboard.downloads import scenario_hash

    stamp = scenario_hash(scenario) if scenario is not None else ""
    words = [page, *map(str, parts), stamp, datetime.date.today().isoformat()]
    return "_".join(w for w in (re.sub(r"[^A-Za-z0-9.+-]+", "-", w).strip("-") for w in words) if w) + f".{ext}"


def dash_for_missing(frame, columns=("infeasible solves", "episodes with infeasible")):
    """A copy of a summary table for display: counts that do not apply (NaN, e.g. infeasible solves of a PID)
    shown as "–" instead of Streamlit's "None"."""
    out = frame.copy()
    for c in columns:
        if c in out:
            out[c] = [("–" if v != v else f"{v:.0f}") for v in out[c]]
    return out


def show_summary(frame, key: str) -> None:
    """A comparison's summary (one row per controller) as two tables that fit the page's width (as one, its last
    columns were cut off): the errors (episodes, M-RMSE and ε), then what went wrong and what it cost
    (divergences, infeasible solves, saturation, time per step). Counts that do not apply show as "–"."""
    shown = dash_for_missing(frame)
    errors = [c for c in shown.columns if c == "episodes" or c.startswith(("M-RMSE", "ε"))]
    rest = [c for c in shown.columns if c not in errors and c != "controller"]
    numbers = {c: st.column_config.NumberColumn(format="%.4g") for c in shown.columns if c.endswith("]")}
    numbers["episodes with infeasible"] = st.column_config.Column("episodes w/ infeasible")
    for part, k in ((errors, key), (rest, f"{key}_more")):
        if part:
            st.dataframe(shown[["controller", *part]], hide_index=True, key=k, width="stretch", column_config=numbers)


def show_figure(fig, key: str) -> None:
    """``st.plotly_chart`` of a library figure in the project's colours
    (:func:`ctxctrl.sim.trajectory.style_figure`)."""
    st.plotly_chart(style_figure(fig), key=key)


def notify_when_done(what: str) -> None:
    """A toast now, for a long job that just ended (the page also shows its results)."""
    st.toast(f"{what} finished", icon=":material/check_circle:")


_LISTING = "_runs_listing"  # (runs, consumers yet to use them): the frame's look at runs/ in this script run


def share_runs_listing(listed, consumers=("form", "watch")) -> None:
    """The frame's :func:`ctxctrl.training.jobs.list_runs` of this script run, offered once to each consumer."""
    st.session_state[_LISTING] = (listed, set(consumers))


def runs_listing(consumer: str):
    """The runs as the frame listed them in this script run, the first time ``consumer`` asks; else a fresh
    :func:`ctxctrl.training.jobs.list_runs` (a fragment's own rerun, a page run without the frame). One look at the
    runs folder per page run: each look probes the training lock."""
    from ctxctrl.training import jobs as training_jobs

    listed, consumers = st.session_state.get(_LISTING, (None, set()))
    if listed is not None and consumer in consumers:
        consumers.discard(consumer)
        return listed
    return training_jobs.list_runs()


def previous_plants():
    """The plants last sampled on the Plants page in this session, as (PlantBatch, description), or None."""
    entry = st.session_state.get("sampled_plants")
    return (entry["plants"], entry["label"]) if entry else None


__all__ = [
    "PERSIST",
    "plant",
    "switch_plant",
    "key",
    "SHARED",
    "PER_CLASS",
    "seed",
    "checkpoint_path",
    "checkpoint_meta",
    "solver_lock",
    "error",
    "csv_download",
    "solver_turn",
    "previous_plants",
    "checkpoint_caption",
    "remember",
    "keep_widget_state",
    "valid_choice",
    "editor_data",
    "editor_result",
    "set_editor",
    "share_checkpoints",
    "class_checkpoints",
    "portable_path",
    "checkpoint_label_of",
    "pending_scenario",
    "hold_scenario",
    "take_scenario",
    "write_url",
    "out_of_range",
    "results_state",
    "checkpoint_input",
    "dash_for_missing",
    "download_name",
    "show_figure",
    "notify_when_done",
    "share_runs_listing",
    "runs_listing",
]
