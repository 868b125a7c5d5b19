"""The optimised cost terms, map queries, kinematic model, noise and MPPI against the outputs of the
code before the shared map query (golden data, tests/reference/costs_v0.npz, recorded from the frozen
copy now kept in benchmarks/reference_v0/): same inputs -> the same results.

Randomised maps with NaN holes and origins off 0 (the float64 local-offset path), poses near and off
the map edge, reversing samples (the steep-face probes flip), angles past the rollover limit and
non-finite poses; every term on its own and inside a CostFunction; a whole kinematic-mppi plan
sequence with the same seed. Tolerances are float32 roundoff (today the results are bit-identical).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from reference import golden

import vertiplan as vp
from vertiplan import costs
from vertiplan.models.kinematic import KinematicDynamics, planar_rollout
from vertiplan.planners.mppi import MPPI, MPPIPlanner
from vertiplan.terrain import MapGrid, terrain_attitude
from vertiplan.terrain.grid import Workspace, bilinear_local, local_xy

pytestmark = pytest.mark.usefixtures("one_thread")

RTOL, ATOL = 2e-6, 1e-6  # float32 roundoff (totals reach INFEASIBLE_COST = 1e6: rtol covers its ulp)
ORIGINS = [(0.0, 0.0), (0.37, -0.11), (1024.25, -640.5)]  # zero, float64 offset path, exact offset
G = golden("costs_v0")


def _random_map(seed: int, origin=(0.0, 0.0), holes: bool = True) -> vp.ElevationMap:
    """Rough terrain with rocks, scattered unknown cells and unknown blobs."""
    rng = np.random.default_rng(seed)
    nx, ny = int(rng.integers(60, 140)), int(rng.integers(40, 90))
    h = rng.normal(0.0, 0.03, (nx, ny))
    for _ in range(6):  # rocks
        cx, cy, r = rng.integers(0, nx), rng.integers(0, ny), rng.integers(3, 12)
        ii, jj = np.mgrid[:nx, :ny]
        h += rng.uniform(0.05, 0.3) * np.exp(-((ii - cx) ** 2 + (jj - cy) ** 2) / (2.0 * r * r))
    if holes:
        h[rng.random(h.shape) < 0.03] = np.nan
        for _ in range(3):
            x0, y0 = rng.integers(0, nx - 8), rng.integers(0, ny - 8)
            h[x0 : x0 + rng.integers(2, 8), y0 : y0 + rng.integers(2, 8)] = np.nan
    return vp.ElevationMap(h.astype(np.float32), float(rng.choice([0.01, 0.02, 0.03])), origin=origin)


def _random_batch(m: vp.ElevationMap, K: int, H: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Poses spread over the map and 15 cm beyond its edges, any heading, roll/pitch up to ~70 deg
    (some past the 60 deg limit); throttle of both signs (reversing flips the steep-face probes)."""
    g = torch.Generator().manual_seed(seed)
    x0, x1, y0, y1 = m.bounds
    poses = torch.zeros(K, H, 6, dtype=torch.float64)
    poses[..., 0] = x0 - 0.15 + torch.rand(K, H, generator=g, dtype=torch.float64) * (x1 - x0 + 0.3)
    poses[..., 1] = y0 - 0.15 + torch.rand(K, H, generator=g, dtype=torch.float64) * (y1 - y0 + 0.3)
    poses[..., 2] = 0.11 + 0.05 * torch.randn(K, H, generator=g, dtype=torch.float64)
    poses[..., 3:5] = 0.45 * torch.randn(K, H, 2, generator=g, dtype=torch.float64)
    poses[..., 5] = (torch.rand(K, H, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    actions = torch.rand(K, H, 2, generator=g) * 2 - 1
    actions[: K // 4, :, 0] = actions[: K // 4, :, 0].abs() * 0.1  # some below the stuck / moving gates
    # float32 poses from float64 world values (a far origin: what a model would hand over)
    return poses.float(), actions


def _state(m: vp.ElevationMap, seed: int) -> vp.State:
    rng = np.random.default_rng(seed)
    x0, x1, y0, y1 = m.bounds
    pose = np.array(
        [rng.uniform(x0, x1), rng.uniform(y0, y1), 0.11, 0.0, 0.0, rng.uniform(-math.pi, math.pi)]
    )
    s = vp.State.at_rest(pose)
    acts = s.actions.copy()
    acts[-1] = rng.uniform(-1, 1, 2)  # the control term measures from the last command
    return vp.State(pose=s.pose, poses=s.poses, actions=acts, time=s.time)


def _context(m, state, goal):
    return costs.CostContext(goal=goal, map=m, state=state, bounds=m.bounds)


def _check(key, value):
    """``value`` (tensor or array) against the golden output recorded under ``key``."""
    _close(value, G.expect(key, value), key)


def _check_keys(key, names):
    """The same names (dict keys: terms, reasons) as recorded."""
    assert sorted(names) == sorted(G.expect(key, np.array(sorted(names), dtype=str)).tolist()), key


def _close(a, b, what):
    a, b = torch.as_tensor(a), torch.as_tensor(b)
    assert a.shape == b.shape, what
    if a.dtype == torch.bool:
        assert torch.equal(a, b), what
    else:
        torch.testing.assert_close(a, b, rtol=RTOL, atol=ATOL, msg=what)


TERMS = ("GoalCost", "RolloverCost", "StuckCost", "HighCentreCost", "SteepFaceCost", "MapCost", "ControlCost")


def _terms(**kw):
    """The default term set with the given parameters per class name."""
    return [getattr(costs, name)(**kw.get(name, {})) for name in TERMS]


@pytest.mark.parametrize("seed", range(6))
def test_every_term_and_the_sum_match_the_reference_on_random_maps(seed):
    m = _random_map(seed, ORIGINS[seed % 3], holes=seed != 4)  # seed 4: no unknown cell at all
    state = _state(m, seed)
    goal = vp.Goal(float(np.mean(m.bounds[:2])), float(np.mean(m.bounds[2:])))
    cn = _context(m, state, goal)
    # a few term settings (negative map margin: the known-mask path that checks the map edge too)
    params = [{}, {"MapCost": {"margin": -0.03, "unknown_weight": 2.0}, "SteepFaceCost": {"soft_deg": 5.0}}]
    for i, kw in enumerate(params):
        terms = _terms(**kw)
        for K, H in ((96, 12), (1, 20)):
            poses, actions = _random_batch(m, K, H, seed * 10 + K)
            case = f"terms/s{seed}/p{i}/K{K}"
            for term in terms:  # each term called on its own (its own map query)
                _check(f"{case}/{term.name}/alone", term(poses, actions, cn))
                raw, hard = term.evaluate(poses, actions, cn)
                _check(f"{case}/{term.name}/raw", raw)
                assert (hard is not None) == bool(G.expect(f"{case}/{term.name}/has_bool", hard is not None))
                if hard is not None:
                    _check(f"{case}/{term.name}/bool", hard)
            a = costs.CostFunction(terms)(poses, actions, cn)
            _check(f"{case}/total", a.total)
            _check(f"{case}/infeasible", a.infeasible)
            _check_keys(f"{case}/term_names", a.terms)
            _check_keys(f"{case}/reason_names", a.reasons)
            for k in a.terms:
                _check(f"{case}/term/{k}", a.terms[k])
            for k in a.reasons:
                _check(f"{case}/reason/{k}", a.reasons[k])
    # the random batches exercise what they should: off-map and unknown probes, reversing, rollover
    assert bool(a.infeasible.any()) or K == 1


def test_term_subsets_custom_terms_and_non_finite_poses_match_the_reference():
    m = _random_map(11, (0.37, -0.11))
    state = _state(m, 11)
    cn = _context(m, state, vp.Goal(*m.bounds[::2]))
    poses, actions = _random_batch(m, 64, 10, 3)
    poses[5, 3] = float("nan")  # a broken model's sample: scored on the current pose, infeasible
    poses[9, :, 0] = float("inf")

    class Wobble(costs.CostTerm):  # a user term on the plain tensors
        name = "wobble"

        def evaluate(self, poses, actions, ctx):
            return actions[..., 1].diff(dim=-1).abs().sum(-1), None

    subsets = [
        ["MapCost"],
        ["SteepFaceCost", "HighCentreCost"],
        ["MapCost", "SteepFaceCost"],  # map's points first: the shared layout orders them differently
        ["RolloverCost", "GoalCost"],
    ]
    for names in subsets:
        case = "subsets/" + "+".join(names)
        a = costs.CostFunction([getattr(costs, n)() for n in names] + [Wobble(0.3)])(poses, actions, cn)
        _check(f"{case}/total", a.total)
        _check_keys(f"{case}/reason_names", a.reasons)
        assert "non_finite" in a.reasons
        _check_keys(f"{case}/term_names", a.terms)
        for k in a.terms:
            _check(f"{case}/term/{k}", a.terms[k])


def test_map_queries_match_the_reference():
    for seed, origin in enumerate(ORIGINS):
        m = _random_map(20 + seed, origin)
        grid = MapGrid.from_map(m)
        g = torch.Generator().manual_seed(seed)
        x0, x1, y0, y1 = m.bounds
        xy = torch.stack(
            [
                x0 - 0.2 + torch.rand(7, 300, generator=g) * (x1 - x0 + 0.4),
                y0 - 0.2 + torch.rand(7, 300, generator=g) * (y1 - y0 + 0.4),
            ],
            -1,
        )
        case = f"queries/s{seed}"
        lx, ly = local_xy(grid, xy[..., 0].contiguous(), xy[..., 1].contiguous())
        want_h = G.expect(f"{case}/height", vp.terrain.height_at(m, xy))  # old height_at
        for work in (None, Workspace()):
            h, known = bilinear_local(grid, lx, ly, known_rows=slice(0, 7), work=work)
            _close(h, want_h, "height")
            inside = (lx >= 0) & (lx <= grid.shape[0] * grid.resolution) & (ly >= 0)
            inside &= ly <= grid.shape[1] * grid.resolution
            _check(f"{case}/known", inside & known)  # old known_at: inside the map and measured
        _close(vp.terrain.height_at(m, xy), want_h, "height_at")
        yaw = torch.rand(7, 300, generator=g) * 6.0
        for i, a in enumerate(terrain_attitude(m, xy, yaw, vp.RobotSpec.v4w(), 0.11)):
            _check(f"{case}/attitude{i}", a)
    with pytest.raises(ValueError, match="non-finite"):
        terrain_attitude(m, torch.full((2, 2), float("nan")), torch.zeros(2), vp.RobotSpec.v4w(), 0.11)


def test_kinematic_rollout_and_noise_match_the_reference():
    robot = vp.RobotSpec.v4w()
    for seed, origin in enumerate(ORIGINS):
        m = _random_map(30 + seed, origin)
        state = _state(m, seed)
        a = torch.rand(128, 15, 2, generator=torch.Generator().manual_seed(seed)) * 2 - 1
        dyn = KinematicDynamics()
        for _ in range(2):  # the second call reuses the workspace buffers
            _check(f"kinematic/s{seed}/rollout", dyn.rollout(state, a, m))
        _check(f"kinematic/s{seed}/rollout_K1", dyn.rollout(state, a[:1], m))
        g = torch.Generator().manual_seed(100 + seed)
        xy0, yaw0 = torch.rand(128, 2, generator=g), torch.rand(128, generator=g) * 6
        for i, u in enumerate(planar_rollout(xy0, yaw0, a, robot)):
            _check(f"kinematic/s{seed}/planar{i}", u)
    for j, kw in enumerate(({}, {"K": 300, "H": 35, "smoothing": 0.9}, {"noise": "gaussian"}, {"H": 1})):
        new = MPPI(seed=5, **kw)
        for n in range(3):
            _check(f"noise/{j}/{n}", new.sample_noise())


@pytest.mark.parametrize("origin", ORIGINS[:2])
def test_a_kinematic_mppi_plan_sequence_matches_the_reference(origin):
    """Same seed, same map, same states: the same plans (warm starts included) to ~1e-5."""
    m = _random_map(40, origin)
    x0, x1, y0, y1 = m.bounds
    goal = vp.Goal(x1 - 0.2, 0.5 * (y0 + y1))
    v1 = costs.CostFunction(costs.default_costs("v1"))  # the set the golden outputs were scored with
    new = MPPIPlanner(KinematicDynamics(), v1, map=m, K=256, H=20, seed=7)
    starts = [
        vp.State.at_rest(np.array([x0 + 0.3, 0.5 * (y0 + y1), 0.11, 0.0, 0.0, 0.0])),
        vp.State.at_rest(np.array([x0 + 0.05, y1 - 0.04, 0.11, 0.0, 0.0, 2.5])),  # at the edge, facing off it
    ]
    for i, state in enumerate(starts):
        new.reset()
        for step in range(4):
            a = new.plan(state, goal)
            case = f"plans/o{origin[0]}/start{i}/step{step}"
            np.testing.assert_allclose(
                a.actions, G.expect(f"{case}/actions", a.actions), rtol=0, atol=1e-5, err_msg=case
            )
            np.testing.assert_allclose(
                a.poses, G.expect(f"{case}/poses", a.poses), rtol=0, atol=1e-5, err_msg=case
            )
            assert a.cost == pytest.approx(float(G.expect(f"{case}/cost", a.cost)), rel=1e-5, abs=1e-5)
            _check_keys(f"{case}/cost_names", a.info.costs)
            for k, v in a.info.costs.items():
                assert v == pytest.approx(float(G.expect(f"{case}/costs/{k}", v)), rel=1e-5, abs=1e-5), k
            flags = [str(f) for f in (a.info.fallback, a.info.infeasible, a.info.n_infeasible)]
            assert flags == G.expect(f"{case}/flags", np.array(flags, dtype=str)).tolist(), case
            # move along the plan (the next solve warm-starts from the shifted one)
            p = a.poses[0]
            state = vp.State.at_rest(np.array([p[0], p[1], 0.11, 0.0, 0.0, p[5]]))


def test_reused_buffers_work_in_and_out_of_inference_mode_and_under_autograd():
    """The shared query keeps scratch buffers between calls: inference-mode buffers cannot be written
    outside it, and out= kernels do not differentiate; both cases fall back correctly."""
    m = _random_map(50, (0.37, -0.11))
    state = _state(m, 50)
    cn = _context(m, state, vp.Goal(*m.bounds[::2]))
    poses, actions = _random_batch(m, 64, 10, 50)  # K * H >= 512: the buffers are used
    fn = costs.CostFunction(costs.default_costs("v1"))
    with torch.inference_mode():
        first = fn(poses, actions, cn).total
    want = G.expect("buffers/total", first)
    _close(first, want, "inference mode")
    _close(fn(poses, actions, cn).total, want, "then outside it")
    with torch.inference_mode():
        _close(fn(poses, actions, cn).total, want, "and inside again")
    assert len(fn._work._bufs) > 0  # the buffers were in use (one set per mode)
    p = poses.clone().requires_grad_(True)
    got = fn(p, actions, cn).total
    _close(got.detach(), want, "under autograd")
    got[~fn(p, actions, cn).infeasible].sum().backward()  # the terrain terms differentiate through x, y
    assert p.grad is not None and bool(torch.isfinite(p.grad).all()) and bool((p.grad[..., :2] != 0).any())
    dyn, grid = KinematicDynamics(), MapGrid.from_map(m)
    xy = torch.rand(5, 2, generator=torch.Generator().manual_seed(50)) + torch.tensor([0.5, 0.2])
    for _ in range(2):
        z, roll, pitch = terrain_attitude(grid, xy, torch.zeros(5), dyn.robot, 0.11)
        _check("buffers/attitude_z", z)


def test_a_probing_term_on_its_own_refuses_non_finite_poses_as_before():
    m = _random_map(60)
    cn = _context(m, _state(m, 60), vp.Goal(*m.bounds[::2]))
    poses, actions = _random_batch(m, 4, 5, 60)
    poses[1, 2, 0] = float("nan")
    for term in _terms()[3:6]:  # high_centre, steep_face, map: they read the map
        with pytest.raises(ValueError, match="non-finite"):
            term.evaluate(poses, actions, cn)
