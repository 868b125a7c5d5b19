"""VertiCoder latent rollout (models/verticoder_latent.py) and its multi-step training."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import vertiplan as vp
from vertiplan.models.checkpoint import save_checkpoint
from vertiplan.models.swae import SWAEConfig
from vertiplan.models.verticoder import VertiCoder, VertiCoderConfig
from vertiplan.models.verticoder_latent import (
    LatentCell,
    LatentConfig,
    LatentDynamics,
    coarse_cropper,
    load_default,
    save_latent,
    state_window,
    window_ctx,
)
from vertiplan.terrain import MapGrid, extract_patches

pytestmark = pytest.mark.usefixtures("one_thread")

STATS = {"delta_scale": [0.1, 0.03, 0.03, 0.05, 0.05, 0.1]}


def _tiny_backbone(seed: int = 0) -> VertiCoder:
    torch.manual_seed(seed)
    cfg = VertiCoderConfig(
        d_model=32,
        n_heads=2,
        d_ff=64,
        n_layers=1,
        swae=SWAEConfig(latent_dim=32, channels=(8, 8, 16, 16, 32)),
    )
    return VertiCoder(cfg, stats=STATS).eval()


def _tiny_cell(seed: int = 1) -> LatentCell:
    torch.manual_seed(seed)
    return LatentCell(LatentConfig(d_ctx=32, hidden=48), stats=STATS).eval()


@pytest.fixture(scope="module")
def world():
    m = vp.terrain.generate("rock_testbed", seed=5)
    poses = np.array([[0.3 + 0.02 * i, 0.65, 0.05, 0.0, 0.02, 0.01 * i] for i in range(20)])
    acts = np.tile([[0.5, 0.1]], (20, 1))
    state = vp.State(pose=poses[-1], poses=poses, actions=acts)
    g = torch.Generator().manual_seed(3)
    actions = torch.rand(6, 7, 2, generator=g) * 2 - 1
    return m, state, actions


def test_rollout_shapes_finite_deterministic(world):
    m, state, actions = world
    dyn = LatentDynamics(_tiny_backbone(), _tiny_cell())
    a = dyn.rollout(state, actions, m)
    b = dyn.rollout(state, actions, m)
    assert a.shape == (6, 7, 6) and a.dtype == torch.float32
    assert torch.isfinite(a).all()
    assert torch.equal(a, b)
    assert set(dyn.last_timing) >= {"total_s", "ctx_s", "patches_s", "cell_s"}
    # samples do not interact: sample 2 alone gives the same poses as inside the batch
    one = dyn.rollout(state, actions[2:3], m)
    torch.testing.assert_close(one[0], a[2], atol=1e-5, rtol=0)
    # different actions, different poses (the actions reach the cell)
    assert not torch.allclose(a[0], a[1])


def test_rollout_latent_keeps_ctx_and_hidden_states(world):
    """rollout_latent gives rollout's poses bit for bit, the plan's ctx and h_1..h_H (what the
    failure head reads): h_1 is the cell's first step from h_0 = tanh(W ctx)."""
    m, state, actions = world
    dyn = LatentDynamics(_tiny_backbone(), _tiny_cell())
    poses, ctx, hidden = dyn.rollout_latent(state, actions, m)
    assert torch.equal(poses, dyn.rollout(state, actions, m))
    torch.testing.assert_close(ctx, dyn.context(state, m), atol=1e-6, rtol=0)
    assert hidden.shape == (6, 7, 48) and hidden.dtype == torch.float32 and torch.isfinite(hidden).all()
    assert not torch.allclose(hidden[0, -1], hidden[1, -1])  # per-sample states
    with pytest.raises(ValueError, match="one State"):
        dyn.rollout_latent([state] * 6, actions, m)


def test_rollout_is_the_trained_function(world):
    """The planner's rollout == the training path (window_ctx + LatentCell.unroll on extract_patches
    crops), so what the multi-step loss optimises is what the planner gets."""
    m, state, actions = world
    bb, cell = _tiny_backbone(), _tiny_cell()
    dyn = LatentDynamics(bb, cell)
    grid = MapGrid.from_map(m)
    with torch.no_grad():
        p, d, a, pose0, d_last = state_window(state, grid, 20, torch.device("cpu"))
        ctx = window_ctx(bb, p, d, a).expand(6, -1)
        nd0 = (d_last / cell.scale().double()).float()[None].expand(6, 6)
        ref, _ = cell.unroll(ctx, pose0[None].expand(6, 6), nd0, actions, coarse_cropper(grid, (20, 8)))
    torch.testing.assert_close(dyn.rollout(state, actions, m), ref.float(), atol=1e-5, rtol=0)


