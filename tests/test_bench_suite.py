"""Closed-loop suite: data, certificates, metrics, resumable records, executors (real MuJoCo, real Ray)."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _tiny_suite import tiny_suite

from vertiplan import bench_suite as bs
from vertiplan.machine import isa_tag

ROOT = Path(__file__).resolve().parent.parent
SUITE_V1 = ROOT / "benchmarks" / "suites" / "closed_loop_v1.json"
SUITE = ROOT / "benchmarks" / "suites" / "closed_loop_v2.json"
CERTS = ROOT / "benchmarks" / "suites" / "closed_loop_v2.certs.jsonl"


# ----------------------------------------------------------------------------------------- suite
@pytest.mark.parametrize("path, make", [(SUITE_V1, bs.make_suite_v1), (SUITE, bs.make_suite_v2)])
def test_shipped_suites_are_graded_versioned_and_reproducible(path, make):
    suite = bs.load_suite(path)
    assert suite.version == path.stem.replace("_", "-")
    want = {"rock_h0.08", "rock_h0.15", "rock_h0.20", "rock_h0.30", "rock_nocorridor", "boulders", "slopes"}
    assert want | {"cul_de_sac", "rock_h0.15_noisy"} == set(suite.levels)
    for lv in suite.levels:
        assert sum(t.level == lv for t in suite.tasks) >= 30
    # the file is what the generator function writes (so results of one version compare)
    assert make(30).digest() == suite.digest()
    for t in suite.tasks:
        if t.level == "boulders":
            assert 8.0 <= np.hypot(t.goal[0] - t.start[0], t.goal[1] - t.start[1]) <= 12.0
    noisy = suite.by_id()["rock_h0.15_noisy/00"]
    world, seen, _, _ = bs.build_task(noisy)
    assert not np.isnan(world.heights).any() and np.isnan(seen.heights).mean() > 0.03


@pytest.mark.parametrize("path, make", [(SUITE_V1, bs.make_suite_v1), (SUITE, bs.make_suite_v2)])
def test_the_suite_functions_write_the_shipped_files_byte_for_byte(path, make, tmp_path):
    # suite v1 is a table of levels now (it was one add() call per task): every task the same, field by field
    suite = make(30)
    bs.save_suite(suite, tmp_path / "suite.json")
    assert (tmp_path / "suite.json").read_bytes() == path.read_bytes()
    shipped = bs.load_suite(path)
    assert suite.levels == shipped.levels and suite.description == shipped.description
    for made, kept in zip(suite.tasks, shipped.tasks, strict=True):
        assert dataclasses.asdict(made) == dataclasses.asdict(kept)


def test_v2_keeps_v1_rock_tasks_and_regrades_the_rest():
    v1, v2 = bs.load_suite(SUITE_V1).by_id(), bs.load_suite(SUITE)
    rock = [t for t in v2.tasks if t.level.startswith("rock_")]
    assert len(rock) == 6 * 30
    for t in rock:  # same task as v1 (so v1 certificates apply), only the time limit is v2's
        assert t == dataclasses.replace(v1[t.id], max_time=20.0)
    by = {lv: [t for t in v2.tasks if t.level == lv] for lv in v2.levels}
    assert all(t.max_time == 40.0 and t.params["min_height"] >= 0.12 for t in by["boulders"])
    v1_boulders = [v1[t.id] for t in by["boulders"]]
    assert all(t.params["density"] > 2 * u.params["density"] for t, u in zip(by["boulders"], v1_boulders))
    ramps = [t.params["slope_deg"] for t in by["slopes"] if t.generator == "ramp"]
    sides = [t.params["max_deg"] for t in by["slopes"] if t.generator == "side_slope"]
    assert len(ramps) == len(sides) == 15 and min(ramps) >= 36.0 and max(ramps) == 48.0 and min(sides) >= 44.0
    assert max(ramps[:4]) - min(ramps[:4]) > 5.0  # difficulty is shuffled: a prefix spans the range
    cds = by["cul_de_sac"]
    assert len({json.dumps(t.params, sort_keys=True) for t in cds}) == 30  # 30 different U's


def test_one_cul_de_sac_generator_blocks_the_straight_line():
    from vertiplan.terrain import generate

    assert not hasattr(bs, "cul_de_sac")  # the suite has no generator of its own
    for tid in ("cul_de_sac/00", "cul_de_sac/07"):
        t = bs.load_suite(SUITE).by_id()[tid]
        world, _, start, goal = bs.build_task(t)
        np.testing.assert_array_equal(world.heights, generate("cul_de_sac", seed=t.seed, **t.params).heights)
        xs = np.linspace(start[0], goal.x, 300)
        ix = ((xs - world.origin[0]) / world.resolution).astype(int)
        iy = int((start[1] - world.origin[1]) / world.resolution)
        assert (
            world.heights[ix, iy].max() > 0.3
        )  # the back wall (0.45 m rocks, saddles > 0.3 m) is in the way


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
    """Every certificate found on this machine's CPU feature set (``isa``) replays to the goal; on
    another, last-bit differences grow in the rocks, so many, not all, do. Half a run never does."""
    suite = bs.load_suite(SUITE).by_id()
    certs = bs.load_certificates(CERTS)
    assert set(certs) <= set(suite)
    good = [c for c in certs.values() if c["certified"]]
    assert len(good) >= 9
    sample = good[:12]
    replays = [
        bs.verify_certificate(suite[c["task"]], bs.decode_actions(c["actions"]), seed=int(c.get("seed", 0)))
        for c in sample
    ]
    assert all(ok for c, ok in zip(sample, replays) if c.get("isa") == isa_tag())
    assert sum(replays) >= len(sample) // 3, replays  # 7 of 12 on an AVX2-only EPYC; none if physics broke
    c = next(c for c, ok in zip(sample, replays) if ok)
    acts = bs.decode_actions(c["actions"])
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
    most = s["winner_most_tasks"]["L"]
    assert most == {"n": 12, "rows": ["a lockstep", "b lockstep"], "winner": "a lockstep"}
    # a third row on 2 tasks blocks the all-rows winner (too few pairs) but not the most-tasks one
    extra = [{**r, "pipeline": "c"} for r in recs[:4] if r["pipeline"] == "a"]
    s3 = bs.summarize(recs + extra)
    assert s3["winner"]["L"] == "none distinguishable"
    assert s3["winner_most_tasks"]["L"]["winner"] == "a lockstep"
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

    suite = bs.load_suite(SUITE_V1)
    tasks = select_tasks(suite, ["rock_h0.08", "slopes", "cul_de_sac"], 2)
    assert [t.id for t in tasks] == [
        "rock_h0.08/00",
        "slopes/00",
        "cul_de_sac/00",
        "rock_h0.08/01",
        "slopes/01",
        "cul_de_sac/01",
    ]


def test_episode_records_the_trajectory_and_a_success_certifies_its_task(tmp_path):
    """The record holds every step (poses T + 1, actions T, plan times T); a successful episode's
    actions replay to the goal, so it certifies the task; a record whose actions stop short does not."""
    task = bs.load_suite(tiny_suite(tmp_path)).tasks[1]
    rec = bs.run_one(bs.EpisodeSpec(task, "kinematic-mppi", {"K": 16, "H": 5}, 0, config="K16-H5"))
    assert rec["success"]
    T = len(rec["actions"])
    assert len(rec["poses"]) == T + 1 and len(rec["plan_ms"]) == T and rec["time"] == pytest.approx(0.1 * T)
    assert rec["cpu_s"] > 0
    assert rec["isa"] == isa_tag()  # which vector-math code paths produced it
    certs = list(bs.certificates_from_records([rec], {task.id: task}))
    assert len(certs) == 1 and certs[0]["source"] == rec["key"]
    assert bs.verify_certificate(task, bs.decode_actions(certs[0]["actions"]))
    short = {**rec, "actions": rec["actions"][: T // 2]}
    assert list(bs.certificates_from_records([short], {task.id: task})) == []
    assert list(bs.certificates_from_records([rec], {task.id: task}, have={task.id})) == []


def test_run_plan_rows_progress_in_proportion_on_level_prefixes():
    from benchmarks.closed_loop import plan_specs

    suite = bs.load_suite(SUITE)
    plan = {
        "rows": [
            {"tasks_per_level": 4, "budget": "K16-H5", "pipelines": ["kinematic-mppi", "pure-pursuit"]},
            {"tasks_per_level": 2, "levels": ["slopes"], "latency": "real", "pipelines": ["pure-pursuit"]},
            {"tasks_per_level": 1, "budget": "K16-H5", "pipelines": ["kinematic-mppi"]},  # all duplicates
        ]
    }
    specs = plan_specs(plan, suite)
    assert len(specs) == 2 * 4 * 9 + 2 and len({s.key for s in specs}) == len(specs)
    real = [i for i, s in enumerate(specs) if s.latency == "real"]
    # the 2-task row's tasks sort at 0.25 and 0.75: after the 4-task row's first and third tasks
    first = [specs.index(s) for s in specs if s.task.id.endswith("/00") and s.latency == "lockstep"]
    third = [specs.index(s) for s in specs if s.task.id.endswith("/02") and s.latency == "lockstep"]
    assert max(first) < real[0] < min(third) and max(third) < real[1]
    assert [specs[i].task.id for i in real] == ["slopes/00", "slopes/01"]
    with pytest.raises(ValueError, match="needs a budget"):
        plan_specs({"rows": [{"tasks_per_level": 1, "pipelines": ["kinematic-mppi"]}]}, suite)


def test_diagnostic_state_is_the_state_the_simulator_handed_the_planner():
    """state_at rebuilds, from a recorded trajectory, exactly the State the simulator produced at
    every step (history, padding at the start), so the model sees what the planner saw."""
    from benchmarks.closed_loop_diagnostic import state_at
    from vertiplan.sim import Simulator
    from vertiplan.terrain import generate
    from vertiplan.types import HISTORY

    sim = Simulator(generate("ramp", slope_deg=10.0, length=4.0, width=2.0), seed=0, n_threads=1)
    states = [sim.reset((0.5, 1.0, 0.0))]
    acts = [np.array([0.6, 0.3 * np.sin(0.3 * k)]) for k in range(30)]
    for a in acts:
        states.append(sim.step(a))
    poses = np.asarray([s.pose for s in states])
    for k in (0, 1, 5, HISTORY - 1, HISTORY, 29):
        st = state_at(poses, np.asarray(acts), k, HISTORY)
        np.testing.assert_array_equal(st.poses, states[k].poses)
        np.testing.assert_array_equal(st.actions, states[k].actions)
        np.testing.assert_array_equal(st.pose, states[k].pose)
