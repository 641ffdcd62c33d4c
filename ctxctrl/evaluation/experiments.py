"""The experiment registry: each section of ``ctxctrl evaluate`` registers itself once.

An :class:`Experiment` holds the section's library function, how the CLI runs it from its arguments, its
result type, its figures, the CLI flag that counts its plants, which classes it applies to and the headline
metric of its "best non-oracle" line; its file prefix is the evaluation folder's (:data:`ctxctrl.evaluation.folder.
SECTION_PREFIX`, the module that owns that layout). ``ctxctrl evaluate`` and the dashboard's Benchmark page
dispatch through :func:`get`. The sections are registered by :mod:`ctxctrl.evaluation.evaluate`, which the
package's ``__init__`` imports (so they are registered once anything of :mod:`ctxctrl.evaluation` is imported), a new
one with one more :func:`register` call beside its function.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .folder import SECTION_PREFIX
from ..controllers.registry import is_oracle

__all__ = ["Experiment", "register", "get", "experiments", "for_result", "best_non_oracle_line"]


@dataclass(frozen=True)
class Experiment:
    """One section of ``ctxctrl evaluate``."""

    section: str  #: its key, e.g. "paper" (``--sections``)
    title: str  #: what it is, one line
    function: Callable  #: the library function ``function(controllers, **options) -> result``
    result_type: type  #: what it returns
    run: Callable  #: ``run(controllers, args, checked, common, progress)``: the CLI's call of it
    figures: Callable  #: ``figures(result) -> {name: figure}``
    plants_flag: str  #: the CLI flag counting its plants, e.g. "--paper-plants"
    length_flag: str = "--length"  #: the CLI flag of its episode length [samples]
    headline: Callable | None = None  #: ``headline(result) -> [(label, {controller: value})]``, lower is better
    applies: Callable = lambda plant: True  #: ``applies(plant class) -> bool``: whether it runs for the class
    order: int = 100  #: position in listings

    @property
    def prefix(self) -> str:
        """The prefix of its files in an evaluation folder."""
        return SECTION_PREFIX[self.section]


_EXPERIMENTS: dict[str, Experiment] = {}


def register(experiment: Experiment) -> Experiment:
    """Add a section (ValueError if its key is taken or the evaluation folder has no prefix for it)."""
    if experiment.section in _EXPERIMENTS:
        raise ValueError(f"experiment {experiment.section!r} is registered already")
    if experiment.section not in SECTION_PREFIX:
        raise ValueError(
            f"experiment {experiment.section!r} has no file prefix in ctxctrl.evaluation.folder.SECTION_PREFIX"
        )
    _EXPERIMENTS[experiment.section] = experiment
    return experiment


def experiments() -> tuple[Experiment, ...]:
    """Every registered section, in listing order."""
    return tuple(sorted(_EXPERIMENTS.values(), key=lambda e: e.order))


def get(section: str) -> Experiment:
    """The section ``section``; ValueError naming the registered ones otherwise."""
    known = {e.section: e for e in experiments()}
    if section not in known:
        raise ValueError(f"unknown section {section!r}; allowed: {', '.join(known)}")
    return known[section]


def for_result(result) -> Experiment:
    """The section whose result type ``result`` is (the first registered: the paper protocol for a plain
    comparison)."""
    for e in experiments():
        if type(result) is e.result_type:
            return e
    raise ValueError(f"no experiment returns a {type(result).__name__}")


def best_non_oracle_line(result) -> str:
    """``"best non-oracle: ..."``: per headline metric of the result's section, the best controller that does
    not know the true plant, and the contextual controller against it; empty without a headline."""
    experiment = for_result(result)
    if experiment.headline is None:
        return ""
    lines = []
    for label, values in experiment.headline(result):
        fair = {c: v for c, v in values.items() if not is_oracle(c) and np.isfinite(v)}
        if not fair:
            continue
        best = min(fair, key=fair.get)
        text = f"best non-oracle ({label}): {best} {fair[best]:.4g}"
        if "contextual" in fair and best != "contextual" and fair[best] > 0:
            text += f"; contextual {fair['contextual']:.4g} = {fair['contextual'] / fair[best]:.3g} × {best}"
        elif best == "contextual" and len(fair) > 1:
            second = min((c for c in fair if c != best), key=fair.get)
            text += (
                f"; next {second} {fair[second]:.4g} (contextual = {fair[best] / fair[second]:.3g} × it)"
                if fair[second] > 0
                else ""
            )
        lines.append(text)
    return "\n\n".join(lines)
