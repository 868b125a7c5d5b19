"""The two shipped IKD heads: the default fine-tuned one (its own fine-tuned backbone, the frozen SWAE
referenced by hash) and the frozen one (head only, on the pretext backbone by hash). Each runs on the
backbone it was trained with, a changed referenced checkpoint is refused, and `vertiplan train ikd
--finetune` starts from the shipped weights."""

from __future__ import annotations

import json
import shutil

import pytest
import torch
from safetensors.torch import load_file, save_file
from test_data import synthetic_episode

import vertiplan as vp
from vertiplan.cli import main
from vertiplan.data import write_dataset
from vertiplan.models import WEIGHTS_DIR, load_default_head
from vertiplan.models.checkpoint import CheckpointError, file_sha256
from vertiplan.models.export import load_head, save_finetuned_head
from vertiplan.models.registry import load_trained

pytestmark = pytest.mark.usefixtures("one_thread")


def _window(seed: int = 0, B: int = 3):
    g = torch.Generator().manual_seed(seed)
    patches = torch.rand(B, 20, 40, 40, generator=g) * 2 - 1
    deltas = torch.randn(B, 20, 6, generator=g) * 0.02
    acts = torch.rand(B, 20, 2, generator=g) * 2 - 1
    want = torch.randn(B, 6, generator=g) * 0.03
    return patches, deltas, acts, want


def _copy(tmp_path, *names):
    for n in names:
        for ext in (".json", ".safetensors"):
            shutil.copy(WEIGHTS_DIR / f"{n}{ext}", tmp_path / f"{n}{ext}")


def _perturb(stem):
    """Change one weight of a checkpoint and keep its JSON consistent (a different, valid model)."""
    w = stem.with_suffix(".safetensors")
    t = load_file(str(w))
    k = sorted(n for n, v in t.items() if v.is_floating_point())[0]
    t[k] = t[k] + 0.01
    save_file(t, str(w), metadata={"format_version": "1", "storage_dtype": "fp16"})
    cfg = json.loads(stem.with_suffix(".json").read_text())
    cfg["weights_sha256"] = file_sha256(w)
    stem.with_suffix(".json").write_text(json.dumps(cfg))


def test_shipped_ikd_heads_run_on_their_own_backbones():
    ft, fr = load_default_head("ikd"), load_default_head("ikd-frozen")
    assert ft.kind == fr.kind == "ikd" and not ft.frozen and fr.frozen
    pretext = load_trained(WEIGHTS_DIR / "verticoder_pretext").state_dict()
    own = {k.removeprefix("backbone."): v for k, v in fr.state_dict().items() if k.startswith("backbone.")}
    # frozen: exactly the pretext backbone (delta_scale comes from the head's JSON stats in fp32)
    assert all(torch.equal(pretext[k], own[k]) for k in pretext if k != "delta_scale")
    torch.testing.assert_close(pretext["delta_scale"], own["delta_scale"], atol=2e-4, rtol=0)
    tuned = {k.removeprefix("backbone."): v for k, v in ft.state_dict().items() if k.startswith("backbone.")}
    changed = [k for k in pretext if not k.startswith("swae.") and not torch.equal(pretext[k], tuned[k])]
    assert changed  # fine-tuned: its own transformer ...
    assert all(torch.equal(pretext[k], tuned[k]) for k in pretext if k.startswith("swae."))  # ... same SWAE
    p, d, a, w = _window()
    with torch.no_grad():
        for h in (ft, fr):
            out = h(p, d, a, w)
            assert out.shape == (3, 2) and out.abs().max() <= 1.0
        assert not torch.allclose(ft.ctx(p, d, a), fr.ctx(p, d, a))
    # the fine-tuned file holds no SWAE: small
    assert (WEIGHTS_DIR / "verticoder_ikd.safetensors").stat().st_size < 2_000_000


