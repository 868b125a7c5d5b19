"""run_episode(latency="real"): the simulator keeps executing the previous plan while the planner thinks."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

import vertiplan as vp
from vertiplan.sim import Simulator, run_episode


class SlowPlanner:
    """Sleeps ``think`` s per call; plan k's action j is (0.3, 0.05 * k + 0.001 * j) (readable back)."""

    name = "slow"

    def __init__(self, think: float, horizon: int = 12) -> None:
        self.think, self.horizon, self.calls = think, horizon, 0

    def reset(self, seed: int | None = None) -> None:
        self.calls = 0

    def set_map(self, m: vp.ElevationMap) -> None:  # the Planner protocol; the map is not used
        pass

    def plan(self, state: vp.State, goal: vp.Goal) -> vp.Plan:
        time.sleep(self.think)
        k = self.calls
        self.calls += 1
        steer = np.clip(0.05 * k + 0.001 * np.arange(self.horizon), -1, 1)
        acts = np.stack([np.full(self.horizon, 0.3), steer], -1)
        return vp.Plan(actions=acts, poses=np.zeros((self.horizon, 6)), cost=0.0)


@pytest.fixture(scope="module")
def sim() -> Simulator:
    return Simulator(vp.ElevationMap(np.zeros((200, 150)), 0.02))


def expected_actions(steps_per_plan: np.ndarray, horizon: int, n_exec: int) -> np.ndarray:
    """The schedule the contract implies: brake until plan 0 arrives, then plan k from its action n_k."""
    out, current, idx = [], None, 0
    for k, n in enumerate(steps_per_plan):
        for _ in range(n):
            if current is not None and idx < horizon:
                out.append((0.3, min(1.0, 0.05 * current + 0.001 * idx)))
            else:
                out.append((0.0, out[-1][1] if out else 0.0))
            idx += 1
        current, idx = k, n
    return np.asarray(out[:n_exec])


def test_real_latency_executes_the_previous_plan_while_thinking(sim):
    # 25 ms of thinking on a machine emulated 10x slower = 0.25 s = 3 control steps per plan
    planner = SlowPlanner(think=0.021)
    res = run_episode(
        sim, planner, vp.Goal(3.5, 1.5), max_time=3.0, start=(0.5, 1.5, 0.0), latency="real", speedup=0.1
    )
    n = res.info["steps_per_plan"]
    assert res.info["latency"] == "real" and res.info["speedup"] == 0.1
    assert len(n) == len(res.plan_seconds) == planner.calls
    assert n.min() >= 3  # ceil(>= 0.21 s / 0.1 s)
    np.testing.assert_array_equal(n, np.ceil(res.plan_seconds / 0.1 / 0.1 - 1e-9).astype(int))
    assert n.sum() >= len(res.actions) > n[:-1].sum()  # the last plan's wait was cut by the timeout
    np.testing.assert_allclose(res.actions, expected_actions(n, planner.horizon, len(res.actions)))
    # the robot stood still while the first plan was computed
    assert not res.actions[: n[0]].any()
    assert res.reason == "timeout" and math.isclose(res.time, 3.0)


def test_slow_thinking_costs_progress_only_in_real_mode(sim):
    kw = dict(max_time=2.0, start=(0.5, 1.5, 0.0))
    lock = run_episode(sim, SlowPlanner(think=0.0), vp.Goal(3.5, 1.5), **kw)
    real = run_episode(sim, SlowPlanner(think=0.006), vp.Goal(3.5, 1.5), latency="real", speedup=0.05, **kw)
    assert lock.info["latency"] == "lockstep" and "steps_per_plan" not in lock.info
    # lockstep: one plan per step, each plan's first action
    np.testing.assert_allclose(lock.actions[:, 1], np.minimum(1.0, 0.05 * np.arange(len(lock.actions))))
    # real mode: 6 ms on a machine emulated 20x slower = 0.12 s > one step per plan: fewer plans than steps
    assert len(real.plan_seconds) < len(real.actions) == len(lock.actions)


def test_bad_latency_arguments(sim):
    sim.reset((0.5, 1.5, 0.0))
    with pytest.raises(ValueError, match="latency"):
        run_episode(sim, SlowPlanner(0.0), vp.Goal(3.5, 1.5), latency="fast")
    with pytest.raises(ValueError, match="speedup"):
        run_episode(sim, SlowPlanner(0.0), vp.Goal(3.5, 1.5), latency="real", speedup=0.0)
