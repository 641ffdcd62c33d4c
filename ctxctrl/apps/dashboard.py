"""What the dashboard shows beside the experiments: committed results, checkpoint records, saturation counts,
scenario stamps for downloads, per-class defaults and limits of the pages' inputs, and a page's scenario (the
Closed loop's, the Benchmark's: :data:`SCENARIO_FORMS`) as URL query parameters and as a JSON file
(:func:`scenario_to_params`, :func:`scenario_from_params`, :func:`scenario_to_json`, :func:`scenario_from_json`:
one check per field, an error naming it).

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

from ..evaluation import evaluate
from ..evaluation import folder as evaluation_folder
from .. import plants as _plants
from ..model.checkpoint import checkpoint_plant
from ..sim.style import EPISODE_COLOR
from ..core.safe_io import json_lines, parse_json
from ..training.train import STAGE_NAMES
from ..evaluation import experiments
from ..controllers import registry
from ..plants import MAX_PERTURBATION
from ..sim.disturbances import TABLE_COLUMNS, schedule_from_table
from ..sim.references import step_reference_from_rows

__all__ = [
    "CommittedEvaluation",
    "committed_evaluation",
    "perturbation_text",
    "squared",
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
    "CLOSED_LOOP_LIMITS",
    "BENCHMARK_LIMITS",
    "BENCHMARK_SECTIONS",
    "benchmark_experiments",
    "benchmark_controllers",
    "robustness_levels",
    "EPISODE_DASHES",
    "episode_styles",
    "PLANT_KINDS",
    "SCENARIO_FIELDS",
    "BENCHMARK_FIELDS",
    "SCENARIO_FORMS",
    "ScenarioReading",
    "scenario_to_params",
    "scenario_from_params",
    "scenario_to_json",
    "scenario_from_json",
    "floor_frame",
]

#: ``ctxctrl evaluate``'s committed output (``results/evaluate`` of the source checkout: ctxctrl/apps/ -> the root)
RESULTS_ROOT = Path(__file__).resolve().parents[2] / "results" / "evaluate"
#: Section of ``ctxctrl evaluate`` -> what a user reads as its heading.
SECTION_TITLES = {
    "paper": "The paper's protocol (noisy, one shared reference)",
    "noise-free": "Noise-free comparison on held-out plants (a reference per plant)",
    "noise-sweep": "Noise sweep",
    "disturbances": "Unmeasured disturbances",
    "long-run": "One long run (a step every 2 min)",
    "robustness": "Robustness map",
}


# ---------------------------------------------------------------------------------------------- committed results
@dataclass(frozen=True)
class CommittedEvaluation:
    """The committed output of ``ctxctrl evaluate`` for one plant class."""

    folder: Path  #: where it lies
    args: dict  #: the command's arguments (seed, plants per section …)
    sections: dict  #: section -> markdown of its tables (in the index's order)

    @property
    def where(self) -> str:
        """The folder as a user finds it, ``results/evaluate/<class>``."""
        try:
            return self.folder.resolve().relative_to(RESULTS_ROOT.parent.parent).as_posix()
        except ValueError:
            return str(self.folder)

    def title(self, section: str) -> str:
        return SECTION_TITLES.get(section, section)


def committed_folder(plant, root=None) -> Path:
    """``results/evaluate/<class>/``; the default class's results also lie at ``results/evaluate/`` itself
    (where they were written before there were classes)."""
    plant = _plants.get(plant)
    root = Path(RESULTS_ROOT if root is None else root)
    own = root / plant.name
    if (own / evaluation_folder.INDEX).is_file() or plant.name != _plants.DEFAULT:
        return own
    return root


def committed_evaluation(plant, root=None) -> CommittedEvaluation | None:
    """The committed evaluation of a class, or None when there is none (or its index cannot be read)."""
    folder = committed_folder(plant, root)
    index = evaluation_folder.read_index(folder)
    sections = {k: v["markdown"] for k, v in index["sections"].items() if isinstance(v.get("markdown"), str)}
    if not sections:
        return None
    return CommittedEvaluation(folder, index["args"], sections)


def held_out_figure(plant, controller: str = "contextual", root=None) -> str | None:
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


def floor_frame(plant, section: str = "noise-free", root=None):
    """Each controller's committed M-RMSE median beside the NMPC oracle's (about the reference model's
    feed-through floor, which is in every score): the excess over it and the share of the PID-to-oracle gap
    closed (empty for the oracle and the PID themselves); None when the section is not committed. The oracle is
    the best true-state ``NMPC oracle`` row; the PID is the ``PID`` row (nominal-tuned). ``plant``: the page's
    class (a :class:`ctxctrl.plants.PlantClass`, required)."""
    import pandas as pd

    plant = _plants.require(plant, "floor_frame")
    path = committed_folder(plant, root) / evaluation_folder.section_files(section)["summary_csv"]
    try:
        frame = pd.read_csv(path, comment="#")
    except (OSError, ValueError):
        return None
    column = next((c for c in frame.columns if c.startswith("M-RMSE median")), None)
    if column is None or "controller" not in frame:
        return None
    names = frame["controller"].astype(str)
    oracle = frame[names.str.match(r"NMPC oracle N=\d+$")]
    if oracle.empty:
        return None
    floor = float(oracle[column].min())
    pid = frame.loc[names == "PID", column]
    pid = float(pid.iloc[0]) if len(pid) else math.nan
    unit = plant.output.unit
    rows = []
    for name, value in zip(names, frame[column].astype(float)):
        excess = value - floor if abs(value - floor) > 1e-6 * abs(floor) else 0.0  # not 4.7e-9 for the N=10 oracle
        own = name.startswith("NMPC oracle") or name == "PID" or not pid > floor
        rows.append(
            {
                "controller": name,
                f"M-RMSE median [{unit}]": value,
                f"the oracle's [{unit}]": floor,
                f"above the oracle's [{unit}]": excess,
                "PID-to-oracle gap closed [%]": math.nan if own else 100 * (pid - value) / (pid - floor),
            }
        )
    return pd.DataFrame(rows)


def squared(unit: str) -> str:
    """A unit squared, bracketed where it is a compound: ``%²``, ``K²``, ``(mol/L)²`` (not ``mol/L²``).

    Examples
    --------
    >>> squared("%"), squared("mol/L")
    ('%²', '(mol/L)²')
    """
    return f"({unit})²" if any(c in unit for c in "/· *") else f"{unit}²"


def perturbation_text(plant) -> str:
    """How far the class's constants are perturbed, from the class object: ``± 2 % (k0 ± 5 %, EA_over_R and Ti
    ± 0.2 %)`` where some constants have a level of their own, else ``± 5 %``."""
    plant = _plants.get(plant)
    levels = dict(zip(plant.constant_names, (float(v) for v in plant.perturbation_levels)))
    common = float(plant.perturbation)
    own: dict[float, list[str]] = {}
    for name, level in levels.items():
        if not math.isclose(level, common):
            own.setdefault(level, []).append(name)
    text = f"± {100 * common:g} %"
    if own:
        text += (
            " ("
            + ", ".join(
                f"{' and '.join(names)} ± {100 * level:g} %" for level, names in sorted(own.items(), reverse=True)
            )
            + ")"
        )
    return text


def metrics_help(plant) -> str:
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
        "- **The floor.** The reference model M passes each step of r through in the step's own sample, which no "
        f"plant can follow (an input acts on {y} one sample later at the earliest): every controller's M-RMSE holds "
        "that same unavoidable error. This is why the **NMPC oracle**'s M-RMSE is the same on every plant and "
        "horizon: it is the floor itself (plus the oracle's own error). Read each score as its excess over the "
        "oracle's, and the share of the PID-to-oracle gap a controller closes as the measure of what it learned "
        "in context.\n"
        "- **NMPC oracle** knows every plant's true constants as they were at the start: not the unmeasured "
        "disturbances (changes of the constants during the episode, Closed loop's table), nor the noise; **NMPC id** "
        "uses constants identified from open-loop data first; **EKF / offset-free**: the NMPC's state estimator "
        "on the measured output.\n"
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
    head = "".join(_header_lines(k, v) for k, v in scenario.items())
    return head + f"# scenario hash: {scenario_hash(scenario)}\n" + frame.to_csv(index=False)


def _header_lines(key: str, value) -> str:
    """``# key: value``, or for a table (a list of rows: the reference's steps, the disturbances) ``# key:`` and
    one ``#   cell, cell, …`` line per row."""
    if isinstance(value, (list, tuple)) and value and all(isinstance(r, (list, tuple)) for r in value):
        return f"# {key}:\n" + "".join(f"#   {', '.join(_flat(c) for c in row)}\n" for row in value)
    return f"# {key}: {_flat(value)}\n"


