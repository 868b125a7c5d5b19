"""Multi-step (unrolled) training of E2E, TAL and WM-VCT (`vertiplan train e2e|tal|wmvct --horizon N`):
the training unroll is the Dynamics rollout, the CLI fine-tunes the shipped weights on it and writes
an ordinary checkpoint of the model's kind, and bad combinations are named."""

from __future__ import annotations

import json

import pytest
import torch

import vertiplan as vp
from vertiplan.cli import main
from vertiplan.models import WEIGHTS_DIR, load_dynamics
from vertiplan.models.baselines_common import load_baseline
from vertiplan.models.verticoder_latent_train import MultiMapCropper
from vertiplan.terrain import MapGrid, extract_patches

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    from vertiplan.data.collect import collect

    root = tmp_path_factory.mktemp("ms") / "data"
    collect(root, minutes_rock=0.1, minutes_flat=0.05, episode_seconds=4.0, workers=1, seed=7,
            test_fraction=0.25, progress=False)  # fmt: skip
    return root


@pytest.mark.parametrize("name", ["e2e", "tal", "wmvct"])
def test_training_unroll_is_the_rollout(name):
    """``unroll`` with the multi-map crop (two maps, each sample its own) gives the Dynamics rollout's
    poses on each map: the loss trains the model that plans."""
    maps = [vp.terrain.generate("rock_testbed", seed=3), vp.terrain.generate("rock_testbed", seed=5)]
    grids = [MapGrid.from_map(m) for m in maps]
    module = load_baseline(WEIGHTS_DIR / name).eval()
    dyn = module.dynamics()
    g = torch.Generator().manual_seed(0)
    actions = torch.rand(6, 8, 2, generator=g) * 2 - 1
    state = vp.State.at_rest([0.5, 0.6, 0.12, 0.02, -0.03, 0.2])
    from vertiplan.models.baselines_common import state_history

    pose, delta, a_prev = state_history(state, 6, torch.device("cpu"))
    ids = torch.tensor([0, 1, 0, 1, 0, 1])
    crop = MultiMapCropper(grids, (40, 40))
    with torch.no_grad():
        got = module.unroll(pose, delta, a_prev, actions, lambda p, **kw: crop(p, ids, **kw))
    for i, m in enumerate(maps):
        ref = dyn.rollout(state, actions[ids == i], m)
        torch.testing.assert_close(got[ids == i], ref, atol=2e-4, rtol=0)


def test_multimap_crop_takes_extract_patches_geometry():
    """TAL's world-aligned window (length / width / shape overrides) matches extract_patches."""
    m = vp.terrain.generate("rock_testbed", seed=3)
    crop = MultiMapCropper([MapGrid.from_map(m)], (40, 40))
    poses = torch.tensor([[0.7, 0.5, 0.1, 0.0, 0.0, 0.0], [2.9, 1.2, 0.05, 0.0, 0.0, 0.0]])
    kw = dict(length=1.28, width=1.28, shape=(32, 32))
    ref = extract_patches(m, poses, **kw)[0]
    torch.testing.assert_close(crop(poses, torch.zeros(2, dtype=torch.long), **kw), ref, atol=1e-5, rtol=0)


def _train(tiny_data, out, *extra):
    argv = ["train", *extra, "--data", str(tiny_data), "--out", str(out), "--batch-size", "8"]
    argv += ["--amp", "off", "--device", "cpu", "--no-progress", "--threads", "1"]
    return main(argv)


@pytest.mark.parametrize("name", ["tal", "e2e"])
def test_cli_fine_tunes_shipped_weights_on_the_unrolled_loss(tiny_data, tmp_path, name):
    out = tmp_path / name
    init = str(WEIGHTS_DIR / name)
    rc = _train(tiny_data, out, name, "--horizon", "4", "--init", init, "--max-steps", "6", "--lr", "1e-4")
    assert rc == 0
    cfg = json.loads((out / "model.json").read_text())
    assert cfg["arch"]["kind"] == name and cfg["train"]["horizon"] == 4 and cfg["train"]["init"] == init
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert log[-1]["steps"] == 6 and "last_pos" in log[-1]
    # started from the shipped weights (a few small steps away from them), and plans as its kind
    trained = load_baseline(out / "model").state_dict()
    shipped = load_baseline(WEIGHTS_DIR / name).state_dict()
    moved = [k for k in shipped if shipped[k].is_floating_point() and not torch.equal(shipped[k], trained[k])]
    assert moved, "no weight changed"
    rel = max(float((trained[k] - shipped[k]).norm() / (shipped[k].norm() + 1e-6)) for k in moved)
    assert rel < 0.2
    dyn = load_dynamics(name, out / "model")
    poses = dyn.rollout(
        vp.State.at_rest([0.5, 0.6, 0.1, 0, 0, 0]), torch.zeros(2, 3, 2), vp.terrain.generate("flat")
    )
    assert torch.isfinite(poses).all()


def test_unrolled_loss_decreases_from_scratch(tiny_data, tmp_path):
    """WM-VCT from a fresh init on a 5-step loss: the loss falls over a few epochs."""
    out = tmp_path / "wmvct"
    assert _train(tiny_data, out, "wmvct", "--horizon", "5", "--epochs", "4", "--lr", "3e-3") == 0
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert log[-1]["loss"] < 0.8 * log[0]["loss"], log


@pytest.mark.parametrize(
    "extra, message",
    [
        (["fkd", "--backbone", "b"], "--horizon trains"),
        (["e2e", "--task", "bc"], "e2e --task fkd"),
        (["tal", "--max-windows", "10"], "--max-windows"),
        (["tal", "--horizon", "25"], "horizon must be in 1..20"),
    ],
)
def test_bad_multistep_options_are_named(tiny_data, tmp_path, capsys, extra, message):
    args = extra if "--horizon" in extra else [*extra, "--horizon", "3"]
    assert _train(tiny_data, tmp_path / "x", *args) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("name", [n for n in vp.models.list_defaults() if n.endswith("-ms")])
def test_shipped_multistep_variants_load_by_their_own_name(name):
    """Each shipped multi-step variant loads by its name, is its base model's kind, was trained on a
    10-20 step unrolled loss, and the default 1-step weights stay what they were (no train.horizon)."""
    from vertiplan.models.checkpoint import read_config

    base = name.removesuffix("-ms")
    cfg = read_config(WEIGHTS_DIR / name)
    assert cfg["arch"]["kind"] == base and 10 <= cfg["train"]["horizon"] <= 20
    assert "horizon" not in read_config(WEIGHTS_DIR / base).get("train", {})
    dyn = vp.models.load_default(name)
    assert dyn.name == base
    m = vp.terrain.generate("flat", seed=0)
    acts = torch.zeros(2, 10, 2)
    acts[0, :, 0] = 1.0  # full throttle straight vs standing still
    poses = dyn.rollout(vp.State.at_rest([1.0, 1.0, 0.11, 0, 0, 0]), acts, m)
    assert torch.isfinite(poses).all()
    assert float(poses[0, -1, 0]) - 1.0 > 0.2 and abs(float(poses[1, -1, 0]) - 1.0) < 0.1
