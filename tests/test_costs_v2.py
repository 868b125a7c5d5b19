"""The v2 cost set: progress along a navigation function, rollover as risk, the stalled planner.

Each test pins one promise of the calibrated costs (issue 19): waiting costs time, the route goes
round a wall the straight line hits, a survivable climb is cheap and a tip-over is not, the static
tip angles are the MuJoCo model's, a planner that stops making progress widens its search and says
so, and every navigation fallback shows in PlanInfo.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import vertiplan as vp
from vertiplan.costs import (
    TIP_PITCH_DEG,
    TIP_ROLL_DEG,
    CostFunction,
    ProgressCost,
    TipRiskCost,
    default_costs,
)
from vertiplan.models.kinematic import KinematicDynamics
from vertiplan.navigation import DETOUR, cost_context, navigation_field
from vertiplan.planners.mppi import STALL_REROUTE, STALL_SECONDS, MPPIPlanner
from vertiplan.planners.mppi_sampling import StallMonitor
from vertiplan.terrain.generators import flat

pytestmark = pytest.mark.usefixtures("one_thread")

H = 10
REST_Z = 0.11


def _walled(gap_y: float | None = None) -> vp.ElevationMap:
    """4 m x 2 m flat ground, a 0.4 m wall across x = 2.0 m, with a 0.6 m gap centred at ``gap_y``
    (None: no gap, the goal side is walled off)."""
    m = flat(4.0, 2.0, 0.02)
    h = m.heights.copy()
    h[98:103, :] = 0.4
    if gap_y is not None:
        j0, j1 = int((gap_y - 0.3) / 0.02), int((gap_y + 0.3) / 0.02)
        h[98:103, j0:j1] = 0.0
    return vp.ElevationMap(h, 0.02)


def _state(x: float, y: float, yaw: float = 0.0) -> vp.State:
    return vp.State.at_rest(np.array([x, y, REST_Z, 0.0, 0.0, yaw]))


def _poses(xy: list[tuple[float, float]], roll: float = 0.0, pitch: float = 0.0) -> torch.Tensor:
    """(1, len(xy), 6) poses at the points given (heading +x, level unless roll / pitch, rad)."""
    p = torch.zeros(1, len(xy), 6)
    p[0, :, :2] = torch.tensor(xy, dtype=torch.float32)
    p[0, :, 2] = REST_Z
    p[0, :, 3], p[0, :, 4] = roll, pitch
    return p


def test_the_navigation_field_goes_round_a_wall_the_straight_line_hits():
    m = _walled(gap_y=1.6)
    goal = vp.Goal(3.5, 0.5)
    nav = navigation_field(m, goal)
    assert nav.fallback is None
    q = nav.query(torch.tensor([[0.5, 0.5], [0.5, 1.6], [2.6, 0.5]]))
    # behind the wall on the straight line (3.0 m): the route runs up to the gap and back, >= 3.7 m
    assert float(q[0]) > 3.6
    # in front of the gap the route is shorter though the straight line is longer
    assert float(q[1]) < float(q[0])
    # past the wall: close to the straight distance (open ground)
    assert float(q[2]) == pytest.approx(0.9, abs=0.15)
    assert navigation_field(m, goal) is nav  # cached per map and goal


def test_progress_makes_waiting_cost_time_and_prices_the_route():
    m = _walled(gap_y=1.6)
    goal = vp.Goal(3.5, 0.5)
    ctx = cost_context(m, goal, _state(0.5, 0.5))
    term = ProgressCost()
    a = torch.zeros(1, H, 2)
    stay = term(_poses([(0.5, 0.5)] * H), a, ctx)
    drive = term(_poses([(0.5 + 0.03 * (h + 1), 0.5) for h in range(H)]), a, ctx)  # 0.3 m straight on
    speed = term.speed_fraction * ctx.robot.max_speed
    assert float(stay - drive) > 0.0  # moving toward the goal saves time
    # towards the gap is progress along the route, though the straight-line distance grows
    to_gap = term(_poses([(0.5, 0.5 + 0.03 * (h + 1)) for h in range(H)]), a, ctx)
    assert float(to_gap) < float(stay)
    assert math.hypot(3.0, 1.1 - 0.5) > math.hypot(3.0, 0.0)
    # units: seconds = route metres / the reference speed (terminal + running mean)
    d0 = float(ctx.nav.query(torch.tensor([0.5, 0.5])))
    want = (d0 - 0.5 * goal.tolerance) * (1 + term.running) / speed
    assert float(stay) == pytest.approx(want, rel=1e-5)


def test_tip_risk_prices_a_survivable_climb_cheaply_and_a_tip_over_dearly():
    ctx = cost_context(flat(4.0, 2.0, 0.02), vp.Goal(3.5, 1.0), _state(1.0, 1.0))
    term = TipRiskCost()
    a = torch.zeros(1, H, 2)
    xy = [(1.0 + 0.03 * h, 1.0) for h in range(H)]

    def risk(**tilt):
        return float(term(_poses(xy, **tilt), a, ctx)) / term.weight

    assert risk() == 0.0 and risk(pitch=math.radians(12)) == 0.0  # no risk on gentle ground
    climb, sidehill = risk(pitch=math.radians(30)), risk(roll=math.radians(30))
    near_tip, past_tip = risk(roll=math.radians(TIP_ROLL_DEG - 2)), risk(pitch=math.radians(57))
    # the calibrated risk (TIP_RISK): ~9 % for a 30 deg climb, ~20 % at the tip angle, > 70 % past it
    assert 0.05 < climb < 0.12 and 0.05 < sidehill < 0.12
    assert 0.15 < near_tip < 0.25 and past_tip > 0.7
    assert risk(roll=math.radians(40)) > climb  # monotone in the tilt
    # one moment near the tip counts as much as a whole horizon there (risk, not mean tilt)
    brief = _poses(xy)
    brief[0, 4, 3] = math.radians(TIP_ROLL_DEG - 2)
    assert float(term(brief, a, ctx)) / term.weight == pytest.approx(near_tip)
    # past the simulator's rollover angle: infeasible
    raw, bad = term.evaluate(_poses(xy, roll=math.radians(61)), a, ctx)
    assert bool(bad[0]) and float(raw[0]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="knots"):
        TipRiskCost(risk=((0.5, 0.3), (0.4, 0.6)))


def test_the_static_tip_angles_are_the_mujoco_models():
    """Measured again: the robot at rest on flat ground, its centre of mass and its outermost tyre
    contacts (across for roll, along for pitch) give atan(half-span / CoM height)."""
    sim = vp.sim.Simulator(flat(4.0, 2.0, 0.02), seed=0)
    sim.reset((2.0, 1.0, 0.0))
    d, root = sim.data, sim.model.body("chassis").id
    com = d.subtree_com[root]
    ground = float(sim.terrain_height(com[None, :2])[0])
    contacts = np.array([d.contact[i].pos for i in range(d.ncon)])
    assert len(contacts) >= 4  # all four tyres touch the ground
    h = com[2] - ground
    roll = math.degrees(math.atan2(np.abs(contacts[:, 1] - com[1]).max(), h))
    pitch = math.degrees(math.atan2(np.abs(contacts[:, 0] - com[0]).max(), h))
    assert roll == pytest.approx(TIP_ROLL_DEG, abs=1.0)
    assert pitch == pytest.approx(TIP_PITCH_DEG, abs=1.0)


def test_navigation_fallbacks_are_flagged_in_plan_info():
    def plan(m, goal, start=(0.5, 1.0)):
        pl = MPPIPlanner(KinematicDynamics(), CostFunction(), map=m, K=16, H=6, seed=0)
        return pl.plan(_state(*start), goal).info

    open_ground = plan(flat(4.0, 2.0, 0.02), vp.Goal(3.5, 1.0))
    assert open_ground.fallback is None and open_ground.reason == ""
    off = plan(flat(4.0, 2.0, 0.02), vp.Goal(9.0, 1.0))
    assert off.fallback == "straight_line" and "off the map" in off.reason
    walled = plan(_walled(gap_y=None), vp.Goal(3.5, 1.0))
    assert walled.fallback == "no_route" and "no traversable route" in walled.reason
    on_wall = plan(_walled(gap_y=1.6), vp.Goal(2.0, 0.5, tolerance=0.05))
    assert on_wall.fallback == "straight_line" and "untraversable" in on_wall.reason


def test_an_unreachable_cell_keeps_a_finite_slope_out_of_the_hard_zone():
    nav = navigation_field(_walled(gap_y=None), vp.Goal(3.5, 1.0))
    xs = nav.origin[0] + (np.arange(nav.values.shape[0]) + 0.5) * nav.resolution
    assert np.isfinite(nav.values).all() and not nav.reachable[xs < 1.9].any()
    q = nav.query(torch.tensor([[1.0, 1.0], [1.5, 1.0]]))
    # a metre further from the goal side costs DETOUR metres, roughly
    assert float(q[0] - q[1]) == pytest.approx(0.5 * DETOUR, rel=0.1)


def test_a_stalled_planner_widens_its_search_and_says_so():
    # a wall the kinematic model cannot cross in front, the goal behind it: the robot makes no progress
    m = _walled(gap_y=None)
    pl = MPPIPlanner(KinematicDynamics(), CostFunction(), map=m, K=16, H=6, seed=0)
    goal = vp.Goal(3.5, 1.0)
    seen = []
    for k in range(int(STALL_SECONDS / vp.DT) + 3):
        st = _state(1.0, 1.0)
        st.time = k * vp.DT
        info = pl.plan(st, goal).info
        seen.append(info.search)
    assert seen[0] == "normal" and seen[-1] == "widened"
    assert info.extra["stall"]["seconds"] >= STALL_SECONDS - 1e-6
    # the primitives are among the samples: one of them backs off at full lock
    pl.mppi.return_rollouts, pl.mppi.n_rollouts = True, None
    st = _state(1.0, 1.0)
    st.time = 100.0  # keeps the stalled history (time moves forward)
    info = pl.plan(st, goal).info
    acts = info.rollout_actions
    assert any(np.allclose(a, [-0.6, 1.0]) for a in acts[:, 0])
    pl.reset()
    st.time = 0.0
    assert pl.plan(st, goal).info.search == "normal"  # reset forgets the history


def _two_gaps() -> vp.ElevationMap:
    """The walled map with two 0.6 m gaps, centred at y = 0.6 m and y = 1.4 m."""
    m = _walled(gap_y=0.6)
    h = m.heights.copy()
    h[98:103, 55:85] = 0.0
    return vp.ElevationMap(h, 0.02)


def test_a_blocked_disc_sends_the_route_through_the_other_gap():
    m, goal = _two_gaps(), vp.Goal(3.5, 0.6)
    robot = torch.tensor([[1.0, 0.6]])
    free = float(navigation_field(m, goal).query(robot)[0])
    blocked = navigation_field(m, goal, blocked=((2.0, 0.6, 0.35),))
    assert navigation_field(m, goal, blocked=((2.0, 0.6, 0.35),)) is blocked  # cached per disc set
    via_other = float(blocked.query(robot)[0])
    # the route now runs up to the y = 1.4 m gap and back: longer than the straight one by about
    # 2 x 0.8 m of sideways travel, far cheaper than 0.7 m through the disc (~15 m-equivalent)
    assert free + 0.5 < via_other < free + 3.0
    assert (
        float(blocked.query(torch.tensor([[2.5, 1.4]]))[0])
        < float(blocked.query(torch.tensor([[2.5, 0.6]]))[0]) + 1.5
    )
    for bad in (((2.0, 0.6, 0.0),), ((float("nan"), 0.6, 0.2),)):
        with pytest.raises(ValueError, match="blocked discs"):
            navigation_field(m, goal, blocked=bad)


def test_a_robot_without_progress_for_long_blocks_the_route_ahead():
    # the robot is held in front of the y = 0.6 m gap (as if a rock the map calls passable stopped it)
    m, goal = _two_gaps(), vp.Goal(3.5, 0.6)
    pl = MPPIPlanner(KinematicDynamics(), CostFunction(), map=m, K=16, H=6, seed=0)
    blocked_at = None
    for k in range(int(STALL_REROUTE / vp.DT) + 3):
        st = _state(1.6, 0.6)
        st.time = k * vp.DT
        info = pl.plan(st, goal).info
        if "blocked" in info.extra.get("stall", {}):
            blocked_at, disc = k * vp.DT, info.extra["stall"]["blocked"]
            break
    assert blocked_at == pytest.approx(STALL_REROUTE)
    assert info.search == "widened"  # it was stalled (and widening) first
    x, y, r = disc
    assert math.hypot(x - 1.6, y - 0.6) == pytest.approx(0.3, abs=1e-3) and x > 1.8 and r > 0
    # the stall clock restarts on the new route: the next plan is not stalled yet
    st = _state(1.6, 0.6)
    st.time = blocked_at + vp.DT
    assert pl.plan(st, goal).info.search == "normal"
    assert pl.blocked == (disc,)
    pl.reset()
    assert pl.blocked == ()


def test_a_dithering_robot_counts_as_making_no_progress():
    # back and forth in front of a rock: each 2 s window can show progress, the best never improves
    mon = StallMonitor()
    for k in range(80):
        t = k * vp.DT
        mon.update(t, 3.0 - 0.2 * abs(math.sin(math.pi * t / 2.0)), 0.1)
    assert mon.no_progress_for(7.9) >= STALL_REROUTE
    # steady progress keeps the clock at zero
    mon.reset()
    for k in range(80):
        mon.update(k * vp.DT, 3.0 - 0.01 * k, 0.1)
    assert mon.no_progress_for(7.9) < 1.0


def test_v1_is_kept_as_a_named_cost_set():
    v1, v2 = CostFunction(default_costs("v1")), CostFunction()
    assert "goal" in v1.names and "progress" not in v1.names and not v1.needs_nav
    assert "progress" in v2.names and v2.needs_nav
    with pytest.raises(ValueError, match="cost set"):
        default_costs("best")


def test_the_ompl_trackers_take_the_shared_hazards_of_either_set():
    m = flat(4.0, 2.0, 0.02)
    for cs, rollover in (("v1", "RolloverCost"), ("v2", "TipRiskCost")):
        p = vp.planners.make_planner("ompl-kinematic-mppi", map=m, cost_set=cs, K=16, H=6)
        terms = {t.name: type(t).__name__ for t in p.local.costs.terms}
        assert terms["rollover"] == rollover and {"path", "cost_to_go"} <= set(terms)
        if cs == "v1":  # the tracker as it was: the straight-line goal term towards the carrot
            assert terms["goal"] == "GoalCost" and "progress" not in terms and not p.local.costs.needs_nav
        else:  # the shared set: progress along the navigation function to the real goal
            assert terms["progress"] == "ProgressCost" and "goal" not in terms and p.local.costs.needs_nav
    # a weight of the shared set reaches the tracker's term
    p = vp.planners.make_planner("ompl-kinematic-mppi", map=m, weights={"progress": 2.0}, K=16, H=6)
    assert next(t for t in p.local.costs.terms if t.name == "progress").weight == 2.0