def test_ctx_ignores_the_current_action_and_uses_history(world):
    m, state, _ = world
    dyn = LatentDynamics(_tiny_backbone(), _tiny_cell())
    c1 = dyn.context(state, m)
    other = vp.State(pose=state.pose, poses=state.poses, actions=state.actions * 0.0)
    assert c1.shape == (32,)
    assert not torch.allclose(c1, dyn.context(other, m))  # history actions matter


def test_bf16_close_to_fp32(world):
    m, state, actions = world
    bb, cell = _tiny_backbone(), _tiny_cell()
    a = LatentDynamics(bb, cell, dtype="fp32").rollout(state, actions, m)
    b = LatentDynamics(bb, cell, dtype="bf16").rollout(state, actions, m)
    assert torch.isfinite(b).all()
    assert (a[..., :3] - b[..., :3]).abs().max() < 0.05


def test_bad_input_errors(world):
    m, state, actions = world
    dyn = LatentDynamics(_tiny_backbone(), _tiny_cell())
    with pytest.raises(ValueError, match="shape"):
        dyn.rollout(state, actions[0], m)
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        dyn.rollout(state, actions * 3, m)
    with pytest.raises(ValueError, match="non-finite"):
        dyn.rollout(state, torch.full((2, 3, 2), float("nan")), m)
    short = vp.State(pose=state.pose, poses=state.poses[-5:], actions=state.actions[-5:])
    with pytest.raises(ValueError, match="exactly 20"):
        dyn.rollout(short, actions, m)
    with pytest.raises(ValueError, match="map must be"):
        dyn.rollout(state, actions, m.heights)
    with pytest.raises(ValueError, match="State"):
        dyn.rollout(state.poses, actions, m)
    with pytest.raises(ValueError, match="ctx"):
        LatentDynamics(_tiny_backbone(), LatentCell(LatentConfig(d_ctx=64)))
    with pytest.raises(ValueError, match="dtype"):
        LatentDynamics(_tiny_backbone(), _tiny_cell(), dtype="fp8")
    with pytest.raises(ValueError, match="patch_shape"):
        LatentConfig(patch_shape=(0, 4))


def test_checkpoint_round_trip_and_backbone_check(world, tmp_path):
    m, state, actions = world
    bb, cell = _tiny_backbone(), _tiny_cell()
    save_checkpoint(tmp_path / "bb", bb, dtype="fp16")
    save_latent(tmp_path / "lat", cell, tmp_path / "bb", dtype="fp16")
    cfg = json.loads((tmp_path / "lat.json").read_text())
    assert cfg["backbone"]["stem"] == "bb"  # relative: the folder can move as a whole
    dyn = load_default(tmp_path / "lat")
    # fp16 storage of both parts: the loaded model is the saved one up to fp16 rounding
    ref = LatentDynamics(bb, cell).rollout(state, actions, m)
    got = dyn.rollout(state, actions, m)
    assert (got - ref)[..., :3].abs().max() < 5e-3
    assert torch.equal(got, load_default(tmp_path / "lat").rollout(state, actions, m))
    # a different backbone under the same name is refused, naming the problem
    save_checkpoint(tmp_path / "bb", _tiny_backbone(seed=7), dtype="fp16")
    with pytest.raises(ValueError, match="sha256"):
        load_default(tmp_path / "lat")
    (tmp_path / "bb.safetensors").unlink()
    with pytest.raises(ValueError, match="does not exist"):
        load_default(tmp_path / "lat")


