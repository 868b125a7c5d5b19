"""Traversability map and the OMPL global planner (real OMPL, no mocks)."""

import math

import numpy as np
import pytest

import vertiplan as vp
from vertiplan.planners.global_planner import GlobalPlanner, ModelEdgeScorer, NoPathError
from vertiplan.traversability import cost_to_go, segment_cost, traversability_map

pytestmark = pytest.mark.usefixtures("one_thread")


def _flat(lx=3.0, ly=2.0, res=0.02):
    return vp.ElevationMap(np.zeros((round(lx / res), round(ly / res))), res)


def _with_wall(m, x0, x1, y0, y1, h=0.45):
    hh = np.array(m.heights)
    xs = (np.arange(hh.shape[0]) + 0.5) * m.resolution
    ys = (np.arange(hh.shape[1]) + 0.5) * m.resolution
    hh[np.ix_((xs >= x0) & (xs <= x1), (ys >= y0) & (ys <= y1))] = h
    return vp.ElevationMap(hh, m.resolution)


def test_traversability_flat_is_free_and_a_wall_is_hard():
    m = _with_wall(_flat(), 1.4, 1.6, 0.0, 2.0)
    tm = traversability_map(m)
    assert tm.cost.shape[0] == 16 and np.isfinite(tm.cost).all() and (tm.cost >= 0).all()
    c, h = tm.query(np.array([[0.5, 1.0], [1.5, 1.0]]))
    assert not h[0] and c[0] == pytest.approx(0.0, abs=1e-6)
    assert h[1]  # on top of a 0.45 m wall: no heading holds
    # driving into the wall face: hard before reaching it (steep face / high centre), heading-dependent
    _, h_in = tm.query(np.array([1.25, 1.0]), np.array(0.0))
    _, h_along = tm.query(np.array([1.0, 1.0]), np.array(math.pi / 2))
    assert h_in and not h_along
    assert traversability_map(m) is tm  # cached per map


def test_traversability_unknown_is_finite_not_hard():
    hh = np.zeros((150, 100), dtype=np.float32)
    hh[60:90, 30:70] = np.nan
    tm = traversability_map(vp.ElevationMap(hh, 0.02))
    c, h = tm.query(np.array([1.5, 1.0]))
    assert not h and 0 < c <= tm.unknown_cost + 1e-6


def test_default_planner_is_deterministic_per_seed():
    assert vp.planners.GlobalPlanner is GlobalPlanner
    a = GlobalPlanner(_with_wall(_flat(), 1.4, 1.6, 0.0, 1.3), seed=4)
    b = GlobalPlanner(_with_wall(_flat(), 1.4, 1.6, 0.0, 1.3), seed=4)  # new map object: no cache
    pa, pb = a.solve((0.3, 0.6, 0.0), vp.Goal(2.7, 0.6)), b.solve((0.3, 0.6, 0.0), vp.Goal(2.7, 0.6))
    np.testing.assert_array_equal(pa.waypoints, pb.waypoints)
    assert pa.cost == pb.cost
    va, _, _ = a.roadmap()
    vc, _, _ = GlobalPlanner(a.map, seed=5).roadmap()
    assert not np.array_equal(va, vc)  # the seed does drive the roadmap


def test_wall_forces_a_detour_without_hard_cells():
    m = _with_wall(_flat(), 1.4, 1.6, 0.0, 1.3)
    gp = GlobalPlanner(m, seed=0)
    p = gp.solve((0.3, 0.6, 0.0), vp.Goal(2.7, 0.6))
    assert p.algorithm == "prm-roadmap" and p.info["hard"] is False
    # it goes round the end of the wall (y > 1.3 + clearance) and is longer than the straight line
    pts = p.resample(0.02)
    near = pts[np.abs(pts[:, 0] - 1.5) < 0.1]
    assert near.size and near[:, 1].min() > 1.3
    assert p.length > 2.4 + 0.5
    _, _, hard = segment_cost(gp.trav, p.xy[:-1], p.xy[1:])
    assert not hard[1:].any()
    # the same map without the wall: a near-straight path
    q = GlobalPlanner(_flat(), seed=0).solve((0.3, 0.6, 0.0), vp.Goal(2.7, 0.6))
    assert q.length < 2.45


