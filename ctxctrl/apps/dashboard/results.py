"""The committed output of ``ctxctrl evaluate`` as the dashboard shows it: a class's folder
(:func:`committed_folder`), its sections' tables (:func:`committed_evaluation`), the held-out figure of the
sidebar (:func:`held_out_figure`) and each controller's score beside the NMPC oracle's (:func:`floor_frame`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from ... import plants as _plants
from ...evaluation import folder as evaluation_folder

__all__ = [
    "RESULTS_ROOT",
    "CommittedEvaluation",
    "committed_folder",
    "committed_evaluation",
    "held_out_figure",
    "floor_frame",
]

#: ``ctxctrl evaluate``'s committed output (``results/evaluate`` of the source checkout: ctxctrl/apps/dashboard/ ->
#: the root)
RESULTS_ROOT = Path(__file__).resolve().parents[3] / "results" / "evaluate"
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
