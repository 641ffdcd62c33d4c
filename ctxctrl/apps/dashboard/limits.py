"""Per-class defaults and limits of the pages' inputs and what they offer: the Closed loop's first step
reference (:func:`default_steps`) and size limits (:data:`CLOSED_LOOP_LIMITS`, :data:`PLANT_KINDS`), the
Benchmark's limits (:data:`BENCHMARK_LIMITS`), sections (:func:`benchmark_experiments`), controllers
(:func:`benchmark_controllers`) and robustness levels (:func:`robustness_levels`). The pages' labels and checks
and the scenario's validation (:mod:`ctxctrl.apps.dashboard.scenario`) read them.
"""

from __future__ import annotations

import inspect
import math

from ... import plants as _plants
from ...evaluation import evaluate
from ...evaluation import experiments
from ...plants import MAX_PERTURBATION
from ...sim.disturbances import MIN_DISTURBANCE_LENGTH

__all__ = [
    "default_steps",
    "CLOSED_LOOP_LIMITS",
    "BENCHMARK_LIMITS",
    "BENCHMARK_SECTIONS",
    "benchmark_experiments",
    "benchmark_controllers",
    "robustness_levels",
    "PLANT_KINDS",
]


def default_steps(plant) -> list[tuple[float, float]]:
    """The Closed loop page's first step reference for a class: three levels inside its set-point range at
    0, 20 and 60 samples (times in seconds, multiples of the sample time)."""
    plant = _plants.get(plant)
    lo, hi = plant.setpoint_range
    levels = (hi, lo + 0.2 * (hi - lo), lo + 0.7 * (hi - lo))
    digits = max(0, 2 - int(math.floor(math.log10(max(hi - lo, 1e-12)))))
    return [(k * plant.ts, round(v, digits)) for k, v in zip((0, 20, 60), levels)]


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
    "disturbance_samples": (MIN_DISTURBANCE_LENGTH, 1200),  # a disturbance episode [samples]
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
