"""Bad command-line input is one line on stderr and exit status 2, never a traceback (issue 13)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import vertiplan as vp
from vertiplan.cli import main

pytestmark = pytest.mark.usefixtures("one_thread")
# A CUDA device this machine does not have: plain "cuda" without CUDA, an absurd index with it.
NO_CUDA = "cuda" if not torch.cuda.is_available() else "cuda:99"


@pytest.fixture(scope="module")
def flat_map(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "flat.npz"
    vp.save_map(vp.ElevationMap(np.zeros((60, 40)), 0.05), path)
    return path


def _replan(map_path, *extra):
    base = ["replan", str(map_path), "--start", "0.3", "0.65", "0", "--goal", "2.5", "0.65", "--steps", "2"]
    return main([*base, "--planner", "kinematic-mppi", "--K", "8", "--quiet", *extra])


def _one_line_error(capsys, *needles):
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in err, err
    return err


@pytest.mark.parametrize(
    "device, needle", [(NO_CUDA, "CUDA"), ("bogus", "unknown device 'bogus'"), ("tpu", "device 'tpu'")]
)
def test_replan_with_a_device_this_machine_lacks(flat_map, capsys, device, needle):
    assert _replan(flat_map, "--device", device, "--no-rrd") == 2
    _one_line_error(capsys, needle)


def test_demo_with_a_device_this_machine_lacks(capsys):
    assert main(["demo", "--planner", "kinematic-mppi", "--device", "bogus", "--no-rrd"]) == 2
    _one_line_error(capsys, "unknown device 'bogus'")


@pytest.mark.parametrize("out", ["/proc/r.rrd", "DIR"])
def test_replan_out_that_cannot_be_written(flat_map, tmp_path, capsys, out):
    target = str(tmp_path) if out == "DIR" else out
    assert _replan(flat_map, "--out", target) == 2
    _one_line_error(capsys, "--out", target)


def test_make_planner_checks_the_device():
    m = vp.ElevationMap(np.zeros((10, 10)), 0.1)
    with pytest.raises(ValueError, match="unknown device 'bogus'"):
        vp.planners.make_planner("kinematic-mppi", map=m, device="bogus")
    with pytest.raises(ValueError, match="CUDA"):
        vp.planners.make_planner("kinematic-mppi", map=m, device=NO_CUDA)


def test_collect_import_of_a_garbage_pickle(tmp_path, capsys):
    garbage = tmp_path / "garbage.pkl"
    garbage.write_bytes(b"this is not a pickle at all\x00\x01")
    rc = main(["collect", "--import-vertiencoder", str(garbage), "--trust", "--out", str(tmp_path / "ds")])
    assert rc == 2
    _one_line_error(capsys, "garbage.pkl", "not a readable VertiEncoder pickle")


def test_train_with_missing_data_is_one_line(tmp_path, capsys):
    rc = main(["train", "swae", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "run")])
    assert rc == 2
    _one_line_error(capsys, "missing", "not a vertiplan dataset")


def test_train_with_a_device_this_machine_lacks(tmp_path, capsys):
    rc = main(["train", "swae", "--data", str(tmp_path), "--out", str(tmp_path / "run"), "--device", "bogus"])
    assert rc == 2
    _one_line_error(capsys, "unknown device 'bogus'")
