"""Trackers of a global path in MuJoCo (real OMPL, CasADi/IPOPT, the shipped IKD head)."""

import math

import numpy as np
import pytest

import vertiplan as vp
from vertiplan.models.kinematic import KinematicDynamics
from vertiplan.planners.nmpc import NMPCTracker
from vertiplan.planners.trackers import IKDTracker, MPPITracker
from vertiplan.sim import Simulator, run_episode

pytestmark = pytest.mark.usefixtures("one_thread")


def _map(wall: bool) -> vp.ElevationMap:
    h = np.zeros((150, 100), dtype=np.float32)  # 3 x 2 m at 2 cm
    if wall:  # a 0.45 m wall from the bottom edge to y = 1.0: the path must curve round its end
        h[60:70, :50] = 0.45
    return vp.ElevationMap(h, 0.02)


def _tracker(kind: str, m: vp.ElevationMap):
    if kind == "mppi":
        return MPPITracker(KinematicDynamics(), m, seed=0, K=64, H=15)
    if kind == "nmpc":
        return NMPCTracker(m, seed=0)
    return IKDTracker(m, seed=0)


def _cross_track(path, poses: np.ndarray) -> float:
    return max(path.project(p[:2])[1] for p in poses)


@pytest.mark.parametrize("kind", ["mppi", "nmpc", "ikd"])
@pytest.mark.parametrize("curved", [False, True], ids=["straight", "curved"])
def test_tracker_follows_the_global_path(kind, curved):
    m = _map(curved)
    tracker = _tracker(kind, m)
    sim = Simulator(m, seed=0, n_threads=1)
    start, goal = ((0.4, 0.5, 0.0), vp.Goal(2.5, 0.5)) if curved else ((0.4, 1.0, 0.0), vp.Goal(2.2, 1.0))
    r = run_episode(sim, tracker, goal, max_time=14.0 if curved else 8.0, start=start)
    assert r.success, (kind, r.reason, r.poses[-1])
    path = tracker.path
    assert path.algorithm == "prm-roadmap"
    if curved:
        # the path goes round the wall's end, and so does the robot
        assert path.xy[:, 1].max() > 1.0 and r.poses[:, 1].max() > 1.0
    assert _cross_track(path, r.poses) < (0.3 if curved else 0.12)


def test_plan_info_carries_the_global_path_and_the_carrot():
    m = _map(True)
    tracker = MPPITracker(KinematicDynamics(), m, seed=0, K=32, H=10)
    state = vp.State.at_rest(np.array([0.4, 0.5, 0.11, 0.0, 0.0, 0.0]))
    plan = tracker.plan(state, vp.Goal(2.5, 0.5))
    info = plan.info
    assert info.global_path.shape[1] == 3 and info.global_path.shape[0] >= 2
    np.testing.assert_allclose(info.global_path[0, :2], [0.4, 0.5])
    assert info.target is not None and info.extra["global"]["replanned"] == "new map"
    assert "path" in info.costs and "cost_to_go" in info.costs
    # no replan while on the path; a replan when set_map is called or the robot strays
    assert tracker.plan(state, vp.Goal(2.5, 0.5)).info.extra["global"]["replanned"] is None
    far = vp.State.at_rest(np.array([2.0, 1.8, 0.11, 0.0, 0.0, 0.0]))
    assert "cross-track" in tracker.plan(far, vp.Goal(2.5, 0.5)).info.extra["global"]["replanned"]
    tracker.set_map(m)
    assert tracker.plan(state, vp.Goal(2.5, 0.5)).info.extra["global"]["replanned"] == "new map"


def test_nmpc_respects_action_bounds():
    m = _map(False)
    nmpc = NMPCTracker(m, seed=0, throttle_bounds=(0.0, 0.4), steering_bounds=(-0.5, 0.5))
    # facing away from the path: the unconstrained answer would be full throttle and full lock
    state = vp.State.at_rest(np.array([0.5, 1.0, 0.11, 0.0, 0.0, math.pi / 2]))
    for _ in range(3):
        plan = nmpc.plan(state, vp.Goal(2.5, 1.0))
        a = plan.actions
        assert a.shape == (20, 2)
        assert (a[:, 0] >= 0.0).all() and (a[:, 0] <= 0.4).all()
        assert (np.abs(a[:, 1]) <= 0.5).all()
    assert np.isclose(np.abs(a[:, 1]).max(), 0.5, atol=1e-3)  # the steering bound is active
    assert not plan.info.infeasible
    with pytest.raises(ValueError, match="throttle_bounds"):
        NMPCTracker(m, throttle_bounds=(0.5, 1.5))


def test_a_moving_mppi_tracker_is_not_called_stalled():
    # the carrot stays ~lookahead ahead of a robot that drives along the path: the stall monitor must
    # watch the path still to go, not the carrot's distance (which never shrinks)
    m = _map(False)
    tracker = _tracker("mppi", m)
    goal = vp.Goal(2.8, 1.0)
    searches = []
    for k in range(40):  # 4 s at 0.5 m/s along the path
        st = vp.State.at_rest(np.array([0.4 + 0.05 * k, 1.0, 0.11, 0.0, 0.0, 0.0]))
        st.time = k * vp.DT
        searches.append(tracker.plan(st, goal).info.search)
    assert searches[-1] == "normal" and "widened" not in searches
    # held in place, it is stalled after 2 s and widens its search
    for k in range(40, 70):
        st = vp.State.at_rest(np.array([2.35, 1.0, 0.11, 0.0, 0.0, 0.0]))
        st.time = k * vp.DT
        searches.append(tracker.plan(st, goal).info.search)
    assert searches[-1] == "widened"
    with pytest.raises(ValueError, match="to_go"):
        tracker.local.plan(st, goal, to_go=float("nan"))
