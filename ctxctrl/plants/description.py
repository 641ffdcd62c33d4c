"""What a plant class declares about itself, checked: its states, inputs and constants (none missing, no
duplicate names; the output among the states), the sample time, the signals' ranges, the constants'
perturbation levels, the references' ranges, the disturbance constants and the free states; its sizes and its
signal layout.

:class:`ClassDescription` holds these methods of :class:`~ctxctrl.plants.PlantClass` (which inherits them and
calls the ``_set_*`` checks from its constructor).
"""

from __future__ import annotations

import numpy as np

from .signals import FRACTION, MAX_PERTURBATION, Constant
from ..core.validation import check_int, check_number

__all__ = ["ClassDescription"]


class ClassDescription:
    """The checked signals, constants, ranges and disturbances of a plant class, its sizes and names (methods of
    :class:`~ctxctrl.plants.PlantClass`)."""

    def _set_signals(self, states, inputs, constants, output: str) -> None:
        """The states, inputs and constants (none missing, no duplicate names) and the output among the states."""
        name = self.name
        self.states, self.inputs, self.constants = tuple(states), tuple(inputs), tuple(constants)
        for what, items in (("states", self.states), ("inputs", self.inputs), ("constants", self.constants)):
            if not items:
                raise ValueError(f"plant class {name}: needs at least one of {what}")
            names = [s.name for s in items]
            if len(set(names)) != len(names):
                raise ValueError(f"plant class {name}: duplicate names in {what}: {names}")
        self.state_names = tuple(s.name for s in self.states)
        self.input_names = tuple(s.name for s in self.inputs)
        self.constant_names = tuple(c.name for c in self.constants)
        if output not in self.state_names:
            raise ValueError(f"plant class {name}: output {output!r} must be one of its states {self.state_names}")
        self.output_index = self.state_names.index(output)
        self.output = self.states[self.output_index]

    def _set_ranges(self, ts, equation_time_unit_s, perturbation, setpoint_range, hold_range) -> None:
        """The sample time, the nominal constants, the signals' ranges, the perturbations and the references'."""
        name = self.name
        self.ts = check_number(f"plant class {name}: ts [s]", ts, 0, low_open=True)
        self.equation_time_unit_s = check_number(
            f"plant class {name}: equation_time_unit_s", equation_time_unit_s, 0, low_open=True
        )
        self.nominal = np.array([c.nominal for c in self.constants], dtype=float)
        self.nominal.setflags(write=False)
        self.state_low = np.array([s.low for s in self.states])
        self.state_high = np.array([s.high for s in self.states])
        self.input_low = np.array([s.low for s in self.inputs])
        self.input_high = np.array([s.high for s in self.inputs])
        for a in (self.state_low, self.state_high, self.input_low, self.input_high):
            a.setflags(write=False)
        self.perturbation = check_number(
            FRACTION.format(f"plant class {name}: perturbation"), perturbation, 0, MAX_PERTURBATION
        )
        self.perturbation_levels = np.array(
            [self.perturbation if c.perturbation is None else c.perturbation for c in self.constants]
        )
        self.perturbation_levels.setflags(write=False)
        lo, hi = (float(v) for v in setpoint_range)
        if not (self.output.low <= lo <= hi <= self.output.high):
            raise ValueError(
                f"plant class {name}: setpoint_range {setpoint_range} must lie inside the output's "
                f"range [{self.output.low}, {self.output.high}] {self.output.unit}"
            )
        self.setpoint_range = (lo, hi)
        self.hold_range = (
            check_int(f"plant class {name}: hold_range[0]", hold_range[0]),
            check_int(f"plant class {name}: hold_range[1]", hold_range[1], hold_range[0]),
        )

    def _set_disturbances(self, disturbances, free_states, output: str) -> None:
        """The disturbance constants (with their largest relative steps) and the free states (not the output)."""
        name = self.name
        disturbances = dict(disturbances or {})
        unknown = sorted(set(disturbances) - set(self.constant_names))
        if unknown:
            raise ValueError(f"plant class {name}: disturbances {unknown} are not constants of the class")
        for k, v in disturbances.items():
            check_number(f"plant class {name}: largest relative step of disturbance {k}", v, 0, 0.9, low_open=True)
        self.disturbances = tuple(disturbances)  #: names of the disturbance constants
        self.disturbance_sizes = disturbances  #: name -> largest relative step
        self.free_states = dict(free_states or {})
        unknown = sorted(set(self.free_states) - set(self.state_names) | ({output} & set(self.free_states)))
        if unknown:
            raise ValueError(f"plant class {name}: free_states {unknown} must be states other than the output")

    # ---- sizes and names
    @property
    def n_states(self) -> int:
        """Number of states ``n_x``."""
        return len(self.states)

    @property
    def n_inputs(self) -> int:
        """Number of inputs ``n_u``."""
        return len(self.inputs)

    @property
    def n_constants(self) -> int:
        """Number of constants ``n_c`` (the width of a row of :attr:`PlantBatch.theta`)."""
        return len(self.constants)

    def constant(self, name: str) -> Constant:
        """The constant called ``name``.

        Parameters
        ----------
        name : str
            One of :attr:`constant_names`.

        Returns
        -------
        Constant
            Its row of the constants table.

        Raises
        ------
        ValueError
            For an unknown name (the message lists the allowed ones).
        """
        if name not in self.constant_names:
            raise ValueError(f"unknown constant {name!r} of the {self.name}; allowed: {', '.join(self.constant_names)}")
        return self.constants[self.constant_names.index(name)]

    def signal_layout(self) -> dict:
        """Plain description of the signals (stored in checkpoints, shown by ``ctxctrl plants``).

        Returns
        -------
        dict
            ``"plant"`` (the class's name), ``"states"`` and ``"inputs"`` (lists of names), ``"output"`` (its
            name) and ``"units"`` (name -> unit of every state and input).
        """
        return {
            "plant": self.name,
            "states": list(self.state_names),
            "inputs": list(self.input_names),
            "output": self.output.name,
            "units": {s.name: s.unit for s in self.states + self.inputs},
        }
