"""Closed-loop episodes in the real simulator with the pure-pursuit baseline."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

import vertiplan as vp
from vertiplan.planners.pure_pursuit import PurePursuit, arc_poses
from vertiplan.sim import EpisodeResult, Simulator, run_episode

RES = 0.02


@pytest.fixture(scope="module")
def flat() -> vp.ElevationMap:
    return vp.ElevationMap(np.zeros((200, 150)), RES)  # 4 m x 3 m


class Recorder:
    def __init__(self) -> None:
        self.steps: list[tuple[float, np.ndarray]] = []
        self.result: EpisodeResult | None = None

    def log_step(self, sim, state, plan, goal) -> None:
        assert sim.state is state  # called before the action is applied
        self.steps.append((state.time, plan.actions[0].copy()))

    def log_result(self, result) -> None:
        self.result = result


def test_pure_pursuit_reaches_goal_on_flat_ground(flat):
    sim = Simulator(flat)
    goal = vp.Goal(3.4, 2.5)
    rec = Recorder()
    res = run_episode(sim, PurePursuit(speed=0.5), goal, max_time=20.0, logger=rec, start=(0.5, 0.5, 1.5))
    assert res.success and res.reason == "goal"
    T = len(res.actions)
    assert res.poses.shape == (T + 1, 6) and res.actions.shape == (T, 2)
    assert res.time == pytest.approx(T * vp.DT) and res.plan_seconds.shape == (T,)
    assert np.hypot(*(res.poses[-1, :2] - goal.xy)) <= goal.tolerance
    assert np.hypot(*(res.poses[-2, :2] - goal.xy)) > goal.tolerance  # stopped at the first arrival
    # ~3.6 m at 0.5 m/s along a curve: between the straight-line time and 1.5x it.
    straight = np.hypot(3.4 - 0.5, 2.5 - 0.5) - goal.tolerance
    assert straight / 0.5 <= res.time <= 1.5 * straight / 0.5
    assert res.mean_abs_roll < math.radians(1) and res.mean_abs_pitch < math.radians(1)
    assert len(rec.steps) == T and rec.result is res
    np.testing.assert_array_equal(np.array([a for _, a in rec.steps]), res.actions)
    assert "goal" in res.summary()


def test_goal_behind_the_robot_is_reached_by_turning(flat):
    sim = Simulator(flat)
    res = run_episode(sim, PurePursuit(), vp.Goal(0.6, 0.6), max_time=20.0, start=(3.0, 2.4, 0.0))
    assert res.success
    assert res.actions[0, 1] == 1.0 or res.actions[0, 1] == -1.0  # full lock first


def test_terrain_blind_pursuit_gets_stuck_on_a_tall_rock():
    x = (np.arange(150) + 0.5) * RES
    y = (np.arange(60) + 0.5) * RES
    X, Y = np.meshgrid(x, y, indexing="ij")
    d = np.hypot((X - 1.5) / 0.2, (Y - 0.6) / 0.5)
    rock = vp.ElevationMap(0.30 * np.sqrt(np.clip(1 - d**2, 0, 1)), RES)
    sim = Simulator(rock)
    res = run_episode(sim, PurePursuit(speed=1.0), vp.Goal(2.6, 0.6), max_time=20.0, start=(0.6, 0.6, 0))
    assert not res.success and res.reason == "stuck"
    assert res.poses[:, 0].max() < 1.35
    assert 3.0 <= res.time < 8.0


def test_goal_past_the_map_edge_ends_off_map_and_timeout(flat):
    sim = Simulator(flat)
    res = run_episode(sim, PurePursuit(speed=0.8), vp.Goal(5.0, 1.5), max_time=20.0, start=(2.0, 1.5, 0))
    assert res.reason == "off_map" and not res.success
    assert res.poses[-1, 0] + 0.5 * sim.robot.wheelbase > flat.bounds[1]  # front wheels left the map
    res = run_episode(sim, PurePursuit(speed=0.3), vp.Goal(3.5, 1.5), max_time=1.0, start=(0.5, 1.5, 0))
    assert res.reason == "timeout" and len(res.actions) == 10 and res.time == pytest.approx(1.0)


class Slow:
    """Wraps a planner and sleeps: lock-step means only the wall time changes."""

    name = "slow"

    def __init__(self, inner, delay: float) -> None:
        self.inner, self.delay = inner, delay

    def set_map(self, m) -> None:
        self.inner.set_map(m)

    def reset(self, seed=None) -> None:
        self.inner.reset(seed)

    def plan(self, state, goal):
        time.sleep(self.delay)
        return self.inner.plan(state, goal)


def test_lock_step_slow_planner_same_outcome(flat):
    goal = vp.Goal(2.0, 2.0)
    fast = run_episode(Simulator(flat), PurePursuit(), goal, max_time=2.0, start=(0.5, 0.5, 0.3))
    slow = run_episode(Simulator(flat), Slow(PurePursuit(), 0.05), goal, max_time=2.0, start=(0.5, 0.5, 0.3))
    np.testing.assert_array_equal(fast.poses, slow.poses)
    # medians: a loaded machine can stall any single call
    assert slow.plan_seconds.min() >= 0.05 > np.median(fast.plan_seconds)


class Bad(Slow):
    def __init__(self) -> None:
        super().__init__(PurePursuit(), 0.0)

    def plan(self, state, goal):
        return vp.Plan(actions=np.array([[1.5, 0.0]]), poses=np.zeros((1, 6)), cost=0.0)


def test_bad_inputs_raise_value_error(flat):
    sim = Simulator(flat)
    with pytest.raises(ValueError, match="reset"):
        run_episode(sim, PurePursuit(), vp.Goal(1, 1))
    sim.reset((1.0, 1.0, 0.0))
    with pytest.raises(ValueError, match="invalid action"):
        run_episode(sim, Bad(), vp.Goal(3, 1))
    with pytest.raises(ValueError, match="max_time"):
        run_episode(sim, PurePursuit(), vp.Goal(3, 1), max_time=0.0)
    with pytest.raises(ValueError, match="Goal"):
        run_episode(sim, PurePursuit(), (3, 1))
    with pytest.raises(ValueError, match="lookahead"):
        PurePursuit(lookahead=0.0)
    with pytest.raises(ValueError, match="speed"):
        PurePursuit(speed=2.0)


def test_pure_pursuit_plan_shape_sign_and_prediction():
    r = vp.RobotSpec.v4w()
    pp = PurePursuit(robot=r, lookahead=0.5, speed=0.5, H=15)
    st = vp.State.at_rest(np.array([0.0, 0.0, 0.11, 0.0, 0.0, 0.0]))
    left = pp.plan(st, vp.Goal(2.0, 1.0))
    assert left.actions.shape == (15, 2) and left.poses.shape == (15, 6)
    assert left.actions[0, 0] == pytest.approx(0.5) and left.actions[0, 1] > 0  # goal left: steer left
    assert (left.actions == left.actions[0]).all()
    pp.reset()
    right = pp.plan(st, vp.Goal(2.0, -1.0))
    assert right.actions[0, 1] == pytest.approx(-left.actions[0, 1])
    # kinematic prediction = constant-curvature arc: radius L / tan(delta)
    delta = left.actions[0, 1] * r.max_steer
    R = r.wheelbase / math.tan(delta)
    arc = arc_poses(st.pose, left.actions, r)
    np.testing.assert_allclose(np.hypot(arc[:, 0], arc[:, 1] - R), R, rtol=1e-9)
    assert arc[-1, 5] == pytest.approx(0.5 * 1.5 / R)
    np.testing.assert_allclose(left.poses, arc)
    # a waypoint path is followed through its corner
    pp.set_path(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]))
    assert pp.plan(st, vp.Goal(1.0, 1.0)).actions[0, 1] == pytest.approx(0.0, abs=1e-9)


def test_make_planner_builds_pure_pursuit(flat):
    from vertiplan.planners import make_planner

    planner = make_planner("pure-pursuit", map=flat, seed=0, speed=0.4)
    assert isinstance(planner, PurePursuit) and planner.speed == 0.4
    res = run_episode(Simulator(flat), planner, vp.Goal(2.0, 0.5), max_time=10.0, start=(0.5, 0.5, 0))
    assert res.success
