"""End to end: a MuJoCo run exported as a bag (real rosbags writer, all three formats) replays through
the same planner with the same seed to the same first actions (the exported map window holds every
cell the planner looks at, so the maps agree); the recording shows the run on its own clock."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import rerun.chunk as rrc

import vertiplan as vp
from vertiplan.bag_writer import BagRecorder
from vertiplan.bags import MapStream, read_run
from vertiplan.replay import format_replay, predictions, replay_bag, replay_run

pytestmark = pytest.mark.usefixtures("one_thread")

GOAL = vp.Goal(3.0, 1.5)
START = (1.2, 1.5, 0.0)
BUDGET = dict(K=16, H=8)
# The v2 progress term measures along a navigation function of the map it is given: the exported
# windows are 3 m crops (the goal lies beyond them), so a v2 replay plans a different, valid, run.
# Replay reproduces the run with the map-local v1 set (and the planner as it was: no stall widening).
V1 = dict(cost_set="v1", widen_on_stall=False)


def _terrain() -> vp.ElevationMap:
    # the start lies > 1 m from every edge and the 3 m window covers everything an 8-step rollout
    # reaches, so the exported maps and the simulator's map agree wherever the planner looks
    return vp.terrain.generate("boulder_field", seed=1, length=4.0, width=3.0)


def _export(path: Path, planner: str, max_time: float, cmd_type: str = "twist") -> vp.sim.EpisodeResult:
    m = _terrain()
    sim = vp.sim.Simulator(m, seed=0)
    pl = vp.planners.make_planner(planner, map=m, seed=0, **BUDGET, **V1)
    with BagRecorder(path, crop=(3.0, 3.0), cmd_type=cmd_type) as rec:
        return vp.sim.run_episode(sim, pl, GOAL, max_time=max_time, start=START, logger=rec, seed=0)


@pytest.mark.parametrize("ext", [".bag", ".db3", ".mcap"])
def test_exported_run_replays_to_the_same_first_actions(tmp_path: Path, ext: str) -> None:
    path = tmp_path / f"run{ext}"
    res = _export(path, "kinematic-mppi", 1.5, cmd_type="ackermann" if ext == ".bag" else "twist")
    T = len(res.actions)
    rp = replay_bag(path, "kinematic-mppi", goal=GOAL, seed=0, cost_set="v1", **BUDGET)
    assert rp.skipped == 0 and len(rp.steps) == T + 1  # every control step and the final pose
    # ackermann commands travel as float32: the history differs by ~1e-8, the plans barely
    tol = 1e-4 if ext == ".bag" else 1e-9
    np.testing.assert_allclose(rp.planned[:T], res.actions, atol=tol)
    np.testing.assert_allclose(rp.recorded[:T], res.actions, atol=1e-6)
    assert [s.map_index for s in rp.steps[:6]] == [0, 0, 1, 1, 2, 2]  # 5 Hz maps, 10 Hz steps
    # a different seed plans differently: the agreement above is not an accident of the terrain
    other = replay_bag(path, "kinematic-mppi", goal=GOAL, seed=1, max_steps=3, cost_set="v1", **BUDGET)
    assert np.abs(other.planned - res.actions[:3]).max() > 1e-3


def test_every_goal_default_recording_and_table(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    res = _export(path, "kinematic-mppi", 1.2)
    run = read_run(path)
    maps = MapStream.read(path)
    out = tmp_path / "replay.rrd"
    rp = replay_run(run, maps, "kinematic-mppi", every=3, seed=0, out=out, top_n=4, **BUDGET)
    assert [s.k for s in rp.steps] == list(range(0, len(run), 3))
    np.testing.assert_allclose(rp.goal.xy, res.poses[-1, :2])  # default goal: the last recorded pose
    table = format_replay(rp)
    assert "first action vs recorded command" in table and "predicts" in table
    # the .rrd: one map mesh per received map on the timeline, the recorded path, plans, rollouts,
    # all on the recording's own clock
    reader = rrc.RrdReader(out)
    seen: dict[str, list] = {}
    for chunk in reader.stream().to_chunks():
        rb = chunk.to_record_batch()
        if "ros_time" in rb.schema.names:
            seen.setdefault(chunk.entity_path, []).extend(rb.column("ros_time").cast("int64").to_pylist())
        else:
            seen.setdefault(chunk.entity_path, [])
    stamps = sorted(set(seen["/world/plan"]))
    assert stamps == [run.stamp_ns(s.k) for s in rp.steps]
    assert len(set(seen["/world/map"])) == len({s.map_index for s in rp.steps})
    assert "/world/recorded_path" in seen and "/world/rollouts" in seen and "/world/robot" in seen
    # the layout opens on the recording's clock, with planned vs recorded commands beside the costs
    (bp,) = reader.blueprints()
    names, timelines = set(), set()
    for chunk in reader.stream(store=bp).to_chunks():
        rb = chunk.to_record_batch()
        for col, into in (("ViewBlueprint:display_name", names), ("TimePanelBlueprint:timeline", timelines)):
            if col in rb.schema.names:
                into.update(v for row in rb.column(col).to_pylist() if row for v in row)
    assert {"throttle: planned vs recorded", "steering: planned vs recorded"} <= names
    assert timelines == {"ros_time"}


def test_predictions_and_bad_input(tmp_path: Path) -> None:
    poses = np.zeros((5, 6))
    actions = np.full((5, 2), 0.5)
    stuck = vp.Plan(actions=actions, poses=poses, cost=1.0)
    assert predictions(stuck) == ["stuck"]
    poses[3, 3] = 1.2  # 69 deg roll
    assert "rollover" in predictions(vp.Plan(actions=actions, poses=poses, cost=1.0))
    path = tmp_path / "run.mcap"
    _export(path, "kinematic-mppi", 0.3)
    with pytest.raises(ValueError, match="every"):
        replay_bag(path, "kinematic-mppi", every=0)
    with pytest.raises(ValueError, match="unknown planner"):
        replay_bag(path, "fast-mppi")
    with pytest.raises(ValueError, match="oracle"):
        replay_bag(path, "oracle-mppi")
    with pytest.raises(ValueError, match="no topic"):
        replay_bag(path, "kinematic-mppi", map_topic="/map")


# ------------------------------------------------------------------------------------------ the CLI
def _csv(path: Path) -> dict[str, np.ndarray]:
    import csv

    with open(path) as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([r[k] for r in rows]) for k in rows[0]}


@pytest.mark.parametrize("planner", ["kinematic-mppi", "tal-mppi", "wmvct-mppi", "pure-pursuit"])
def test_vertiplan_replan_bag_reproduces_the_exported_run(tmp_path: Path, planner: str, capsys) -> None:
    from vertiplan.cli import main

    path = tmp_path / "run.mcap"
    m = _terrain()
    sim = vp.sim.Simulator(m, seed=0)
    budget = {} if planner == "pure-pursuit" else {**BUDGET, **V1}
    pl = vp.planners.make_planner(planner, map=m, seed=0, **budget)
    with BagRecorder(path, crop=(3.0, 3.0)) as rec:
        res = vp.sim.run_episode(sim, pl, GOAL, max_time=0.8, start=START, logger=rec, seed=0)
    argv = ["replan", "--bag", str(path), "--planner", planner, "--goal", str(GOAL.x), str(GOAL.y)]
    argv += ["--map-topic", "/elevation_mapping/elevation_map_raw", "--pose-topic", "/odom"]
    argv += ["--cmd-topic", "/cmd_vel", "--csv", str(tmp_path / "steps.csv"), "--no-rrd", "--quiet"]
    if budget:
        argv += ["--K", "16", "--H", "8", "--cost-set", "v1"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "first action vs recorded command" in out and "predicts" in out
    steps = _csv(tmp_path / "steps.csv")
    T = len(res.actions)
    planned = np.stack([steps["planned_throttle"], steps["planned_steering"]], 1).astype(float)
    recorded = np.stack([steps["recorded_throttle"], steps["recorded_steering"]], 1).astype(float)
    np.testing.assert_allclose(recorded[:T], res.actions, atol=0)
    np.testing.assert_allclose(planned[:T], res.actions, atol=1e-4)


def test_vertiplan_demo_bag_then_replan_bag(tmp_path: Path, capsys) -> None:
    from vertiplan.cli import main

    bag = tmp_path / "demo.db3"
    argv = ["demo", "--planner", "kinematic-mppi", "--K", "16", "--H", "8", "--max-time", "0.6"]
    assert main(argv + ["--no-rrd", "--no-progress", "--bag", str(bag)]) == 0
    assert "wrote" in capsys.readouterr().out and bag.is_file()
    run = read_run(bag)
    assert len(run) == 7 and run.info["n_commands"] == 6
    rrd = tmp_path / "replay.rrd"
    assert (
        main(
            ["replan", "--bag", str(bag), "--planner", "kinematic-mppi", "--K", "16", "--every", "3"]
            + ["--out", str(rrd), "--quiet"]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "3 step(s) planned (every 3)" in out and rrd.is_file()
    # bad input: a clear message and exit status 2
    assert main(["replan", "--bag", str(bag), "map.npz"]) == 2
    assert "not both" in capsys.readouterr().err
    assert main(["replan", "--bag", str(tmp_path / "none.mcap")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["replan", "--bag", str(bag), "--pose-topic", "/cmd_vel"]) == 2
    assert "not a pose" in capsys.readouterr().err
    assert main(["replan", "map.npz"]) == 2
    assert "--start" in capsys.readouterr().err


@pytest.mark.parametrize("planner", ["ompl-kinematic-mppi", "ompl-nmpc"])
def test_global_pipelines_replay_a_bag(tmp_path: Path, planner: str, capsys) -> None:
    # a global pipeline replans its path on each moving map window; the windows differ from the
    # simulator's whole map, so only sane, bounded commands at every replayed step are asserted
    from vertiplan.cli import main

    path = tmp_path / "run.db3"
    res = _export(path, "kinematic-mppi", max_time=0.6)
    argv = ["replan", "--bag", str(path), "--planner", planner, "--goal", str(GOAL.x), str(GOAL.y)]
    argv += ["--csv", str(tmp_path / "steps.csv"), "--no-rrd", "--quiet"]
    if planner.endswith("mppi"):
        argv += ["--K", "16", "--H", "8"]
    assert main(argv) == 0
    assert "first action vs recorded command" in capsys.readouterr().out
    steps = _csv(tmp_path / "steps.csv")
    planned = np.stack([steps["planned_throttle"], steps["planned_steering"]], 1).astype(float)
    assert len(planned) >= len(res.actions)
    assert np.isfinite(planned).all() and (np.abs(planned) <= 1.0).all()
    assert (planned[:, 0] > 0).any()  # it drives towards the goal, not a safe stop at every step
