"""`vertiplan replan`: open-loop planning on a saved map (real planner, real map I/O, rerun reader)."""

from __future__ import annotations

import re

import numpy as np
import pytest
import rerun.chunk as rrc
import torch

import vertiplan as vp
from vertiplan.cli import main
from vertiplan.models.kinematic import KinematicDynamics
from vertiplan.replan import advance, replan, start_state

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def flat_npz(tmp_path_factory):
    path = tmp_path_factory.mktemp("maps") / "flat.npz"
    vp.save_map(vp.terrain.generate("flat", seed=0, length=2.0, width=1.0), path)
    return path


def test_start_state_matches_the_kinematic_model_surface():
    m = vp.terrain.generate("ramp", seed=0, slope_deg=15.0, run_in=1.0, length=3.0, width=1.5)
    for x, y, yaw in [(0.5, 0.75, 0.0), (2.0, 0.75, 0.0), (2.0, 0.7, 0.8)]:
        st = start_state(m, x, y, yaw)
        assert st.poses.shape == (20, 6) and (st.poses == st.pose).all() and not st.actions.any()
        # a zero action keeps the kinematic model in place: its pose must be exactly the start pose
        same = KinematicDynamics().rollout(st, torch.zeros(1, 1, 2), m)[0, 0].numpy()
        np.testing.assert_allclose(same, st.pose, atol=1e-5)
    flat = start_state(m, 0.5, 0.75, 0.0)
    assert flat.pose[2] == pytest.approx(0.11, abs=1e-6) and flat.pose[3:5] == pytest.approx([0, 0], abs=1e-6)
    up = start_state(m, 2.0, 0.75, 0.0)
    assert up.pose[4] == pytest.approx(-np.radians(15.0), abs=1e-3)  # nose up = negative pitch


def test_advance_shifts_history_by_the_plan():
    st = vp.State.at_rest([0.5, 0.5, 0.11, 0, 0, 0])
    poses = [[0.55, 0.5, 0.11, 0, 0, 0.01], [0.6, 0.5, 0.11, 0, 0, 0.02]]
    plan = vp.Plan(actions=[[0.5, 0.1], [0.2, 0.0]], poses=poses, cost=1.0)
    nxt = advance(st, plan)
    np.testing.assert_array_equal(nxt.pose, plan.poses[0])
    np.testing.assert_array_equal(nxt.poses[-1], plan.poses[0])
    np.testing.assert_array_equal(nxt.poses[:-1], st.poses[1:])
    np.testing.assert_array_equal(nxt.actions[-1], [0.5, 0.1])
    assert nxt.time == pytest.approx(0.1) and nxt.velocity[0] == pytest.approx(0.5)


def test_replan_open_loop_follows_its_own_predictions(flat_npz):
    m = vp.load_map(flat_npz)
    plans = []
    res = replan(
        m, (0.3, 0.5, 0.0), vp.Goal(1.5, 0.5), planner="kinematic-mppi", seed=0, steps=40, K=32, H=10,
        on_step=lambda k, s, p: plans.append(p),
    )  # fmt: skip
    assert res.reached and res.final_distance <= 0.2
    assert len(plans) == len(res.actions) == len(res.poses) - 1 == len(res.costs)
    for k, p in enumerate(plans):
        np.testing.assert_allclose(res.poses[k + 1], p.poses[0])
        np.testing.assert_allclose(res.actions[k], p.actions[0])
    assert set(res.costs[0]) >= {"progress", "rollover", "stuck", "map", "control"}
    again = replan(
        m, (0.3, 0.5, 0.0), vp.Goal(1.5, 0.5), planner="kinematic-mppi", seed=0, steps=40, K=32, H=10
    )
    np.testing.assert_array_equal(again.poses, res.poses)  # same seed, same path