def _flat(value) -> str:
    if isinstance(value, (list, tuple)):
        return "; ".join(_flat(v) for v in value) or "none"
    if isinstance(value, dict):
        return "; ".join(f"{k} {_flat(v)}" for k, v in value.items()) or "none"
    return "–" if value is None else str(value).replace("\n", " ")


# ---------------------------------------------------------------------------------------------- page defaults
def default_steps(plant) -> list[tuple[float, float]]:
    """The Closed loop page's first step reference for a class: three levels inside its set-point range at
    0, 20 and 60 samples (times in seconds, multiples of the sample time)."""
    plant = _plants.get(plant)
    lo, hi = plant.setpoint_range
    levels = (hi, lo + 0.2 * (hi - lo), lo + 0.7 * (hi - lo))
    digits = max(0, 2 - int(math.floor(math.log10(max(hi - lo, 1e-12)))))
    return [(k * plant.ts, round(v, digits)) for k, v in zip((0, 20, 60), levels)]


# ---------------------------------------------------------------------------------------------- closed-loop scenario
#: The Closed loop page's size limits (the page's labels and checks and the scenario's validation read them).
CLOSED_LOOP_LIMITS = {
    "samples": (2, 3600),  # episode length [samples]
    "n": (1, 32),  # sampled plants
    "horizon": (1, 30),  # NMPC horizon [samples]
    "noise": 100.0,  # a noise variance may be at most this many times the class's
    "rows": 100,  # rows of the step or the disturbance table
}


