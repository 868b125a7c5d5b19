"""The CLI is one layer: argparse only under vertiplan/cli/ (not in the core, planners or models),
every command registered there."""

from __future__ import annotations

import ast
from pathlib import Path

import vertiplan
from vertiplan.cli import COMMANDS

ROOT = Path(vertiplan.__file__).resolve().parent.parent


def _imports(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_only_the_cli_layer_imports_argparse():
    users = {
        str(p.relative_to(ROOT))
        for d in ("vertiplan", "planners", "models")
        for p in (ROOT / d).rglob("*.py")
        if "argparse" in _imports(p)
    }
    assert users and all(u.startswith("vertiplan/cli/") for u in users), sorted(users)


def test_every_command_lives_in_the_cli_package():
    assert set(COMMANDS) == {"map", "train", "collect", "demo", "replan", "bench"}
    for name, module in COMMANDS.items():
        assert module == f"vertiplan.cli.{name}"
        assert (ROOT / "vertiplan" / "cli" / f"{name}.py").is_file()
