"""Plans do not depend on where the map sits (issue 13): planners work in the map's local frame,
offsets taken in float64 before anything becomes float32 (vertiplan.frames)."""

from __future__ import annotations

import numpy as np
import pytest

import vertiplan as vp
from vertiplan.frames import LocalFrame, world_map

pytestmark = pytest.mark.usefixtures("one_thread")
SHIFT = np.array([5e5, 4e6])


@pytest.fixture(scope="module")
def rocks():
    return vp.terrain.generate("rock_testbed", seed=3)


def _plan(name, m, shift, **kw):
    planner = vp.planners.make_planner(name, map=m, seed=0, K=48, H=12, return_rollouts=True, **kw)
    state = vp.State.at_rest([0.3 + shift[0], 0.65 + shift[1], 0.1, 0.0, 0.0, 0.1])
    goal = vp.Goal(2.8 + shift[0], 0.65 + shift[1])
    return [planner.plan(state, goal) for _ in range(2)]  # the second one warm-started


# verticoder-mppi is left out for time (loading it costs ~40 s on the shared CPU); the frame is model-agnostic
@pytest.mark.parametrize("name", ["kinematic-mppi", "tal-mppi", "wmvct-mppi", "e2e-mppi"])
def test_same_plan_wherever_the_map_sits(rocks, name):
    at_zero = _plan(name, rocks, (0.0, 0.0))
    far = _plan(name, rocks.replace(origin=tuple(SHIFT)), SHIFT)
    off = np.array([*SHIFT, 0, 0, 0, 0])
    for k, (a, b) in enumerate(zip(at_zero, far)):
        # the local frames differ by 32 m (offsets are multiples of 64 m): float32 rounding only
        # (poses 4 um apart at 32 m; the route-progress term, ~3 s per m at temperature 0.1, turns
        # that into up to ~2e-4 of an action; without the frame the error would be ~0.1-1)
        tol = roll_tol = 5e-4
        if k == 1 and name == "tal-mppi":
            # TAL crops its patches on a 0.32 m world grid, a step in its input: the warm start
            # carries the first plan's 2e-5 of rounding, and a sample whose path ends that close to a
            # cell edge gets the neighbouring patch (one rollout 7 cm apart, the plan 0.015, with the
            # round-2 weights). The model's discontinuity, not the frame's.
            tol, roll_tol = 0.03, 0.1
        np.testing.assert_allclose(b.actions, a.actions, atol=tol)
        np.testing.assert_allclose(b.poses - off, a.poses, atol=tol)
        np.testing.assert_allclose(b.info.rollouts - off, a.info.rollouts, atol=roll_tol)
        assert b.info.costs == pytest.approx(a.info.costs, abs=1e-4 if tol < 1e-3 else 0.05)
        # the plan moves smoothly, not in float32's 0.25 m steps at y = 4e6
        dy = np.diff(b.poses[:, 1])
        assert np.abs(dy).max() < 0.2 and len(np.unique(np.round(b.poses[:, 1], 6))) > 3


def test_oracle_plans_in_the_local_frame_too():
    m = vp.ElevationMap(np.zeros((150, 80)), 0.02, origin=(1000.0, -2000.0))
    sim = vp.sim.Simulator(m, seed=0)
    state = sim.reset((1001.0, -1999.2, 0.0))
    planner = vp.planners.make_planner("oracle-mppi", sim=sim, seed=0, K=8, H=5)
    plan = planner.plan(state, vp.Goal(1002.5, -1999.2))
    assert plan.info.dynamics == "oracle" and not plan.info.infeasible
    # its predicted poses are world poses beside the robot
    assert np.hypot(*(plan.poses[0, :2] - state.pose[:2])) < 0.2


def test_local_frame_round_trip():
    m = vp.ElevationMap(np.zeros((4, 4)), 0.5, origin=tuple(SHIFT))
    f = LocalFrame.of_map(m)
    local = f.map(m)
    assert f.offset == (499968.0, 4000000.0)  # multiples of 64 m
    assert local.origin == (32.0, 0.0) and f.map(m) is local and world_map(local) is m
    s = vp.State.at_rest([SHIFT[0] + 0.25, SHIFT[1] + 1.5, 0.1, 0.0, 0.0, 0.2])
    ls = f.state(s)
    np.testing.assert_allclose(ls.pose, [32.25, 1.5, 0.1, 0.0, 0.0, 0.2], atol=1e-9)
    np.testing.assert_allclose(f.poses_to_world(ls.poses), s.poses, atol=1e-9)
    g = f.goal(vp.Goal(SHIFT[0] + 1, SHIFT[1] + 2, tolerance=0.3))
    assert (g.x, g.y, g.tolerance) == (33.0, 2.0, 0.3)
    ident = LocalFrame.of_map(vp.ElevationMap(np.zeros((4, 4)), 0.5))
    assert ident.is_identity and ident.state(s) is s


def test_dropped_far_maps_are_freed():
    """A planner replacing maps far from 0 keeps no old map (or its local copy) alive."""
    import gc
    import weakref

    planner = vp.planners.make_planner("kinematic-mppi", K=8, H=4)
    refs = []
    for i in range(3):
        m = vp.ElevationMap(np.zeros((20, 20)), 0.1, origin=(5e5 + i, 4e6))
        planner.set_map(m)
        refs.append((weakref.ref(m), weakref.ref(planner._local_map)))
        planner.plan(
            vp.State.at_rest([5e5 + i + 1.0, 4e6 + 1.0, 0.1, 0, 0, 0]), vp.Goal(5e5 + i + 1.5, 4e6 + 1.0)
        )
        del m
    gc.collect()
    assert all(w() is None and loc() is None for w, loc in refs[:-1])
    assert refs[-1][0]() is planner.map and world_map(planner._local_map) is planner.map
