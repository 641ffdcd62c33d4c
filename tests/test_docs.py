"""The public API (``ctxctrl.__all__``) carries numpydoc docstrings that name every parameter.

``numpydoc.validate`` reads each docstring against its signature: every public callable, and every public
method and property of the public classes (no leading underscore, defined in ctxctrl: a class's own or its
ctxctrl base class's, each checked once where it is defined). A parameter added without its line in the
Parameters section (or documented but gone, or out of order) fails here, as python-control's tests check
that public arguments are documented. Every repository path the README and docs/ cite exists.
"""

import inspect
import re
from pathlib import Path

import pytest
from numpydoc.docscrape import get_doc_object
from numpydoc.validate import validate

import ctxctrl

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


def _members() -> dict[str, object]:
    """``{"Class.name": function or property}``: the public methods and properties of the public classes.

    Each is taken where it is defined (a base class's method once, on the base class), as the plain function
    (a classmethod's or a cached method's), so that numpydoc checks its signature and its Returns; a property
    as the property (a summary, no Parameters or Returns).
    """
    members = {}
    for cls in (getattr(ctxctrl, n) for n in PUBLIC if inspect.isclass(getattr(ctxctrl, n))):
        for klass in cls.__mro__:
            for name, member in vars(klass).items():
                if isinstance(member, (classmethod, staticmethod)):
                    member = member.__func__
                if name.startswith("_") or not (isinstance(member, property) or callable(member)):
                    continue
                code = inspect.unwrap(member.fget if isinstance(member, property) else member)
                if getattr(code, "__module__", "").startswith("ctxctrl."):
                    members[f"{klass.__qualname__}.{name}"] = member if isinstance(member, property) else code
    return members


MEMBERS = _members()


def _problems(obj) -> list[str]:
    return [f"{code} {msg}" for code, msg in validate(get_doc_object(obj))["errors"] if code in REQUIRED]


@pytest.mark.parametrize("name", PUBLIC)
def test_public_callable_has_numpydoc_sections_its_signature_needs(name):
    assert _problems(getattr(ctxctrl, name)) == []


def test_the_public_classes_methods_are_collected():
    wanted = {"ClassEquations.casadi_step", "ReferenceModel.tustin", "Trajectory.m_rmse", "Controller.step"}
    assert wanted <= set(MEMBERS)  # PlantClass.casadi_step: checked on ClassEquations, where it is defined
    assert "PID.step" in MEMBERS and "PID.plant_class" not in MEMBERS  # inherited: checked on Controller
    assert not [name for name in MEMBERS if name.split(".")[-1].startswith("_")]


@pytest.mark.parametrize("name", MEMBERS)
def test_public_method_has_numpydoc_sections_its_signature_needs(name):
    assert _problems(MEMBERS[name]) == []


def _raises_itself(obj) -> bool:
    """Whether the callable's own code (a class: its ``__init__`` / ``__post_init__``) has a raise statement
    (an interface's ``raise NotImplementedError`` aside)."""
    if isinstance(obj, property):
        parts = [obj.fget]
    elif inspect.isclass(obj):  # a dataclass's generated __init__ has no source: its checks are __post_init__'s
        parts = [vars(obj)[m] for m in ("__init__", "__post_init__") if m in vars(obj)]
    else:
        parts = [obj]
    sources = []
    for part in parts:
        try:
            sources.append(inspect.getsource(part))
        except OSError:
            pass
    return any("raise " in source.replace("raise NotImplementedError", "") for source in sources)


@pytest.mark.parametrize("name", [n for n in PUBLIC if _raises_itself(getattr(ctxctrl, n))])
def test_public_callable_that_raises_has_a_raises_section(name):
    assert "\nRaises\n------\n" in inspect.cleandoc(getattr(ctxctrl, name).__doc__)


@pytest.mark.parametrize("name", [n for n in MEMBERS if _raises_itself(MEMBERS[n])])
def test_public_method_that_raises_has_a_raises_section(name):
    assert "\nRaises\n------\n" in inspect.cleandoc(MEMBERS[name].__doc__ or "")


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

    assert _problems(run) == ["PR01 Parameters {'speed_up'} not documented"]


# ------------------------------------------------------------------------------------------ cited paths

ROOT = Path(__file__).resolve().parents[1]
#: the documents a newcomer reads: the README and every page of docs/
DOCUMENTS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
#: a repository path as the documents cite one: under a folder of the repository, or a file at its root
CITED = re.compile(
    r"(?<![\w./-])((?:ctxctrl|tests|docs|checkpoints|results|benchmarks|pages)/[\w./-]*[\w/]"
    r"|(?:app\.py|Makefile|pyproject\.toml|setup\.py|constraints\.txt))(?![\w<*{-])"
)


def cited_paths(text: str) -> set[str]:
    """Repository paths a document cites (placeholders such as ``<class>`` or ``*`` left out; a test id's
    ``::name`` and a line's ``:12`` cut off)."""
    out = set()
    for m in CITED.finditer(text):
        path = m.group(1).rstrip("./")
        if path and not re.search(r"[<>*{}]", text[m.start() : m.end() + 1]) and not re.search(r"-v\d+$", path):
            out.add(path)  # (a name ending in -v0 is a Gymnasium id such as ctxctrl/cstr-v0, not a path)
    return out


def test_the_path_finder_finds_what_a_document_cites():
    text = "see `tests/test_docs.py::test_x`, [a](docs/plants.md), checkpoints/<class>/README.md, ctxctrl/cstr-v0."
    assert cited_paths(text) == {"tests/test_docs.py", "docs/plants.md"}


@pytest.mark.parametrize("document", DOCUMENTS, ids=lambda p: p.name)
def test_every_repository_path_a_document_cites_exists(document):
    missing = sorted(p for p in cited_paths(document.read_text()) if not (ROOT / p).exists())
    assert missing == [], f"{document.relative_to(ROOT)} cites paths that do not exist: {missing}"


# ------------------------------------------------------------------------------------------ generated results


def _make_results():
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_results", ROOT / "docs" / "make_results.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_docs_results_is_what_the_committed_result_files_hold():
    """docs/results.md is regenerated from results/evaluate/*/*_summary.csv and compared: a number re-run or
    edited without ``make results-doc`` fails here."""
    assert (ROOT / "docs" / "results.md").read_text() == _make_results().results_page()


def test_the_readme_results_table_is_what_the_committed_result_files_hold():
    make_results = _make_results()
    readme = (ROOT / "README.md").read_text()
    assert make_results.readme_with_table(readme) == readme
    assert "| **contextual (shipped)** | **0." in readme  # the table is there, with the shipped controller's row


def test_the_results_generator_prints_four_significant_digits():
    number = _make_results().number
    assert [number(v) for v in ("0.50095", "0.12001", "20", "0.00037346", "nan", "", "PID")] == [
        "0.5010",
        "0.1200",
        "20",
        "0.0003735",
        "nan",
        "–",
        "PID",
    ]


def test_the_readme_quick_starts_run_as_printed(tmp_path, monkeypatch):
    """The README's first two Python blocks (the evaporator's and the CSTR's quick start), run as printed."""
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    assert "import ctxctrl" in blocks[0] and 'get_plant("cstr")' in blocks[1]
    monkeypatch.chdir(tmp_path)
    scope = {}
    exec(compile(blocks[0] + blocks[1], "README.md", "exec"), scope)
    assert (tmp_path / "contextual.csv").is_file() and (tmp_path / "compare.html").is_file()
    assert scope["traj"].u.shape[0] == 5 and scope["reactors"].plant.name == "cstr"
