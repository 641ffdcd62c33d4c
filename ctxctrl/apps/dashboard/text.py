"""The pages' words for a plant class: a unit squared (:func:`squared`), how far its constants are perturbed
(:func:`perturbation_text`) and what the metrics mean in its output unit (:func:`metrics_help`).
"""

from __future__ import annotations

import math

from ... import plants as _plants

__all__ = ["squared", "perturbation_text", "metrics_help"]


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
