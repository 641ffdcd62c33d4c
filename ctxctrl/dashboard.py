"""What the dashboard shows beside the experiments: committed results, checkpoint records, saturation counts,
scenario stamps for downloads, per-class defaults of the pages' inputs.

Plain functions of the library's objects (no Streamlit): the pages in ``pages/`` call them, the tests call them
directly (``tests/test_dashboard.py``).
"""

from __future__ import annotations

import datetime
import hashlib
import inspect
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import evaluation_folder
from . import plants as _plants
from .checkpoint import checkpoint_plant
from .safe_io import json_lines

__all__ = [
    "accepts",
    "CommittedEvaluation",
    "committed_evaluation",
    "committed_folder",
    "held_out_figure",
    "metrics_help",
    "training_record",
    "checkpoint_caption",
    "saturation_frame",
    "saturation_message",
    "scenario_hash",
    "csv_with_scenario",
    "default_steps",
    "checkpoint_class",
    "RESULTS_ROOT",
]

RESULTS_ROOT = (
    Path(__file__).resolve().parent.parent / "results" / "evaluate"
)  #: ``ctxctrl evaluate``'s committed output
#: Section of ``ctxctrl evaluate`` -> what a user reads as its heading.
SECTION_TITLES = {
    "paper": "The paper's protocol (noisy, one shared reference)",
    "noise-free": "Noise-free comparison on held-out plants (a reference per plant)",
    "noise-sweep": "Noise sweep",
    "disturbances": "Unmeasured disturbances",
    "long-run": "One long run (a step every 2 min)",
    "robustness": "Robustness map",
}


def accepts(function, name: str) -> bool:
    """Whether ``function`` takes the keyword argument ``name`` (or any keyword)."""
    try:
        params = inspect.signature(function).parameters
    except (TypeError, ValueError):
        return False
    return name in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())


# ---------------------------------------------------------------------------------------------- committed results
@dataclass(frozen=True)
class CommittedEvaluation:
    """The committed output of ``ctxctrl evaluate`` for one plant class."""

    folder: Path  #: where it lies
    args: dict  #: the command's arguments (seed, plants per section …)
    sections: dict  #: section -> markdown of its tables (in the index's order)

    @property
    def where(self) -> str:
        """The folder as a user finds it, e.g. ``results/evaluate/evaporator``."""
        try:
            return self.folder.resolve().relative_to(RESULTS_ROOT.parent.parent).as_posix()
        except ValueError:
            return str(self.folder)

    def title(self, section: str) -> str:
        return SECTION_TITLES.get(section, section)


def committed_folder(plant=None, root=None) -> Path:
    """``results/evaluate/<class>/``; the default class's results also lie at ``results/evaluate/`` itself
    (where they were written before there were classes)."""
    plant = _plants.get(plant)
    root = Path(RESULTS_ROOT if root is None else root)
    own = root / plant.name
    if (own / evaluation_folder.INDEX).is_file() or plant.name != _plants.DEFAULT:
        return own
    return root


def committed_evaluation(plant=None, root=None) -> CommittedEvaluation | None:
    """The committed evaluation of a class, or None when there is none (or its index cannot be read)."""
    folder = committed_folder(plant, root)
    index = evaluation_folder.read_index(folder)
    sections = {k: v["markdown"] for k, v in index["sections"].items() if isinstance(v.get("markdown"), str)}
    if not sections:
        return None
    return CommittedEvaluation(folder, index["args"], sections)


def held_out_figure(plant=None, controller: str = "contextual", root=None) -> str | None:
    """The committed noise-free held-out median M-RMSE of ``controller``, e.g. ``"0.16 % median M-RMSE on 100
    held-out plants, noise-free"``, or None when none is committed."""
    import pandas as pd

    plant = _plants.get(plant)
    path = committed_folder(plant, root) / evaluation_folder.section_files("noise-free")["summary_csv"]
    try:
        frame = pd.read_csv(path)
    except (OSError, ValueError):
        return None
    column = next((c for c in frame.columns if c.startswith("M-RMSE median")), None)
    rows = frame[frame["controller"] == controller] if "controller" in frame else frame.iloc[:0]
    if column is None or rows.empty:
        return None
    episodes = int(rows["episodes"].iloc[0]) if "episodes" in rows else None
    value = float(rows[column].iloc[0])
    return (
        f"{value:.3g} {plant.output.unit} median M-RMSE on "
        + (f"{episodes} " if episodes else "")
        + "held-out plants, noise-free"
    )


