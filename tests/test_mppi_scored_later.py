"""The chosen plan's cost terms are scored when first read (MPPIPlanner.plan decides feasibility with
the terms that can reject a plan, CostFunction.feasibility): the values a user reads are the ones the
planner used to compute at once, bit for bit, whatever happens between the plan and the read."""

from __future__ import annotations

import copy
import dataclasses
import pickle

import numpy as np
import pytest
import torch
from reference import golden
from test_costs_reference import _context, _random_batch, _random_map, _state

import vertiplan as vp
from vertiplan import costs
from vertiplan.models.kinematic import KinematicDynamics
from vertiplan.planners.mppi import MPPIPlanner

pytestmark = pytest.mark.usefixtures("one_thread")


G = golden("costs_v0")  # the outputs of the code before the deferred scoring (tests/reference/)


def test_plan_cost_and_terms_read_later_equal_the_reference_exactly():
    m = _random_map(41, (0.37, -0.11))
    x0, x1, y0, y1 = m.bounds
    goal = vp.Goal(x1 - 0.2, 0.5 * (y0 + y1))
    v1 = costs.CostFunction(costs.default_costs("v1"))  # the set the golden outputs were scored with
    new = MPPIPlanner(KinematicDynamics(), v1, map=m, K=64, H=15, seed=3)
    state = vp.State.at_rest(np.array([x0 + 0.3, 0.5 * (y0 + y1), 0.11, 0.0, 0.0, 0.0]))
    plans = []
    for _ in range(5):
        a = new.plan(state, goal)
        plans.append(a)
        p = a.poses[0]
        state = vp.State.at_rest(np.array([p[0], p[1], 0.11, 0.0, 0.0, p[5]]))
    # read only now, after later solves reused the planner's buffers
    assert any(type(a).__name__ == "_ScoredPlan" for a in plans)  # the deferred path ran
    for i, a in enumerate(plans):
        case = f"scored_later/plan{i}"
        assert np.array_equal(a.actions, G.expect(f"{case}/actions", a.actions))
        assert np.array_equal(a.poses, G.expect(f"{case}/poses", a.poses))
        assert a.cost == float(G.expect(f"{case}/cost", np.float64(a.cost)))
        by_name = a.info["costs"]  # the same values by name: {"plan": costs, "mean": mean_costs}
        assert by_name == {"plan": a.info.costs, "mean": a.info.mean_costs}
        for what, d in (("costs", a.info.costs), ("mean_costs", a.info.mean_costs)):
            names = G.expect(f"{case}/{what}_names", np.array(list(d), dtype=str)).tolist()
            assert list(d) == names, what
            for k, v in d.items():  # exact: bit for bit what the planner computed at once before
                assert v == float(G.expect(f"{case}/{what}/{k}", np.float64(v))), (what, k)
        flags = [str(a.info.infeasible), str(a.info.fallback), str(a.info.reason)]
        assert flags == G.expect(f"{case}/flags", np.array(flags, dtype=str)).tolist()


def test_terms_changed_after_the_plan_do_not_change_its_cost():
    """A global pipeline sets a new path on its PathCost before the next solve: the previous plan's
    cost, read afterwards, is still the one scored against the path it was planned with."""
    m = _random_map(42)
    x0, x1, y0, y1 = m.bounds
    goal = vp.Goal(x1 - 0.2, 0.5 * (y0 + y1))
    state = vp.State.at_rest(np.array([x0 + 0.3, 0.5 * (y0 + y1), 0.11, 0.0, 0.0, 0.0]))
    path = np.stack([np.linspace(x0, x1, 50), np.full(50, 0.5 * (y0 + y1))], 1)

    def planner():
        pc = costs.PathCost(weight=2.0)
        pc.set_path(path)
        terms = [*costs.default_costs("v1"), pc]
        return MPPIPlanner(KinematicDynamics(), terms, map=m, K=64, H=15, seed=1), pc

    (early, _), (late, pc_late) = planner(), planner()
    a = early.plan(state, goal)
    want = (a.cost, dict(a.info.costs))  # read at once
    b = late.plan(state, goal)
    pc_late.set_path(path + np.array([0.0, 0.3]))  # moved before anyone read b's cost
    assert want[1]["path"] > 0
    assert (b.cost, b.info.costs) == want