def test_conv_patch_encoder_rolls_out_round_trips_and_is_checked(world, tmp_path):
    """patch_encoder="conv": the cell reads its patch through strided convolutions; it rolls out,
    survives a checkpoint round trip (the choice is in its config) and sees the terrain (a different
    map changes the poses); a bad choice or a patch too small for it is refused."""
    m, state, actions = world
    bb = _tiny_backbone()
    torch.manual_seed(1)
    cfg = LatentConfig(d_ctx=32, hidden=48, patch_shape=(40, 16), patch_encoder="conv")
    cell = LatentCell(cfg, stats=STATS).eval()
    dyn = LatentDynamics(bb, cell)
    poses = dyn.rollout(state, actions, m)
    assert poses.shape == (6, 7, 6) and torch.isfinite(poses).all()
    flat = vp.terrain.generate("flat")
    assert not torch.allclose(poses, dyn.rollout(state, actions, flat))
    assert dyn.flops_per_step(6) > LatentDynamics(bb, _tiny_cell()).flops_per_step(6)
    save_checkpoint(tmp_path / "bb", bb)
    save_latent(tmp_path / "lat", cell, tmp_path / "bb")
    assert json.loads((tmp_path / "lat.json").read_text())["arch"]["cell"]["patch_encoder"] == "conv"
    assert torch.equal(load_default(tmp_path / "lat").rollout(state, actions, m), poses)
    with pytest.raises(ValueError, match="patch_encoder"):
        LatentConfig(patch_encoder="resnet")
    with pytest.raises(ValueError, match="at least 4 x 4"):
        LatentConfig(patch_shape=(20, 2), patch_encoder="conv")


def test_multimap_cropper_matches_extract_patches():
    from vertiplan.models.verticoder_latent_train import MultiMapCropper

    maps = [vp.terrain.generate("rock_testbed", seed=3), vp.terrain.generate("flat", seed=0)]
    grids = [MapGrid.from_map(x) for x in maps]
    crop = MultiMapCropper(grids, (20, 8))
    g = torch.Generator().manual_seed(0)
    lo = torch.tensor([-0.2, -0.1, 0.0, -0.2, -0.2, -3.1], dtype=torch.float64)
    span = torch.tensor([3.6, 1.6, 0.2, 0.4, 0.4, 6.2], dtype=torch.float64)
    poses = lo + span * torch.rand(40, 6, generator=g, dtype=torch.float64)  # some off the map
    ids = torch.arange(40) % 2
    got = crop(poses, ids)
    for i, grid in enumerate(grids):
        ref = extract_patches(grid, poses[ids == i], shape=(20, 8))[0]
        torch.testing.assert_close(got[ids == i], ref, atol=1e-5, rtol=0)


@pytest.mark.parametrize("name", ["verticoder-latent", "verticoder-latent-ft"])
def test_shipped_latent_model_drives_forward(name):
    """The shipped weights (frozen backbone; fine-tuned backbone, its SWAE from models/weights/swae):
    full throttle straight on flat ground from rest drives within 25 % of MuJoCo's distance, steering
    left turns left, the rollout stays finite. The start is the simulator's own rest pose (chassis
    0.11 m up): a pose sunk into the ground is not a state the robot can be in."""
    dyn = vp.models.load_default(name)
    assert dyn.name == name
    m = vp.terrain.generate("flat", seed=0)
    sim = vp.sim.Simulator(m, seed=0)
    state = sim.reset((1.0, 1.0, 0.0))
    truth = state
    for _ in range(20):
        truth = sim.step(np.array([1.0, 0.0]))
    driven = float(truth.pose[0] - 1.0)  # ~1.95 m
    acts = torch.zeros(3, 20, 2)
    acts[0, :, 0] = 1.0
    acts[1, :, 0], acts[1, :, 1] = 1.0, 1.0
    poses = dyn.rollout(state, acts, m)
    assert torch.isfinite(poses).all()
    assert 0.75 * driven < float(poses[0, -1, 0] - 1.0) < 1.25 * driven
    assert abs(float(poses[2, -1, 0] - 1.0)) < 0.1  # zero throttle: stays near the start
    # steering > 0 turns left: the heading change, unwrapped (a 2 s full-lock turn passes pi)
    turn = torch.atan2(torch.sin(poses[:2, :, 5].diff(dim=1)), torch.cos(poses[:2, :, 5].diff(dim=1))).sum(1)
    assert float(turn[1]) > float(turn[0]) + 0.2


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    from vertiplan.data.collect import collect

    root = tmp_path_factory.mktemp("lat") / "data"
    collect(root, minutes_rock=0.15, minutes_flat=0.05, episode_seconds=5.0, workers=1, seed=99,
            test_fraction=0.25, progress=False)  # fmt: skip
    return root


