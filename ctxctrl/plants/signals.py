"""The rows of a plant class's tables: a state or an input (:class:`Signal`: name, unit, physical range, label)
and a constant of its model (:class:`Constant`: nominal value, unit, meaning, its own perturbation level), with
the largest relative perturbation a class accepts (:data:`MAX_PERTURBATION`).
"""

from __future__ import annotations

from dataclasses import dataclass

from ..core.validation import check_number

__all__ = ["Signal", "Constant", "MAX_PERTURBATION"]

MAX_PERTURBATION = 0.5  #: largest relative perturbation a sampler accepts (beyond it constants may change sign)
FRACTION = "{} (a fraction, 0.05 = ±5 %)"  #: label of a perturbation setting in its error message


@dataclass(frozen=True)
class Signal:
    """A state or an input of a plant class: its name, unit, physical range and display label.

    For a state, leaving ``(low, high]`` stops an episode (the plant left its physical range); for an
    input, ``[low, high]`` is the actuator's range the closed loop saturates to. ``scale`` is a typical size
    of a change of the signal (same unit): the NMPC scales its decision variables by it.
    """

    name: str  #: identifier (columns, CasADi symbols, OPC UA tags)
    unit: str  #: physical unit, e.g. "%" or "kPa"
    low: float  #: physical lower bound
    high: float  #: physical upper bound
    label: str  #: what it is, e.g. "product composition"
    scale: float = 1.0  #: typical size of a change [unit]

    def __post_init__(self):
        check_number(f"{self.name}: low", self.low)
        check_number(f"{self.name}: high", self.high, self.low, low_open=True)
        check_number(f"{self.name}: scale", self.scale, 0.0, low_open=True)

    @property
    def column(self) -> str:
        """Its column name in tables and CSVs, ``"name [unit]"``."""
        return f"{self.name} [{self.unit}]"

    @property
    def title(self) -> str:
        """Its figure title, ``"label name [unit]"``."""
        return f"{self.label} {self.name} [{self.unit}]"


@dataclass(frozen=True)
class Constant:
    """One constant of a plant class's model."""

    name: str  #: identifier (tables, CSVs, CasADi symbols, disturbance rows)
    nominal: float  #: value of the nominal plant (nonzero: members are ``nominal * (1 + δ)``)
    unit: str  #: physical unit
    meaning: str  #: what it stands for
    perturbation: float | None = None  #: its own default half-width δ (a fraction); None: the class's level

    def __post_init__(self):
        check_number(f"constant {self.name}: nominal", self.nominal)
        if self.nominal == 0:
            raise ValueError(f"constant {self.name}: nominal must be nonzero (members are nominal * (1 + δ))")
        if self.perturbation is not None:
            check_number(FRACTION.format(f"constant {self.name}: perturbation"), self.perturbation, 0, MAX_PERTURBATION)
