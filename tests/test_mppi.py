"""MPPI: convergence on a convex cost, warm start, bounds, stable weights, infeasibility, seeding."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

import vertiplan as vp
from vertiplan.costs import INFEASIBLE_COST, CostTerm, RolloverCost
from vertiplan.planners import MPPI, MPPIPlanner
from vertiplan.planners.mppi import Evaluation
from vertiplan.terrain.generators import flat

pytestmark = pytest.mark.usefixtures("one_thread")


class Integrator:
    """Point mass whose velocity is the action: x_{h+1} = x_h + a_h * dt (a 2D integrator).
    Records every batch of actions it is asked to roll out."""

    name = "integrator"
    device = torch.device("cpu")

    def __init__(self, delay: float = 0.0, roll: float = 0.0, nan: bool = False):
        self.calls: list[torch.Tensor] = []
        self.delay, self.roll, self.nan = delay, roll, nan

    def rollout(self, state, actions, map):
        self.calls.append(actions.clone())
        if self.delay:
            time.sleep(self.delay)
        K, H, _ = actions.shape
        p = torch.zeros(K, H, 6)
        p[..., :2] = torch.as_tensor(state.pose[:2], dtype=torch.float32) + torch.cumsum(actions, 1) * vp.DT
        p[..., 2] = 0.11
        p[..., 3] = self.roll
        if self.nan:
            p[::2] = float("nan")
        return p


class TargetAction(CostTerm):
    """Convex: sum over the horizon of |a_h - target|^2 (minimum at a = target)."""

    name = "target"

    def __init__(self, target, weight=1.0):
        super().__init__(weight)
        self.target = torch.as_tensor(target, dtype=torch.float32)

    def evaluate(self, poses, actions, ctx):
        return ((actions - self.target) ** 2).sum((1, 2)), None


MAP = flat(4.0, 2.0, 0.05)
STATE = vp.State.at_rest(np.array([1.0, 1.0, 0.11, 0.0, 0.0, 0.0]))
GOAL = vp.Goal(3.0, 1.0)


def _planner(dyn=None, costs=None, **kw):
    kw.setdefault("K", 128)
    kw.setdefault("H", 8)
    return MPPIPlanner(dyn or Integrator(), costs or [TargetAction((0.3, -0.5))], map=MAP, **kw)


def test_converges_to_the_minimum_of_a_convex_cost():
    target = np.tile([0.3, -0.5], (8, 1))
    kw = dict(K=1024, iterations=20, temperature=0.3, sigma=(0.3, 0.3), control_cost=0.0)
    start = float(((0 - target) ** 2).sum())  # the cost of the initial plan (U = 0)
    pl = _planner(noise="gaussian", **kw)
    plan = pl.plan(STATE, GOAL)
    np.testing.assert_allclose(plan.actions, target, atol=0.06)
    assert np.abs(plan.actions - target).mean() < 0.03
    assert plan.cost < 0.01 * start and plan.info.iterations == 20
    # cost terms and predicted poses belong to the returned plan
    assert plan.info.costs["target"] == pytest.approx(plan.cost, rel=1e-5)
    np.testing.assert_allclose(plan.poses[:, :2], 1.0 + np.cumsum(plan.actions, 0) * vp.DT, atol=1e-5)
    # smooth noise reaches the same minimum
    smooth = _planner(noise="smooth", smoothing=0.5, **kw).plan(STATE, GOAL)
    np.testing.assert_allclose(smooth.actions, target, atol=0.08)
    assert smooth.cost < 0.02 * start


def test_warm_start_shifts_the_previous_plan_by_one_step():
    dyn = Integrator()
    pl = _planner(dyn, iterations=1, include_nominal=True)
    first = pl.plan(STATE, GOAL)
    prev_U = pl.optimizer.U.clone()
    np.testing.assert_allclose(first.actions, prev_U.numpy(), atol=1e-6)
    dyn.calls.clear()
    pl.plan(STATE, GOAL)
    nominal = dyn.calls[0][0]  # sample 0 of the first iteration is the warm-started nominal
    torch.testing.assert_close(nominal[:-1], prev_U[1:])
    torch.testing.assert_close(nominal[-1], prev_U[-1])
    m = MPPI(K=4, H=5)
    m.U = torch.arange(10.0).reshape(5, 2)
    m.shift()
    assert m.U.tolist() == [[2, 3], [4, 5], [6, 7], [8, 9], [8, 9]]
    pl.reset()
    assert bool((pl.optimizer.U == 0).all())


def test_actions_stay_in_bounds_and_an_out_of_bounds_optimum_saturates():
    dyn = Integrator()
    pl = _planner(dyn, [TargetAction((2.0, -3.0))], iterations=30, sigma=(2.0, 2.0), temperature=0.1)
    plan = pl.plan(STATE, GOAL)
    for batch in dyn.calls:
        assert batch.abs().max() <= 1.0
    assert np.abs(plan.actions).max() <= 1.0
    np.testing.assert_allclose(plan.actions, np.tile([1.0, -1.0], (8, 1)), atol=0.02)


@pytest.mark.parametrize(
    "make_cost",
    [
        lambda K: torch.full((K,), 1e30),  # all huge
        lambda K: torch.full((K,), 3.0),  # all equal
        lambda K: torch.cat([torch.tensor([1e30]), torch.rand(K - 1)]),  # one huge outlier
        lambda K: torch.cat([torch.tensor([float("nan"), float("inf")]), torch.rand(K - 2) * 1e-8]),
        lambda K: torch.linspace(0, 1e9, K),  # huge spread
    ],
)
def test_weights_are_finite_and_normalised_for_extreme_costs(make_cost):
    K = 64
    m = MPPI(K=K, H=6, temperature=1e-3, control_cost=0.0, seed=1)
    res = m.optimize(lambda V: Evaluation(make_cost(K), torch.zeros(K, dtype=torch.bool)))
    assert torch.isfinite(res.weights).all() and torch.isfinite(res.U).all()
    assert res.weights.sum().item() == pytest.approx(1.0, abs=1e-5)
    assert 1.0 - 1e-6 <= res.ess <= K + 1e-3
    if torch.unique(make_cost(K)).numel() == 1:
        assert res.ess == pytest.approx(K, rel=1e-4)  # equal costs: uniform weights


def test_all_infeasible_returns_the_safe_action_with_a_reason():
    dyn = Integrator(roll=1.3)  # every rollout is rolled over (> 60 deg)
    pl = _planner(dyn, [TargetAction((0.5, 0.0)), RolloverCost()], iterations=2)
    plan = pl.plan(STATE, GOAL)
    assert plan.info.infeasible is True
    assert "rollover" in plan.info.reason and "safe action" in plan.info.reason
    np.testing.assert_array_equal(plan.actions, np.zeros((8, 2)))
    assert np.isfinite(plan.poses).all() and np.isfinite(plan.cost)
    assert bool((pl.optimizer.U == 0).all())  # the next solve starts from standing still
    # a feasible world: not infeasible
    ok = _planner(Integrator(), [TargetAction((0.5, 0.0)), RolloverCost()]).plan(STATE, GOAL)
    assert ok.info.infeasible is False and ok.cost < INFEASIBLE_COST


def test_non_finite_dynamics_output_still_gives_a_finite_plan():
    pl = _planner(Integrator(nan=True), [TargetAction((0.5, 0.0))], iterations=3)
    plan = pl.plan(STATE, GOAL)
    assert np.isfinite(plan.actions).all() and np.isfinite(plan.poses).all()
    assert plan.info.n_infeasible == 64  # every other sample returned NaN


def test_same_seed_same_plan_and_different_seed_different_plan():
    a = _planner(seed=3).plan(STATE, GOAL).actions
    b = _planner(seed=3).plan(STATE, GOAL).actions
    c = _planner(seed=4).plan(STATE, GOAL).actions
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    pl = _planner(seed=3)
    pl.plan(STATE, GOAL)
    pl.reset()  # reset re-seeds: an episode replays exactly
    np.testing.assert_array_equal(pl.plan(STATE, GOAL).actions, a)


def test_time_budget_stops_early_with_the_best_plan_so_far():
    dyn = Integrator(delay=0.03)
    pl = _planner(dyn, iterations=200, time_budget=0.2)
    t0 = time.perf_counter()
    plan = pl.plan(STATE, GOAL)
    wall = time.perf_counter() - t0
    assert 1 <= plan.info.iterations < 20
    assert wall < 1.0  # vs ~6 s for all 200 iterations
    assert np.isfinite(plan.actions).all()


def test_rollouts_info_ess_and_timings():
    pl = _planner(return_rollouts=True, n_rollouts=10)
    plan = pl.plan(STATE, GOAL)
    r, c = plan.info.rollouts, plan.info.rollout_costs
    assert r.shape == (10, 8, 6) and c.shape == (10,) and plan.info.rollout_actions.shape == (10, 8, 2)
    assert np.all(np.diff(c) >= 0)  # lowest cost first
    assert 1.0 <= plan.info.ess <= 128
    s = plan.info.seconds
    assert s.total >= s.dynamics > 0 and s.costs > 0
    assert set(plan.info.costs) == set(plan.info.mean_costs) == {"target"}
    # the dictionary view keeps the documented names
    assert plan.info["costs"] == {"plan": plan.info.costs, "mean": plan.info.mean_costs}
    assert (
        plan.info["ess"] == plan.info.ess
        and plan.info["K"] == 128
        and plan.info["seconds"]["total"] == s.total
    )
    everything = _planner(return_rollouts=True, n_rollouts=None).plan(STATE, GOAL)
    assert everything.info.rollouts.shape == (128, 8, 6)


def test_smooth_noise_has_sigma_marginals_and_step_correlation():
    m = MPPI(K=4000, H=12, sigma=(0.2, 0.5), noise="smooth", smoothing=0.7, seed=0)
    eps = m.sample_noise()
    std = eps.std((0, 1))
    torch.testing.assert_close(std, torch.tensor([0.2, 0.5]), rtol=0.03, atol=0.0)
    lag1 = (eps[:, 1:, 1] * eps[:, :-1, 1]).mean() / 0.25
    assert lag1.item() == pytest.approx(0.7, abs=0.03)
    white = MPPI(K=4000, H=12, sigma=(0.2, 0.5), noise="gaussian", seed=0).sample_noise()
    assert abs(((white[:, 1:, 1] * white[:, :-1, 1]).mean() / 0.25).item()) < 0.03


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(K=1), "K"),
        (dict(H=0), "H"),
        (dict(temperature=0.0), "temperature"),
        (dict(sigma=(0.1, -0.1)), "sigma"),
        (dict(sigma=(0.1,)), "sigma"),
        (dict(noise="pink"), "noise"),
        (dict(smoothing=1.0), "smoothing"),
        (dict(iterations=0), "iterations"),
        (dict(time_budget=-1.0), "time_budget"),
    ],
)
def test_bad_settings_raise_value_error(kw, match):
    with pytest.raises(ValueError, match=match):
        MPPI(**kw)


def test_planner_input_errors():
    with pytest.raises(ValueError, match="unknown MPPI setting"):
        _planner(lamda=0.1)
    pl = MPPIPlanner(Integrator(), [TargetAction((0, 0))])
    with pytest.raises(ValueError, match="no map"):
        pl.plan(STATE, GOAL)
    pl.set_map(MAP)
    with pytest.raises(ValueError, match="Goal"):
        pl.plan(STATE, (3.0, 1.0))
    # settings can change at run time
    pl.mppi.H = 5
    assert pl.plan(STATE, GOAL).actions.shape == (5, 2)
