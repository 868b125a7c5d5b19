"""The planner interfaces: MPPISettings checked on assignment, PlanInfo, the Planner protocol."""

from __future__ import annotations

import numpy as np
import pytest

import vertiplan as vp
from vertiplan.planners import MPPIPlanner, PurePursuit, make_planner
from vertiplan.terrain.generators import flat


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("K", 32.7, "K"),
        ("K", 1, "K"),
        ("K", True, "K"),
        ("H", "5", "H"),
        ("sigma", [0.3], "sigma"),
        ("sigma", "ab", "sigma"),
        ("temperature", float("nan"), "temperature"),
        ("noise", "pink", "noise"),
        ("smoothing", 1.0, "smoothing"),
        ("time_budget", 0.0, "time_budget"),
        ("include_nominal", 1, "include_nominal"),
        ("n_rollouts", 0, "n_rollouts"),
        ("lamda", 0.1, "unknown MPPI setting.*'lamda'"),
    ],
)
def test_settings_are_checked_on_assignment(field, value, match):
    s = vp.MPPISettings()
    before = s.to_dict()
    with pytest.raises(ValueError, match=match):
        setattr(s, field, value)
    assert s.to_dict() == before  # a refused value leaves the settings as they were
    with pytest.raises(ValueError, match=match):
        vp.MPPISettings.from_dict({field: value})


def test_settings_coerce_what_is_unambiguous():
    s = vp.MPPISettings(K=64.0, sigma=[0.3, 0.2], time_budget=1)
    assert s.K == 64 and isinstance(s.K, int) and s.sigma == (0.3, 0.2) and s.time_budget == 1.0
    assert s.replace(H=5) == vp.MPPISettings(K=64, H=5, sigma=(0.3, 0.2), time_budget=1.0)
    with pytest.raises(ValueError, match=r"unknown MPPI setting\(s\) \['k'\]"):
        s.replace(k=3)


def test_planner_settings_are_live_and_own():
    m = flat(3.0, 2.0, 0.05)
    a = make_planner("kinematic-mppi", map=m, K=32, H=6)
    b = make_planner("kinematic-mppi", map=m, settings=a.mppi, H=4)
    assert a.mppi.H == 6 and b.mppi.H == 4 and b.mppi.K == 32  # copies, not shared
    a.mppi.K = 16
    with pytest.raises(ValueError, match="sigma"):
        a.mppi.sigma = [0.3]
    plan = a.plan(vp.State.at_rest([0.5, 1.0, 0.11, 0, 0, 0]), vp.Goal(2.5, 1.0))
    assert plan.info.settings.K == 16 and plan.info.planner == "kinematic-mppi"


def test_every_planner_is_a_planner_and_plan_info_is_typed():
    m = flat(3.0, 2.0, 0.05)
    for pl in (make_planner("kinematic-mppi", map=m), make_planner("pure-pursuit", map=m), PurePursuit()):
        assert isinstance(pl, vp.Planner)
    assert isinstance(make_planner("kinematic-mppi", map=m), MPPIPlanner)
    plan = PurePursuit().plan(vp.State.at_rest([0.5, 1.0, 0.11, 0, 0, 0]), vp.Goal(2.5, 1.0))
    assert plan.info.target.shape == (2,) and plan.info.seconds.total > 0 and plan.info.ess is None
    with pytest.raises(ValueError, match="Plan.info must be a vertiplan.PlanInfo"):
        vp.Plan(actions=np.zeros((2, 2)), poses=np.zeros((2, 6)), cost=0.0, info={"ess": 1.0})
    with pytest.raises(ValueError, match="global_path"):
        vp.PlanInfo(global_path=np.zeros((4, 2)))
    with pytest.raises(KeyError, match="no 'nope'"):
        vp.PlanInfo()["nope"]