def _default(function, name: str):
    return inspect.signature(function).parameters[name].default


#: The Benchmark page's size limits. The lower ones are what :mod:`ctxctrl.evaluation.evaluate` itself enforces with the
#: arguments the page leaves at their defaults (a long run holds a step past its drift start; a disturbance
#: episode room to settle and react); the upper ones keep a dashboard run to minutes.
BENCHMARK_LIMITS = {
    "n": (1, 200),  # plants (episodes) of a run: more than the Closed loop's, which plots every one
    "long_samples": (_default(evaluate.long_run, "drift_start_s") + _default(evaluate.long_run, "step_s"), 3600),
    "disturbance_samples": (evaluate.MIN_DISTURBANCE_LENGTH, 1200),  # a disturbance episode [samples]
}
#: The ``ctxctrl evaluate`` sections the Benchmark page runs (those of them that apply to a class): every section
#: but ``paper-sd``, the paper protocol under the authors' noise reading (the command line's).
BENCHMARK_SECTIONS = tuple(s for s in evaluate.SECTIONS if s != "paper-sd")


def benchmark_experiments(plant) -> list[str]:
    """The sections of :data:`BENCHMARK_SECTIONS` that apply to a class (each experiment's ``applies``)."""

    cls = _plants.get(plant)
    return [s for s in BENCHMARK_SECTIONS if experiments.get(s).applies(cls)]


def benchmark_controllers() -> list[str]:
    """The registry names the Benchmark page offers: every evaluate section's default controllers, in order."""
    return list(dict.fromkeys(n for s in evaluate.SECTIONS for n in evaluate.SECTION_CONTROLLERS[s]))


def robustness_levels(plant) -> list[float]:
    """The perturbation levels [± %] the Benchmark page offers for the robustness map: 0 to 10 times the class's
    level, up to :data:`ctxctrl.plants.MAX_PERTURBATION` (whole numbers as ints)."""

    p = 100 * _plants.get(plant).perturbation
    levels = (round(m * p, 3) for m in (0, 0.5, 1, 2, 3, 4, 5, 6, 8, 10))
    return sorted({int(v) if float(v).is_integer() else v for v in levels if v <= 100 * MAX_PERTURBATION})


