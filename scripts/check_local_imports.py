"""No function-local import (issue 23): a lint step (`make lint`), run on the package code.

An import inside a function hides a dependency (and often an import cycle that the layers should
have fixed). One is allowed only when

- it imports an optional or heavy dependency of :data:`OPTIONAL` (ompl, ray, rerun, optuna, ...);
- it is in the CLI (``vertiplan/cli/``), whose lazy imports keep ``vertiplan --help`` and argument
  errors fast;
- or a line of the statement carries ``# lazy: <reason>`` (e.g. a vertiplan module that imports rerun).

Prints each offender as ``path:line: import X inside f()`` and exits 1 when there is one.

    .venv/bin/python scripts/check_local_imports.py [paths...]   # default: vertiplan planners models
"""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_PATHS = ("vertiplan", "planners", "models")

# Modules that may be imported inside a function (a module and its submodules): optional extras,
# or heavy to import and needed by few calls.
OPTIONAL = frozenset({"ompl", "ray", "rerun", "optuna", "mujoco.viewer"})
LAZY_PACKAGES = ("vertiplan/cli/",)
"""Folders whose modules import lazily on purpose (matched anywhere in a file's path)."""
LAZY_MARK = re.compile(r"#\s*lazy:\s*\S")


def imported_modules(node: ast.Import | ast.ImportFrom) -> list[str]:
    """The dotted names ``node`` imports (``from a import b``: ``a.b``; relative ones keep their dots)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    base = "." * node.level + (node.module or "")
    return [f"{base}.{a.name}" if base and not base.endswith(".") else f"{base}{a.name}" for a in node.names]


def is_optional(name: str) -> bool:
    return any(name == m or name.startswith(f"{m}.") for m in OPTIONAL)


def local_imports(path: Path) -> list[tuple[int, str, str]]:
    """(line, imported module, qualified function name) of every import inside a function of ``path``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    out: list[tuple[int, str, str]] = []

    def visit(node: ast.AST, prefix: str, func: str | None) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                visit(child, f"{prefix}{child.name}.", f"{prefix}{child.name}")
            elif isinstance(child, ast.ClassDef):
                visit(child, f"{prefix}{child.name}.", func)
            elif isinstance(child, (ast.Import, ast.ImportFrom)):
                if func is not None:
                    if isinstance(child, ast.ImportFrom):
                        what = "." * child.level + (child.module or "")
                    else:
                        what = ", ".join(a.name for a in child.names)
                    out.append((child.lineno, what, func))
            else:
                visit(child, prefix, func)

    visit(tree, "", None)
    return out


def offenders(path: Path, rel: str) -> list[str]:
    """``rel:line: import X inside f()`` for every function-local import of ``path`` not allowed."""
    if any(f"/{p}" in f"/{rel}" for p in LAZY_PACKAGES):
        return []
    source = path.read_text()
    lines = source.splitlines()
    nodes = {
        n.lineno: n
        for n in ast.walk(ast.parse(source, filename=str(path)))
        if isinstance(n, (ast.Import, ast.ImportFrom))
    }
    bad = []
    for line, what, func in local_imports(path):
        node = nodes[line]
        if all(is_optional(m) for m in imported_modules(node)):
            continue
        if any(LAZY_MARK.search(text) for text in lines[node.lineno - 1 : node.end_lineno]):
            continue
        bad.append(f"{rel}:{line}: import {what} inside {func}()")
    return bad


def main(argv: list[str] | None = None) -> int:
    bad: list[str] = []
    for base in [ROOT / p for p in (argv or DEFAULT_PATHS)]:
        for f in sorted(base.rglob("*.py") if base.is_dir() else [base]):
            f = f.resolve()
            bad += offenders(f, f.relative_to(ROOT).as_posix() if f.is_relative_to(ROOT) else f.as_posix())
    for msg in bad:
        print(msg)
    if bad:
        print(
            f"{len(bad)} function-local import(s): import at module level (fix a cycle by moving the shared "
            "piece down a layer), or mark a heavy one `# lazy: <reason>`"
        )
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