def test_copies_pickles_and_replace_give_plain_plans_with_the_values():
    m = _random_map(43)
    x0, x1, y0, y1 = m.bounds
    goal = vp.Goal(x1 - 0.2, 0.5 * (y0 + y1))
    state = vp.State.at_rest(np.array([x0 + 0.3, 0.5 * (y0 + y1), 0.11, 0.0, 0.0, 0.0]))
    pl = MPPIPlanner(KinematicDynamics(), map=m, K=32, H=10, seed=0)
    want = pl.plan(state, goal)
    want_cost, want_costs, want_mean = want.cost, dict(want.info.costs), dict(want.info.mean_costs)
    for make in (copy.deepcopy, copy.copy, lambda p: pickle.loads(pickle.dumps(p))):
        pl.reset()
        got = make(pl.plan(state, goal))  # copied before its cost was read
        assert type(got) is vp.Plan and type(got.info) is vp.PlanInfo
        assert got.cost == want_cost and got.info.costs == want_costs and got.info.mean_costs == want_mean
        np.testing.assert_array_equal(got.actions, want.actions)
    pl.reset()
    r = dataclasses.replace(pl.plan(state, goal), cost=1.5)
    assert r.cost == 1.5 and r.info.costs == want_costs
    pl.reset()
    p = pl.plan(state, goal)
    p.info.costs = {"x": 1.0}  # assigning replaces the deferred value
    p.cost = 2.0
    assert (p.cost, p.info.costs) == (2.0, {"x": 1.0})


@pytest.mark.parametrize("seed", range(3))
def test_feasibility_gives_the_mask_and_reasons_of_the_full_call(seed):
    m = _random_map(50 + seed)
    poses, actions = _random_batch(m, 64, 12, seed)  # roll/pitch past the limit in some samples
    poses[3, 4, 0] = float("nan")  # a broken model's sample
    ctx = _context(m, _state(m, seed), vp.Goal(*m.bounds[1::2]))
    cf = costs.CostFunction(costs.default_costs("v1"))
    full, feas = cf(poses, actions, ctx), cf.feasibility(poses, actions, ctx)
    assert bool(full.infeasible.any()) and not bool(full.infeasible.all())
    assert torch.equal(feas.infeasible, full.infeasible)
    assert feas.reasons.keys() == full.reasons.keys() == {"non_finite", "rollover"}
    for k in full.reasons:
        assert torch.equal(feas.reasons[k], full.reasons[k]), k
    assert set(feas.terms) == {"rollover"} and torch.equal(feas.terms["rollover"], full.terms["rollover"])


def test_only_unmodified_built_in_terms_are_skipped():
    class Wall(costs.MapCost):  # a subclass that rejects: must be scored for feasibility
        def score(self, batch, ctx):
            raw, _ = super().score(batch, ctx)
            return raw, batch.x.amax(-1) > 0.5

    class Mine(costs.CostTerm):
        name = "mine"

        def evaluate(self, poses, actions, ctx):
            return poses[..., 0].mean(-1), None

    skipped = {t.name for t in costs.default_costs("v1") if not costs.may_reject(t)}
    assert skipped == {"goal", "stuck", "high_centre", "steep_face", "map", "control"}
    skipped = {t.name for t in costs.default_costs() if not costs.may_reject(t)}
    assert skipped == {"progress", "stuck", "high_centre", "steep_face", "map", "control"}
    assert not costs.may_reject(costs.PathCost()) and not costs.may_reject(costs.CostToGoCost())
    assert costs.may_reject(costs.RolloverCost()) and costs.may_reject(Wall()) and costs.may_reject(Mine())
    m = _random_map(60)
    poses, actions = _random_batch(m, 32, 8, 0)
    ctx = _context(m, _state(m, 0), vp.Goal(*m.bounds[1::2]))
    cf = costs.CostFunction([costs.GoalCost(), Wall()])
    full, feas = cf(poses, actions, ctx), cf.feasibility(poses, actions, ctx)
    assert bool(full.infeasible.any()) and torch.equal(feas.infeasible, full.infeasible)
    # no term can reject: nothing is scored, only the finite check
    none = costs.CostFunction([costs.GoalCost(), costs.ControlCost()]).feasibility(poses, actions, ctx)
    assert none.terms == {} and not bool(none.infeasible.any())
