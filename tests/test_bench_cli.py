"""`vertiplan bench closed-loop` inside the CLI's error handling (issue 20): bad options are one
``error:`` line before any episode runs, nothing is overwritten or counted twice, relative paths are
the user's, Ctrl-C shuts the pool down. Real MuJoCo episodes on a tiny flat suite."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _tiny_suite import tiny_suite

from benchmarks.closed_loop import main as closed_loop
from vertiplan import bench_suite as bs
from vertiplan.cli import main as cli

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.usefixtures("one_thread")


def _base(tmp_path: Path, **over: str) -> list[str]:
    opts = {
        "--suite": str(tiny_suite(tmp_path, n=1)),
        "--certs": str(tmp_path / "certs.jsonl"),
        "--out": str(tmp_path / "ep.jsonl"),
        "--results": str(tmp_path / "res"),
        "--pipelines": "pure-pursuit",
        "--max-time": "1",
        **over,
    }
    return [x for k, v in opts.items() if v is not None for x in (k, v)]


def _one_line_error(capsys, *needles: str) -> None:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error:") and "Traceback" not in err, err
    for n in needles:
        assert n in err, err


@pytest.mark.parametrize(
    "over, extra, needle",
    [
        ({}, ["--workers", "0"], "--workers must be >= 1"),
        ({}, ["--seeds", "0"], "--seeds must be >= 1"),
        ({}, ["--tasks-per-level", "-1"], "--tasks-per-level must be >= 1"),
        ({"--suite": "missing.json"}, [], "--suite 'missing.json' is not a file"),
        ({}, ["--plan", "missing.json"], "--plan 'missing.json' is not a file"),
        ({}, ["--plan", "BADJSON"], "not valid JSON"),
        ({"--out": "DIR"}, [], "is a directory"),
        ({"--out": "/proc/x.jsonl"}, [], "/proc/x.jsonl"),
        ({"--results": "/proc/x"}, [], "--results"),
        ({}, ["--budgets", "K0-H5", "--pipelines", "kinematic-mppi"], "K (samples)"),
    ],
)
def test_bad_options_are_one_error_line_before_any_work(tmp_path, capsys, over, extra, needle):
    over = {k: (str(tmp_path) if v == "DIR" else v) for k, v in over.items()}
    if "BADJSON" in extra:
        bad = tmp_path / "plan.json"
        bad.write_text("{not json")
        extra = [str(bad) if x == "BADJSON" else x for x in extra]
    assert closed_loop(_base(tmp_path, **over) + extra) == 2
    _one_line_error(capsys, needle)
    assert not (tmp_path / "ep.jsonl").exists() and not (tmp_path / "res" / "closed_loop.json").exists()


def test_out_over_another_file_is_refused_without_force(tmp_path, capsys):
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes\n")
    assert closed_loop(_base(tmp_path, **{"--out": str(notes)})) == 2
    _one_line_error(capsys, "--force")
    assert notes.read_text() == "my notes\n"
    assert closed_loop(_base(tmp_path, **{"--out": str(notes)}) + ["--force"]) == 0
    assert [r["pipeline"] for r in bs.read_records(notes)] == ["pure-pursuit"]


def test_quick_keeps_explicit_budgets_and_a_record_twice_counts_once(tmp_path, capsys):
    args = _base(tmp_path, **{"--pipelines": "kinematic-mppi", "--max-time": None})
    assert closed_loop(args + ["--quick", "--levels", "flat", "--budgets", "K8-H3"]) == 0
    (rec,) = bs.read_records(tmp_path / "ep.jsonl")
    assert rec["config"] == "K8-H3-T12" and rec["settings"] == {"K": 8, "H": 3}
    dup = tmp_path / "dup.jsonl"
    dup.write_text((tmp_path / "ep.jsonl").read_text() * 2)  # two runs concatenated
    capsys.readouterr()
    assert closed_loop(args + ["--out", str(dup), "--report-only"]) == 0
    assert "1 record(s) with a key already seen dropped" in capsys.readouterr().err
    meta = json.loads((tmp_path / "res" / "closed_loop.json").read_text())["meta"]
    assert meta["episodes"] == 1 and meta["summary"]["uncertified_episodes"] == 1


def test_relative_paths_are_the_users_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    suite = tiny_suite(tmp_path, n=1)
    args = ["--suite", str(suite), "--certs", "certs.jsonl", "--pipelines", "pure-pursuit", "--max-time", "1"]
    assert cli(["bench", "closed-loop", *args, "--out", "rel.jsonl", "--results", "res"]) == 0
    assert (
        len(bs.read_records(tmp_path / "rel.jsonl")) == 1 and (tmp_path / "res" / "closed_loop.md").exists()
    )


def _session_pids(sid: int) -> list[int]:
    """Live processes of session ``sid`` (from /proc; zombies excluded)."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            fields = stat[stat.rindex(")") + 2 :].split()
            if int(fields[3]) == sid and fields[0] != "Z":
                pids.append(int(d.name))
    return pids