def test_bad_input_gets_a_clear_error():
    m = _with_wall(_flat(), 1.4, 1.6, 0.0, 2.0)  # a wall across the whole map
    gp = GlobalPlanner(m, seed=0)
    with pytest.raises(NoPathError, match="no traversable path") as e:
        gp.solve((0.3, 1.0, 0.0), vp.Goal(2.7, 1.0))
    assert e.value.reason == "no_path"
    # the trackers' least-bad fallback: through the wall, and it says so
    soft = gp.solve((0.3, 1.0, 0.0), vp.Goal(2.7, 1.0), allow_hard=True)
    assert soft.info["hard"] is True and soft.algorithm == "prm-roadmap-through-hard"
    with pytest.raises(NoPathError, match="off the map"):
        gp.solve((-1.0, 1.0), vp.Goal(2.7, 1.0))
    with pytest.raises(NoPathError, match="hard cell") as e:
        gp.solve((0.3, 1.0), vp.Goal(1.5, 1.0))
    assert e.value.reason == "goal_in_hard_cell"
    # boxed in: a ring of wall around the start
    ring = np.array(_flat().heights)
    xs, ys = np.meshgrid((np.arange(150) + 0.5) * 0.02, (np.arange(100) + 0.5) * 0.02, indexing="ij")
    r = np.hypot(xs - 1.0, ys - 1.0)
    ring[(r > 0.4) & (r < 0.55)] = 0.45
    with pytest.raises(NoPathError) as e:
        GlobalPlanner(vp.ElevationMap(ring, 0.02), seed=0).solve((1.0, 1.0), vp.Goal(2.7, 1.0))
    assert e.value.reason in ("start_boxed_in", "no_path")
    with pytest.raises(ValueError, match="unknown algorithm"):
        GlobalPlanner(m, algorithm="astar")


def test_bitstar_and_dubins_by_name():
    m = _with_wall(_flat(), 1.4, 1.6, 0.0, 1.3)
    p = GlobalPlanner(m, algorithm="bitstar", iterations=1, time_limit=10.0).solve(
        (0.3, 0.6, 0.0), vp.Goal(2.7, 0.6)
    )
    assert p.info["hard"] is False and p.length > 2.9  # round the wall
    # Dubins on open ground: start facing +y, goal straight ahead in +x -> a curvature-bounded turn
    d = GlobalPlanner(_flat(), algorithm="bitstar", space="dubins", iterations=1, time_limit=10.0)
    pd = d.solve((0.6, 0.6, math.pi / 2), vp.Goal(2.4, 0.6))
    assert pd.algorithm == "bitstar-dubins" and pd.info["hard"] is False
    assert pd.length > 1.8  # longer than the straight line: it has to turn first
    dyaw = np.abs(np.angle(np.exp(1j * np.diff(pd.waypoints[:-1, 2]))))
    ds = np.hypot(*np.diff(pd.xy[:-1], axis=0).T)
    ok = ds > 1e-3
    assert (dyaw[ok] / ds[ok]).max() < 1.3 / d.turning_radius


def test_model_scored_mode_converges_lazily():
    from vertiplan.models.kinematic import KinematicDynamics

    m = _with_wall(_flat(), 1.4, 1.6, 0.0, 1.3)
    scorer = ModelEdgeScorer(KinematicDynamics())
    gp = GlobalPlanner(m, seed=0, scorer=scorer)
    p = gp.solve((0.3, 0.6, 0.0), vp.Goal(2.7, 0.6))
    lazy = p.info["lazy"]
    assert lazy["converged"] and lazy["edges_scored"] >= p.waypoints.shape[0] - 1
    # lazy: far fewer rollouts than roadmap edges
    assert scorer.edges < p.info["edges"] / 10  # lazy: a small share of the roadmap rolled out
    assert scorer.calls <= p.info["lazy"]["iterations"]  # one batched rollout per lazy iteration


def test_cost_to_go_decreases_towards_the_goal():
    m = _with_wall(_flat(), 1.4, 1.6, 0.0, 1.3)
    tm = traversability_map(m)
    ctg = cost_to_go(tm, (2.7, 0.6))
    ix, iy, _ = tm.cell(np.array([[2.7, 0.6], [0.3, 0.6], [1.0, 1.6]]))
    v = ctg[ix, iy]
    assert v[0] < 0.05 and v[1] > 2.9  # behind the wall: the detour, not the straight line
    assert np.isfinite(ctg).all()


