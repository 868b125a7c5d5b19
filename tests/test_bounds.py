"""Resource bounds and silent wrong answers (issue 20): K x H, the global planner's map size, a
State whose history is not the robot's, a global fallback that must show in PlanInfo."""

from __future__ import annotations

import time

import numpy as np
import pytest

import vertiplan as vp
from vertiplan.cli import main
from vertiplan.planning import MPPISettings

pytestmark = pytest.mark.usefixtures("one_thread")


def _flat(nx: int = 60, ny: int = 40, res: float = 0.05) -> vp.ElevationMap:
    return vp.ElevationMap(np.zeros((nx, ny), dtype=np.float32), res)


# ----------------------------------------------------------------------------------------- K x H
def test_k_times_h_is_bounded_with_a_clear_message():
    with pytest.raises(ValueError, match=r"K x H = 1000000000 x 20 .* exceeds the bound"):
        MPPISettings(K=10**9)
    s = MPPISettings(K=(1 << 20) // 20, H=20)  # at the bound (MAX_SAMPLE_STEPS): fine
    with pytest.raises(ValueError, match="exceeds the bound"):
        s.H = 21
    with pytest.raises(ValueError, match="exceeds the bound"):
        vp.planners.make_planner("kinematic-mppi", map=_flat(), K=10**9)


def test_cli_k_beyond_the_bound_is_one_line(tmp_path, capsys):
    path = tmp_path / "flat.npz"
    vp.save_map(_flat(), path)
    argv = ["replan", str(path), "--start", "0.3", "0.65", "0", "--goal", "2.5", "0.65", "--no-rrd"]
    t0 = time.perf_counter()
    assert main([*argv, "--K", "1000000000"]) == 2
    assert time.perf_counter() - t0 < 5
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "exceeds the bound" in err, err


# --------------------------------------------------------------------------------- global planner
def test_global_planner_refuses_a_huge_map_up_front():
    from vertiplan.planners.global_planner import MAX_CELLS, GlobalPlanner

    big = vp.ElevationMap(np.zeros((2001, 2000), dtype=np.float32), 0.01)
    assert big.heights.size > MAX_CELLS
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match="too large for the global planner"):
        GlobalPlanner(big)
    with pytest.raises(ValueError, match="too large for the global planner"):
        vp.planners.make_planner("ompl-kinematic-mppi", map=big)
    assert time.perf_counter() - t0 < 2


# ------------------------------------------------------------------------------------------ State
def test_state_history_must_end_at_the_robot_and_hold_real_actions():
    s = vp.State.at_rest(np.array([1.0, 0.5, 0.0, 0.0, 0.0, np.pi]))
    with pytest.raises(ValueError, match=r"State.pose must equal State.poses\[-1\]"):
        vp.State(pose=s.pose + [0.5, 0, 0, 0, 0, 0], poses=s.poses, actions=s.actions)
    with pytest.raises(ValueError, match=r"State.actions must lie in \[-1, 1\]"):
        vp.State(pose=s.pose, poses=s.poses, actions=np.full_like(s.actions, 50.0))
    # rounding and the yaw seam are the same pose
    vp.State(pose=s.pose + [1e-5, 0, 0, 0, 0, -2 * np.pi], poses=s.poses, actions=np.ones_like(s.actions))


# ------------------------------------------------------------------------------ global fallback
def _walled() -> vp.ElevationMap:
    """3 x 1.5 m flat ground, a 0.5 m wall across x = 2 m (the goal beyond it is walled off)."""
    h = np.zeros((150, 75), dtype=np.float32)
    h[95:105, :] = 0.5
    h[20:26, 35:41] = 0.5  # a block to put a goal on
    return vp.ElevationMap(h, 0.02)


@pytest.mark.parametrize(
    "goal, why", [((2.6, 0.75), "walled off"), ((0.46, 0.76), "on an obstacle"), ((5.0, 0.75), "off the map")]
)
def test_a_global_fallback_shows_in_plan_info(goal, why):
    m = _walled()
    pl = vp.planners.make_planner("ompl-kinematic-mppi", map=m, seed=0, K=16, H=6)
    plan = pl.plan(vp.State.at_rest(np.array([1.0, 0.75, 0.0, 0, 0, 0])), vp.Goal(*goal))
    assert plan.info.fallback in ("straight-line", "least-bad-path"), why
    assert "no traversable global path" in plan.info.reason, plan.info.reason