def _slow_suite(tmp_path: Path) -> Path:
    """A 1 s task, then two that keep a worker busy (12 m of flat ground: 18 s at K4096-H40)."""
    tasks = [
        bs.Task(
            "flat/00", "flat", "flat", {"length": 2.4, "width": 1.2}, 0, (0.4, 0.6, 0.0), (2.0, 0.6), 1.0
        ),
        *(
            bs.Task(
                f"flat/{i:02d}",
                "flat",
                "flat",
                {"length": 12.0, "width": 1.2},
                i,
                (0.4, 0.6, 0.0),
                (11.5, 0.6),
                120.0,
            )
            for i in (1, 2)
        ),
    ]
    path = tmp_path / "slow.json"
    bs.save_suite(bs.Suite("test-slow", ["flat"], tasks), path)
    return path


@pytest.mark.parametrize("group", [True, False], ids=["ctrl-c", "sigint-to-main"])
def test_ctrl_c_with_a_pool_shuts_every_worker_down(tmp_path, group):
    out = tmp_path / "ep.jsonl"
    args = _base(tmp_path, **{"--suite": str(_slow_suite(tmp_path)), "--max-time": None})
    args[args.index("--pipelines") + 1] = "kinematic-mppi"
    cmd = [
        sys.executable,
        str(ROOT / "benchmarks" / "closed_loop.py"),
        *args,
        "--budgets",
        "K256-H30",
        "--workers",
        "2",
    ]
    # SIGINT back to its default in the child: a test run started in the background of a shell without
    # job control (`cmd &`, nohup) inherits SIGINT ignored, and an ignored signal stays ignored across
    # exec, so the run would never see the Ctrl-C (it then finishes and exits 0)
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.time() + 120
    while time.time() < deadline and not bs.read_records(out) and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()
    time.sleep(0.5)  # both workers are in a long episode now
    t0 = time.time()
    if group:
        os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole process group
    else:
        os.kill(proc.pid, signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=30)
    finally:
        os.killpg(proc.pid, signal.SIGKILL) if _session_pids(proc.pid) else None
    assert proc.returncode == 130, err.decode()
    assert time.time() - t0 < 6  # the running episodes (18 s each) are stopped, not waited for
    assert "Traceback" not in err.decode() and "interrupted" in err.decode()
    deadline = time.time() + 10
    while time.time() < deadline and _session_pids(proc.pid):
        time.sleep(0.1)
    assert _session_pids(proc.pid) == []  # no pool worker, no resource tracker left
    assert [r["task"] for r in bs.read_records(out)] == ["flat/00"]


@pytest.mark.parametrize(
    "text, needle",
    [
        ('{"key": "a"}\ngarbage\n{"key": "c"}\n', "corrupt record on line 2"),
        ('[{"key": "a"}]\n', "line 1 is a JSON list"),
        ('{"task": "t"}\n', "has no 'key'"),
    ],
)
def test_report_only_on_a_broken_records_file_is_one_error_line(tmp_path, capsys, text, needle):
    bad = tmp_path / "bad.jsonl"
    bad.write_text(text)
    assert closed_loop(_base(tmp_path, **{"--out": str(bad)}) + ["--report-only"]) == 2
    _one_line_error(capsys, needle)
