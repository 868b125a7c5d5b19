"""VertiCoder Dynamics: the optimised batched rollout against the plain reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import vertiplan as vp
from vertiplan.dynamics import Dynamics
from vertiplan.machine import native_bf16
from vertiplan.models.heads import FKD
from vertiplan.models.swae import SWAEConfig
from vertiplan.models.verticoder import VertiCoder, VertiCoderConfig
from vertiplan.models.verticoder_dynamics import (
    BF16_TOLERANCE_M,
    VerticoderDynamics,
    flops_per_step,
    mkldnn_fused_ops_available,
)

torch.set_num_threads(1)
STATS = {"delta_scale": [0.08, 0.02, 0.02, 0.05, 0.05, 0.08]}
# optimised fp32 vs reference: same math in another order (fused BN, ctx-only last layer, matmul
# attention, deltas not recomputed from poses) -> float32 rounding only
FP32_TOL = 1e-4


def make_fkd(ordering: str = "sequential", small: bool = True, seed: int = 0) -> FKD:
    torch.manual_seed(seed)
    if small:
        cfg = VertiCoderConfig(
            d_model=32, n_heads=4, d_ff=64, n_layers=2, ordering=ordering,
            swae=SWAEConfig(latent_dim=32, channels=(8, 8, 16, 16, 16)),
        )  # fmt: skip
    else:
        cfg = VertiCoderConfig(ordering=ordering)
    v = VertiCoder(cfg, stats=STATS)
    for m in v.swae.modules():  # non-trivial BatchNorm statistics, so BN folding is exercised
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 2.0)
    fkd = FKD(v, frozen=True)
    with torch.no_grad():  # a head that actually moves the robot forward, so patches change
        fkd.head.net[-1].bias.copy_(torch.tensor([0.6, 0.0, 0.0, 0.0, 0.0, 0.1]))
    return fkd.eval()


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(0)
    heights = (rng.random((160, 100)) * 0.15).astype(np.float32)
    heights[60:80, 40:60] += 0.2  # a rock
    m = vp.ElevationMap(heights, 0.01)
    t = np.arange(20)
    poses = np.zeros((20, 6))
    poses[:, 0] = 0.4 + 0.02 * t
    poses[:, 1] = 0.5 + 0.002 * t
    poses[:, 2] = 0.1 + 0.001 * t
    poses[:, 3] = 0.02 * np.sin(t)
    poses[:, 4] = -0.03
    poses[:, 5] = 0.05 + 0.005 * t
    acts = np.stack([np.full(20, 0.4), 0.1 * np.cos(t)], -1)
    state = vp.State(pose=poses[-1], poses=poses, actions=acts)
    g = torch.Generator().manual_seed(1)
    actions = torch.rand(6, 8, 2, generator=g) * 2 - 1
    return m, state, actions


@pytest.mark.parametrize(
    "ordering,attention,fused,chunk",
    [
        ("sequential", "sdpa", None, None),
        ("interleaved", "sdpa", None, None),
        ("sequential", "matmul", None, None),
        ("interleaved", "matmul", None, 4),  # K=6 in chunks of 4 + 2
        ("sequential", "matmul", False, 4),  # the portable (non-oneDNN) path, as on CUDA
        ("sequential", "sdpa", False, None),
    ],
)
def test_optimised_matches_reference_fp32(scene, ordering, attention, fused, chunk):
    m, state, actions = scene
    fkd = make_fkd(ordering)
    dyn = VerticoderDynamics(
        fkd.backbone, fkd.head, dtype="fp32", attention=attention, fused=fused, chunk=chunk
    )
    assert dyn.fused == (mkldnn_fused_ops_available(dyn.device) if fused is None else fused)
    assert isinstance(dyn, Dynamics) and dyn.name == "verticoder"
    out = dyn.rollout(state, actions, m)
    ref = dyn.reference_rollout(state, actions, m)
    # building the fast path (pre-cast, pre-scaled weights) must leave the model's weights untouched
    for k, t in fkd.backbone.state_dict().items():
        assert torch.equal(t, dyn.backbone.state_dict()[k]), k
    assert out.shape == (6, 8, 6) and out.dtype == torch.float32 and torch.isfinite(out).all()
    assert (out - ref).abs().max() < FP32_TOL
    # the rollout really moves and depends on the actions (not a constant)
    assert (out[:, -1, 0] - state.pose[0]).min() > 0.1
    assert out[:, -1].std(0).max() > 1e-3


def test_default_architecture_matches_reference_and_first_step_is_fkd(scene):
    m, state, actions = scene
    fkd = make_fkd(small=False)
    dyn = fkd.dynamics(dtype="fp32")
    a = actions[:3, :4]
    out = dyn.rollout(state, a, m)
    assert (out - dyn.reference_rollout(state, a, m)).abs().max() < FP32_TOL
    # step 0 == FKD.forward on the window built from the State (CONTRACT window alignment)
    poses = torch.as_tensor(state.poses, dtype=torch.float32)
    patches, _ = vp.terrain.extract_patches(m, poses)
    deltas = torch.cat([torch.zeros(1, 6), vp.geometry.pose_delta(poses[:-1], poses[1:])])
    win_actions = torch.cat([torch.as_tensor(state.actions[1:], dtype=torch.float32)[None].expand(3, 19, 2),
                             a[:, :1]], 1)  # fmt: skip
    with torch.no_grad():
        first = fkd(
            patches.expand(3, 20, 40, 40), deltas.expand(3, 20, 6), win_actions, poses[-1].expand(3, 6)
        )
    assert (out[:, 0] - first).abs().max() < FP32_TOL


def test_deterministic_and_samples_independent(scene):
    m, state, actions = scene
    dyn = make_fkd().dynamics(dtype="fp32")
    a = dyn.rollout(state, actions, m)
    assert torch.equal(a, dyn.rollout(state, actions, m))
    single = dyn.rollout(state, actions[2:3], m)  # no leakage across the K samples
    assert (single[0] - a[2]).abs().max() < 1e-5


@pytest.mark.parametrize("fused", [None, False])
def test_bf16_close_to_fp32(scene, fused):
    m, state, actions = scene
    fkd = make_fkd(small=False)
    a = actions[:, :8]
    fp32 = fkd.dynamics(dtype="fp32").rollout(state, a, m)
    bf16 = VerticoderDynamics(fkd.backbone, fkd.head, dtype="bf16", fused=fused, chunk=4).rollout(state, a, m)
    assert bf16.dtype == torch.float32 and torch.isfinite(bf16).all()
    assert (bf16[..., :3] - fp32[..., :3]).abs().max() < BF16_TOLERANCE_M


def test_off_map_rollout_stays_finite(scene):
    m, _, _ = scene
    state = vp.State.at_rest([1.55, 0.95, 0.0, 0.0, 0.0, 0.7])  # at the map corner
    out = make_fkd().dynamics(dtype="fp32").rollout(state, torch.ones(4, 10, 2), m)
    assert torch.isfinite(out).all() and out.shape == (4, 10, 6)


def test_bad_inputs_rejected(scene):
    m, state, actions = scene
    dyn = make_fkd().dynamics(dtype="fp32")
    with pytest.raises(ValueError, match=r"shape \(K, H, 2\)"):
        dyn.rollout(state, actions[..., :1], m)
    with pytest.raises(ValueError, match=r"shape \(K, H, 2\)"):
        dyn.rollout(state, actions[0], m)
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        dyn.rollout(state, actions * 3, m)
    nan = actions.clone()
    nan[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        dyn.rollout(state, nan, m)
    short = vp.State(pose=state.pose, poses=state.poses[-10:], actions=state.actions[-10:])
    with pytest.raises(ValueError, match="history has 10 steps"):
        dyn.rollout(short, actions, m)
    with pytest.raises(ValueError, match="map must be"):
        dyn.rollout(state, actions, m.heights)
    with pytest.raises(ValueError, match="state must be"):
        dyn.rollout(state.poses, actions, m)
    with pytest.raises(ValueError, match="dtype"):
        VerticoderDynamics(dyn.backbone, dyn.head, dtype="fp8")
    with pytest.raises(ValueError, match="chunk"):
        VerticoderDynamics(dyn.backbone, dyn.head, chunk=0)


def test_flops_estimate():
    fkd = make_fkd(small=False)
    opt = flops_per_step(fkd.backbone, fkd.head, 256)
    ref = flops_per_step(fkd.backbone, fkd.head, 256, optimised=False)
    assert flops_per_step(fkd.backbone, fkd.head, 512) == pytest.approx(2 * opt)
    # paper sizes: ~0.1 GFLOP per sample-step optimised (transformer ~0.085, one SWAE patch ~0.023)
    assert 0.08e9 < opt / 256 < 0.14e9
    assert ref > 3 * opt
    assert fkd.dynamics().flops_per_step(256) == opt


def test_auto_dtype_follows_the_cpu():
    dyn = make_fkd().dynamics()
    assert dyn.dtype == ("bf16" if native_bf16() else "fp32")
    assert make_fkd().dynamics(dtype="fp32").dtype == "fp32"
