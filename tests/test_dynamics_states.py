"""The Dynamics protocol's per-sample start states (a list of K States): every model, real weights."""

import numpy as np
import pytest
import torch

import vertiplan as vp
from vertiplan.models.evaluate import ConstantVelocity
from vertiplan.models.kinematic import KinematicDynamics
from vertiplan.planners.global_planner import ModelEdgeScorer
from vertiplan.terrain import MapGrid, rest_height_of, terrain_attitude

pytestmark = pytest.mark.usefixtures("one_thread")


def _states(m, n, seed=0, moving=False):
    r = vp.RobotSpec.v4w()
    rng = np.random.default_rng(seed)
    xy = rng.uniform([0.5, 0.4], [2.5, 0.9], (n, 2))
    yaw = rng.uniform(-3.0, 3.0, n)
    z, roll, pitch = terrain_attitude(
        MapGrid.from_map(m), torch.tensor(xy, dtype=torch.float32), torch.tensor(yaw), r, rest_height_of(r)
    )
    out = []
    for i in range(n):
        pose = np.array([xy[i, 0], xy[i, 1], float(z[i]), float(roll[i]), float(pitch[i]), yaw[i]])
        s = vp.State.at_rest(pose)
        if moving:  # a history with motion in it (deltas and actions differ per sample)
            poses = np.array(s.poses)
            poses[:, 0] -= np.linspace(0.3, 0.0, poses.shape[0]) * np.cos(yaw[i])
            poses[:, 1] -= np.linspace(0.3, 0.0, poses.shape[0]) * np.sin(yaw[i])
            acts = np.tile([0.4 + 0.05 * i, 0.1 * (i % 3 - 1)], (poses.shape[0], 1))
            s = vp.State(pose=pose, poses=poses, actions=acts, time=2.0)
        out.append(s)
    return out


@pytest.mark.parametrize(
    "name", ["kinematic", "constant-velocity", "verticoder", "tal", "wmvct", "e2e", "verticoder-latent"]
)
def test_list_of_states_matches_one_rollout_per_state(name):
    m = vp.terrain.generate("rock_testbed", seed=3)
    if name == "kinematic":
        dyn = KinematicDynamics()
    elif name == "constant-velocity":
        dyn = ConstantVelocity()
    else:
        dyn = vp.models.load_default(name)
    states = _states(m, 5, moving=True)
    acts = torch.rand(5, 8, 2, generator=torch.Generator().manual_seed(1)) * 2 - 1
    both = dyn.rollout(states, acts, m)
    one = torch.cat([dyn.rollout(s, acts[i : i + 1], m) for i, s in enumerate(states)])
    assert both.shape == (5, 8, 6)
    # bf16 models batch with ~1e-3 m of rounding (as K = 1 against K = 5 from one state does)
    tol = 3e-3 if getattr(dyn, "dtype", "fp32") == "bf16" else 2e-4
    torch.testing.assert_close(both, one, atol=tol, rtol=0)
    assert (both[:, -1, :2] - both[0, -1, :2]).abs().max() > 0.1  # the starts really differ
    with pytest.raises(ValueError, match="one per sample"):
        dyn.rollout(states[:3], acts, m)
    with pytest.raises(ValueError, match=r"state\[1\]"):
        dyn.rollout([states[0], "nope", *states[2:]], acts, m)


def test_edge_scorer_batches_edges_into_one_call_with_the_same_scores():
    m = vp.terrain.generate("rock_testbed", seed=3)
    rng = np.random.default_rng(4)
    a = rng.uniform([0.4, 0.3], [2.6, 1.0], (12, 2))
    b = a + rng.normal(0, 0.3, (12, 2))
    for dyn in (KinematicDynamics(), vp.models.load_default("tal")):
        batched, single = ModelEdgeScorer(dyn), ModelEdgeScorer(dyn, batch=1)
        cb, hb = batched.score(m, a, b)
        cs, hs = single.score(m, a, b)
        assert batched.calls == 1 and single.calls == 12 and batched.edges == single.edges == 12
        np.testing.assert_array_equal(hb, hs)
        np.testing.assert_allclose(cb, cs, rtol=1e-4)
        assert np.ptp(cb / np.hypot(*(b - a).T)) > 0  # the scores are not all the same