def test_train_latent_resumes_and_learns(tiny_data, tmp_path):
    import shutil

    from vertiplan.models.verticoder_latent_train import train_latent

    save_checkpoint(tmp_path / "bb", _tiny_backbone())
    kw = dict(horizon=5, epochs=12, batch_size=32, lr=5e-3, arch={"hidden": 32}, seed=0)
    full = train_latent(tiny_data, tmp_path / "full", tmp_path / "bb", **kw)
    (tmp_path / "part").mkdir()
    shutil.copy(tmp_path / "full" / "ctx_cache.safetensors", tmp_path / "part")  # same ctx: reused
    part = train_latent(tiny_data, tmp_path / "part", tmp_path / "bb", **kw, stop_after=5)
    assert part.steps == 5
    resumed = train_latent(tiny_data, tmp_path / "part", tmp_path / "bb", **kw)
    assert resumed.resumed and resumed.steps == full.steps
    sd_a, sd_b = full.module.state_dict(), resumed.module.state_dict()
    assert all(torch.equal(sd_a[k], sd_b[k]) for k in sd_a)
    losses = full.epoch_losses
    assert losses[-1] < 0.7 * losses[0], losses  # the multi-step loss goes down
    dyn = load_default(tmp_path / "full" / "model")
    assert isinstance(dyn, LatentDynamics)


def test_latent_ctx_cache_is_keyed_by_the_data(tiny_data, tmp_path):
    """A ctx cache left in an out folder by another dataset of the same size is recomputed, not read
    (the window count and the backbone alone do not identify the data)."""
    import shutil

    from safetensors import safe_open
    from safetensors.torch import save_file

    from vertiplan.models.stage_data import open_windows
    from vertiplan.models.verticoder_latent_data import prepare

    save_checkpoint(tmp_path / "bb", _tiny_backbone())
    other = tmp_path / "other"
    shutil.copytree(tiny_data, other)
    meta = json.loads((other / "meta.json").read_text())
    (other / "meta.json").write_text(json.dumps({**meta, "note": "another dataset, same windows"}))
    t = prepare(open_windows(tiny_data), tmp_path / "bb", tmp_path / "run", 5)
    path = tmp_path / "run" / "ctx_cache.safetensors"

    def key_of() -> str:
        with safe_open(str(path), "pt") as f:
            return (f.metadata() or {})["key"]

    first = key_of()
    poisoned = {"ctx": torch.full_like(t["ctx"], 7.0)}  # a cache this very data wrote is read back
    save_file(poisoned, str(path), metadata={"key": first})
    again = prepare(open_windows(tiny_data), tmp_path / "bb", tmp_path / "run", 5)
    assert torch.equal(again["ctx"], poisoned["ctx"])
    t2 = prepare(open_windows(other), tmp_path / "bb", tmp_path / "run", 5)
    assert key_of() != first
    assert torch.allclose(t2["ctx"], t["ctx"])  # the same windows' ctx, recomputed


def test_train_stage_cli_checks_its_options(tmp_path):
    """`vertiplan train verticoder-latent` is a registered stage; it names a missing backbone (frozen
    and --finetune) and refuses --init without --finetune (a frozen run trains a fresh cell)."""
    import argparse

    from vertiplan.cli.train import add_arguments, options_from_args
    from vertiplan.models.stages import train_from_folder

    p = argparse.ArgumentParser()
    add_arguments(p)
    base = ["verticoder-latent", "--data", str(tmp_path), "--out", str(tmp_path / "o")]
    with pytest.raises(ValueError, match="--backbone"):
        train_from_folder(
            "verticoder-latent", tmp_path, tmp_path / "o", options_from_args(p.parse_args(base))
        )
    opts = options_from_args(p.parse_args([*base, "--backbone", "x", "--finetune", "--horizon", "5"]))
    assert opts.horizon == 5 and opts.finetune
    with pytest.raises(ValueError, match="--backbone x: no such checkpoint"):
        train_from_folder("verticoder-latent", tmp_path, tmp_path / "o", opts)
    opts = options_from_args(p.parse_args([*base, "--backbone", "x", "--init", "y"]))
    with pytest.raises(ValueError, match="needs --finetune"):
        train_from_folder("verticoder-latent", tmp_path, tmp_path / "o", opts)


def _ft_args(data, out, bb, init, *extra):
    return ["verticoder-latent", "--data", str(data), "--out", str(out), "--backbone", str(bb),
            "--init", str(init), "--finetune", "--horizon", "4", "--epochs", "2", "--batch-size", "16",
            "--max-steps", "6", "--threads", "1", "--no-progress", *extra]  # fmt: skip