PLANT_KINDS = ("nominal", "sampled", "previous")  #: the page's plants: nominal, sampled here, from the Plants page
SCENARIO_VERSION = 1  #: the ``"ctxctrl <page> scenario"`` entry of a scenario file
_MAX_SEED = 2**31 - 1


#: scenario field -> what it is (the URL parameter and the JSON key are the field's name)
SCENARIO_FIELDS = {
    "plant": "the plant class",
    "seed": "the seed",
    "checkpoint": "the sidebar's checkpoint, a file path",
    "length": "the episode length [s]",
    "steps": "the step reference, rows of time [s] and level",
    "disturbances": "the disturbances, rows of time [s], constant, change, kind, ramp [s]",
    "plants": "the plants",
    "level": "the perturbation level [± %]",
    "n": "the number of plants",
    "pick": "which previously sampled plant",
    "noise": "noise on or off",
    "pvar": "the process noise variances",
    "mvar": "the measurement noise variance",
    "controllers": "the controllers",
    "checkpoints": "the other checkpoints compared, file paths",
    "horizon": "the NMPC horizon [samples]",
    "ekf": "the NMPC state from an EKF",
}
#: The Benchmark page's scenario fields (as :data:`SCENARIO_FIELDS`); an experiment's own fields are written only
#: for it (``levels`` for the robustness map, ``long_length`` for the long run, ``disturbance_length``).
BENCHMARK_FIELDS = {
    "plant": SCENARIO_FIELDS["plant"],
    "seed": SCENARIO_FIELDS["seed"],
    "checkpoint": SCENARIO_FIELDS["checkpoint"],
    "experiment": "the experiment, an evaluate section",
    "n": "the number of plants",
    "levels": "the robustness map's perturbation levels [± %]",
    "long_length": "the long run's length [s]",
    "disturbance_length": "the disturbance episodes' length [s]",
    "controllers": "the controllers",
    "checkpoints": SCENARIO_FIELDS["checkpoints"],
}
#: Page (its URL path) -> its scenario's fields; one reader and writer serves them all.
SCENARIO_FORMS = {"closed_loop": SCENARIO_FIELDS, "benchmark": BENCHMARK_FIELDS}
_FORM_TITLES = {"closed_loop": "Closed loop", "benchmark": "Benchmark"}


def _file_key(page: str) -> str:
    """A scenario file's marker entry: ``"ctxctrl closed-loop scenario"``, ``"ctxctrl benchmark scenario"``."""
    return f"ctxctrl {page.replace('_', '-')} scenario"


@dataclass(frozen=True)
class ScenarioReading:
    """What a URL's query parameters or a scenario file said: the fields that are valid (``values``, typed as
    :func:`scenario_to_json` writes them) and one message per field that is not (``errors``: the field, what
    is allowed, what was given). A page applies ``values`` and shows ``errors``; its other inputs stay."""

    values: dict
    errors: tuple = ()


def _number(field, value, low=None, high=None, whole=False):
    given = value
    if isinstance(value, str):
        try:
            value = float(value.strip())
        except ValueError:
            value = value.strip()
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (not whole or float(value).is_integer())
    ok = ok and (low is None or value >= low) and (high is None or value <= high)
    if not ok:
        kind = "a whole number" if whole else "a number"
        where = f" in [{low:g}, {high:g}]" if low is not None and high is not None else ""
        raise ValueError(f"{field}: must be {kind}{where}; got {given!r}")
    return int(value) if whole else float(value)


def _flag(field, value) -> bool:
    words = {"1": True, "true": True, "on": True, "0": False, "false": False, "off": False}
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.strip().lower() in words:
        return words[value.strip().lower()]
    raise ValueError(f"{field}: must be on or off (1/0, true/false); got {value!r}")


def _rows(field, value, width: int) -> list:
    """A table as a list of rows: JSON lists, or the URL's ``a:b,c:d`` text."""
    if isinstance(value, str):
        value = [row.split(":") for row in value.split(",")] if value.strip() else []
    if not isinstance(value, (list, tuple)) or not all(isinstance(r, (list, tuple)) for r in value):
        raise ValueError(f"{field}: must be a list of rows of {width} cells; got {value!r}")
    if len(value) > CLOSED_LOOP_LIMITS["rows"]:
        raise ValueError(f"{field}: at most {CLOSED_LOOP_LIMITS['rows']} rows; got {len(value)}")
    bad = [i for i, r in enumerate(value, 1) if len(r) != width]
    if bad:
        raise ValueError(f"{field}: row {bad[0]} has {len(value[bad[0] - 1])} cells; each row needs {width}")
    return [list(r) for r in value]


