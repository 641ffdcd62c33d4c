"""A page's scenario (the Closed loop's, the Benchmark's: :data:`SCENARIO_FORMS`) as URL query parameters and as a
JSON file (:func:`scenario_to_params`, :func:`scenario_from_params`, :func:`scenario_to_json`,
:func:`scenario_from_json`): one check per field, an error naming it (:class:`ScenarioReading`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

from ... import plants as _plants
from ...controllers import registry
from ...core.safe_io import parse_json
from ...plants import MAX_PERTURBATION
from ...sim.disturbances import TABLE_COLUMNS, schedule_from_table
from ...sim.references import step_reference_from_rows
from .limits import (
    BENCHMARK_LIMITS,
    CLOSED_LOOP_LIMITS,
    PLANT_KINDS,
    benchmark_controllers,
    benchmark_experiments,
    robustness_levels,
)

__all__ = [
    "SCENARIO_FIELDS",
    "BENCHMARK_FIELDS",
    "SCENARIO_FORMS",
    "ScenarioReading",
    "scenario_to_params",
    "scenario_from_params",
    "scenario_to_json",
    "scenario_from_json",
]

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
