"""Closed-loop suite: data, certificates, metrics, resumable records, executors (real MuJoCo, real Ray)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from vertiplan import bench_suite as bs

ROOT = Path(__file__).resolve().parent.parent
SUITE = ROOT / "benchmarks" / "suites" / "closed_loop_v1.json"
CERTS = ROOT / "benchmarks" / "suites" / "closed_loop_v1.certs.jsonl"


def tiny_suite(tmp_path: Path, n: int = 3) -> Path:
    """n short tasks on 2 x 1.2 m flat ground at 2 cm (fast episodes)."""
    tasks = [
        bs.Task(
            id=f"flat/{i:02d}",
            level="flat",
            generator="flat",
            params={"length": 2.4, "width": 1.2},
            seed=i,
            start=(0.4, 0.6, 0.0),
            goal=(1.2 + 0.2 * i, 0.6 + 0.1 * i),
            max_time=4.0,
        )
        for i in range(n)
    ]
    path = tmp_path / "suite.json"
    bs.save_suite(bs.Suite("test-v0", ["flat"], tasks), path)
    return path


# ----------------------------------------------------------------------------------------- suite
def test_shipped_suite_is_graded_versioned_and_reproducible():
    suite = bs.load_suite(SUITE)
    assert suite.version == "closed-loop-v1"
    want = {"rock_h0.08", "rock_h0.15", "rock_h0.20", "rock_h0.30", "rock_nocorridor", "boulders", "slopes"}
    assert want | {"cul_de_sac", "rock_h0.15_noisy"} == set(suite.levels)
    for lv in suite.levels:
        assert sum(t.level == lv for t in suite.tasks) >= 30
    # the file is what the generator function writes (so results of one version compare)
    assert bs.make_suite_v1(30).digest() == suite.digest()
    for t in suite.tasks:
        if t.level == "boulders":
            assert 8.0 <= np.hypot(t.goal[0] - t.start[0], t.goal[1] - t.start[1]) <= 12.0
    noisy = suite.by_id()["rock_h0.15_noisy/00"]
    world, seen, _, _ = bs.build_task(noisy)
    assert not np.isnan(world.heights).any() and np.isnan(seen.heights).mean() > 0.03


def test_cul_de_sac_blocks_the_straight_line():
    t = bs.load_suite(SUITE).by_id()["cul_de_sac/00"]
    world, _, start, goal = bs.build_task(t)
    xs = np.linspace(start[0], goal.x, 200)
    ix = ((xs - world.origin[0]) / world.resolution).astype(int)
    iy = int((start[1] - world.origin[1]) / world.resolution)
    assert world.heights[ix, iy].max() > 0.3  # the back wall (0.45 m rocks, saddles > 0.3 m) is in the way


def test_bad_suite_files_are_named(tmp_path):
    p = tmp_path / "s.json"
    p.write_text(json.dumps({"format": 9, "version": "x", "tasks": []}))
    with pytest.raises(ValueError, match="format"):
        bs.load_suite(p)
    p.write_text(json.dumps({"format": 1, "version": "x", "tasks": [{"id": "a"}]}))
    with pytest.raises(ValueError, match="bad task"):
        bs.load_suite(p)


# ----------------------------------------------------------------------------------- certificates
def test_stored_certificates_replay_to_the_goal():
    suite = bs.load_suite(SUITE).by_id()
    certs = bs.load_certificates(CERTS)
    good = [c for c in certs.values() if c["certified"]]
    assert len(good) >= 9
    c = next(c for c in good if c["task"].startswith("rock_h0.20"))
    acts = bs.decode_actions(c["actions"])
    assert bs.verify_certificate(suite[c["task"]], acts)
    assert not bs.verify_certificate(suite[c["task"]], acts[: len(acts) // 2])  # half a run is not enough


def test_certify_finds_a_run_on_flat_ground(tmp_path):
    task = bs.load_suite(tiny_suite(tmp_path)).tasks[1]
    c = bs.certify(task, budget=20)
    assert c["certified"] and bs.verify_certificate(task, bs.decode_actions(c["actions"]))
    np.testing.assert_array_equal(
        bs.decode_actions(bs.encode_actions(np.array([[1, 0], [1, 0], [0.5, 1]]))), [[1, 0], [1, 0], [0.5, 1]]
    )


# ----------------------------------------------------------------------------------------- metrics
def test_wilson_and_mcnemar_match_textbook_values():
    lo, hi = bs.wilson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-3)
    lo, hi = bs.wilson(8, 10)
    assert (lo, hi) == pytest.approx((0.4902, 0.9433), abs=1e-3)
    assert bs.mcnemar_exact(0, 6) == pytest.approx(2 / 64)
    assert bs.mcnemar_exact(3, 3) == 1.0 and bs.mcnemar_exact(0, 0) == 1.0


def test_summary_pairs_by_task_and_names_a_winner_only_when_significant():
    recs = []
    for i in range(12):
        for name, ok in (("a", True), ("b", i < 2)):
            recs.append(
                {
                    "task": f"t{i}",
                    "level": "L",
                    "pipeline": name,
                    "config": "",
                    "latency": "lockstep",
                    "speedup": 1.0,
                    "seed": 0,
                    "success": ok,
                    "reason": "goal" if ok else "stuck",
                    "time": 5.0,
                    "path_length": 2.0,
                    "mean_abs_roll": 0.1,
                    "var_abs_roll": 0.0,
                    "max_abs_roll": 0.2,
                    "mean_abs_pitch": 0.1,
                    "var_abs_pitch": 0.0,
                    "max_abs_pitch": 0.2,
                    "plan_p50_ms": 1.0,
                    "plan_p95_ms": 2.0,
                }
            )
    s = bs.summarize(recs)
    pair = s["paired"]["L"]["a lockstep vs b lockstep"]
    assert (pair["n"], pair["a_only"], pair["b_only"]) == (12, 10, 0)
    assert pair["p_mcnemar"] == pytest.approx(2 / 1024)
    assert s["winner"]["L"] == "a lockstep"
    assert s["paired_pooled"]["a lockstep vs b lockstep"] == pair  # one level: pooled = per level
    assert s["levels"]["L"]["b lockstep"]["failures"]["stuck"] == 10
    s2 = bs.summarize(recs[:6])  # 3 tasks: 1 discordant pair is not evidence
    assert s2["winner"]["L"] == "none distinguishable"
    assert bs.summarize(recs, certified={"t0"})["uncertified_episodes"] == 22


# ----------------------------------------------------------------------------------------- records
def test_torn_last_line_is_dropped_and_never_corrupts_the_next_record(tmp_path):
    p = tmp_path / "r.jsonl"
    bs.append_record(p, {"key": "a"})
    with open(p, "ab") as f:
        f.write(b'{"key": "b", "x"')  # a writer killed mid-line
    assert [r["key"] for r in bs.read_records(p)] == ["a"]
    bs.append_record(p, {"key": "c"})
    assert [r["key"] for r in bs.read_records(p)] == ["a", "c"]
    p.write_bytes(b'{"key": "a"}\nnot json\n{"key": "c"}\n')
    with pytest.raises(ValueError, match="corrupt record on line 2"):
        bs.read_records(p)


def _specs(suite_path: Path) -> list[bs.EpisodeSpec]:
    tasks = bs.load_suite(suite_path).tasks
    return [
        bs.EpisodeSpec(tasks[1], "kinematic-mppi", {"K": 16, "H": 5}, 0, config="K16-H5"),
        bs.EpisodeSpec(tasks[2], "pure-pursuit", {}, 0),
    ]


def _outcomes(records: list[dict]) -> dict[str, tuple]:
    return {r["key"]: tuple(json.dumps(r[f]) for f in bs.OUTCOME_FIELDS) for r in records}


def test_process_pool_and_ray_give_the_same_results_as_serial(tmp_path):
    specs = _specs(tiny_suite(tmp_path))
    serial = bs.run_suite(specs, tmp_path / "serial.jsonl", workers=1, log=None)
    pool = bs.run_suite(specs, tmp_path / "pool.jsonl", workers=2, log=None)
    assert len(serial) == len(specs) and any(r["success"] for r in serial)
    assert _outcomes(serial) == _outcomes(pool)
    ray = pytest.importorskip("ray")  # the `ray` extra (in requirements.lock, so CI has it)
    ray.init(num_cpus=1, include_dashboard=False)
    try:
        ray_recs = bs.run_suite(specs, tmp_path / "ray.jsonl", executor="ray", log=None)
    finally:
        ray.shutdown()
    assert _outcomes(serial) == _outcomes(ray_recs)


def test_sigkill_mid_run_then_resume_loses_and_recomputes_nothing(tmp_path):
    suite = tiny_suite(tmp_path, n=3)
    out = tmp_path / "ep.jsonl"
    cmd = [
        sys.executable,
        str(ROOT / "benchmarks" / "closed_loop.py"),
        "--suite",
        str(suite),
        "--certs",
        str(tmp_path / "none.jsonl"),
        "--out",
        str(out),
        "--results",
        str(tmp_path / "res"),
        "--pipelines",
        "pure-pursuit,kinematic-mppi",
        "--budgets",
        "K16-H5",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=ROOT)
    deadline = time.time() + 120
    while time.time() < deadline and len(bs.read_records(out)) < 2:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    before = bs.read_records(out)
    assert 2 <= len(before) < 6, "killed too late to test resuming"
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert f"{len(before)} already in" in res.stdout and f"{6 - len(before)} to run" in res.stdout
    after = bs.read_records(out)
    keys = [r["key"] for r in after]
    assert len(keys) == len(set(keys)) == 6  # nothing lost, nothing twice
    assert after[: len(before)] == before  # the records written before the kill are untouched
    assert (tmp_path / "res" / "closed_loop.md").exists()


def test_tasks_are_interleaved_across_levels():
    from benchmarks.closed_loop import select_tasks

    suite = bs.load_suite(SUITE)
    tasks = select_tasks(suite, ["rock_h0.08", "slopes", "cul_de_sac"], 2)
    assert [t.id for t in tasks] == [
        "rock_h0.08/00",
        "slopes/00",
        "cul_de_sac/00",
        "rock_h0.08/01",
        "slopes/01",
        "cul_de_sac/01",
    ]
