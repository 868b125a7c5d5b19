"""Every checkpoint field is validated at load (issue 13): each bad value is a CheckpointError naming
the file and the field, non-finite weights are refused. Mutations of the shipped TAL / VertiCoder
checkpoints, loaded by the real loader."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from vertiplan.models.checkpoint import CheckpointError, file_sha256
from vertiplan.models.stages import load_trained

WEIGHTS = Path(__file__).resolve().parents[1] / "models" / "weights"


def _copy(tmp_path: Path, name: str) -> Path:
    for ext in (".json", ".safetensors"):
        shutil.copy(WEIGHTS / f"{name}{ext}", tmp_path / f"{name}{ext}")
    return tmp_path / name


def _edit(stem: Path, path: str, value) -> None:
    cfg = json.loads(stem.with_suffix(".json").read_text())
    *parents, last = path.split(".")
    node = cfg
    for p in parents:
        node = node[p]
    node[last] = value
    stem.with_suffix(".json").write_text(json.dumps(cfg))  # json writes NaN as the token NaN


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("arch.config.features", -1, "TALConfig.features must be a positive integer, got -1"),
        ("arch.config.features", 2.5, "TALConfig.features must be a positive integer"),
        ("arch.config.bogus", 1, r"unknown TALConfig fields: \['bogus'\]"),
        ("arch.config.channels", "abc", "TALConfig.channels must be a list"),
        ("arch.config.channels", [16, "x", 64], r"TALConfig.channels\[1\] must be a positive integer"),
        ("arch.config.snap", -5, "TALConfig.snap must be a finite number >= 0"),
        ("arch.config.angle_scale", math.nan, "config.arch.config.angle_scale is nan"),
        ("arch.config.window", math.inf, "config.arch.config.window is inf"),
        ("stats.delta_scale", [math.nan] * 6, r"config.stats.delta_scale\[0\] is nan"),
        ("robot.wheelbase", -1, "robot: RobotSpec.wheelbase must be a finite positive number"),
        ("robot.wheelbase", "x", "robot: RobotSpec.wheelbase must be a finite positive number"),
        ("robot.wings", 2.0, "robot: unknown RobotSpec fields"),
        ("robot", [1, 2], "robot must be an object"),
        ("arch.config", "nope", "TALConfig must be a JSON object"),
    ],
)
def test_bad_tal_config_field_is_a_checkpoint_error_naming_file_and_field(tmp_path, field, value, message):
    stem = _copy(tmp_path, "tal")
    _edit(stem, field, value)
    with pytest.raises(CheckpointError, match=message) as e:
        load_trained(stem)
    assert str(stem.with_suffix(".json")) in str(e.value)


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("arch.backbone.d_model", 0, "VertiCoderConfig.d_model must be a positive integer"),
        ("arch.backbone.swae.latent_dim", "big", "SWAEConfig.latent_dim must be a positive integer"),
        ("arch.backbone.dropout", -0.5, "VertiCoderConfig.dropout must be a finite number >= 0"),
    ],
)
def test_bad_verticoder_config_field_names_it(tmp_path, field, value, message):
    stem = _copy(tmp_path, "verticoder_ikd_frozen")
    _edit(stem, field, value)
    with pytest.raises(CheckpointError, match=message) as e:
        load_trained(stem)
    assert "verticoder_ikd_frozen.json" in str(e.value)


def test_head_block_is_checked(tmp_path):
    stem = _copy(tmp_path, "verticoder_ikd_frozen")
    cfg = json.loads(stem.with_suffix(".json").read_text())
    assert "head" in cfg["arch"]
    for value, message in (
        ({"hidden": "abc"}, "arch.head.hidden must be a list"),
        ({"dropout": 3.0}, r"arch.head.dropout must be in \[0, 1\)"),
    ):
        _edit(stem, "arch.head", value)
        with pytest.raises(CheckpointError, match=message):
            load_trained(stem)


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_weights_are_refused_even_with_a_matching_hash(tmp_path, bad):
    stem = _copy(tmp_path, "tal")
    wpath = stem.with_suffix(".safetensors")
    tensors = load_file(str(wpath))
    name = sorted(k for k, t in tensors.items() if t.is_floating_point())[0]
    tensors[name] = tensors[name].clone()
    tensors[name].view(-1)[0] = bad
    save_file(tensors, str(wpath))
    _edit(stem, "weights_sha256", file_sha256(wpath))  # a consistent, re-hashed checkpoint
    with pytest.raises(CheckpointError, match=f"tensor '{name}' holds 1 non-finite value") as e:
        load_trained(stem)
    assert str(wpath) in str(e.value)


def test_unmodified_copy_loads(tmp_path):
    m = load_trained(_copy(tmp_path, "tal"))
    assert isinstance(m, torch.nn.Module)
