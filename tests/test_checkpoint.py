"""Checkpoints: safetensors + JSON round trips, fp16 storage, and clear failures on mismatch."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

import vertiplan as vp
import vertiplan.models as vm
from vertiplan.models.checkpoint import (
    FORMAT_VERSION,
    CheckpointError,
    file_sha256,
    load_checkpoint,
    read_config,
    save_checkpoint,
)
from vertiplan.models.heads import FKD, build_from_config
from vertiplan.models.swae import SWAEConfig
from vertiplan.models.verticoder import VertiCoder, VertiCoderConfig
from vertiplan.models.verticoder_dynamics import VerticoderDynamics

torch.set_num_threads(1)
STATS = {"delta_scale": [0.05, 0.01, 0.01, 0.02, 0.02, 0.05]}


def small_fkd(seed: int = 0, **kw) -> FKD:
    torch.manual_seed(seed)
    cfg = VertiCoderConfig(
        d_model=32,
        n_heads=4,
        d_ff=64,
        n_layers=2,
        swae=SWAEConfig(latent_dim=32, channels=(8, 8, 16, 16, 16)),
        **kw,
    )
    v = VertiCoder(cfg, stats=STATS)
    for m in v.swae.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.1, 0.1)
    return FKD(v, frozen=False)


def save(tmp_path, model=None, **kw):
    model = model or small_fkd()
    stem = tmp_path / "fkd"
    save_checkpoint(stem, model, {"robot": vp.RobotSpec.v4w().to_dict(), "data_hash": "abc123"}, **kw)
    return stem, model


def test_round_trip_is_bit_exact(tmp_path):
    stem, model = save(tmp_path)
    cfg = read_config(stem)
    assert cfg["format_version"] == FORMAT_VERSION and cfg["data_hash"] == "abc123"
    assert cfg["arch"]["kind"] == "fkd" and cfg["stats"]["delta_scale"] == pytest.approx(STATS["delta_scale"])
    assert cfg["robot"]["wheelbase"] == pytest.approx(0.32)
    loaded = load_checkpoint(stem, build_from_config)
    assert isinstance(loaded, FKD) and loaded.checkpoint_config["data_hash"] == "abc123"
    a, b = model.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]), k
    # same weights -> same predictions
    x = (torch.rand(2, 20, 40, 40), torch.randn(2, 20, 6) * 0.01, torch.rand(2, 20, 2), torch.zeros(2, 6))
    with torch.no_grad():
        assert torch.equal(model.eval()(*x), loaded.eval()(*x))


def test_fp16_storage_round_trip(tmp_path):
    model = small_fkd()
    stem32, _ = save(tmp_path / "a", model)
    stem16, _ = save(tmp_path / "b", model, dtype="fp16")
    size32 = stem32.with_suffix(".safetensors").stat().st_size
    size16 = stem16.with_suffix(".safetensors").stat().st_size
    assert size16 < 0.6 * size32
    stored = load_file(str(stem16) + ".safetensors")
    assert stored["head.net.0.weight"].dtype == torch.float16
    loaded = load_checkpoint(stem16, build_from_config)
    for k, ref in model.state_dict().items():
        got = loaded.state_dict()[k]
        assert got.dtype == ref.dtype
        if ref.is_floating_point():
            # fp16 has a 10-bit mantissa: relative error <= 2^-11 for normal numbers
            assert torch.allclose(got, ref, rtol=2**-11, atol=1e-7), k
        else:
            assert torch.equal(got, ref)


def test_wrong_shape_fails_clearly(tmp_path):
    stem, _ = save(tmp_path)

    def build_other(cfg):  # a model of another width, ignoring the checkpoint's arch
        swae = SWAEConfig(latent_dim=32, channels=(8, 8, 16, 16, 16))
        return FKD(VertiCoder(VertiCoderConfig(d_model=32, n_heads=4, d_ff=128, n_layers=2, swae=swae)))

    with pytest.raises(CheckpointError, match=r"linear1.weight' has shape \(64, 32\).*\(128, 32\)"):
        load_checkpoint(stem, build_other)


def test_wrong_arch_config_fails_clearly(tmp_path):
    stem, _ = save(tmp_path)
    cpath = tmp_path / "fkd.json"
    cfg = json.loads(cpath.read_text())
    cfg["arch"]["backbone"]["n_layers"] = 3  # config edited: no longer matches the weights
    cpath.write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match=r"missing keys \['backbone.encoder.layers.2"):
        load_checkpoint(stem, build_from_config)
    stem2, _ = save(tmp_path / "b")
    with pytest.raises(CheckpointError, match=r"config.arch.kind: expected 'ikd', checkpoint has 'fkd'"):
        load_checkpoint(stem2, build_from_config, expect={"arch": {"kind": "ikd"}})
    with pytest.raises(CheckpointError, match="data_hash"):
        load_checkpoint(stem2, build_from_config, expect={"data_hash": "other"})


def test_missing_key_fails_clearly(tmp_path):
    stem, _ = save(tmp_path)
    wpath = tmp_path / "fkd.safetensors"
    tensors = load_file(str(wpath))
    del tensors["head.net.0.bias"]
    save_file(tensors, str(wpath))
    cpath = tmp_path / "fkd.json"
    cfg = json.loads(cpath.read_text())
    cfg["weights_sha256"] = file_sha256(wpath)  # a consistent, but incomplete, checkpoint
    cpath.write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match=r"missing keys \['head.net.0.bias'\]"):
        load_checkpoint(stem, build_from_config)


def test_corrupt_files_fail_clearly(tmp_path):
    stem, _ = save(tmp_path)
    wpath = tmp_path / "fkd.safetensors"
    raw = bytearray(wpath.read_bytes())
    raw[-10] ^= 0xFF  # one flipped byte in the tensor data
    wpath.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(stem, build_from_config)
    # garbage whose hash was (wrongly) recorded: safetensors itself refuses it
    wpath.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00not json")
    cpath = tmp_path / "fkd.json"
    cfg = json.loads(cpath.read_text())
    cfg["weights_sha256"] = file_sha256(wpath)
    cpath.write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="cannot be read as safetensors"):
        load_checkpoint(stem, build_from_config)
    cpath.write_text("{ not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_checkpoint(stem, build_from_config)
    with pytest.raises(CheckpointError, match="do not exist"):
        load_checkpoint(tmp_path / "nothing", build_from_config)
    assert isinstance(CheckpointError("x"), ValueError)


def test_wrong_format_version_and_dtype_fail_clearly(tmp_path):
    stem, _ = save(tmp_path)
    cpath = tmp_path / "fkd.json"
    good = json.loads(cpath.read_text())
    cpath.write_text(json.dumps({**good, "format_version": FORMAT_VERSION + 1}))
    with pytest.raises(CheckpointError, match=f"format_version {FORMAT_VERSION + 1}"):
        load_checkpoint(stem, build_from_config)
    cpath.write_text(json.dumps({**good, "storage_dtype": "fp16"}))  # but the tensors are fp32
    with pytest.raises(CheckpointError, match="stored as torch.float32, expected torch.float16"):
        load_checkpoint(stem, build_from_config)
    with pytest.raises(CheckpointError, match="dtype must be one of"):
        save_checkpoint(tmp_path / "x", small_fkd(), dtype="int8")


def test_load_default_registry(tmp_path, monkeypatch):
    assert "verticoder" in vm.list_defaults()
    with pytest.raises(ValueError, match="unknown default model 'nope'"):
        vm.load_default("nope")
    monkeypatch.setattr(vm, "WEIGHTS_DIR", tmp_path)
    with pytest.raises(ValueError, match="no shipped weights for 'verticoder'"):
        vm.load_default("verticoder")
    model = small_fkd()
    save_checkpoint(tmp_path / "verticoder", model, dtype="fp16")
    dyn = vm.load_default("verticoder", dtype="fp32")
    assert isinstance(dyn, VerticoderDynamics) and isinstance(dyn, vp.dynamics.Dynamics)
    heights = np.random.default_rng(0).random((120, 80)).astype(np.float32) * 0.1
    m = vp.ElevationMap(heights, 0.01)
    state = vp.State.at_rest([0.6, 0.4, 0.05, 0.0, 0.0, 0.0])
    poses = dyn.rollout(state, torch.full((3, 4, 2), 0.5), m)
    assert poses.shape == (3, 4, 6) and torch.isfinite(poses).all()