def test_finetune_trains_backbone_and_cell_resumes_and_loads(tiny_data, tmp_path, world):
    """`vertiplan train verticoder-latent --finetune --init CELL`: backbone (not its SWAE) and cell
    both move, a run stopped and resumed ends where a straight one does, and the checkpoint loads as
    the "verticoder-latent-ft" Dynamics, with batched rollouts equal to one-by-one ones."""
    import argparse

    from vertiplan.cli.train import add_arguments, options_from_args
    from vertiplan.models.stages import train_from_folder
    from vertiplan.models.verticoder_latent import load_latent_ft
    from vertiplan.models.verticoder_latent_train import BACKBONE_LR_SCALE, FT_LR, train_latent_ft

    bb, cell = _tiny_backbone(), _tiny_cell()
    save_checkpoint(tmp_path / "bb", bb)
    save_latent(tmp_path / "lat", cell, tmp_path / "bb")
    p = argparse.ArgumentParser()
    add_arguments(p)
    args = options_from_args(
        p.parse_args(_ft_args(tiny_data, tmp_path / "full", tmp_path / "bb", tmp_path / "lat"))
    )
    full = train_from_folder("verticoder-latent", tiny_data, tmp_path / "full", args)
    assert full.steps == 6
    groups = json.loads((tmp_path / "full" / "train_state.json").read_text())["optimizer"]["param_groups"]
    cell_lr = {g["lr"] for g in groups if "lr_scale" not in g}
    bb_lr = {g["lr"] for g in groups if g.get("lr_scale") == BACKBONE_LR_SCALE}
    assert len(cell_lr) == len(bb_lr) == 1 and len(groups) == 4  # the backbone at its lower rate
    assert bb_lr.pop() == pytest.approx(BACKBONE_LR_SCALE * cell_lr.pop(), rel=1e-9)
    part = train_latent_ft(tiny_data, tmp_path / "part", tmp_path / "bb", tmp_path / "lat", horizon=4,
                           epochs=2, batch_size=16, lr=FT_LR, max_steps=6, stop_after=3)  # fmt: skip
    assert part.steps == 3
    args_p = options_from_args(
        p.parse_args(_ft_args(tiny_data, tmp_path / "part", tmp_path / "bb", tmp_path / "lat"))
    )
    resumed = train_from_folder("verticoder-latent", tiny_data, tmp_path / "part", args_p)
    assert resumed.resumed and resumed.steps == 6
    sd_a, sd_b = full.module.state_dict(), resumed.module.state_dict()
    assert all(torch.equal(sd_a[k], sd_b[k]) for k in sd_a)

    ft = load_latent_ft(tmp_path / "full" / "model")
    ref_bb, ref_cell = bb.state_dict(), cell.state_dict()
    got_bb = ft.backbone.state_dict()
    assert not torch.equal(got_bb["action_tok.weight"], ref_bb["action_tok.weight"])  # fine-tuned
    assert not torch.equal(
        got_bb["encoder.layers.0.linear1.weight"], ref_bb["encoder.layers.0.linear1.weight"]
    )
    assert all(torch.equal(got_bb[k], ref_bb[k]) for k in ref_bb if k.startswith("swae."))  # frozen
    assert not torch.equal(ft.cell.state_dict()["cell.weight_ih"], ref_cell["cell.weight_ih"])

    m, state, actions = world
    dyn = vp.models.load_dynamics("verticoder-latent-ft", tmp_path / "full" / "model")
    assert dyn.name == "verticoder-latent-ft"
    batched = dyn.rollout(state, actions, m)
    assert batched.shape == (actions.shape[0], actions.shape[1], 6) and torch.isfinite(batched).all()
    for k in (0, 3):
        torch.testing.assert_close(
            batched[k : k + 1], dyn.rollout(state, actions[k : k + 1], m), atol=1e-5, rtol=0
        )
    other = vp.State(pose=state.poses[-2], poses=np.concatenate([state.poses[:1], state.poses[:-1]]),
                     actions=state.actions)  # fmt: skip
    starts = [state, other, state, other, other, state]
    each = dyn.rollout(starts, actions, m)
    for k, s in enumerate(starts):
        torch.testing.assert_close(each[k : k + 1], dyn.rollout(s, actions[k : k + 1], m), atol=1e-5, rtol=0)
    assert not torch.allclose(each[1], batched[1])  # a different start is a different rollout