def _blank(value) -> bool:
    """An empty cell of a table (the library's tables read it as the column's default)."""
    return (
        value is None or (isinstance(value, float) and math.isnan(value)) or str(value).strip() in ("", "nan", "None")
    )


EPISODE_DASHES = ("solid", "dash", "dot", "dashdot", "longdash", "longdashdot", "5px 2px", "1px 4px")


def episode_styles(fig, trajectories, episodes) -> None:
    """Tell the episodes of :func:`ctxctrl.sim.trajectory.comparison_figure` apart, in place: each episode's lines
    get their own dash style (:data:`EPISODE_DASHES`; a controller keeps its colour) and the legend one entry
    per episode naming it, in :data:`~ctxctrl.sim.style.EPISODE_COLOR` (no signal's or controller's).
    Nothing changes for one episode."""
    episodes = list(episodes)
    if len(episodes) < 2 or not trajectories:
        return
    per_episode = 1 + trajectories[0].plant.n_inputs  # comparison_figure: the output, then each input
    names = {t.name for t in trajectories}
    seen: dict = {}
    for trace in fig.data:
        if trace.legendgroup in names:
            j = seen.get(trace.legendgroup, 0) // per_episode
            seen[trace.legendgroup] = seen.get(trace.legendgroup, 0) + 1
            trace.update(line_dash=EPISODE_DASHES[j % len(EPISODE_DASHES)])
    for j, ep in enumerate(episodes):
        dash = EPISODE_DASHES[j % len(EPISODE_DASHES)]
        fig.add_scatter(
            x=[None], y=[None], mode="lines", name=f"episode {ep}", line=dict(color=EPISODE_COLOR, dash=dash)
        )


def _names(field, value) -> list[str]:
    if isinstance(value, str):
        value = [v for v in value.split(",") if v.strip()]
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
        raise ValueError(f"{field}: must be a list of names; got {value!r}")
    return [v.strip() for v in value]


def _seconds(field, value, samples: tuple[int, int], ts: float) -> float:
    """A length [s] of ``samples`` = (low, high) samples of ``ts`` s, a whole number of samples."""
    length = _number(field, value, samples[0] * ts, samples[1] * ts)
    if abs(length / ts - round(length / ts)) > 1e-9:
        raise ValueError(f"{field}: must be a multiple of the sample time {ts:g} s; got {length:g}")
    return length


def _benchmark_field(field: str, name: str, value, cls):
    """A Benchmark field :func:`_check_field` does not share with the Closed loop's."""
    lim = BENCHMARK_LIMITS
    if name == "experiment":
        offered = benchmark_experiments(cls)
        if value not in offered:
            raise ValueError(f"{field}: must be one of {', '.join(offered)} for the {cls.name}; got {value!r}")
        return value
    if name == "n":
        return _number(field, value, *lim["n"], whole=True)
    if name == "levels":
        offered = robustness_levels(cls)
        levels = [_number(field, v) for v in (value.split(",") if isinstance(value, str) else value)]
        bad = [v for v in levels if v not in offered]
        if bad or not levels:
            raise ValueError(
                f"{field}: each must be one of {', '.join(map(_text, offered))}; got {_text(bad) if bad else 'none'}"
            )
        return [int(v) if float(v).is_integer() else v for v in levels]
    if name == "long_length":
        return _seconds(field, value, lim["long_samples"], cls.ts)
    if name == "disturbance_length":
        return _seconds(field, value, lim["disturbance_samples"], cls.ts)
    if name == "controllers":
        offered = benchmark_controllers()
        names = _names(field, value)
        unknown = [v for v in names if v not in offered]
        if unknown:
            raise ValueError(f"{field}: each must be one of {', '.join(offered)}; got {', '.join(unknown)}")
        return names
    raise KeyError(name)