def test_lattice_grid_equals_the_cost_terms_pose_by_pose():
    """The separable lattice build gives what MPPI's own terms give at each pose (with a NaN hole)."""
    import torch

    from vertiplan.costs import CostContext, HighCentreCost, RolloverCost, SteepFaceCost
    from vertiplan.terrain import MapGrid, known_at, rest_height_of, terrain_attitude

    base = vp.terrain.generate("rock_testbed", seed=2)
    hh = np.array(base.heights)
    hh[100:130, 40:60] = np.nan
    m = vp.ElevationMap(hh, base.resolution, origin=base.origin)
    tm = traversability_map(m)
    rng = np.random.default_rng(0)
    xs, ys = tm.centres()
    k = rng.integers(0, tm.n_yaw, 3000)
    # cells whose probes all lie inside the map (on its very edge the in/out test is a float tie)
    ii = np.flatnonzero((xs > 0.25) & (xs < xs[-1] - 0.25))
    jj = np.flatnonzero((ys > 0.25) & (ys < ys[-1] - 0.25))
    i, j = rng.choice(ii, 3000), rng.choice(jj, 3000)
    robot = vp.RobotSpec.v4w()
    grid = MapGrid.from_map(m)
    xy = torch.tensor(np.stack([xs[i], ys[j]], -1), dtype=torch.float32)
    yaw = torch.tensor(tm.yaws[k], dtype=torch.float32)
    z, roll, pitch = terrain_attitude(grid, xy, yaw, robot, rest_height_of(robot))
    poses = torch.stack([xy[:, 0], xy[:, 1], z, roll, pitch, yaw], -1)[:, None]
    acts = torch.tensor([[[0.5, 0.0]]]).expand(len(k), 1, 2)
    ctx = CostContext(goal=vp.Goal(1.0, 0.5), map=grid, state=vp.State.at_rest(np.zeros(6)), robot=robot)
    for name, term in (
        ("rollover", RolloverCost()),
        ("high_centre", HighCentreCost()),
        ("steep_face", SteepFaceCost()),
    ):
        want = (
            term(poses, acts, ctx).numpy()
            if name != "rollover"
            else term._combine(term.evaluate(poses, acts, ctx)[0], None).numpy()
        )
        np.testing.assert_allclose(tm.terms[name][k, i, j], want, atol=2e-3, err_msg=name)
    pts = torch.tensor(np.stack([xs[i], ys[j]], -1))
    hx, hy = robot.wheelbase / 2, robot.track / 2
    c, s = np.cos(tm.yaws[k]), np.sin(tm.yaws[k])
    share = np.zeros(len(k))
    for bx, by in ((0, 0), (hx, hy), (hx, -hy), (-hx, hy), (-hx, -hy)):
        q = pts + torch.tensor(np.stack([c * bx - s * by, s * bx + c * by], -1))
        share += ~known_at(m, q.numpy())
    np.testing.assert_allclose(tm.terms["map"][k, i, j], share / 5, atol=1e-6)
    assert tm.terms["map"].max() > 0.5  # the hole is seen


def test_segment_cost_fast_path_matches_per_sample_costing():
    from vertiplan.traversability import _segment_cost_slow

    tm = traversability_map(vp.terrain.generate("rock_testbed", seed=3))
    rng = np.random.default_rng(1)
    x0, x1, y0, y1 = tm.bounds
    a = rng.uniform([x0 - 0.2, y0 - 0.2], [x1 + 0.2, y1 + 0.2], (4000, 2))
    b = a + rng.normal(0, 0.4, (4000, 2))
    length, integral, hard = segment_cost(tm, a, b)
    n = np.maximum(1, np.ceil(length / (0.5 * tm.resolution)).astype(np.int64))
    i2, h2 = _segment_cost_slow(tm, a, b - a, n, length)
    assert hard.any() and (~hard).any()
    np.testing.assert_array_equal(hard, h2)
    np.testing.assert_allclose(integral, i2, atol=1e-9)


