"""No function over MAX_LINES lines (issue 23): a lint step (`make lint`), run on the package code.

A function's length is its source lines from ``def`` to its last line, docstring and comments
included (what a reader has to hold at once). Prints each offender as ``path:line: name (N lines)``
and exits 1 when there is one that ALLOWED does not list; exits 1 too when an ALLOWED entry is gone or
short again, so the list only shrinks.

    .venv/bin/python scripts/check_function_length.py [paths...]   # default: vertiplan planners models
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

MAX_LINES = 80
ROOT = Path(__file__).resolve().parents[1]
DEFAULT_PATHS = ("vertiplan", "planners", "models")

# Known offenders, each with the reason it is not split yet ("path::qualified name").
ALLOWED: dict[str, str] = {}


def long_functions(path: Path, max_lines: int = MAX_LINES) -> list[tuple[str, int, int]]:
    """(qualified name, first line, length in lines) of every function in ``path`` over ``max_lines``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    out: list[tuple[str, int, int]] = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                name = f"{prefix}{child.name}"
                first = min([child.lineno, *(d.lineno for d in child.decorator_list)])
                n = child.end_lineno - first + 1
                if n > max_lines:
                    out.append((name, first, n))
                visit(child, f"{name}.")
            elif isinstance(child, ast.ClassDef):
                visit(child, f"{prefix}{child.name}.")

    visit(tree, "")
    return out


def main(argv: list[str] | None = None) -> int:
    paths = [ROOT / p for p in (argv or DEFAULT_PATHS)]
    found: dict[str, str] = {}
    for base in paths:
        for f in sorted(base.rglob("*.py") if base.is_dir() else [base]):
            for name, line, n in long_functions(f):
                found[f"{f.relative_to(ROOT).as_posix()}::{name}"] = (
                    f"{f.relative_to(ROOT)}:{line}: {name} ({n} lines)"
                )
    bad = [msg for key, msg in found.items() if key not in ALLOWED]
    stale = [
        key
        for key in ALLOWED
        if key not in found and any(key.startswith(str(p.relative_to(ROOT))) for p in paths)
    ]
    for msg in bad:
        print(f"{msg} > {MAX_LINES}: split it")
    for key in stale:
        print(f"{key}: no longer over {MAX_LINES} lines (or gone): drop it from ALLOWED")
    for key in ALLOWED:
        if key in found:
            print(f"allowed for now: {found[key]} ({ALLOWED[key]})")
    return 1 if bad or stale else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
