"""One safety rule for every pipeline (issue 13): a state the planner cannot act on (off the map,
rolled over, beyond float32) gets the safe stop with the reason in plan.info."""

from __future__ import annotations

import math

import numpy as np
import pytest

import vertiplan as vp
from vertiplan.safety import unactionable

pytestmark = pytest.mark.usefixtures("one_thread")
# verticoder-mppi is left out for time (loading it costs ~40 s on the shared CPU); the rule runs before
# any dynamics, in the same line of MPPIPlanner.plan for every model
PIPELINES = [
    "kinematic-mppi",
    "tal-mppi",
    "wmvct-mppi",
    "e2e-mppi",
    "pure-pursuit",
    "ompl-kinematic-mppi",
    "ompl-ikd",
    "verticoder-bc",
    "e2e-bc",
]
BAD = {
    "off_map": [1000.3, 0.65, 0.1, 0.0, 0.0, 0.0],  # 1 km off the map
    "rolled_over": [0.3, 0.65, 0.1, math.pi, 0.0, 0.0],  # upside down
    "rolled_over_wall": [0.3, 0.65, 0.1, 0.0, -1.45, 0.0],  # standing on a wall
    "non_finite": [1e39, 0.65, 0.1, 0.0, 0.0, 0.0],  # above float32's 3.4e38
}


@pytest.fixture(scope="module")
def rocks():
    return vp.terrain.generate("rock_testbed", seed=3)


@pytest.mark.parametrize("name", PIPELINES)
def test_every_pipeline_stops_safely_on_a_state_it_cannot_act_on(rocks, name):
    kw = dict(K=16, H=8) if name.endswith("mppi") else {}
    planner = vp.planners.make_planner(name, map=rocks, seed=0, **kw)
    goal = vp.Goal(2.8, 0.65)
    for case, pose in BAD.items():
        state = vp.State.at_rest(pose)
        plan = planner.plan(state, goal)
        rule = case.removesuffix("_wall")
        assert plan.info.infeasible is True and plan.info.safety == rule, (case, plan.info)
        assert plan.info["safety"] == rule and "safe action (stop)" in plan.info.reason
        assert not plan.actions.any()
        np.testing.assert_array_equal(plan.poses, np.repeat(state.pose[None], len(plan.actions), 0))
    # and the next good state is planned normally (no state is kept from the safe stop)
    plan = planner.plan(vp.State.at_rest([0.3, 0.65, 0.1, 0.0, 0.0, 0.0]), goal)
    assert not plan.info.infeasible and plan.info.safety is None
    assert plan.actions[:, 0].max() > 0.05


def test_unactionable_rule():
    m = vp.ElevationMap(np.zeros((10, 10)), 0.1)
    ok = vp.State.at_rest([0.5, 0.5, 0.0, 0.2, -0.3, 3.0])
    assert unactionable(ok, m) is None
    assert unactionable(vp.State.at_rest([1.01, 0.5, 0, 0, 0, 0]), m)[0] == "off_map"
    assert unactionable(vp.State.at_rest([1.01, 0.5, 0, 0, 0, 0]), None) is None  # no map, no map rule
    assert unactionable(vp.State.at_rest([0.5, 0.5, 0, math.radians(61), 0, 0]), m)[0] == "rolled_over"
    # a history value beyond float32 is caught too
    s = vp.State.at_rest([0.5, 0.5, 0, 0, 0, 0])
    s.poses[0, 2] = -1e39
    assert unactionable(s, m)[0] == "non_finite"
