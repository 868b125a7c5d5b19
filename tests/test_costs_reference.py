"""The optimised cost terms, map queries, kinematic model, noise and MPPI against the frozen reference
(tests/reference/, the code before the shared map query): same inputs -> the same results.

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
from reference import costs_v0, grid_v0, kinematic_v0, mppi_v0

import vertiplan as vp
from vertiplan import costs
from vertiplan.models.kinematic import KinematicDynamics, planar_rollout
from vertiplan.planners.mppi import MPPI, MPPIPlanner
from vertiplan.terrain import MapGrid, terrain_attitude
from vertiplan.terrain.grid import Workspace, bilinear_local, local_xy

pytestmark = pytest.mark.usefixtures("one_thread")

RTOL, ATOL = 2e-6, 1e-6  # float32 roundoff (totals reach INFEASIBLE_COST = 1e6: rtol covers its ulp)
ORIGINS = [(0.0, 0.0), (0.37, -0.11), (1024.25, -640.5)]  # zero, float64 offset path, exact offset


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


def _contexts(m, state, goal):
    kw = dict(goal=goal, map=m, state=state, bounds=m.bounds)
    return costs.CostContext(**kw), costs_v0.CostContext(**kw)


def _close(a, b, what):
    a, b = torch.as_tensor(a), torch.as_tensor(b)
    assert a.shape == b.shape, what
    if a.dtype == torch.bool:
        assert torch.equal(a, b), what
    else:
        torch.testing.assert_close(a, b, rtol=RTOL, atol=ATOL, msg=what)


def _term_pairs(**kw):
    """(new, reference) term pairs, the default set with the given parameters per class name."""
    out = []
    for name in (
        "GoalCost",
        "RolloverCost",
        "StuckCost",
        "HighCentreCost",
        "SteepFaceCost",
        "MapCost",
        "ControlCost",
    ):
        args = kw.get(name, {})
        out.append((getattr(costs, name)(**args), getattr(costs_v0, name)(**args)))
    return out


@pytest.mark.parametrize("seed", range(6))
def test_every_term_and_the_sum_match_the_reference_on_random_maps(seed):
    m = _random_map(seed, ORIGINS[seed % 3], holes=seed != 4)  # seed 4: no unknown cell at all
    state = _state(m, seed)
    goal = vp.Goal(float(np.mean(m.bounds[:2])), float(np.mean(m.bounds[2:])))
    cn, cr = _contexts(m, state, goal)
    # a few term settings (negative map margin: the known-mask path that checks the map edge too)
    params = [{}, {"MapCost": {"margin": -0.03, "unknown_weight": 2.0}, "SteepFaceCost": {"soft_deg": 5.0}}]
    for kw in params:
        pairs = _term_pairs(**kw)
        for K, H in ((96, 12), (1, 20)):
            poses, actions = _random_batch(m, K, H, seed * 10 + K)
            for new, ref in pairs:  # each term called on its own (its own map query)
                _close(new(poses, actions, cn), ref(poses, actions, cr), f"{new.name} alone")
                rn, bn = new.evaluate(poses, actions, cn)
                rr, br = ref.evaluate(poses, actions, cr)
                _close(rn, rr, f"{new.name} raw")
                assert (bn is None) == (br is None) and (bn is None or torch.equal(bn, br)), new.name
            fn = costs.CostFunction([p[0] for p in pairs])
            fr = costs_v0.CostFunction([p[1] for p in pairs])
            a, b = fn(poses, actions, cn), fr(poses, actions, cr)
            _close(a.total, b.total, "total")
            _close(a.infeasible, b.infeasible, "infeasible")
            assert a.terms.keys() == b.terms.keys() and a.reasons.keys() == b.reasons.keys()
            for k in b.terms:
                _close(a.terms[k], b.terms[k], k)
            for k in b.reasons:
                _close(a.reasons[k], b.reasons[k], f"reason {k}")
    # the random batches exercise what they should: off-map and unknown probes, reversing, rollover
    assert bool(b.infeasible.any()) or K == 1


def test_term_subsets_custom_terms_and_non_finite_poses_match_the_reference():
    m = _random_map(11, (0.37, -0.11))
    state = _state(m, 11)
    cn, cr = _contexts(m, state, vp.Goal(*m.bounds[::2]))
    poses, actions = _random_batch(m, 64, 10, 3)
    poses[5, 3] = float("nan")  # a broken model's sample: scored on the current pose, infeasible
    poses[9, :, 0] = float("inf")

    class Wobble(costs.CostTerm):  # a user term on the plain tensors
        name = "wobble"

        def evaluate(self, poses, actions, ctx):
            return actions[..., 1].diff(dim=-1).abs().sum(-1), None

    class Wobble0(costs_v0.CostTerm):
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
        new = [getattr(costs, n)() for n in names] + [Wobble(0.3)]
        ref = [getattr(costs_v0, n)() for n in names] + [Wobble0(0.3)]
        a = costs.CostFunction(new)(poses, actions, cn)
        b = costs_v0.CostFunction(ref)(poses, actions, cr)
        _close(a.total, b.total, f"{names} total")
        assert a.reasons.keys() == b.reasons.keys() and "non_finite" in a.reasons
        for k in b.terms:
            _close(a.terms[k], b.terms[k], f"{names} {k}")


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
        lx, ly = local_xy(grid, xy[..., 0].contiguous(), xy[..., 1].contiguous())
        for work in (None, Workspace()):
            h, known = bilinear_local(grid, lx, ly, known_rows=slice(0, 7), work=work)
            _close(h, grid_v0.height_at(m, xy), "height")
            inside = (lx >= 0) & (lx <= grid.shape[0] * grid.resolution) & (ly >= 0)
            inside &= ly <= grid.shape[1] * grid.resolution
            _close(inside & known, grid_v0.known_at(m, xy), "known")
        _close(vp.terrain.height_at(m, xy), grid_v0.height_at(m, xy), "height_at")
        yaw = torch.rand(7, 300, generator=g) * 6.0
        for a, b in zip(
            terrain_attitude(m, xy, yaw, vp.RobotSpec.v4w(), 0.11),
            grid_v0.terrain_attitude(m, xy, yaw, vp.RobotSpec.v4w(), 0.11),
        ):
            _close(a, b, "attitude")
    with pytest.raises(ValueError, match="non-finite"):
        terrain_attitude(m, torch.full((2, 2), float("nan")), torch.zeros(2), vp.RobotSpec.v4w(), 0.11)


def test_kinematic_rollout_and_noise_match_the_reference():
    robot = vp.RobotSpec.v4w()
    for seed, origin in enumerate(ORIGINS):
        m = _random_map(30 + seed, origin)
        state = _state(m, seed)
        a = torch.rand(128, 15, 2, generator=torch.Generator().manual_seed(seed)) * 2 - 1
        dyn, ref = KinematicDynamics(), kinematic_v0.KinematicDynamics()
        for _ in range(2):  # the second call reuses the workspace buffers
            _close(dyn.rollout(state, a, m), ref.rollout(state, a, m), "rollout")
        _close(dyn.rollout(state, a[:1], m), ref.rollout(state, a[:1], m), "rollout K=1")
        xy0, yaw0 = torch.rand(128, 2), torch.rand(128) * 6
        for u, w in zip(
            planar_rollout(xy0, yaw0, a, robot), kinematic_v0.planar_rollout(xy0, yaw0, a, robot)
        ):
            _close(u, w, "planar")
    for kw in ({}, {"K": 300, "H": 35, "smoothing": 0.9}, {"noise": "gaussian"}, {"H": 1}):
        new, old = MPPI(seed=5, **kw), mppi_v0.MPPI(seed=5, **kw)
        for _ in range(3):
            _close(new.sample_noise(), old.sample_noise(), f"noise {kw}")


@pytest.mark.parametrize("origin", ORIGINS[:2])
def test_a_kinematic_mppi_plan_sequence_matches_the_reference(origin):
    """Same seed, same map, same states: the same plans (warm starts included) to ~1e-5."""
    m = _random_map(40, origin)
    x0, x1, y0, y1 = m.bounds
    goal = vp.Goal(x1 - 0.2, 0.5 * (y0 + y1))
    kw = dict(K=256, H=20, seed=7)
    new = MPPIPlanner(KinematicDynamics(), costs.CostFunction(costs.default_costs("v1")), map=m, **kw)
    ref = mppi_v0.MPPIPlanner(kinematic_v0.KinematicDynamics(), costs_v0.CostFunction(), map=m, **kw)
    starts = [
        vp.State.at_rest(np.array([x0 + 0.3, 0.5 * (y0 + y1), 0.11, 0.0, 0.0, 0.0])),
        vp.State.at_rest(np.array([x0 + 0.05, y1 - 0.04, 0.11, 0.0, 0.0, 2.5])),  # at the edge, facing off it
    ]
    for state in starts:
        new.reset()
        ref.reset()
        for step in range(4):
            a, b = new.plan(state, goal), ref.plan(state, goal)
            np.testing.assert_allclose(
                a.actions, b.actions, rtol=0, atol=1e-5, err_msg=f"actions, step {step}"
            )
            np.testing.assert_allclose(a.poses, b.poses, rtol=0, atol=1e-5, err_msg=f"poses, step {step}")
            assert a.cost == pytest.approx(b.cost, rel=1e-5, abs=1e-5)
            assert a.info.costs.keys() == b.info.costs.keys()
            for k in b.info.costs:
                assert a.info.costs[k] == pytest.approx(b.info.costs[k], rel=1e-5, abs=1e-5), k
            assert (a.info.fallback, a.info.infeasible, a.info.n_infeasible) == (
                b.info.fallback,
                b.info.infeasible,
                b.info.n_infeasible,
            )
            # move along the plan (the next solve warm-starts from the shifted one)
            p = a.poses[0]
            state = vp.State.at_rest(np.array([p[0], p[1], 0.11, 0.0, 0.0, p[5]]))


def test_reused_buffers_work_in_and_out_of_inference_mode_and_under_autograd():
    """The shared query keeps scratch buffers between calls: inference-mode buffers cannot be written
    outside it, and out= kernels do not differentiate; both cases fall back correctly."""
    m = _random_map(50, (0.37, -0.11))
    state = _state(m, 50)
    cn, cr = _contexts(m, state, vp.Goal(*m.bounds[::2]))
    poses, actions = _random_batch(m, 64, 10, 50)  # K * H >= 512: the buffers are used
    want = costs_v0.CostFunction()(poses, actions, cr).total
    fn = costs.CostFunction(costs.default_costs("v1"))
    with torch.inference_mode():
        _close(fn(poses, actions, cn).total, want, "inference mode")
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
    xy = torch.rand(5, 2) + torch.tensor([0.5, 0.2])
    for _ in range(2):
        z, roll, pitch = terrain_attitude(grid, xy, torch.zeros(5), dyn.robot, 0.11)
        _close(z, grid_v0.terrain_attitude(grid, xy, torch.zeros(5), dyn.robot, 0.11)[0], "attitude")


def test_a_probing_term_on_its_own_refuses_non_finite_poses_as_before():
    m = _random_map(60)
    cn, cr = _contexts(m, _state(m, 60), vp.Goal(*m.bounds[::2]))
    poses, actions = _random_batch(m, 4, 5, 60)
    poses[1, 2, 0] = float("nan")
    for new, ref in _term_pairs()[3:6]:  # high_centre, steep_face, map: they read the map
        with pytest.raises(ValueError, match="non-finite"):
            ref.evaluate(poses, actions, cr)
        with pytest.raises(ValueError, match="non-finite"):
            new.evaluate(poses, actions, cn)
