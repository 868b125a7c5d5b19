"""The lint rules of issue 23 can fail: every module sits in a layer of the import contract, and the
function-length check finds a long function."""

from __future__ import annotations

import sys
from pathlib import Path

import tomllib

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

import check_function_length  # noqa: E402


def test_every_vertiplan_module_is_in_a_layer_of_the_import_contract():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    (contract,) = [c for c in cfg["contracts"] if c["type"] == "layers"]
    listed = {m.strip() for layer in contract["layers"] for m in layer.replace("|", ":").split(":")}
    assert contract["layers"][1:3] == [
        "vertiplan.planners",
        "vertiplan.models",
    ]  # apps > planners > models > core
    here = {f"vertiplan.{p.stem}" for p in (ROOT / "vertiplan").glob("*.py") if p.stem != "__init__"}
    here |= {f"vertiplan.{p.parent.name}" for p in (ROOT / "vertiplan").glob("*/__init__.py")}
    assert here - listed == set(), "a new module needs a layer in pyproject.toml [tool.importlinter]"


def test_function_length_check_finds_a_long_function(tmp_path):
    body = "\n".join(f"        x{i} = {i}" for i in range(85))
    f = tmp_path / "m.py"
    f.write_text(f"def short():\n    return 1\n\n\nclass C:\n    def long(self):\n{body}\n")
    assert check_function_length.long_functions(f) == [("C.long", 6, 86)]
    assert check_function_length.long_functions(f, max_lines=100) == []


PRIVATE_ALLOWED: set[tuple[str, str, str]] = set()


def test_no_module_imports_another_modules_private_names():
    import ast

    found = set()
    for base in ("vertiplan", "planners", "models"):
        for f in (ROOT / base).rglob("*.py"):
            for node in ast.walk(ast.parse(f.read_text())):
                if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("vertiplan"):
                    for a in node.names:
                        if a.name.startswith("_") and not a.name.startswith("__"):
                            found.add((f.relative_to(ROOT).as_posix(), node.module, a.name))
    assert found == PRIVATE_ALLOWED, sorted(found - PRIVATE_ALLOWED)