def _check_field(name: str, value, cls, length_s: float | None, page: str = "closed_loop"):
    """One scenario field of ``page``'s form, checked and typed for the class ``cls`` (``length_s``: the episode
    length the tables are checked against); ValueError naming the field and what is allowed."""

    field = f"{name} ({SCENARIO_FORMS[page][name]})"
    if page == "benchmark" and name not in ("plant", "seed", "checkpoint", "checkpoints"):
        return _benchmark_field(field, name, value, cls)
    lim = CLOSED_LOOP_LIMITS
    n_samples = int(round((length_s or lim["samples"][1] * cls.ts) / cls.ts))
    if name == "plant":
        if value not in _plants.names():
            raise ValueError(f"{field}: must be one of {', '.join(_plants.names())}; got {value!r}")
        return value
    if name == "seed":
        return _number(field, value, 0, _MAX_SEED, whole=True)
    if name == "length":
        return _seconds(field, value, lim["samples"], cls.ts)
    if name == "steps":
        rows = [[_number(field, c) for c in r] for r in _rows(field, value, 2)]
        try:
            step_reference_from_rows(rows, n_samples, plant=cls)
        except ValueError as exc:
            raise ValueError(f"{field}: {exc}") from None
        return rows
    if name == "disturbances":
        rows = _rows(field, value, len(TABLE_COLUMNS))
        rows = [
            [_number(field, t), str(c), _number(field, d), "relative" if _blank(k) else str(k), 0.0 if _blank(r) else r]
            for t, c, d, k, r in rows
        ]
        rows = [[*r[:4], _number(field, r[4], 0.0)] for r in rows]
        try:
            schedule_from_table([dict(zip(TABLE_COLUMNS, r)) for r in rows], n_samples, plant=cls)
        except ValueError as exc:
            raise ValueError(f"{field}: {exc}") from None
        return rows
    if name == "plants":
        if value not in PLANT_KINDS:
            raise ValueError(f"{field}: must be one of {', '.join(PLANT_KINDS)}; got {value!r}")
        return value
    if name == "level":
        return _number(field, value, 0.0, 100 * MAX_PERTURBATION)
    if name == "n":
        return _number(field, value, *lim["n"], whole=True)
    if name == "pick":
        if value == "all":
            return value
        return (
            f"plant {_number(f'{field} (all, or a plant number)', str(value).removeprefix('plant '), 0, 10**6, True)}"
        )
    if name in ("noise", "ekf"):
        return _flag(field, value)
    if name == "pvar":
        defaults = np.atleast_1d(cls.noise.process_var)
        values = value.split(",") if isinstance(value, str) else np.atleast_1d(value).tolist()
        if len(values) != len(defaults):
            per = " (one per state: " + ", ".join(s.name for s in cls.states) + ")" if len(defaults) > 1 else ""
            raise ValueError(
                f"{field}: needs {len(defaults)} number{'s' if len(defaults) > 1 else ''}{per}; got {value!r}"
            )
        return [_number(field, v, 0.0, lim["noise"] * float(d)) for v, d in zip(values, defaults)]
    if name == "mvar":
        return _number(field, value, 0.0, lim["noise"] * cls.noise.measurement_var)
    if name == "controllers":
        offered = [k.kind for k in registry.kinds() if k.example is not None]
        names = _names(field, value)
        unknown = [v for v in names if v not in offered]
        if unknown:
            raise ValueError(f"{field}: each must be one of {', '.join(offered)}; got {', '.join(unknown)}")
        return names
    if name == "checkpoints":
        return _names(field, value)
    if name == "checkpoint":
        if not isinstance(value, str) or not value.strip():
            raise ValueError(f"{field}: must be a file path; got {value!r}")
        return value.strip()
    if name == "horizon":
        return _number(field, value, *lim["horizon"], whole=True)
    raise KeyError(name)


def _form(page: str) -> dict:
    if page not in SCENARIO_FORMS:
        raise ValueError(f"no scenario form for the page {page!r}; pages with one: {', '.join(SCENARIO_FORMS)}")
    return SCENARIO_FORMS[page]


