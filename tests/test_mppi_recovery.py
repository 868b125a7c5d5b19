"""A planner recovers after a bad solve (issue 13): settings are validated in float32 (the solve's
dtype), a non-finite nominal plan is never kept, and the next solve after a refused one plans."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import vertiplan as vp

pytestmark = pytest.mark.usefixtures("one_thread")
STATE = vp.State.at_rest([0.3, 0.65, 0.1, 0.0, 0.0, 0.0])
GOAL = vp.Goal(2.8, 0.65)


@pytest.fixture(scope="module")
def rocks():
    return vp.terrain.generate("rock_testbed", seed=3)


@pytest.mark.parametrize(
    "setting, message",
    [
        (dict(sigma=(1e-20, 1e-20)), "sigma .* outside float32's usable range"),
        (dict(sigma=(1e30, 0.5)), "sigma .* outside float32's usable range"),
        (dict(temperature=1e-50), r"temperature \(lambda\) 1e-50 is 0 or infinite in float32"),
        (dict(temperature=1e300), "is 0 or infinite in float32"),
    ],
)
def test_settings_that_break_in_float32_are_refused_at_build(rocks, setting, message):
    with pytest.raises(ValueError, match=message):
        vp.planners.make_planner("kinematic-mppi", map=rocks, K=16, **setting)


@pytest.mark.parametrize("attr, bad", [("sigma", (1e-20, 1e-20)), ("temperature", 1e-50)])
def test_run_time_change_that_breaks_in_float32_is_refused_and_planning_goes_on(rocks, attr, bad):
    planner = vp.planners.make_planner("kinematic-mppi", map=rocks, K=32, H=10, seed=0)
    first = planner.plan(STATE, GOAL)
    good = getattr(planner.mppi, attr)
    with pytest.raises(ValueError, match="float32"):
        setattr(planner.mppi, attr, bad)
    assert getattr(planner.mppi, attr) == good
    again = planner.plan(STATE, GOAL)  # no reset() needed
    assert np.isfinite(again.actions).all() and not again.info.infeasible
    assert again.actions[:, 0].max() > 0.05 and first.actions[:, 0].max() > 0.05


def test_non_finite_nominal_plan_is_not_kept(rocks):
    planner = vp.planners.make_planner("kinematic-mppi", map=rocks, K=32, H=10, seed=0)
    planner.plan(STATE, GOAL)
    planner.optimizer.U = torch.full_like(
        planner.optimizer.U, float("nan")
    )  # e.g. set by hand, or a bad update
    plan = planner.plan(STATE, GOAL)
    assert np.isfinite(plan.actions).all() and not plan.info.infeasible
    assert bool(torch.isfinite(planner.optimizer.U).all())


def test_update_that_would_be_non_finite_is_rejected(rocks):
    class InfControl(vp.costs.ControlCost):
        """A broken cost term: its total overflows float32 for every sample."""

        def __call__(self, poses, actions, ctx):
            return torch.full((poses.shape[0],), float("inf")) * torch.linspace(-1, 1, poses.shape[0])

    costs = [*vp.costs.default_costs()[:-1], InfControl()]
    planner = vp.planners.make_planner("kinematic-mppi", map=rocks, K=32, H=10, seed=0, costs=costs)
    plan = planner.plan(STATE, GOAL)
    assert np.isfinite(plan.actions).all()
    assert bool(torch.isfinite(planner.optimizer.U).all())


def test_readme_run_time_changes_on_a_live_planner(rocks):
    """The issue's two run-time changes: ``sigma = [.3, .3]`` applies, ``K = 32.7`` is refused clearly."""
    planner = vp.planners.make_planner("kinematic-mppi", map=rocks, K=32, H=10, seed=0)
    planner.mppi.sigma = [0.3, 0.3]
    with pytest.raises(ValueError, match="K"):
        planner.mppi.K = 32.7
    assert planner.mppi.K == 32 and planner.mppi.sigma == (0.3, 0.3)
    plan = planner.plan(STATE, GOAL)
    assert np.isfinite(plan.actions).all() and plan.info.settings.sigma == (0.3, 0.3)
