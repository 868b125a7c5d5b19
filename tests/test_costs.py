"""Cost terms on hand-made trajectories: units, monotonicity, feasibility, finiteness."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import vertiplan as vp
from vertiplan.costs import (
    INFEASIBLE_COST,
    ControlCost,
    CostContext,
    CostFunction,
    GoalCost,
    HighCentreCost,
    MapCost,
    RolloverCost,
    SteepFaceCost,
    StuckCost,
    default_costs,
)
from vertiplan.terrain.generators import flat

pytestmark = pytest.mark.usefixtures("one_thread")


H = 10
REST_Z = 0.11


def _map(heights=None, shape=(200, 100), res=0.02):
    if heights is None:
        return flat(shape[0] * res, shape[1] * res, res)
    return vp.ElevationMap(np.asarray(heights, np.float32), res)


def _ctx(m=None, goal=(3.0, 1.0), pose=(1.0, 1.0, REST_Z, 0.0, 0.0, 0.0)):
    m = _map() if m is None else m
    return CostContext(goal=vp.Goal(*goal), map=m, state=vp.State.at_rest(np.array(pose)))


def _straight(x0=1.0, y=1.0, speed=0.5, yaw=0.0, n=H, roll=0.0, pitch=0.0, z=REST_Z):
    """(1, n, 6) poses driving along the heading at ``speed`` m/s from (x0, y)."""
    s = torch.arange(1, n + 1, dtype=torch.float32) * speed * vp.DT
    p = torch.zeros(1, n, 6)
    p[0, :, 0] = x0 + s * math.cos(yaw)
    p[0, :, 1] = y + s * math.sin(yaw)
    p[0, :, 2] = z
    p[0, :, 3] = roll
    p[0, :, 4] = pitch
    p[0, :, 5] = yaw
    return p


def _const_actions(thr=0.5, steer=0.0, k=1, n=H):
    a = torch.zeros(k, n, 2)
    a[..., 0], a[..., 1] = thr, steer
    return a


def test_goal_cost_is_mean_plus_terminal_distance_in_metres():
    ctx = _ctx(goal=(3.0, 1.0))
    poses = _straight(x0=1.0, speed=1.0)  # x = 1.1 .. 2.0
    d = 3.0 - poses[0, :, 0] - 0.5 * 0.2  # distance minus half the goal tolerance
    got = GoalCost(weight=1.0, terminal=2.0)(poses, _const_actions(), ctx)
    assert got.item() == pytest.approx(float(d.mean() + 2.0 * d[-1]), rel=1e-5)
    # closer end = cheaper; weight scales linearly
    slower = GoalCost()(_straight(speed=0.2), _const_actions(), ctx)
    assert GoalCost()(poses, _const_actions(), ctx) < slower
    assert GoalCost(weight=3.0)(poses, _const_actions(), ctx).item() == pytest.approx(
        3.0 * GoalCost(weight=1.0)(poses, _const_actions(), ctx).item()
    )


def test_rollover_cost_zero_below_soft_limit_and_rising_steeply_to_infeasible():
    ctx = _ctx()
    term = RolloverCost(weight=1.0, soft_roll_deg=10.0, soft_pitch_deg=15.0, limit_deg=60.0)
    rolls = [0.0, 5.0, 15.0, 30.0, 45.0, 55.0, 59.5]
    vals = [term(_straight(roll=math.radians(r)), _const_actions(), ctx).item() for r in rolls]
    assert vals[0] == 0.0 and vals[1] == 0.0
    assert all(b > a for a, b in zip(vals[1:], vals[2:])), vals
    # steeply rising: the last 5 degrees cost more than everything from 15 to 45 degrees together
    assert vals[-1] - vals[-2] > vals[4] - vals[2]
    assert vals[-1] < INFEASIBLE_COST  # still feasible just below the limit
    raw, bad = term.evaluate(_straight(roll=math.radians(62.0)), _const_actions(), ctx)
    assert bool(bad.all())
    assert term(_straight(roll=math.radians(62.0)), _const_actions(), ctx).item() >= INFEASIBLE_COST
    # pitch works the same way, with its own soft limit
    assert term(_straight(pitch=math.radians(12.0)), _const_actions(), ctx).item() == 0.0
    assert term(_straight(pitch=math.radians(-40.0)), _const_actions(), ctx).item() > 0.5
    assert bool(term.evaluate(_straight(pitch=math.radians(-65.0)), _const_actions(), ctx)[1].all())
    # one bad step anywhere in the horizon makes the sample infeasible
    p = _straight()
    p[0, 7, 3] = math.radians(170.0)  # upside down
    assert bool(term.evaluate(p, _const_actions(), ctx)[1].all())


def test_stuck_cost_high_for_stationary_trajectory_under_throttle():
    ctx = _ctx()
    term = StuckCost(weight=1.0)
    still = _straight(speed=0.0)
    assert term(still, _const_actions(0.6), ctx).item() == pytest.approx(1.0)
    assert term(still, _const_actions(-0.6), ctx).item() == pytest.approx(1.0)  # reversing too
    assert term(still, _const_actions(0.0), ctx).item() == 0.0  # not commanded: not stuck
    assert term(still, _const_actions(0.1), ctx).item() == 0.0  # below the 0.2 threshold
    assert term(_straight(speed=0.6), _const_actions(0.6), ctx).item() == 0.0  # moving as commanded
    slow = term(_straight(speed=0.06), _const_actions(0.6), ctx).item()  # 10% of commanded speed
    assert 0.4 < slow < 0.8


def _bump_map(height, width_cells, res=0.01):
    """Flat 2 x 1 m map with a ridge along x at y = 0.5 m (between the tyre tracks), x in [0.8, 1.2]."""
    h = np.zeros((200, 100), np.float32)
    c = 50
    h[80:120, c - width_cells // 2 : c + width_cells // 2] = height
    return vp.ElevationMap(h, res)


def test_high_centre_cost_flags_a_narrow_rock_between_the_tracks():
    term = HighCentreCost(weight=1.0)
    acts = _const_actions(0.3)
    on_ridge = _straight(x0=0.95, y=0.5, speed=0.0)
    flat_ctx = _ctx(_bump_map(0.0, 6), pose=(0.95, 0.5, REST_Z, 0, 0, 0))
    assert term(on_ridge, acts, flat_ctx).item() == 0.0
    vals = []
    for hgt in (0.02, 0.05, 0.08, 0.12):
        ctx = _ctx(_bump_map(hgt, 6), pose=(0.95, 0.5, REST_Z, 0, 0, 0))
        vals.append(term(on_ridge, acts, ctx).item())
    # clearance 0.07 m: soft start at 0.035 m, 1.0 when the chassis touches (0.07 m)
    assert vals[0] == 0.0
    assert 0 < vals[1] < 1.0 < vals[2] < vals[3]
    # a uniform slope (the wheels sit on the same plane) is not high-centring
    x = (np.arange(200) + 0.5) * 0.01
    slope = np.repeat((0.4 * x)[:, None], 100, 1)
    ctx = _ctx(vp.ElevationMap(slope.astype(np.float32), 0.01), pose=(0.95, 0.5, REST_Z, 0, 0, 0))
    assert term(on_ridge, acts, ctx).item() == pytest.approx(0.0, abs=1e-6)


def test_steep_face_cost_for_a_wall_ahead_not_for_a_gentle_ramp():
    term = SteepFaceCost(weight=1.0)
    res = 0.01
    x = (np.arange(300) + 0.5) * res
    wall = np.where(x > 1.3, 0.2, 0.0)[:, None].repeat(100, 1).astype(np.float32)
    ramp = (
        np.clip((x - 1.3) * math.tan(math.radians(10.0)), 0, None)[:, None].repeat(100, 1).astype(np.float32)
    )
    # front wheels at x = 1.0 + 0.16 .. approach the face at 1.3 m
    poses = _straight(x0=1.0, y=0.5, speed=0.1)
    fwd = _const_actions(0.5)
    ctx_wall = _ctx(vp.ElevationMap(wall, res), pose=(1.0, 0.5, REST_Z, 0, 0, 0))
    ctx_ramp = _ctx(vp.ElevationMap(ramp, res), pose=(1.0, 0.5, REST_Z, 0, 0, 0))
    assert term(poses, fwd, ctx_wall).item() > 1.0
    assert term(poses, fwd, ctx_ramp).item() == 0.0
    # reversing away from the wall: the rear wheels lead and see flat ground
    back = _straight(x0=1.0, y=0.5, speed=0.1, yaw=0.0)
    back[0, :, 0] = 1.0 - (back[0, :, 0] - 1.0)
    assert term(back, _const_actions(-0.5), ctx_wall).item() == 0.0
    # standing still in front of the wall costs nothing (no climbing attempted)
    assert term(_straight(x0=1.0, y=0.5, speed=0.0), _const_actions(0.0), ctx_wall).item() == 0.0


def test_map_cost_for_leaving_the_map_and_unknown_cells():
    m = _map(shape=(200, 100), res=0.02)  # 4 x 2 m
    ctx = _ctx(m, pose=(3.0, 1.0, REST_Z, 0, 0, 0))
    term = MapCost(weight=1.0, margin=0.05)
    assert term(_straight(x0=1.0), _const_actions(), ctx).item() == 0.0
    out_a = term(_straight(x0=3.4, speed=1.0), _const_actions(), ctx).item()  # ends 0.4 m beyond x=4
    out_b = term(_straight(x0=3.8, speed=1.0), _const_actions(), ctx).item()
    assert 0 < out_a < out_b
    h = np.zeros((200, 100), np.float32)
    h[60:120, :] = np.nan  # unknown band x in [1.2, 2.4]
    ctx_nan = _ctx(vp.ElevationMap(h, 0.02), pose=(1.0, 1.0, REST_Z, 0, 0, 0))
    through = term(_straight(x0=1.0, speed=1.0), _const_actions(), ctx_nan).item()
    assert 0.1 < through <= 0.5 + 1e-6  # unknown_weight 0.5 x share of steps on unknown cells


def test_control_cost_is_action_rate_from_the_previous_command():
    ctx = _ctx()  # at rest: previous command (0, 0)
    term = ControlCost(weight=1.0)
    p = _straight()
    assert term(p, _const_actions(0.0, 0.0), ctx).item() == 0.0
    assert term(p, _const_actions(0.5, 0.0), ctx).item() == pytest.approx(0.25 / H)  # one jump of 0.5
    chatter = torch.zeros(1, H, 2)
    chatter[0, ::2, 1] = 1.0
    assert term(p, chatter, ctx).item() == pytest.approx(1.0)  # every step jumps by 1 in steering


def test_cost_function_totals_terms_and_stays_finite_for_extreme_and_nan_poses():
    m = vp.terrain.generate("rock_testbed", seed=1)
    ctx = _ctx(m, goal=(2.8, 0.65), pose=(0.3, 0.65, REST_Z, 0, 0, 0))
    costs = CostFunction()
    assert costs.names == ["progress", "rollover", "stuck", "high_centre", "steep_face", "map", "control"]
    g = torch.Generator().manual_seed(0)
    K = 32
    poses = _straight(x0=0.3, y=0.65).repeat(K, 1, 1)
    poses[:, :, :2] += torch.randn(K, H, 2, generator=g)
    poses[1] = 1e6  # absurd but finite
    poses[2, 3, 0] = float("nan")  # a broken model output
    poses[3, :, 3] = 2.0  # rolled over
    acts = (torch.rand(K, H, 2, generator=g) * 2 - 1).clamp(-1, 1)
    res = costs(poses, acts, ctx)
    assert torch.isfinite(res.total).all()
    for name, c in res.terms.items():
        assert torch.isfinite(c).all(), name
    torch.testing.assert_close(res.total[0], sum(c[0] for c in res.terms.values()))
    assert bool(res.infeasible[2]) and bool(res.reasons["non_finite"][2])
    assert bool(res.infeasible[3]) and bool(res.reasons["rollover"][3])
    assert res.total[2] >= INFEASIBLE_COST and res.total[3] >= INFEASIBLE_COST
    assert not bool(res.infeasible[0])
    with pytest.raises(ValueError, match="poses must have shape"):
        costs(poses[..., :5], acts, ctx)


def test_default_costs_weight_overrides_and_bad_input():
    terms = {t.name: t for t in default_costs(progress=2.5, rollover=0.0)}
    assert terms["progress"].weight == 2.5 and terms["rollover"].weight == 0.0
    terms = {t.name: t for t in default_costs("v1", goal=2.5)}
    assert terms["goal"].weight == 2.5 and isinstance(terms["goal"], GoalCost)
    with pytest.raises(ValueError, match="unknown cost set"):
        default_costs("v3")
    with pytest.raises(ValueError, match="unknown cost term"):
        default_costs(goal=1.0)  # the default set measures progress, not straight-line distance
    with pytest.raises(ValueError, match="unknown cost term"):
        default_costs(gaol=1.0)
    with pytest.raises(ValueError, match="weight"):
        GoalCost(weight=-1.0)
    with pytest.raises(ValueError, match="weight"):
        default_costs(progress=float("nan"))
    with pytest.raises(ValueError, match="unique"):
        CostFunction([GoalCost(), GoalCost()])
    with pytest.raises(ValueError, match="Goal"):
        CostContext(goal=(1.0, 2.0), map=_map(), state=vp.State.at_rest(np.zeros(6)))


def test_cost_sets_are_one_table_of_terms_and_weights():
    """The weights of every set live in vertiplan.costs.sets, one per term of the set, in the order
    the set scores; v1 is the set as it was built before it moved there (each term's default)."""
    from vertiplan.costs import COST_SET_TERMS, COST_SET_WEIGHTS, COST_SETS, V1_WEIGHTS

    assert COST_SETS == ("v2", "v1") and set(COST_SET_WEIGHTS) == set(COST_SETS)
    for cs in COST_SETS:
        terms = default_costs(cs)
        assert [type(t) for t in terms] == list(COST_SET_TERMS[cs])
        assert {t.name: t.weight for t in terms} == COST_SET_WEIGHTS[cs]
    v1 = [
        GoalCost(),
        RolloverCost(),
        StuckCost(),
        HighCentreCost(),
        SteepFaceCost(),
        MapCost(),
        ControlCost(),
    ]
    assert V1_WEIGHTS == {t.name: t.weight for t in v1}
