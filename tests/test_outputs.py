"""The output rule (issue 20): every output is checked before any work (writable, not a directory,
not an input, an existing file of another kind refused without --force) and written atomically, so a
typo or a failed run never destroys data. Real MuJoCo runs, real rosbags bags, real rerun files."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

import vertiplan as vp
from vertiplan.bag_writer import BagRecorder
from vertiplan.cli import main

pytestmark = pytest.mark.usefixtures("one_thread")

FAST = ["--planner", "kinematic-mppi", "--K", "8", "--H", "4"]


@pytest.fixture(scope="module")
def run_bag(tmp_path_factory) -> Path:
    """A 0.5 s simulated run on flat ground exported as a ROS 1 bag."""
    path = tmp_path_factory.mktemp("outputs") / "run.bag"
    m = vp.ElevationMap(np.zeros((120, 80)), 0.025)
    sim = vp.sim.Simulator(m, seed=0)
    pl = vp.planners.make_planner("kinematic-mppi", map=m, seed=0, K=8, H=4)
    with BagRecorder(path, crop=(1.5, 1.5)) as rec:
        vp.sim.run_episode(sim, pl, vp.Goal(2.5, 1.0), max_time=0.5, start=(0.5, 1.0, 0.0), logger=rec)
    return path


def _one_line_error(capsys, *needles: str) -> str:
    cap = capsys.readouterr()
    err = cap.err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in err, err
    return cap.out


def _replay(bag: Path, *extra: str) -> int:
    return main(["replan", "--bag", str(bag), *FAST, "--quiet", "--no-rrd", *extra])


def test_replan_csv_onto_the_input_bag_is_refused(run_bag, capsys):
    before = run_bag.read_bytes()
    assert _replay(run_bag, "--csv", str(run_bag)) == 2
    out = _one_line_error(capsys, "--csv", "input")
    assert "replay:" not in out  # refused before any work
    assert run_bag.read_bytes() == before


@pytest.mark.parametrize("where", ["DIR", "/proc/steps.csv"])
def test_replan_csv_that_cannot_be_written_fails_before_the_run(run_bag, tmp_path, capsys, where):
    target = str(tmp_path) if where == "DIR" else where
    assert _replay(run_bag, "--csv", target) == 2
    out = _one_line_error(capsys, "--csv", target)
    assert "replay:" not in out


def test_replan_csv_into_a_missing_folder_creates_it(run_bag, tmp_path, capsys):
    target = tmp_path / "new" / "steps.csv"
    assert _replay(run_bag, "--csv", str(target)) == 0
    assert target.read_text().startswith("k,t,stamp_ns,")
    # the same CSV again replaces it (same kind); a non-CSV file there needs --force
    assert _replay(run_bag, "--csv", str(target)) == 0
    notes = tmp_path / "notes.csv"
    notes.write_text("my notes\n")
    capsys.readouterr()
    assert _replay(run_bag, "--csv", str(notes)) == 2
    _one_line_error(capsys, "--force")
    assert notes.read_text() == "my notes\n"
    assert _replay(run_bag, "--csv", str(notes), "--force") == 0
    assert notes.read_text().startswith("k,t,stamp_ns,")


def _demo(*extra: str) -> int:
    return main(["demo", *FAST, "--max-time", "0.3", "--no-progress", "--terrain", "flat", *extra])


def test_demo_bad_bag_leaves_the_previous_recording(tmp_path, capsys):
    prev = tmp_path / "prev.rrd"
    assert _demo("--out", str(prev)) == 0
    before = prev.read_bytes()
    for bag in ("typo.txt", str(tmp_path), "/proc/run.bag"):
        capsys.readouterr()
        assert _demo("--out", str(prev), "--bag", bag) == 2
        _one_line_error(capsys, "bag")
        assert prev.read_bytes() == before
    assert not list(tmp_path.glob(".*tmp*"))  # no temporary files left behind


def test_demo_out_over_a_file_of_another_kind_needs_force(tmp_path, capsys):
    other = tmp_path / "other.rrd"
    other.write_text("not a recording")
    assert _demo("--out", str(other)) == 2
    _one_line_error(capsys, "--force")
    assert other.read_text() == "not a recording"
    assert _demo("--out", str(other), "--force") == 0
    assert other.read_bytes().startswith(b"RRF")


def test_an_interrupted_recording_keeps_the_previous_file(tmp_path):
    from vertiplan.viz import RerunLogger

    path = tmp_path / "x.rrd"
    path.write_bytes(b"RRF2 previous")
    m = vp.ElevationMap(np.zeros((10, 10)), 0.1)
    with pytest.raises(KeyboardInterrupt), RerunLogger(path, map=m):
        raise KeyboardInterrupt
    assert path.read_bytes() == b"RRF2 previous" and sorted(tmp_path.iterdir()) == [path]
    with RerunLogger(path, map=m):
        pass
    assert path.read_bytes() != b"RRF2 previous" and sorted(tmp_path.iterdir()) == [path]


def test_check_output_rule(tmp_path):
    from vertiplan.files import check_output

    p = tmp_path / "r.jsonl"
    assert check_output(p, kind="records") == p
    with pytest.raises(ValueError, match="also an input"):
        check_output(p, inputs=[tmp_path / "." / "r.jsonl"])
    p.write_text("hello\n")
    with pytest.raises(ValueError, match="not a JSON-lines records file.*--force"):
        check_output(p, kind="records")
    assert check_output(p, kind="records", force=True) == p
    p.write_text('{"key": "a"}\n')
    assert check_output(p, kind="records") == p
    with pytest.raises(ValueError, match="is a directory"):
        check_output(tmp_path, kind="records")


# ---------------------------------------------------------------------------------- replay bounds
def _glitch(src: Path, dst: Path, shift_s: float, k: int = 3) -> None:
    """Copy the ROS 1 bag ``src`` to ``dst`` with the header stamp of odometry message ``k`` moved
    ``shift_s`` seconds ahead (a clock glitch); everything else byte for byte."""
    from rosbags.rosbag1 import Reader, Writer

    from vertiplan.bags import ODOMETRY, bag_typestore

    store = bag_typestore(1)
    with Reader(src) as r, Writer(dst) as w:
        conns = {
            c.id: w.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest)
            for c in r.connections
        }
        n = 0
        for c, t, raw in r.messages():
            if c.msgtype == ODOMETRY:
                if n == k:
                    msg = store.deserialize_ros1(raw, c.msgtype)
                    msg.header.stamp.sec += int(shift_s)
                    raw = store.serialize_ros1(msg, c.msgtype)
                n += 1
            w.write(conns[c.id], t, raw)


def test_a_clock_glitch_in_the_odometry_is_refused_before_the_replay(run_bag, tmp_path, capsys):
    bad = tmp_path / "glitch.bag"
    _glitch(run_bag, bad, 86_400)  # one stamp a day ahead
    t0 = time.perf_counter()
    assert _replay(bad, "--steps", "5") == 2
    _one_line_error(capsys, "jump", "--max-pose-gap")
    # a higher gap bound still meets the replay-length bound (864,000 steps > MAX_REPLAY_STEPS)
    assert _replay(bad, "--steps", "5", "--max-pose-gap", "1e9") == 2
    _one_line_error(capsys, "control steps", "MAX_REPLAY_STEPS")
    assert time.perf_counter() - t0 < 5


def test_the_replay_reports_the_longest_gap_and_clipped_commands(run_bag, capsys):
    assert _replay(run_bag) == 0
    out = capsys.readouterr().out
    assert "longest gap between poses 0.10 s" in out and "clipped" not in out
    assert _replay(run_bag, "--throttle-scale", "0.01") == 0  # every moving command x 100: beyond [-1, 1]
    assert "recorded command(s) outside [-1, 1] were clipped" in capsys.readouterr().out


def test_train_export_from_a_missing_runs_folder_is_one_line(tmp_path, capsys):
    weights = tmp_path / "weights"
    assert main(["train", "export", "--runs", str(tmp_path / "missing"), "--weights", str(weights)]) == 2
    _one_line_error(capsys, "missing", "does not exist")
    assert not weights.exists()  # nothing written
