"""Issue 22: planner demonstrations (successes only, window format, goals, DAgger labels), their
terrain seeds disjoint from every evaluation and the teleop data, the deployment benchmark's table and
paired test, and the BC safety stop."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

import vertiplan as vp
from vertiplan.data import WindowDataset
from vertiplan.data.collect import CollectConfig, terrain_reference
from vertiplan.demonstrations import (
    DEMO_REACH,
    DEMO_SETTINGS,
    DemoConfig,
    attempt_task,
    collect_demos,
    demo_terrain_seed,
    merge_datasets,
    planner_settings,
    pulled_goals,
    run_attempt,
)

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from benchmarks import bc as bench_bc  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")


def test_demo_terrains_are_disjoint_from_suites_deployment_and_teleop():
    demo = set()
    for seed in range(4):
        for mode in ("demo", "dagger"):
            cfg = DemoConfig(seed=seed, mode=mode, bc="verticoder-bc")
            demo |= {demo_terrain_seed(cfg, j) for j in range(2000)}
    assert len(demo) == 4 * 2 * 2000  # no two terrains share a seed
    for suite in ("closed_loop_v1.json", "closed_loop_v2.json"):
        tasks = json.loads((ROOT / "benchmarks" / "suites" / suite).read_text())["tasks"]
        assert not demo & {t["seed"] for t in tasks}, suite
    assert not demo & set(bench_bc.DEPLOY_SEEDS)
    assert not demo & {t.seed for t in bench_bc.deploy_tasks()}
    teleop = {
        terrain_reference(CollectConfig(seed=s), kind, j)["seed"]
        for s in range(4)
        for kind in ("rock", "flat")
        for j in range(2000)
    }
    assert not demo & teleop
    # and the attempts really drive on those terrains
    ref, start, goal, _ = attempt_task(DemoConfig(), 5)
    assert ref["seed"] == demo_terrain_seed(DemoConfig(), 2) and ref["generator"] == "rock_testbed"
    assert abs(start[0] - goal.x) > 2.0


def test_pulled_goals_match_what_bc_planner_feeds():
    poses = np.zeros((4, 6))
    poses[:, 0] = [0.3, 1.0, 2.5, 2.7]
    poses[2, 5] = math.pi / 2  # facing +y: the goal straight ahead in x is to the right (-y)
    g = pulled_goals(poses, vp.Goal(2.8, 0.0), 1.0)
    assert g.shape == (3, 2)
    np.testing.assert_allclose(g[0], [1.0, 0.0], atol=1e-6)  # 2.5 m away: pulled in to 1 m
    np.testing.assert_allclose(g[2], [0.0, -0.3], atol=1e-6)


def test_successes_only_keeps_only_crossings_that_reach_the_goal(tmp_path):
    # 0.5 s cannot cross a 3 m testbed: every attempt times out
    s = collect_demos(tmp_path / "ok", minutes=1.0, max_time=0.5, max_attempts=2, progress=False)
    assert s["attempts"] == 2 and s["kept"] == 0 and s["outcomes"] == {"timeout": 2}
    s = collect_demos(
        tmp_path / "all", minutes=1.0, max_time=0.5, max_attempts=2, successes_only=False, progress=False
    )
    assert s["kept"] == 2
    with pytest.raises(ValueError, match="other settings"):
        collect_demos(tmp_path / "all", minutes=1.0, max_time=0.7, max_attempts=1, progress=False)


def test_demonstrations_are_windows_with_their_goals_and_dagger_labels(tmp_path):
    demo = tmp_path / "demo"
    s = collect_demos(demo, minutes=0.05, max_time=8.0, progress=False)  # one crossing
    assert s["kept"] >= 1 and s["successes"] == s["attempts"] and s["outcomes"] == {"goal": s["attempts"]}
    meta = json.loads((demo / "meta.json").read_text())
    assert meta["complete"] and meta["source"]["type"] == "demonstrations"
    np.testing.assert_allclose(np.linalg.norm(meta["stats"]["goal_scale"]), DEMO_REACH, rtol=1e-6)
    ds = WindowDataset(demo, "train", patches=False)
    ep = ds.episodes[0]
    assert ep.bc_goals is not None and ep.bc_goals.shape == ep.actions.shape
    w = ds[0]
    np.testing.assert_allclose(w["goal"].numpy(), ep.bc_goals[0], atol=1e-6)
    assert float(np.linalg.norm(w["goal"].numpy())) == pytest.approx(DEMO_REACH, rel=1e-5)
    # a DAgger round: the BC policy drives, the demonstrator's actions are the labels
    dag = tmp_path / "dagger"
    s = collect_demos(dag, DemoConfig(mode="dagger", bc="e2e-bc", minutes=0.02, max_time=1.0), progress=False)
    assert s["kept"] >= 1 and s["kept"] == s["attempts"]  # DAgger keeps every episode
    dd = WindowDataset(dag, "train", patches=False)
    e = dd.episodes[0]
    assert e.bc_actions is not None and e.bc_actions.shape == e.actions.shape
    w = dd[3]
    np.testing.assert_allclose(w["target_action"].numpy(), e.bc_actions[3], atol=1e-6)
    np.testing.assert_allclose(w["actions"][-1].numpy(), e.actions[3], atol=1e-6)  # executed history
    merged = merge_datasets(tmp_path / "merged", [demo, dag])
    assert len(merged["splits"]["train"]) == len(ds.episodes) + len(dd.episodes)
    np.testing.assert_allclose(np.linalg.norm(merged["stats"]["goal_scale"]), DEMO_REACH, rtol=1e-6)


def test_demo_config_refuses_bad_input():
    with pytest.raises(ValueError, match="unknown planner"):
        DemoConfig(pipeline="nope")
    with pytest.raises(ValueError, match="BC policy"):
        DemoConfig(mode="dagger")
    with pytest.raises(ValueError, match="minutes"):
        DemoConfig(minutes=float("nan"))
    with pytest.raises(ValueError, match="unknown terrain generator"):
        DemoConfig(generator="nope")
    for bad in (-0.1, float("nan"), 2.0):
        with pytest.raises(ValueError, match="action_noise"):
            DemoConfig(action_noise=bad)


def test_the_demonstrator_plans_with_the_pinned_budget_unless_told():
    # the shipped demonstrations were made at K = 256, H = 20; the pipelines' defaults moved since
    assert planner_settings(DemoConfig()) == DEMO_SETTINGS == {"K": 256, "H": 20}
    assert planner_settings(DemoConfig(settings={"K": 64})) == {"K": 64}
    assert planner_settings(DemoConfig(pipeline="pure-pursuit")) == {}


def test_exploration_noise_perturbs_the_executed_actions_reproducibly():
    cfg = DemoConfig(minutes=0.02, max_time=1.0, successes_only=False)
    noisy = DemoConfig(minutes=0.02, max_time=1.0, successes_only=False, action_noise=0.3)
    _, plain = run_attempt(cfg, 0)
    _, ep = run_attempt(noisy, 0)
    _, again = run_attempt(noisy, 0)
    np.testing.assert_array_equal(ep.actions, again.actions)  # seeded per (seed, attempt)
    assert np.abs(ep.actions).max() <= 1.0
    # the first action is the policy's own plus noise of about the std asked for
    gap = np.abs(ep.actions[0] - plain.actions[0])
    assert 0.0 < gap.max() < 1.5
    assert not np.allclose(ep.actions, plain.actions[: len(ep.actions)], atol=0.05)


def test_demonstrations_on_another_terrain_cross_it_end_to_end(tmp_path):
    # the slope course is 4 x 3 m: start and goal 0.3 m inside its ends, at mid-width (+- jitter)
    cfg = DemoConfig(generator="slope_course", minutes=0.02, max_time=1.0, successes_only=False)
    for k in (0, 1):
        ref, start, goal, _ = attempt_task(cfg, k)
        assert ref["generator"] == "slope_course"
        assert {round(start[0], 6), round(goal.x, 6)} == {0.3, 3.7}
        assert abs(start[1] - 1.5) <= 0.25 and abs(goal.y - 1.5) <= 0.3
    s = collect_demos(tmp_path / "d", cfg, progress=False)
    assert s["kept"] == s["attempts"] >= 1
    # a folder made before the option existed (no "generator" in its config) resumes as rock_testbed
    old = tmp_path / "old"
    collect_demos(old, minutes=0.02, max_time=0.5, max_attempts=1, successes_only=False, progress=False)
    c = json.loads((old / "demo_config.json").read_text())
    del c["generator"]
    (old / "demo_config.json").write_text(json.dumps(c))
    s = collect_demos(old, minutes=0.02, max_time=0.5, max_attempts=1, successes_only=False, progress=False)
    assert s["attempts"] == 1


def test_deployment_benchmark_table_and_paired_test(tmp_path):
    rc = bench_bc.main(["--quick", "--pipelines", "verticoder-bc,kinematic-mppi", "--out", str(tmp_path)])
    assert rc == 0
    out = json.loads((tmp_path / "bc_pipelines.json").read_text())
    rows = {(r["tasks"], r["pipeline"]): r for r in out["rows"]}
    assert rows["deploy", "verticoder-bc"]["n"] == 2 and rows["deploy", "kinematic-mppi"]["n"] == 2
    assert "p=" in rows["deploy", "kinematic-mppi"]["vs verticoder-bc"]
    assert ("paper", "paper: VertiCoder BC (real robot)") in rows
    md = (tmp_path / "bc_pipelines.md").read_text()
    assert "wilson95" in md and "8/10" in md
    # resumed: the records are reused, not driven again
    n = len((tmp_path / "bc_pipelines.records.jsonl").read_text().splitlines())
    assert (
        bench_bc.main(["--quick", "--pipelines", "verticoder-bc,kinematic-mppi", "--out", str(tmp_path)]) == 0
    )
    assert len((tmp_path / "bc_pipelines.records.jsonl").read_text().splitlines()) == n


def test_summary_counts_paired_outcomes():
    def rec(p, t, ok, reason, time=5.0):
        return {"pipeline": p, "task": t, "level": "deploy", "success": ok, "reason": reason, "time": time,
                "mean_abs_roll": 0.1, "mean_abs_pitch": 0.1, "plan_p50_ms": 1.0}  # fmt: skip

    recs = [rec("verticoder-bc", f"deploy/{i}", i < 8, "goal" if i < 8 else "stuck") for i in range(10)]
    recs += [rec("e2e-bc", f"deploy/{i}", i < 3, "goal" if i < 3 else "rollover") for i in range(10)]
    rows = {r["pipeline"]: r for r in bench_bc.summarize(recs)}
    assert rows["verticoder-bc"]["success"] == "8/10" and rows["e2e-bc"]["outcomes"] == "goal 3, rollover 7"
    assert rows["e2e-bc"]["vs verticoder-bc"].startswith("5:0 p=0.0625")
    assert rows["verticoder-bc"]["wilson95"] == "[0.49, 0.94]"


def test_bench_refuses_an_unknown_pipeline(tmp_path, capsys):
    assert bench_bc.main(["--quick", "--pipelines", "nope", "--out", str(tmp_path)]) == 2
    assert "unknown planner" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["verticoder-bc", "e2e-bc"])
def test_bc_stops_safely_off_map_upside_down_and_refuses_nan(name):
    m = vp.terrain.generate("rock_testbed", seed=3)
    planner = vp.planners.make_planner(name, map=m, seed=0)
    sim = vp.sim.Simulator(m, seed=0)
    state = sim.reset((0.3, 0.65, 0.0))
    for pose, rule in (
        ([50.0, 0.65, 0.1, 0, 0, 0], "off_map"),
        ([0.3, 0.65, 0.1, math.pi, 0, 0], "rolled_over"),
    ):
        bad = vp.State(pose=np.array(pose), poses=np.tile(pose, (20, 1)), actions=np.zeros((20, 2)))
        plan = planner.plan(bad, vp.Goal(2.8, 0.65))
        assert plan.info.safety == rule and plan.info.infeasible and "safe action" in plan.info.reason
        np.testing.assert_array_equal(plan.actions, 0.0)
    assert not planner.plan(state, vp.Goal(2.8, 0.65)).info.infeasible
    with pytest.raises(ValueError):  # a NaN state is refused up front, with a clear error
        vp.State(
            pose=np.array([np.nan, 0.65, 0.1, 0, 0, 0]), poses=np.zeros((20, 6)), actions=np.zeros((20, 2))
        )


def test_an_attempt_set_down_past_its_tipping_angle_is_a_failure_not_an_error():
    # attempt 3 of this config starts at the far end of a side slope, steeper than the robot tips
    cfg = DemoConfig(generator="slope_course", seed=4, successes_only=False)
    rec, ep = run_attempt(cfg, 3)
    assert ep is None and rec["reason"] == "rollover" and rec["steps"] == 0 and not rec["kept"]


def test_a_policy_that_cannot_load_is_refused_before_anything_is_written(tmp_path):
    out = tmp_path / "dagger"
    cfg = DemoConfig(mode="dagger", bc=f"verticoder-bc={tmp_path / 'nope'}", minutes=0.02)
    with pytest.raises(ValueError, match=r"cannot load the BC policy .*nope"):
        collect_demos(out, cfg, progress=False)
    with pytest.raises(ValueError, match=r"cannot load the policy 'kinematic-mppi'.*K"):
        collect_demos(out, DemoConfig(settings={"K": 1}, minutes=0.02), progress=False)
    assert not out.exists()


def test_merging_datasets_of_other_physics_or_another_robot_is_refused(tmp_path):
    from vertiplan.data.format import read_meta, write_meta

    a, b = tmp_path / "a", tmp_path / "b"
    for d in (a, b):
        collect_demos(d, minutes=0.02, max_time=0.5, max_attempts=1, successes_only=False, progress=False)
    meta = read_meta(b)
    meta["versions"]["mujoco"] = "3.1.0"
    write_meta(b, meta)
    with pytest.raises(ValueError, match=r"different mujoco versions.*3\.1\.0"):
        merge_datasets(tmp_path / "m1", [a, b])
    meta["versions"]["mujoco"] = read_meta(a)["versions"]["mujoco"]
    meta["robot"] = {**meta["robot"], "mass": 9.9}
    write_meta(b, meta)
    with pytest.raises(ValueError, match="different robots"):
        merge_datasets(tmp_path / "m2", [a, b])
    assert not (tmp_path / "m1").exists() and not (tmp_path / "m2").exists()
    del meta["versions"]["mujoco"]  # a dataset that was not simulated mixes with any
    meta["robot"] = read_meta(a)["robot"]
    write_meta(b, meta)
    assert len(merge_datasets(tmp_path / "m3", [a, b])["splits"]["train"]) >= 1
