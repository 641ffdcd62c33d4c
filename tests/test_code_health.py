"""Issue 33, item 2: no function in ctxctrl/ over 80 lines without a reason in its docstring.

A function's length is counted from its ``def`` line to its last line, docstring included. One over
:data:`MAX_LINES` passes only where its docstring holds a sentence starting with :data:`MARKER` that says why
a split would make it worse (e.g. a numpydoc docstring that is most of it, a loop body that reads best whole).
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAX_LINES = 80  #: longest function (def line to last line, docstring included) that needs no reason
MARKER = "Long because"  #: how a docstring starts the sentence that says why its function is longer


def long_functions(source: str, max_lines: int = MAX_LINES) -> list[tuple[str, int, bool]]:
    """``(qualified name, lines, has a reason)`` of every function and method of ``source`` over ``max_lines``."""
    found = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                name = prefix + child.name
                if not isinstance(child, ast.ClassDef):
                    lines = child.end_lineno - child.lineno + 1
                    if lines > max_lines:
                        found.append((name, lines, MARKER in (ast.get_docstring(child) or "")))
                visit(child, name + ".")
            else:
                visit(child, prefix)

    visit(ast.parse(source), "")
    return found


def test_the_check_finds_a_long_function_and_reads_its_reason():
    body = "".join(f"    x{i} = {i}\n" for i in range(5))
    bare = f"class A:\n    def f(self):\n        '''Short.'''\n{body.replace('    ', '        ')}"
    reasoned = f"def g():\n    '''Short.\n\n    Long because it is a test.\n    '''\n{body}"
    assert long_functions(bare, max_lines=5) == [("A.f", 7, False)]
    assert long_functions(reasoned, max_lines=5) == [("g", 10, True)]
    assert long_functions(reasoned, max_lines=10) == []


@pytest.mark.parametrize(
    "path", sorted((ROOT / "ctxctrl").rglob("*.py")), ids=lambda p: str(p.relative_to(ROOT / "ctxctrl"))
)
def test_no_long_function_without_a_reason(path):
    unexplained = [(name, lines) for name, lines, reason in long_functions(path.read_text()) if not reason]
    assert unexplained == [], (
        f"{path.relative_to(ROOT)}: functions over {MAX_LINES} lines (def line to last line) {unexplained}: split "
        f"each at a natural seam, or say why not in its docstring in a sentence starting {MARKER!r}"
    )