def test_finetune_refuses_mismatched_pairs(tiny_data, tmp_path, world):
    """A cell trained on another backbone is refused as --init; the shipped form (no SWAE, fp16)
    matches the run up to fp16 and refuses a SWAE checkpoint other than the one it was trained with."""
    from vertiplan.models.verticoder_latent_train import export_latent_ft, train_latent_ft

    bb = _tiny_backbone()
    save_checkpoint(tmp_path / "bb", bb)
    save_checkpoint(tmp_path / "other", _tiny_backbone(seed=7))
    save_latent(tmp_path / "lat_other", _tiny_cell(), tmp_path / "other")
    with pytest.raises(ValueError, match="another backbone"):
        train_latent_ft(
            tiny_data, tmp_path / "x", tmp_path / "bb", tmp_path / "lat_other", horizon=3, max_steps=1
        )
    save_latent(tmp_path / "lat", _tiny_cell(), tmp_path / "bb")
    train_latent_ft(tiny_data, tmp_path / "run", tmp_path / "bb", tmp_path / "lat", horizon=3, epochs=1,
                    batch_size=16, max_steps=2)  # fmt: skip
    (tmp_path / "w").mkdir()
    save_checkpoint(tmp_path / "w" / "swae", bb.swae, dtype="fp16")
    size = export_latent_ft(tmp_path / "run" / "model", tmp_path / "w" / "ft", tmp_path / "w" / "swae")
    assert size < 0.5 * (tmp_path / "run" / "model.safetensors").stat().st_size  # no SWAE, fp16
    m, state, actions = world
    ref = vp.models.load_dynamics("verticoder-latent-ft", tmp_path / "run" / "model").rollout(
        state, actions, m
    )
    got = vp.models.load_dynamics("verticoder-latent-ft", tmp_path / "w" / "ft").rollout(state, actions, m)
    assert (got - ref)[..., :3].abs().max() < 5e-3
    with pytest.raises(ValueError, match="not the SWAE"):  # exporting against another SWAE
        save_checkpoint(tmp_path / "w" / "swae2", _tiny_backbone(seed=7).swae, dtype="fp16")
        export_latent_ft(tmp_path / "run" / "model", tmp_path / "w" / "ft2", tmp_path / "w" / "swae2")
    save_checkpoint(tmp_path / "w" / "swae", _tiny_backbone(seed=7).swae, dtype="fp16")
    with pytest.raises(ValueError, match="sha256"):
        vp.models.load_dynamics("verticoder-latent-ft", tmp_path / "w" / "ft")
    with pytest.raises(ValueError, match="not a verticoder-latent-ft"):
        vp.models.load_dynamics("verticoder-latent-ft", tmp_path / "lat")


@pytest.fixture(scope="module")
def branched_train(tmp_path_factory):
    """A tiny real branched dataset (kinematic MPPI drives, MuJoCo rolls out its samples), train split."""
    from vertiplan.branched_collect import collect_branched
    from vertiplan.data.branched import BranchedConfig

    out = tmp_path_factory.mktemp("lat_branched") / "train"
    cfg = BranchedConfig(split="train", seed=0, states=2, K=6, H=4, C=2, per_episode=1, stride=3)
    collect_branched(out, cfg, workers=1, progress=False)
    return out


def test_branched_rows_are_the_samples_from_the_deployed_context(branched_train, tmp_path):
    """Every sample of every branched state is one row: ctx as a plan computes it from the state's
    real history, the sample's actions and MuJoCo's poses; a held-out dataset or a horizon beyond
    H + C is refused."""
    from vertiplan.data.branched import load_branched
    from vertiplan.models.verticoder_latent_data import branched_rows

    bb = _tiny_backbone()
    save_checkpoint(tmp_path / "bb", bb)
    rows, grids, rec = branched_rows(branched_train, tmp_path / "bb", horizon=6)
    ds = load_branched(branched_train)
    assert rows["pose0"].shape[0] == len(ds) * ds.K == rec["rows"] and rec["digest"] == ds.digest
    b = ds[1]
    r = slice(ds.K, 2 * ds.K)
    dyn = LatentDynamics(bb, _tiny_cell(), device="cpu")
    torch.testing.assert_close(
        rows["ctx"][r], dyn.context(b.state, b.map).expand(ds.K, -1), atol=1e-4, rtol=1e-4
    )
    torch.testing.assert_close(rows["poses"][r], torch.as_tensor(b.poses[:, :6], dtype=torch.float32))
    torch.testing.assert_close(rows["actions"][r], torch.as_tensor(b.actions[:, :6], dtype=torch.float32))
    torch.testing.assert_close(rows["pose0"][r][0], torch.as_tensor(b.state.pose, dtype=torch.float32))
    g = grids[int(rows["map_id"][ds.K])]
    assert torch.equal(g.heights, MapGrid.from_map(b.map).heights)
    with pytest.raises(ValueError, match="exceeds"):
        branched_rows(branched_train, tmp_path / "bb", horizon=7)


