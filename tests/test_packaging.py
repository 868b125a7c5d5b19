"""The wheel maps planners/ and models/ to vertiplan.planners / vertiplan.models (setuptools package-dir)
and imports without the source tree (a non-editable install)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_wheel_contains_mapped_packages_and_imports(tmp_path: Path) -> None:
    # build from a copy so the build never writes build/ or *.egg-info into the shared tree
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        if (ROOT / name).exists():
            shutil.copy2(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for d in ("vertiplan", "planners", "models"):
        shutil.copytree(ROOT / d, src / d, ignore=ignore)
    wheels = tmp_path / "wheels"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(wheels),
            str(src),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    # a quiet install: no setuptools deprecation notices (package data, license table, ...)
    assert "Warning" not in r.stdout + r.stderr, r.stdout + r.stderr
    (whl,) = wheels.glob("vertiplan-*.whl")
    names = set(zipfile.ZipFile(whl).namelist())
    for f in (
        "vertiplan/__init__.py",
        "vertiplan/planners/__init__.py",
        "vertiplan/models/__init__.py",
        "vertiplan/terrain/__init__.py",
        "vertiplan/io/maps.py",
        "vertiplan/io/gridmap.py",
        "vertiplan/cli/__init__.py",
        "vertiplan/costs/__init__.py",
    ):
        assert f in names, f"{f} missing from {whl.name}"
    assert not any(n.startswith(("planners/", "models/")) for n in names), "top-level planners/models leaked"
    # the shipped weights travel with a non-editable install
    shipped = sorted(
        p.name for p in (ROOT / "models" / "weights").iterdir() if p.suffix in (".safetensors", ".json")
    )
    assert shipped and all(f"vertiplan/models/weights/{n}" in names for n in shipped), sorted(names)
    entry = [n for n in names if n.endswith("entry_points.txt")]
    assert entry and "vertiplan = vertiplan.cli:main" in zipfile.ZipFile(whl).read(entry[0]).decode()

    # import from the unpacked wheel (PYTHONPATH wins over the editable finder), from outside the repo
    site = tmp_path / "site"
    zipfile.ZipFile(whl).extractall(site)
    code = (
        "import vertiplan, vertiplan.planners, vertiplan.models, vertiplan.terrain, vertiplan.io\n"
        "assert vertiplan.models.load_default('tal') is not None\n"
        "for mod in (vertiplan, vertiplan.planners, vertiplan.models, vertiplan.io):\n"
        "    print(mod.__file__)\n"
    )
    env = dict(os.environ, PYTHONPATH=str(site))
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300
    )
    assert r.returncode == 0, r.stderr
    files = r.stdout.split()
    assert len(files) == 4 and all(Path(f).resolve().is_relative_to(site.resolve()) for f in files), files
