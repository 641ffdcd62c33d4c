"""A checkpoint as the sidebar names it: its plant class (:func:`checkpoint_class`), what the training log beside
it says (:func:`training_record`) and the line under it (:func:`checkpoint_caption`).
"""

from __future__ import annotations

import datetime
import math
from pathlib import Path

from ... import plants as _plants
from ...core.safe_io import json_lines
from ...model.checkpoint import checkpoint_plant
from ...training.config import STAGE_NAMES

__all__ = ["checkpoint_class", "training_record", "checkpoint_caption"]


def checkpoint_class(model=None, meta=None) -> str:
    """The plant-class name of a loaded checkpoint: its model's ``config.plant``, else its meta's."""
    plant = getattr(getattr(model, "config", None), "plant", None)
    return plant if isinstance(plant, str) and plant else checkpoint_plant(meta or {})


def training_record(checkpoint_path) -> dict:
    """What the training log beside a ``controller.pt`` says: ``{"date": "YYYY-MM-DD", "val_size": n}``
    (the date of its last timed event; keys missing when the log has none)."""
    out: dict = {}
    events = json_lines(Path(checkpoint_path).parent / "log.jsonl")
    times = [e["time"] for e in events if isinstance(e.get("time"), (int, float)) and math.isfinite(e["time"])]
    if times:
        out["date"] = datetime.datetime.fromtimestamp(max(times)).strftime("%Y-%m-%d")
    start = next((e for e in events if e.get("event") == "start" and isinstance(e.get("config"), dict)), None)
    if start is not None and isinstance(start["config"].get("val_size"), int):
        out["val_size"] = start["config"]["val_size"]
    return out


def checkpoint_caption(meta: dict, record: dict | None = None, held_out: str | None = None) -> str:
    """The sidebar's line under a checkpoint: stage, iteration, its validation M-RMSE and on which validation
    set, the training date from the run's log and the committed held-out figure.

    A checkpoint saved at the end of a stage carries its validation in the stage record, not in
    ``val_m_rmse``; that record is used then.
    """

    record = record or {}
    plant = _plants.get(checkpoint_plant(meta)) if checkpoint_plant(meta) in _plants.names() else None
    unit = plant.output.unit if plant else "%"
    parts = [f"{k} {meta[k]}" for k in ("stage", "iter") if meta.get(k) is not None]
    val = meta.get("val_m_rmse")
    ends = [s for s in meta.get("stages") or () if isinstance(s, dict) and s.get("stage") == meta.get("stage")]
    if val is None and ends and isinstance(ends[-1].get("val_m_rmse"), (int, float)):
        val = ends[-1]["val_m_rmse"]
    if isinstance(val, (int, float)):
        stage = meta.get("stage")
        size = next((s.get("val_size") for s in ends if isinstance(s.get("val_size"), int)), record.get("val_size"))
        where = f"stage {stage}'s validation set" if stage in STAGE_NAMES else "its validation set"
        if stage in STAGE_NAMES:
            where += f" ({STAGE_NAMES[stage]}" + (f", {size} episodes" if size else "") + ")"
        parts.append(f"validation M-RMSE {val:.3g} {unit} on {where}")
    elif meta.get("validated") is False:
        parts.append("not validated (stopped before its first validation)")
    if record.get("date"):
        parts.append(f"trained {record['date']} (its log)")
    if held_out:
        parts.append(f"held-out: {held_out}")
    return " · ".join(parts) or "no training record in this checkpoint"