def metrics_help(plant=None) -> str:
    """Markdown: what the dashboard's metrics mean, in the class's output unit."""
    plant = _plants.get(plant)
    y, unit = plant.output.name, plant.output.unit
    return (
        f"- **M-RMSE** [{unit}]: the paper's matching RMSE, √(mean over the samples of (y_d − {y})²): how far "
        f"the true output {y} stays from the reference model's y_d = M r (not from r itself). Lower is better.\n"
        f"- **ε** [{unit}]: the paper's matching error ‖y_d − {y}‖₂ over the whole episode (M-RMSE × √samples).\n"
        f"- **IAE** [{unit}·s]: integral of |y_d − {y}| over time; used for disturbance rejection.\n"
        f"- **settling** [s]: time after a step or disturbance until {y} stays within a band around y_d.\n"
        f"- **offset** [{unit}]: the error left at the end of a hold (a steady offset: the controller "
        "does not remove it).\n"
        "- **saturated samples**: samples where the controller asked for an input outside its range "
        f"({', '.join(f'{s.name} {s.low:g}-{s.high:g} {s.unit}' for s in plant.inputs)}) and the plant got "
        "the bound instead.\n"
        "- **diverged**: episodes stopped because the plant left its physical range (their M-RMSE is inf).\n"
        "- **NMPC oracle** knows every plant's true constants; **NMPC id** uses constants identified from "
        "open-loop data first; **EKF / offset-free**: the NMPC's state estimator on the measured output.\n"
        "- **training loss**: the trainer's mean squared matching error over a batch of simulated episodes "
        "(normalised); **validation M-RMSE**: the median M-RMSE on a fixed, seeded validation set of the "
        "stage being trained."
    )


# ---------------------------------------------------------------------------------------------- checkpoints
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
    from .train import STAGE_NAMES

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


# ---------------------------------------------------------------------------------------------- saturation
def saturation_frame(trajectories) -> "pd.DataFrame":  # noqa: F821
    """Per controller: episodes, episodes that saturated, saturated samples (any input) and per input."""
    import pandas as pd

    rows = []
    for t in trajectories:
        sat = np.asarray(t.saturated, bool)  # (B, N, n_u)
        any_input = sat.any(axis=2)
        row = {
            "controller": t.name,
            "episodes": t.batch_size,
            "episodes saturated": int(any_input.any(axis=1).sum()),
            "saturated samples": int(any_input.sum()),
            "most in one episode": int(any_input.sum(axis=1).max()) if t.batch_size else 0,
        }
        for j, sig in enumerate(t.plant.inputs):
            row[f"{sig.name} saturated samples"] = int(sat[..., j].sum())
        rows.append(row)
    return pd.DataFrame(rows)


def saturation_message(trajectories) -> str | None:
    """A warning naming every controller whose inputs saturated, with counts; None when none did."""
    frame = saturation_frame(trajectories)
    hit = frame[frame["saturated samples"] > 0]
    if hit.empty:
        return None
    per = []
    for _, row in hit.iterrows():
        inputs = [
            c.split(" saturated")[0]
            for c in frame.columns
            if c.endswith(" saturated samples") and c != "saturated samples" and row[c] > 0
        ]
        per.append(
            f"{row['controller']}: {row['saturated samples']} samples in {row['episodes saturated']} of "
            f"{row['episodes']} episodes ({', '.join(inputs)}; at most {row['most in one episode']} in one)"
        )
    return (
        "Inputs saturated (the controller asked for more than the actuator gives; the output may miss y_d "
        "meanwhile): " + "; ".join(per) + "."
    )


# ---------------------------------------------------------------------------------------------- downloads
def scenario_hash(scenario: dict) -> str:
    """8 hex digits of the SHA-256 of a scenario (JSON, sorted keys): equal scenarios, equal stamps."""
    text = json.dumps(scenario, sort_keys=True, default=str, ensure_ascii=False)
    return hashlib.sha256(text.encode()).hexdigest()[:8]


def csv_with_scenario(frame, scenario: dict) -> str:
    """CSV text that starts with its scenario as ``# key: value`` lines (``pandas.read_csv(comment="#")``
    reads the table back)."""
    head = "".join(f"# {k}: {_flat(v)}\n" for k, v in scenario.items())
    return head + f"# scenario hash: {scenario_hash(scenario)}\n" + frame.to_csv(index=False)


def _flat(value) -> str:
    if isinstance(value, (list, tuple)):
        return "; ".join(_flat(v) for v in value) or "none"
    if isinstance(value, dict):
        return "; ".join(f"{k} {_flat(v)}" for k, v in value.items()) or "none"
    return "–" if value is None else str(value).replace("\n", " ")


# ---------------------------------------------------------------------------------------------- page defaults
def default_steps(plant=None) -> list[tuple[float, float]]:
    """The Closed loop page's first step reference for a class: three levels inside its set-point range at
    0, 20 and 60 samples (times in seconds, multiples of the sample time)."""
    plant = _plants.get(plant)
    lo, hi = plant.setpoint_range
    levels = (hi, lo + 0.2 * (hi - lo), lo + 0.7 * (hi - lo))
    digits = max(0, 2 - int(math.floor(math.log10(max(hi - lo, 1e-12)))))
    return [(k * plant.ts, round(v, digits)) for k, v in zip((0, 20, 60), levels)]