def test_replan_cli_prints_path_and_costs_and_writes_rrd(flat_npz, tmp_path, capsys):
    out = tmp_path / "replan.rrd"
    argv = ["replan", str(flat_npz), "--start", "0.3", "0.5", "0", "--goal", "1.5", "0.5"]
    argv += ["--K", "32", "--H", "10", "--steps", "40", "--out", str(out), "--seed", "0"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    steps = int(re.search(r"reached the goal after (\d+) steps", text).group(1))
    assert len(re.findall(r"^\s*\d+ t=", text, re.M)) == steps
    assert "mean per-term plan cost: progress=" in text and "rollover=" in text
    assert text.count("path: (0.30,0.50)") == 1
    counts: dict[str, int] = {}
    for chunk in rrc.RrdReader(out).stream().to_chunks():
        counts[chunk.entity_path] = counts.get(chunk.entity_path, 0) + chunk.num_rows
    assert counts["/world/rollouts"] == steps and counts["/world/plan"] == steps and counts["/world/map"] == 1
    # the driven-path trail grows from the second step on, and the whole path lands at the end
    assert counts["/world/path"] == steps and counts["/metrics/cost/progress"] == steps


def test_replan_npy_with_resolution(tmp_path, capsys):
    p = tmp_path / "m.npy"
    np.save(p, np.zeros((100, 50), np.float32))
    argv = ["replan", str(p), "--resolution", "0.02", "--start", "0.3", "0.5", "0", "--goal", "1.5", "0.5",
            "--K", "16", "--H", "5", "--steps", "2", "--no-rrd", "--quiet"]  # fmt: skip
    assert main(argv) == 0
    assert "after 2 steps" in capsys.readouterr().out


def test_replan_bad_input(flat_npz, tmp_path, capsys):
    base = ["--K", "16", "--H", "5", "--steps", "2", "--no-rrd"]
    cases = [
        (["--start", "5", "0.5", "0", "--goal", "1.5", "0.5"], "start (5.000, 0.500) is off the map"),
        (["--start", "0.3", "0.5", "0", "--goal", "1.5", "3"], "goal (1.500, 3.000) is off the map"),
        (
            ["--start", "0.3", "0.5", "0", "--goal", "1.5", "0.5", "--planner", "oracle-mppi"],
            "needs the simulator",
        ),
        (
            ["--start", "0.3", "0.5", "0", "--goal", "1.5", "0.5", "--planner", "nope"],
            "unknown planner 'nope'",
        ),
        (["--start", "0.3", "0.5", "0", "--goal", "1.5", "0.5", "--steps", "0"], "steps must be >= 1"),
    ]
    for extra, message in cases:
        assert main(["replan", str(flat_npz), *base, *extra]) == 2, extra
        assert message in capsys.readouterr().err
    assert main(["replan", str(tmp_path / "missing.npz"), "--start", "0", "0", "0", "--goal", "1", "1"]) == 2
    assert "does not exist" in capsys.readouterr().err
    h = np.zeros((100, 50), np.float32)
    h[10:20, 20:30] = np.nan
    holes = tmp_path / "holes.npz"
    vp.save_map(vp.ElevationMap(h, resolution=0.02), holes)
    assert main(["replan", str(holes), *base, "--start", "0.3", "0.5", "0", "--goal", "1.5", "0.5"]) == 2
    assert "unknown (NaN) map cell" in capsys.readouterr().err


def test_replan_from_a_grid_map_bag_with_topic_and_layer(tmp_path, capsys):
    m = vp.terrain.generate("step", seed=0, length=2.0, width=1.0, step_x=1.0, height=0.05)
    bag = tmp_path / "map.bag"
    vp.save_map(m, bag, topic="/mapping/grid")
    argv = [
        "replan",
        str(bag),
        "--topic",
        "/mapping/grid",
        "--layer",
        "elevation",
        "--start",
        "0.3",
        "0.5",
        "0",
    ]
    argv += ["--goal", "1.6", "0.5", "--K", "32", "--H", "10", "--steps", "3", "--no-rrd"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "100x50 cells @ 0.02 m" in text and "z in [0.000, 0.050] m" in text and "after 3 steps" in text
    assert main([*argv[:3], "/nope", *argv[4:]]) == 2  # a topic the bag does not have
    assert "/nope" in capsys.readouterr().err
