"""The public API (``ctxctrl.__all__``) carries numpydoc docstrings that name every parameter.

``numpydoc.validate`` reads each docstring against its signature; a parameter added without its line in the
Parameters section (or documented but gone, or out of order) fails here, as python-control's tests check
that public arguments are documented.
"""

import inspect

import pytest
from numpydoc.validate import validate

import ctxctrl
from ctxctrl.controllers import Controller

#: numpydoc's checks every public callable must pass: a docstring with a one-line summary ending in a
#: period; known sections in order; Parameters naming each parameter of the signature, in order, each with a
#: type and a description; Returns (with a description) where it returns something, Yields where it yields.
REQUIRED = {
    "GL03": "double blank line",
    "GL06": "unknown section",
    "GL07": "sections out of order",
    "GL08": "no docstring",
    "SS01": "no summary",
    "SS03": "summary without a period",
    "SS06": "summary over one line",
    "PR01": "parameters not documented",
    "PR02": "unknown parameters documented",
    "PR03": "parameters in the wrong order",
    "PR04": "parameter without a type",
    "PR07": "parameter without a description",
    "PR10": "no space before the colon",
    "RT01": "no Returns section",
    "RT03": "return value without a description",
    "YD01": "no Yields section",
}

PUBLIC = [name for name in ctxctrl.__all__ if not inspect.ismodule(getattr(ctxctrl, name))]
#: the interface every controller implements, documented once on the base class
INTERFACE = [Controller.reset, Controller.step]


def _path(obj) -> str:
    return f"{obj.__module__}.{obj.__qualname__}"


def _problems(obj) -> list[str]:
    return [f"{code} {msg}" for code, msg in validate(_path(obj))["errors"] if code in REQUIRED]


@pytest.mark.parametrize("name", PUBLIC)
def test_public_callable_has_numpydoc_sections_its_signature_needs(name):
    assert _problems(getattr(ctxctrl, name)) == []


@pytest.mark.parametrize("method", INTERFACE, ids=lambda m: m.__qualname__)
def test_controller_interface_is_documented(method):
    assert _problems(method) == []


def _raises_itself(obj) -> bool:
    """Whether the callable's own code (a class: its ``__init__`` / ``__post_init__``) has a raise statement."""
    if inspect.isclass(obj):  # a dataclass's generated __init__ has no source: its checks are __post_init__'s
        parts = [vars(obj)[m] for m in ("__init__", "__post_init__") if m in vars(obj)]
    else:
        parts = [obj]
    sources = []
    for part in parts:
        try:
            sources.append(inspect.getsource(part))
        except OSError:
            pass
    return any("raise " in source for source in sources)


@pytest.mark.parametrize("name", [n for n in PUBLIC if _raises_itself(getattr(ctxctrl, n))])
def test_public_callable_that_raises_has_a_raises_section(name):
    assert "\nRaises\n------\n" in inspect.cleandoc(getattr(ctxctrl, name).__doc__)


def test_the_check_catches_an_undocumented_parameter():
    def run(plants, seed=0, speed_up=1.0):
        """Run it.

        Parameters
        ----------
        plants : PlantBatch
            The plants.
        seed : int
            Seed.
        """

    run.__module__, run.__qualname__ = __name__, "run"
    globals()["run"] = run
    try:
        assert _problems(run) == ["PR01 Parameters {'speed_up'} not documented"]
    finally:
        del globals()["run"]