def test_train_latent_takes_branched_rows_and_records_them(tiny_data, branched_train, tmp_path):
    """`vertiplan train verticoder-latent --branched DIR`: the rows join the windows (more steps an
    epoch), the run records the branched digest in its data hash (a resume on other rows is a new
    run), and the option is refused where it has no meaning (--finetune, other stages)."""
    import argparse

    from vertiplan.cli.train import add_arguments, options_from_args
    from vertiplan.data.branched import load_branched
    from vertiplan.models.checkpoint import read_config
    from vertiplan.models.stages import open_windows, train_from_folder
    from vertiplan.models.verticoder_latent_train import train_latent

    save_checkpoint(tmp_path / "bb", _tiny_backbone())
    kw = dict(horizon=5, epochs=1, batch_size=8, arch={"hidden": 16}, seed=0)
    plain = train_latent(tiny_data, tmp_path / "plain", tmp_path / "bb", **kw)
    p = argparse.ArgumentParser()
    add_arguments(p)
    base = ["verticoder-latent", "--data", str(tiny_data), "--out", str(tmp_path / "b"), "--backbone",
            str(tmp_path / "bb"), "--horizon", "5", "--epochs", "1", "--batch-size", "8", "--arch",
            '{"hidden": 16}', "--no-progress", "--branched", str(branched_train)]  # fmt: skip
    res = train_from_folder(
        "verticoder-latent", tiny_data, tmp_path / "b", options_from_args(p.parse_args(base))
    )
    n_win, ds = len(open_windows(tiny_data)), load_branched(branched_train)
    assert plain.steps == n_win // 8  # full batches
    assert res.steps == (n_win + len(ds) * ds.K) // 8 > plain.steps
    cfg = read_config(tmp_path / "b" / "model")
    assert cfg["train"]["branched"]["digest"] == ds.digest
    assert cfg["data_hash"].endswith(f"+branched:{ds.digest}")
    with pytest.raises(ValueError, match="not --finetune"):
        train_from_folder("verticoder-latent", tiny_data, tmp_path / "f",
                          options_from_args(p.parse_args([*base, "--finetune"])))  # fmt: skip
    no_horizon = [a for a in base[1:] if a not in ("--horizon", "5")]
    with pytest.raises(ValueError, match="needs --horizon"):
        train_from_folder(
            "tal", tiny_data, tmp_path / "t", options_from_args(p.parse_args(["tal", *no_horizon]))
        )


def test_multistep_baselines_take_branched_rows_too(tiny_data, branched_train, tmp_path):
    """`vertiplan train wmvct --horizon N --branched DIR`: TAL / WM-VCT / E2E train on the same rows
    as the latent cell (the comparison stays fair), with a_{t-1} and the last delta from the state."""
    import argparse

    from vertiplan.cli.train import add_arguments, options_from_args
    from vertiplan.data.branched import load_branched
    from vertiplan.models.checkpoint import read_config
    from vertiplan.models.stages import open_windows, train_from_folder
    from vertiplan.models.unrolled import branched_futures

    p = argparse.ArgumentParser()
    add_arguments(p)
    args = ["wmvct", "--data", str(tiny_data), "--horizon", "3", "--epochs", "1", "--batch-size", "8",
            "--amp", "off", "--device", "cpu", "--no-progress"]  # fmt: skip
    plain = train_from_folder(
        "wmvct", tiny_data, tmp_path / "p", options_from_args(p.parse_args([*args, "--out", "p"]))
    )
    opts = options_from_args(p.parse_args([*args, "--out", "b", "--branched", str(branched_train)]))
    res = train_from_folder("wmvct", tiny_data, tmp_path / "b", opts)
    ds = load_branched(branched_train)
    assert res.steps == (len(open_windows(tiny_data)) + len(ds) * ds.K) // 8 > plain.steps
    assert read_config(tmp_path / "b" / "model")["train"]["branched"]["digest"] == ds.digest
    rows, _, _ = branched_futures(branched_train, 3)
    b = ds[0]
    torch.testing.assert_close(rows["a_prev"][0], torch.as_tensor(b.state.actions[-1], dtype=torch.float32))
    torch.testing.assert_close(rows["pose0"][0], torch.as_tensor(b.state.pose, dtype=torch.float32))


