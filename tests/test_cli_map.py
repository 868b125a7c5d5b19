"""`vertiplan map` subcommands, run through the real CLI entry point (in-process and as a console script)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vertiplan.cli import main
from vertiplan.io import load_map, save_map
from vertiplan.terrain import generate


def test_generate_info_convert(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "rocks.npz"
    assert (
        main(["map", "generate", "rock_testbed", "--seed", "3", str(out), "--param", "max_height=0.4"]) == 0
    )
    m = load_map(out)
    assert np.array_equal(m.heights, generate("rock_testbed", seed=3, max_height=0.4).heights)
    capsys.readouterr()

    assert main(["map", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "310 x 130 = 40300" in text and "0.01 m" in text and "3.1 m x 1.3 m" in text
    lo, hi = m.height_range()
    assert f"[{lo:.4f}, {hi:.4f}] m" in text and "unknown:    0.00%" in text

    for ext in ("bag", "db3", "mcap"):
        bag = tmp_path / f"rocks.{ext}"
        assert main(["map", "convert", str(out), str(bag), "--out-topic", "/grid"]) == 0
        back = load_map(bag, topic="/grid")
        assert np.array_equal(back.heights, m.heights)
        capsys.readouterr()
        assert main(["map", "info", str(bag), "--topic", "/grid"]) == 0
        text = capsys.readouterr().out
        assert "310 x 130 = 40300" in text and "/grid [grid_map_msgs/msg/GridMap] 1 message(s)" in text


def test_generate_with_artifacts_and_info_unknown(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "noisy.npz"
    assert (
        main(
            ["map", "generate", "boulder_field", str(out), "--seed", "1", "--holes", "0.1", "--noise", "0.01"]
        )
        == 0
    )
    m = load_map(out)
    assert m.unknown_fraction == pytest.approx(0.1, abs=0.003)
    capsys.readouterr()
    assert main(["map", "info", str(out)]) == 0
    assert f"unknown:    {m.unknown_fraction:.2%}" in capsys.readouterr().out


def test_convert_npy_needs_resolution(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    np.save(tmp_path / "h.npy", np.arange(20, dtype=np.float32).reshape(5, 4))
    assert main(["map", "convert", str(tmp_path / "h.npy"), str(tmp_path / "h.npz")]) == 2
    assert "resolution=" in capsys.readouterr().err
    assert (
        main(
            [
                "map",
                "convert",
                str(tmp_path / "h.npy"),
                str(tmp_path / "h.npz"),
                "--resolution",
                "0.1",
                "--origin",
                "1",
                "2",
            ]
        )
        == 0
    )
    m = load_map(tmp_path / "h.npz")
    assert m.resolution == 0.1 and m.origin == (1.0, 2.0) and m.heights[4, 3] == 19


def test_errors_exit_2_with_message(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["map", "generate", "volcano", str(tmp_path / "v.npz")]) == 2
    err = capsys.readouterr().err
    assert "unknown terrain generator 'volcano'" in err and "rock_testbed" in err
    assert main(["map", "generate", "step", str(tmp_path / "s.npz"), "--param", "height=-1"]) == 2
    assert "height must be" in capsys.readouterr().err
    assert main(["map", "generate", "step", str(tmp_path / "s.npz"), "--param", "height"]) == 2
    assert "K=V" in capsys.readouterr().err
    assert main(["map", "info", str(tmp_path / "missing.bag")]) == 2
    assert "does not exist" in capsys.readouterr().err
    p = save_map(generate("flat"), tmp_path / "f.bag")
    assert main(["map", "info", str(p), "--layer", "variance"]) == 2
    assert "no layer 'variance'" in capsys.readouterr().err
    # existing output is never replaced without --force
    before = p.read_bytes()
    assert main(["map", "convert", str(tmp_path / "f.bag"), str(p)]) == 2
    assert "--force" in capsys.readouterr().err and p.read_bytes() == before
    assert main(["map", "generate", "flat", str(p), "--force"]) == 0


def test_list(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["map", "list"]) == 0
    text = capsys.readouterr().out
    for name in ("rock_testbed", "flat", "ramp", "step", "side_slope", "boulder_field"):
        assert f"{name}:" in text
    assert "slope_deg=15.0" in text


def test_console_script(tmp_path: Path) -> None:
    exe = shutil.which("vertiplan", path=str(Path(sys.executable).parent))
    assert exe, "the vertiplan console script is not installed next to the interpreter"
    out = tmp_path / "ramp.npz"
    r = subprocess.run(
        [exe, "map", "generate", "ramp", str(out), "--param", "slope_deg=10"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert "wrote" in r.stdout and load_map(out).shape == (250, 100)