def test_a_changed_referenced_checkpoint_is_refused(tmp_path):
    _copy(tmp_path, "verticoder_ikd", "swae", "verticoder_ikd_frozen", "verticoder_pretext")
    load_head(tmp_path / "verticoder_ikd")
    load_head(tmp_path / "verticoder_ikd_frozen")
    _perturb(tmp_path / "swae")
    with pytest.raises(CheckpointError, match="SWAE checkpoint .* has changed"):
        load_head(tmp_path / "verticoder_ikd")
    _perturb(tmp_path / "verticoder_pretext")
    with pytest.raises(CheckpointError, match="backbone checkpoint .* has changed"):
        load_head(tmp_path / "verticoder_ikd_frozen")


def test_fine_tuned_head_round_trips_without_its_swae(tmp_path):
    _copy(tmp_path, "swae")
    model = load_default_head("ikd")
    save_finetuned_head(tmp_path / "h", model, "swae", tmp_path, dtype="fp16")
    cfg = json.loads((tmp_path / "h.json").read_text())
    assert cfg["without_swae"] and not any(k.startswith("backbone.swae.") for k in cfg["tensors"])
    back = load_head(tmp_path / "h")
    p, d, a, w = _window(1)
    with torch.no_grad():
        torch.testing.assert_close(back(p, d, a, w), model(p, d, a, w), atol=0, rtol=0)
    with pytest.raises(ValueError, match="fine-tuned head"):
        save_finetuned_head(tmp_path / "x", load_default_head("ikd-frozen"), "swae", tmp_path)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ikd") / "ds"
    write_dataset(root, [synthetic_episode(40, 0), synthetic_episode(30, 1)], ["train", "test"])
    return root


def _train(dataset, out, backbone, init):
    argv = ["train", "ikd", "--data", str(dataset), "--out", str(out), "--finetune", "--max-steps", "2"]
    argv += ["--backbone", str(backbone), "--init", str(init), "--batch-size", "4", "--lr", "1e-5"]
    return main([*argv, "--amp", "off", "--device", "cpu", "--no-progress", "--threads", "1"])


def test_cli_fine_tunes_from_the_shipped_frozen_head(dataset, tmp_path, capsys):
    out = tmp_path / "ft"
    assert (
        _train(dataset, out, WEIGHTS_DIR / "verticoder_pretext", WEIGHTS_DIR / "verticoder_ikd_frozen") == 0
    )
    model = load_trained(out / "model")
    shipped = load_default_head("ikd-frozen").state_dict()
    got = model.state_dict()
    assert not model.frozen
    # two tiny steps from the shipped head and backbone: close to them, not equal
    for part in ("head.", "backbone.encoder."):
        keys = [k for k in shipped if k.startswith(part) and shipped[k].is_floating_point()]
        assert max(float((got[k] - shipped[k]).abs().max()) for k in keys) < 1e-2
        assert any(not torch.equal(got[k], shipped[k]) for k in keys)
    # a head trained on another backbone is refused, not silently moved onto --backbone
    _copy(tmp_path, "verticoder_pretext")
    _perturb(tmp_path / "verticoder_pretext")
    capsys.readouterr()
    assert (
        _train(
            dataset, tmp_path / "bad", tmp_path / "verticoder_pretext", WEIGHTS_DIR / "verticoder_ikd_frozen"
        )
        == 2
    )
    assert "trained on the backbone 'verticoder_pretext'" in capsys.readouterr().err


def test_tracker_takes_a_head_by_name():
    from vertiplan.planners.trackers import IKDTracker

    m = vp.ElevationMap(torch.zeros(50, 40).numpy(), 0.04)
    assert IKDTracker(m, head="ikd-frozen").head.frozen
    assert not IKDTracker(m).head.frozen  # the default is the fine-tuned head
    with pytest.raises(ValueError, match="ikd-frozen"):
        IKDTracker(m, head="bc")
    with pytest.raises(ValueError, match="IKD head"):
        IKDTracker(m, head=load_default_head("bc"))