# ------------------------------------------------------------------------ within-state fine-tune
def test_within_state_loss_ignores_an_error_all_siblings_share():
    """A shift common to every sample of a state reorders nothing: no within-state loss; an error
    that differs between siblings is one. Masked steps count for nothing."""
    from vertiplan.models.verticoder_latent_within import within_state_loss

    g = torch.Generator().manual_seed(0)
    true = torch.randn(2, 5, 4, 6, generator=g) * 0.1
    mask = torch.ones(2, 5, 4, dtype=torch.bool)
    shared = true + torch.tensor([0.03, -0.02, 0.01, 0.02, 0.0, 0.05])[None, None, None]
    assert float(within_state_loss(shared, true, mask)) < 1e-10
    odd = shared.clone()
    odd[0, 1, :, 0] += 0.05
    assert float(within_state_loss(odd, true, mask)) > 1e-3
    mask[0, 1] = False  # the odd sample's steps masked: its error is no longer seen
    assert float(within_state_loss(odd, true, mask)) < 1e-10


def test_tilt_rank_loss_prefers_the_true_order_of_max_tilt():
    from vertiplan.models.verticoder_latent_within import max_tilt, tilt_rank_loss

    true = torch.zeros(1, 3, 4, 6)
    true[0, :, 2, 3] = torch.tensor([0.05, 0.15, 0.30])  # max |roll| 0.05 < 0.15 < 0.30 rad
    mask = torch.ones(1, 3, 4, dtype=torch.bool)
    assert torch.allclose(max_tilt(true, mask), torch.tensor([[0.05, 0.15, 0.30]]))
    rev = torch.zeros_like(true)
    rev[0, :, 2, 4] = torch.tensor([0.30, 0.15, 0.05])  # pitch this time, the order reversed
    good, bad = tilt_rank_loss(true, true, mask), tilt_rank_loss(rev, true, mask)
    assert float(good) < 0.01 < float(bad)
    flat = torch.zeros_like(true)  # no sibling pair differs by the margin: nothing to rank
    assert float(tilt_rank_loss(true, flat, mask)) == 0.0


def test_train_latent_within_fine_tunes_on_whole_states(branched_train, tmp_path):
    """Fine-tuning groups the rows by state, starts from the given cell, exports a checkpoint the
    planner loads, records its weights; another backbone than the init's is refused."""
    from vertiplan.data.branched import load_branched
    from vertiplan.models.checkpoint import read_config
    from vertiplan.models.verticoder_latent import load_latent, save_latent
    from vertiplan.models.verticoder_latent_within import grouped_rows, train_latent_within

    save_checkpoint(tmp_path / "bb", _tiny_backbone())
    save_latent(tmp_path / "init", _tiny_cell(), tmp_path / "bb")
    ds = load_branched(branched_train)
    res = train_latent_within([branched_train], tmp_path / "w", tmp_path / "init", tmp_path / "bb",
                              within_weight=1.0, rank_weight=0.5, horizon=5, epochs=2,
                              states_per_batch=1)  # fmt: skip
    assert res.steps == 2 * len(ds)  # one state a step
    cfg = read_config(tmp_path / "w" / "model")
    assert cfg["train"]["within_weight"] == 1.0 and cfg["train"]["branched"]["digest"] == ds.digest
    backbone, cell = load_latent(tmp_path / "w" / "model")
    before = _tiny_cell()
    assert any(
        not torch.equal(a, b) for a, b in zip(cell.state_dict().values(), before.state_dict().values())
    )
    b = ds[0]
    poses = LatentDynamics(backbone, cell, device="cpu").rollout(
        b.state, torch.as_tensor(b.actions[:, :5]), b.map
    )
    assert poses.shape == (ds.K, 5, 6) and torch.isfinite(poses).all()
    save_checkpoint(tmp_path / "bb2", _tiny_backbone(seed=7))
    with pytest.raises(ValueError, match="not the backbone"):
        train_latent_within([branched_train], tmp_path / "x", tmp_path / "init", tmp_path / "bb2")
    rows = {"ctx": torch.zeros(6, 2), "pose0": torch.zeros(6, 6), "last_delta": torch.zeros(6, 6),
            "map_id": torch.zeros(6, dtype=torch.int64), "actions": torch.zeros(6, 3, 2),
            "poses": torch.zeros(6, 3, 6), "mask": torch.ones(6, 3, dtype=torch.bool)}  # fmt: skip
    assert grouped_rows(rows, 2)["actions"].shape == (2, 3, 3, 2)
    with pytest.raises(ValueError, match="equal K"):
        grouped_rows(rows, 4)
