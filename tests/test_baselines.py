"""E2E, TAL and WM-VCT baselines: shapes, sizes, batched finite rollouts on real terrain, TAL's
terrain attention, WM-VCT's kinematics, checkpoint round trip, and that training reduces the loss."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from _tal_windows import TALWindows

import vertiplan as vp
from vertiplan.dynamics import Dynamics
from vertiplan.models.baselines_common import build_baseline, load_baseline
from vertiplan.models.checkpoint import save_checkpoint
from vertiplan.models.e2e import E2E, E2EConfig
from vertiplan.models.kinematic import KinematicDynamics
from vertiplan.models.resnet import ResNet
from vertiplan.models.tal import TAL, tal_inputs
from vertiplan.models.wmvct import WMVCT
from vertiplan.terrain import extract_patches

STATS = {"delta_scale": [0.1, 0.02, 0.03, 0.05, 0.05, 0.12], "goal_scale": [1.5, 1.0]}


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def rocks() -> vp.ElevationMap:
    return vp.terrain.generate("rock_testbed", seed=2)


def moving_state(m: vp.ElevationMap) -> vp.State:
    """A State driving along +x at 0.5 m/s on ``m`` (poses from the kinematic model on the terrain)."""
    kd = KinematicDynamics()
    start = vp.State.at_rest([0.5, 0.6, 0.2, 0.0, 0.0, 0.05])
    acts = torch.tensor([0.5, 0.1]).repeat(1, 20, 1)
    poses = kd.rollout(start, acts, m)[0].double().numpy()
    return vp.State(pose=poses[-1], poses=poses, actions=acts[0].double().numpy(), time=2.0)


def synthetic_batch(B: int = 16, seed: int = 0, m: vp.ElevationMap | None = None) -> dict[str, torch.Tensor]:
    """A WindowDataset-shaped batch (CONTRACT.md keys) with consistent poses / deltas / patches."""
    g = torch.Generator().manual_seed(seed)
    m = m if m is not None else vp.terrain.generate("rock_testbed", seed=5)
    kd = KinematicDynamics()
    starts = torch.rand(B, 2, generator=g) * torch.tensor([1.5, 0.5]) + torch.tensor([0.5, 0.4])
    actions = torch.rand(B, 21, 2, generator=g) * torch.tensor([0.8, 2.0]) + torch.tensor([0.1, -1.0])
    traj = []
    for b in range(B):  # building the fixture, not the code under test
        st = vp.State.at_rest([float(starts[b, 0]), float(starts[b, 1]), 0.2, 0.0, 0.0, 0.0])
        traj.append(kd.rollout(st, actions[b : b + 1], m)[0])
    traj = torch.stack(traj)  # (B, 21, 6): p_{t-19} .. p_{t+1}
    traj[..., 3:5] += 0.02 * torch.randn(B, 21, 2, generator=g)  # not purely kinematic
    poses, nxt = traj[:, :20], traj[:, 20]
    prev = torch.cat([poses[:, :1], poses[:, :-1]], 1)
    deltas = vp.geometry.pose_delta(prev, poses)
    patches, _ = extract_patches(m, poses)
    next_patch, _ = extract_patches(m, nxt)
    window, offset = tal_inputs(m, poses[:, -1])
    return {
        "patches": patches,
        "poses": poses,
        "deltas": deltas,
        "actions": actions[:, :20],
        "target_delta": vp.geometry.pose_delta(poses[:, -1], nxt),
        "next_pose": nxt,
        "next_patch": next_patch,
        "goal": torch.rand(B, 2, generator=g) * 2 - 1,
        "target_action": actions[:, 19],
        "tal_window": window,
        "tal_offset": offset,
    }


def test_resnet_sizes():
    assert sum(p.numel() for p in ResNet(18, 1, 64).parameters()) == 11_170_240
    assert ResNet(18, 1, 16)(torch.zeros(3, 1, 40, 40)).shape == (3, 128)
    assert ResNet(50, 1, 8)(torch.zeros(2, 1, 40, 40)).shape == (2, 256)
    with pytest.raises(ValueError, match="depth"):
        ResNet(19)
    with pytest.raises(ValueError, match="expects"):
        ResNet(18, 1, 16)(torch.zeros(2, 3, 40, 40))


def test_e2e_parameter_counts_match_the_paper_size_and_the_slim_default():
    n18 = sum(p.numel() for p in E2E(E2EConfig(width=64)).parameters())
    n50 = sum(p.numel() for p in E2E(E2EConfig(depth=50, width=64)).parameters())
    slim = sum(p.numel() for p in E2E().parameters())
    assert abs(n18 / 11.47e6 - 1) < 0.05  # paper Table I: E2E-18 11.47 M
    assert abs(n50 / 26.42e6 - 1) < 0.08  # paper Table I: E2E-50 26.42 M
    assert slim < 1.5e6  # shipped slim default: < 3 MB in fp16


@pytest.mark.parametrize("task,shape", [("fkd", (6,)), ("ikd", (2,)), ("bc", (2,)), ("pr", (40, 40))])
def test_e2e_tasks_shapes_and_loss(task, shape):
    batch = synthetic_batch(4)
    model = E2E.from_stats(STATS, task=task).eval()
    args = model._inputs(batch)
    out = model.predict(*args)
    assert out.shape == (4, *shape) and torch.isfinite(out).all()
    if task in ("ikd", "bc"):
        assert out.abs().max() <= 1.0
        # IKD / BC must not see a_t: changing it changes nothing
        b2 = dict(batch, actions=batch["actions"].clone())
        b2["actions"][:, -1] = -b2["actions"][:, -1]
        torch.testing.assert_close(model.predict(*model._inputs(b2)), out)
    loss, logs = model.loss(batch)
    assert loss.ndim == 0 and torch.isfinite(loss) and f"{task}_mse" in logs


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="task"):
        E2EConfig(task="xyz")
    with pytest.raises(ValueError, match="delta_scale"):
        E2E.from_stats({"other": 1})
    batch = synthetic_batch(2)
    del batch["next_pose"]
    with pytest.raises(ValueError, match="next_pose"):
        TAL().loss(batch)
    with pytest.raises(ValueError, match=r"batch\['patches'\] must have shape"):
        E2E().loss(dict(batch, patches=torch.zeros(2, 40, 40)))
    with pytest.raises(ValueError, match="only the FKD"):
        E2E(E2EConfig(task="bc")).dynamics()


MODELS = {
    "e2e": lambda: E2E.from_stats(STATS),
    "tal": lambda: TAL.from_stats(STATS),
    "wmvct": lambda: WMVCT.from_stats(STATS),
}


@pytest.mark.parametrize("name", sorted(MODELS))
def test_rollouts_are_finite_batched_and_deterministic(name, rocks):
    torch.manual_seed(0)
    dyn = MODELS[name]().dynamics("cpu")
    assert isinstance(dyn, Dynamics) and dyn.name == name
    state = moving_state(rocks)
    g = torch.Generator().manual_seed(1)
    actions = torch.rand(8, 6, 2, generator=g) * 2 - 1
    full = dyn.rollout(state, actions, rocks)
    assert full.shape == (8, 6, 6) and full.dtype == torch.float32 and torch.isfinite(full).all()
    one = dyn.rollout(state, actions[:1], rocks)
    torch.testing.assert_close(one[0], full[0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(dyn.rollout(state, actions, rocks), full, atol=0, rtol=0)
    # different action sequences give different futures (the model uses its actions)
    assert (full[0] - full[1]).abs().max() > 1e-4
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        dyn.rollout(state, actions * 3, rocks)


def test_tal_attention_gate_depends_on_the_map_offset(rocks):
    torch.manual_seed(0)
    tal = TAL.from_stats(STATS).eval()
    o1 = torch.tensor([[0.0, 0.0, 0.0, 1.0]])
    o2 = torch.tensor([[0.8, -0.5, 1.0, 0.0]])
    g1, g2 = tal.gate(o1), tal.gate(o2)
    assert g1.shape == (1, tal.config.features) and ((g1 > 0) & (g1 < 1)).all()
    assert (g1 - g2).abs().max() > 1e-3
    # the offset is the robot's place in its snapped, world-aligned window
    cfg = tal.config
    pose = torch.tensor([[2 * cfg.snap, 2 * cfg.snap, 0.2, 0.0, 0.0, 0.3]])
    window, off = tal_inputs(rocks, pose, cfg)
    assert window.shape == (1, cfg.cells, cfg.cells)
    torch.testing.assert_close(off, torch.tensor([[0.0, 0.0, math.sin(0.3), math.cos(0.3)]]))
    moved = pose + torch.tensor([[0.1 * cfg.snap, -0.2 * cfg.snap, 0, 0, 0, 0]])
    w2, off2 = tal_inputs(rocks, moved, cfg)
    torch.testing.assert_close(w2, window)  # same snapped window ...
    torch.testing.assert_close(off2[:, :2], torch.tensor([[0.2, -0.4]]))  # ... different offset
    # and the prediction changes with the offset alone
    att, delta = pose[:, 3:5], torch.zeros(1, 6)
    a = torch.tensor([[0.5, 0.2]])
    out1 = torch.cat(tal(window, off, att, delta, a), -1)
    out2 = torch.cat(tal(window, off2, att, delta, a), -1)
    assert (out1 - out2).abs().max() > 1e-4


def test_tal_windows_dataset_adds_the_inputs(rocks):
    batch = synthetic_batch(3, m=rocks)
    base = [{k: v[i] for k, v in batch.items() if not k.startswith("tal_")} for i in range(3)]
    ds = TALWindows(base, lambda i: rocks)
    s = ds[1]
    torch.testing.assert_close(s["tal_window"], batch["tal_window"][1])
    torch.testing.assert_close(s["tal_offset"], batch["tal_offset"][1])


def test_wmvct_planar_motion_is_the_kinematic_model(rocks):
    torch.manual_seed(0)
    dyn = WMVCT.from_stats(STATS).dynamics()
    state = moving_state(rocks)
    actions = torch.rand(5, 8, 2, generator=torch.Generator().manual_seed(3)) * 2 - 1
    learned = dyn.rollout(state, actions, rocks)
    kin = KinematicDynamics().rollout(state, actions, rocks)
    torch.testing.assert_close(learned[..., [0, 1, 5]], kin[..., [0, 1, 5]], atol=1e-6, rtol=0)


@pytest.mark.parametrize(
    "make",
    [
        lambda: E2E.from_stats(STATS),
        lambda: E2E.from_stats(STATS, task="ikd"),
        lambda: E2E.from_stats(STATS, task="bc"),
        lambda: E2E.from_stats(STATS, task="pr"),
        lambda: TAL.from_stats(STATS),
        lambda: WMVCT.from_stats(STATS),
    ],
    ids=["e2e-fkd", "e2e-ikd", "e2e-bc", "e2e-pr", "tal", "wmvct"],
)
def test_training_reduces_the_loss(make):
    torch.manual_seed(0)
    batch = synthetic_batch(16, seed=1)
    model = make().train()
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    losses = []
    for _ in range(20):
        loss, _ = model.loss(batch)  # train mode throughout: BatchNorm uses the batch statistics
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert all(map(math.isfinite, losses)) and losses[-1] < 0.5 * losses[0], losses


@pytest.mark.parametrize("name", sorted(MODELS))
def test_checkpoint_round_trip_is_exact(name, tmp_path, rocks):
    torch.manual_seed(0)
    model = MODELS[name]().eval()
    stem = tmp_path / name
    save_checkpoint(stem, model)
    loaded = load_baseline(stem, kind=name)
    assert type(loaded) is type(model)
    torch.testing.assert_close(loaded.delta_scale, torch.tensor(STATS["delta_scale"]))
    for (k, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), k
    state = moving_state(rocks)
    actions = torch.full((2, 4, 2), 0.3)
    torch.testing.assert_close(
        loaded.dynamics().rollout(state, actions, rocks), model.dynamics().rollout(state, actions, rocks)
    )
    other = "tal" if name != "tal" else "e2e"
    with pytest.raises(ValueError, match="kind"):
        load_baseline(stem, kind=other)
    with pytest.raises(ValueError, match="kind"):
        build_baseline({"kind": "nope", "config": {}})


def test_fp16_shipping_size_is_small(tmp_path):
    total = 0
    for name, make in MODELS.items():
        w, _ = save_checkpoint(tmp_path / name, make(), dtype="fp16")
        total += w.stat().st_size
    assert total < 4e6, total  # all three baselines together, bytes
    np.testing.assert_array_less(0, total)


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    from vertiplan.data.collect import collect

    root = tmp_path_factory.mktemp("bl_data")
    collect(
        root,
        minutes_rock=0.1,
        minutes_flat=0.0,
        workers=1,
        seed=0,
        episode_seconds=3.0,
        progress=False,
        test_fraction=0.0,
    )
    return root


def test_real_window_batches_train_every_baseline(tiny_dataset):
    from torch.utils.data import DataLoader

    from vertiplan.data import WindowDataset
    from vertiplan.data.format import terrain_map

    ds = WindowDataset(tiny_dataset, "train")
    tw = TALWindows(ds)  # maps from the samples' episodes
    s = tw[len(tw) // 2]
    window, offset = tal_inputs(terrain_map(ds.episodes[int(s["episode"])]), s["poses"][-1])
    torch.testing.assert_close(s["tal_window"], window)
    torch.testing.assert_close(s["tal_offset"], offset)
    batch = next(iter(DataLoader(tw, batch_size=16, shuffle=False)))
    for model in [E2E.from_stats(ds.stats, task=t) for t in ("fkd", "ikd", "bc", "pr")] + [
        TAL.from_stats(ds.stats),
        WMVCT.from_stats(ds.stats),
    ]:
        loss, logs = model.loss(batch)
        assert torch.isfinite(loss) and loss > 0, type(model).__name__
        loss.backward()
    torch.testing.assert_close(
        TAL.from_stats(ds.stats).delta_scale, ds.stats["delta_scale"].float().clamp_min(1e-4)
    )
