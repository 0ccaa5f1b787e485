"""Grep-able rules for the flight package (issue 19, point 4).

No ``except ...: pass`` in flight/: an error the flight stack catches is counted, logged (the
app's ``say``, a flight-log event, the module's logger) or ignored by name with a reason
written as code (``contextlib.suppress(SpecificError)`` and a comment: for close/cleanup
paths and poll timeouts, where it cannot matter).
"""

import ast
from pathlib import Path

FLIGHT = Path(__file__).resolve().parents[1] / "flight"


def _does_nothing(stmt: ast.stmt) -> bool:
    """``pass``, ``...`` or a bare constant (a string standing as a comment)."""
    return isinstance(stmt, ast.Pass) or (isinstance(stmt, ast.Expr)
                                          and isinstance(stmt.value, ast.Constant))


def silent_handlers(root: Path) -> list[str]:
    """``file:line`` of every except handler (bare or typed) whose body does nothing."""
    found = []
    for path in sorted(root.rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.ExceptHandler) and all(_does_nothing(s) for s in node.body):
                found.append(f"{path.relative_to(root.parent)}:{node.lineno}")
    return sorted(found)


def test_flight_has_no_silent_except_handlers():
    found = silent_handlers(FLIGHT)
    assert not found, ("except handlers that swallow the error (count it, log it, or "
                       "contextlib.suppress a named error with the reason): " + ", ".join(found))


def test_the_rule_sees_bare_typed_and_ellipsis_handlers(tmp_path):
    pkg = tmp_path / "flight"
    pkg.mkdir()
    (pkg / "a.py").write_text(
        "try:\n    x = 1\nexcept:\n    pass\n"                       # bare, line 3
        "try:\n    x = 2\nexcept (OSError, ValueError):\n    ...\n"  # typed, line 7
        "try:\n    x = 3\nexcept OSError as e:\n    print(e)\n"      # reported: fine
        "try:\n    x = 4\nexcept OSError:\n    n = 1\n")             # counted: fine
    (pkg / "sub").mkdir()
    (pkg / "sub" / "b.py").write_text("try:\n    y = 1\nexcept Exception:  # why\n    pass\n")
    assert silent_handlers(pkg) == ["flight/a.py:3", "flight/a.py:7", "flight/sub/b.py:3"]