def test_informed_roadmap_search_finds_the_whole_roadmap_optimum():
    """Costing only the edges inside the growing ellipse gives the optimum over every roadmap edge."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra

    m = _with_wall(_flat(4.0, 3.0), 1.9, 2.1, 0.0, 1.6)  # a detour: the ellipse must grow
    gp = GlobalPlanner(m, seed=2, shortcut=False)
    start, goal = np.array([0.4, 0.5]), np.array([3.6, 0.5])
    p = gp.solve(start, vp.Goal(*goal))
    assert p.info["informed_rounds"] > 1 and p.info["edges_costed"] < p.info["edges"]
    v, e, _ = gp.roadmap()
    cost, hard = gp._edge_cost(v[e[:, 0]], v[e[:, 1]])
    near_s = np.atleast_1d(gp_tree_query(v, start, gp.connect_k))
    near_g = np.atleast_1d(gp_tree_query(v, goal, gp.connect_k))
    cs, hs = gp._start_edges(start, v[near_s])
    cg, hg = gp._edge_cost(v[near_g], np.repeat(goal[None], len(near_g), 0))
    V = len(v)
    rows = np.concatenate([e[~hard, 0], np.full((~hs).sum(), V), near_g[~hg]])
    cols = np.concatenate([e[~hard, 1], near_s[~hs], np.full((~hg).sum(), V + 1)])
    g = csr_matrix((np.concatenate([cost[~hard], cs[~hs], cg[~hg]]), (rows, cols)), shape=(V + 2, V + 2))
    best = dijkstra(g, indices=V)[V + 1]
    assert p.info["graph_cost"] == pytest.approx(best, rel=1e-9)


def gp_tree_query(v, x, k):
    from scipy.spatial import cKDTree

    return cKDTree(v).query(x, min(k, len(v)))[1]


def test_fmt_by_name_goes_round_a_wall_on_soft_cells():
    m = _with_wall(_flat(), 1.4, 1.6, 0.0, 1.3)
    gp = GlobalPlanner(m, algorithm="fmt", iterations=600, time_limit=10.0)
    p = gp.solve((0.3, 0.6, 0.0), vp.Goal(2.7, 0.6))
    assert p.algorithm == "fmt" and p.info["hard"] is False
    pts = p.resample(0.02)
    near = pts[np.abs(pts[:, 0] - 1.5) < 0.1]
    assert near.size and near[:, 1].min() > 1.3  # round the end of the wall
    _, _, hard = segment_cost(gp.trav, p.xy[:-1], p.xy[1:])
    assert not hard[1:].any()
    with pytest.raises(ValueError, match="fmt plans in r2"):
        GlobalPlanner(m, algorithm="fmt", space="dubins")


def test_certified_hard_testbed_has_a_soft_path():
    """The suite's certificate for rock_h0.20/01 (MuJoCo drove it to the goal): the grid calls few
    of the poses that run held hard, and the planner finds a path of soft cells (none before the
    calibration against the certified runs)."""
    from pathlib import Path

    from vertiplan.bench_suite import build_task, decode_actions, load_certificates, load_suite
    from vertiplan.sim import Simulator

    root = Path(__file__).resolve().parent.parent / "benchmarks" / "suites"
    task = load_suite(root / "closed_loop_v1.json").by_id()["rock_h0.20/01"]
    cert = load_certificates(root / "closed_loop_v1.certs.jsonl")["rock_h0.20/01"]
    world, seen, start, goal = build_task(task)
    sim = Simulator(world, seed=0, n_threads=1)
    poses = [sim.reset(start).pose]
    for a in decode_actions(cert["actions"]):
        poses.append(sim.step(a).pose)
    poses = np.array(poses)
    assert sim.failure is None and goal.reached(poses[-1])
    tm = traversability_map(seen)
    ix, iy, _ = tm.cell(poses[:, :2])
    assert tm.hard[tm.yaw_index(poses[:, 5]), ix, iy].mean() < 0.35
    p = GlobalPlanner(seen, seed=0).solve(start, goal)
    assert p.info["hard"] is False
    old = traversability_map(seen, hard_weights=(1.0, 1.0, 1.0), inflate=0.06)
    with pytest.raises(NoPathError):
        GlobalPlanner(seen, traversability=old, seed=0).solve(start, goal)
    with pytest.raises(ValueError, match="hard_weights must be 3 finite weights"):
        traversability_map(seen, hard_weights=(1.0, -1.0, 1.0))


def test_wheels_off_the_map_are_hard_heading_by_heading():
    """The simulator ends a run when a wheel centre leaves the map: so does the grid."""
    tm = traversability_map(_flat())
    y = 0.13 + 0.02  # the wheels (track / 2 = 0.13 m) within 5 cm of the edge when heading along x
    _, h_along = tm.query(np.array([1.5, y]), np.array(0.0))
    _, h_across = tm.query(np.array([1.5, 0.19]), np.array(math.pi / 2))  # wheelbase / 2 = 0.16 m
    _, h_ok = tm.query(np.array([1.5, 0.23]), np.array(0.0))  # (cells of 4 cm: centres 0.18, 0.22)
    assert h_along and h_across and not h_ok
    assert GlobalPlanner(_flat(), seed=0).solve((0.3, 0.6), vp.Goal(2.7, 0.25)).xy[:, 1].min() >= 0.18 - 1e-6