def _read_scenario(given: dict, plant, page: str = "closed_loop") -> ScenarioReading:
    """Check each field of ``given`` (typed or text) against ``page``'s form; fields that are not its fields are
    errors too. ``plant``: the page's class (a :class:`ctxctrl.plants.PlantClass`, required); a scenario that
    names another class (its ``plant`` field) is checked for that one, and the frame switches the page to it."""
    fields = _form(page)
    values, errors = {}, []
    unknown = sorted(set(given) - set(fields))
    if unknown:
        errors.append(
            f"unknown field{'s' if len(unknown) > 1 else ''} {', '.join(unknown)}: allowed are {', '.join(fields)}"
        )
    cls = _plants.require(plant, "reading a scenario")
    order = ["plant", "length"] + [f for f in fields if f not in ("plant", "length")]
    for name in order:
        if name not in given or name not in fields:
            continue
        try:
            values[name] = _check_field(name, given[name], cls, values.get("length"), page)
        except ValueError as exc:
            errors.append(str(exc))
            continue
        if name == "plant":
            cls = _plants.get(values["plant"])
    return ScenarioReading(values, tuple(errors))


def _text(value) -> str:
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return str(int(value)) if value.is_integer() else repr(value)
    if isinstance(value, (list, tuple)):
        return ",".join(":".join(map(_text, v)) if isinstance(v, (list, tuple)) else _text(v) for v in value)
    return str(value)


def scenario_to_params(scenario: dict, page: str = "closed_loop") -> dict[str, str]:
    """A page's scenario (fields of its :data:`SCENARIO_FORMS` entry, :data:`SCENARIO_FIELDS` for the Closed
    loop) as URL query parameters, one per field: numbers as written, on/off as 1/0, lists comma-separated,
    table rows ``time:level,...`` (a disturbance row ``time:constant:change:kind:ramp``). None values are left
    out."""
    fields = _form(page)
    return {k: _text(v) for k, v in scenario.items() if v is not None and k in fields}


def scenario_from_params(params, plant, page: str = "closed_loop") -> ScenarioReading:
    """The scenario the URL's query parameters give (:func:`scenario_to_params`'s form), checked field by field
    for the class the parameters name (their ``plant``: the frame then switches the page to that class), else for
    ``plant``, the page's class (a :class:`ctxctrl.plants.PlantClass`, required); a parameter that is not one of
    the page's fields is an error too."""
    given = {k: (v[-1] if isinstance(v, list) and v else v) for k, v in dict(params).items()}
    return _read_scenario(given, plant, page)


def scenario_to_json(scenario: dict, page: str = "closed_loop") -> str:
    """A scenario file: ``{"ctxctrl closed-loop scenario": 1, <field>: <value>, ...}`` (JSON, one field a line;
    ``"ctxctrl benchmark scenario"`` for the Benchmark page's)."""
    fields = _form(page)
    body = {k: v for k, v in scenario.items() if v is not None and k in fields}
    return json.dumps({_file_key(page): SCENARIO_VERSION, **body}, indent=1, ensure_ascii=False) + "\n"


def scenario_from_json(text, plant, page: str = "closed_loop") -> ScenarioReading:
    """The scenario of a file :func:`scenario_to_json` wrote for ``page`` (bytes or text), checked field by field
    for the class the file names (its ``plant``: the frame then switches the page to that class), else for
    ``plant``, the page's class (a :class:`ctxctrl.plants.PlantClass`, required); a file that is not JSON, not an
    object or not that page's scenario file is one error and no values."""
    if isinstance(text, bytes):
        if len(text) > 2**20:
            return ScenarioReading({}, (f"a scenario file is at most 1 MiB; this one has {len(text)} bytes",))
        text = text.decode("utf-8", errors="replace")
    try:
        data = parse_json(text, "the scenario file")  # bounded nesting: a file nested 50 000 deep is refused
    except ValueError as exc:
        return ScenarioReading({}, (str(exc),))
    _form(page)
    key = _file_key(page)
    if not isinstance(data, dict) or data.get(key) != SCENARIO_VERSION:
        other = [p for p in SCENARIO_FORMS if isinstance(data, dict) and _file_key(p) in data and p != page]
        where = f" (this is a {_FORM_TITLES[other[0]]} scenario: load it on that page)" if other else ""
        return ScenarioReading(
            {}, (f'not a scenario file: it must be a JSON object with "{key}": {SCENARIO_VERSION}{where}',)
        )
    return _read_scenario({k: v for k, v in data.items() if k != key}, plant, page)
