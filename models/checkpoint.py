"""Checkpoints: ``<stem>.safetensors`` (weights) + ``<stem>.json`` (config). Never pickle.

The JSON config holds whatever the caller passes (by convention ``arch``, ``stats`` (normalisation
statistics), ``robot`` (RobotSpec dict), ``data_hash``, training info) plus what this module adds:
``format_version``, ``storage_dtype`` ("fp32" | "fp16"), ``weights_sha256`` (of the .safetensors file,
so a corrupt or swapped weights file is caught) and ``tensors`` (name -> [shape, stored dtype]).
``arch`` and ``stats`` default to ``module.arch()`` / ``module.stats()`` when the module has them.

:func:`load_checkpoint` checks, in order: both files exist, the JSON parses, the format version,
that no config value is NaN / inf, the ``robot`` block (a valid RobotSpec), the weights hash, an
optional ``expect`` dict against the config, that every stored tensor is finite, then builds the
module with ``build_fn(config)`` (any failure there, e.g. a field of the wrong type, becomes a
CheckpointError) and compares keys, shapes and dtypes one by one. Every failure raises
:class:`CheckpointError` (a ``ValueError``) whose message names the file and the mismatch.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from vertiplan.files import atomic_path
from vertiplan.types import RobotSpec

FORMAT_VERSION = 1
STORAGE_DTYPES = {"fp32": torch.float32, "fp16": torch.float16}


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupt, or does not match what the caller builds / expects."""


def checkpoint_paths(path_stem: str | os.PathLike) -> tuple[Path, Path]:
    """(weights, config) paths of a checkpoint stem; a trailing .safetensors / .json is dropped."""
    p = Path(path_stem)
    if p.suffix in (".safetensors", ".json"):
        p = p.with_suffix("")
    return p.with_name(p.name + ".safetensors"), p.with_name(p.name + ".json")


def _jsonable(x: Any) -> Any:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().tolist()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        raise CheckpointError(f"config value {x!r} is not finite; JSON configs must be finite")
    return x


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_checkpoint(
    path_stem: str | os.PathLike,
    module: nn.Module,
    config: dict[str, Any] | None = None,
    *,
    dtype: str = "fp32",
) -> tuple[Path, Path]:
    """Write ``module.state_dict()`` and ``config`` as ``<stem>.safetensors`` + ``<stem>.json``.

    ``dtype="fp16"`` stores floating tensors as float16 (half the size, for shipped weights); they
    are cast back to the module's dtype on load. Returns (weights path, config path). Both files are
    written to temporary names first and renamed, so a crash never leaves half a checkpoint.
    """
    if dtype not in STORAGE_DTYPES:
        raise CheckpointError(f"dtype must be one of {sorted(STORAGE_DTYPES)}, got {dtype!r}")
    wpath, cpath = checkpoint_paths(path_stem)
    cfg = dict(config or {})
    if "arch" not in cfg and hasattr(module, "arch"):
        cfg["arch"] = module.arch()
    if "stats" not in cfg and hasattr(module, "stats"):
        cfg["stats"] = module.stats()
    store = STORAGE_DTYPES[dtype]
    tensors: dict[str, torch.Tensor] = {}
    for name, t in module.state_dict().items():
        t = t.detach().to("cpu")
        if t.is_floating_point():
            t = t.to(store)
            if not torch.isfinite(t).all():
                raise CheckpointError(f"tensor {name!r} is not finite when stored as {dtype}")
        tensors[name] = t.contiguous().clone()
    cfg.update(
        format_version=FORMAT_VERSION,
        storage_dtype=dtype,
        tensors={k: [list(v.shape), str(v.dtype).removeprefix("torch.")] for k, v in tensors.items()},
    )
    wpath.parent.mkdir(parents=True, exist_ok=True)
    # the weights replace the old ones first, then the config naming their hash
    with atomic_path(cpath) as tmp_c, atomic_path(wpath) as tmp_w:
        meta = {"format_version": str(FORMAT_VERSION), "storage_dtype": dtype}
        save_file(tensors, str(tmp_w), metadata=meta)
        cfg["weights_sha256"] = file_sha256(tmp_w)
        tmp_c.write_text(json.dumps(_jsonable(cfg), indent=1, sort_keys=True, allow_nan=False))
    return wpath, cpath


def read_config(path_stem: str | os.PathLike) -> dict[str, Any]:
    """The checkpoint's JSON config (format version checked), without loading weights."""
    _, cpath = checkpoint_paths(path_stem)
    if not cpath.is_file():
        raise CheckpointError(f"checkpoint config {cpath} does not exist")
    try:
        cfg = json.loads(cpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"checkpoint config {cpath} is not valid JSON: {e}") from e
    if not isinstance(cfg, dict):
        raise CheckpointError(f"checkpoint config {cpath} must hold a JSON object")
    version = cfg.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {cpath} has format_version {version!r}; "
            f"this vertiplan reads version {FORMAT_VERSION}"
        )
    if cfg.get("storage_dtype") not in STORAGE_DTYPES:
        raise CheckpointError(f"checkpoint {cpath} has unknown storage_dtype {cfg.get('storage_dtype')!r}")
    bad = _non_finite(cfg, "config")
    if bad:  # json.loads accepts NaN / Infinity; a config value must never be one
        raise CheckpointError(
            f"checkpoint config {cpath}: {bad[0]} is {bad[1]!r}; config values must be finite"
        )
    if cfg.get("robot") is not None:  # null: a model that carries no robot (e.g. the SWAE)
        if not isinstance(cfg["robot"], dict):
            raise CheckpointError(f"checkpoint config {cpath}: robot must be an object, got {cfg['robot']!r}")
        try:
            RobotSpec.from_dict(cfg["robot"])
        except ValueError as e:
            raise CheckpointError(f"checkpoint config {cpath}: robot: {e}") from None
    return cfg


def _non_finite(x: Any, path: str) -> tuple[str, float] | None:
    """(path, value) of the first NaN / inf float in a parsed JSON value, else None."""
    if isinstance(x, float) and not math.isfinite(x):
        return path, x
    if isinstance(x, dict):
        items = ((f"{path}.{k}", v) for k, v in x.items())
    elif isinstance(x, list):
        items = ((f"{path}[{i}]", v) for i, v in enumerate(x))
    else:
        return None
    for p, v in items:
        bad = _non_finite(v, p)
        if bad:
            return bad
    return None


def _compare(expect: Any, got: Any, path: str) -> str | None:
    if isinstance(expect, dict):
        if not isinstance(got, dict):
            return f"{path}: expected a dict, checkpoint has {got!r}"
        for k, v in expect.items():
            if k not in got:
                return f"{path}.{k}: missing from the checkpoint config (expected {v!r})"
            msg = _compare(v, got[k], f"{path}.{k}")
            if msg:
                return msg
        return None
    norm_e, norm_g = _jsonable(expect), _jsonable(got)
    if norm_e != norm_g:
        return f"{path}: expected {norm_e!r}, checkpoint has {norm_g!r}"
    return None


def load_checkpoint(
    path_stem: str | os.PathLike,
    build_fn: Callable[[dict[str, Any]], nn.Module],
    *,
    expect: dict[str, Any] | None = None,
    device: str | torch.device = "cpu",
) -> nn.Module:
    """Build ``build_fn(config)`` and load the checkpoint's weights into it (strictly).

    ``expect``: config entries that must match (nested dicts compared key by key), e.g.
    ``{"arch": {"kind": "fkd"}}``. The returned module carries the config as
    ``module.checkpoint_config``. Raises :class:`CheckpointError` naming the first mismatch.
    """
    wpath, cpath = checkpoint_paths(path_stem)
    if not wpath.is_file():
        raise CheckpointError(f"checkpoint weights {wpath} do not exist")
    cfg = read_config(path_stem)
    sha = file_sha256(wpath)
    if cfg.get("weights_sha256") != sha:
        raise CheckpointError(
            f"checkpoint weights {wpath} are corrupt or do not belong to {cpath.name} "
            f"(sha256 {sha[:12]}..., config says {str(cfg.get('weights_sha256'))[:12]}...)"
        )
    if expect:
        msg = _compare(expect, cfg, "config")
        if msg:
            raise CheckpointError(f"checkpoint {cpath} does not match what was expected: {msg}")
    try:
        stored = load_file(str(wpath))
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"checkpoint weights {wpath} cannot be read as safetensors: {e}") from e
    for k, t in stored.items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            n_bad = int((~torch.isfinite(t)).sum())
            raise CheckpointError(
                f"checkpoint weights {wpath}: tensor {k!r} holds {n_bad} non-finite value(s) (NaN / inf); "
                "a model with them would only ever predict NaN"
            )
    try:
        module = build_fn(cfg)
    except CheckpointError:
        raise
    except Exception as e:  # any config the model cannot be built from: say which file, and why
        raise CheckpointError(f"checkpoint config {cpath} cannot build the model: {e}") from e
    if not isinstance(module, nn.Module):
        raise CheckpointError(f"build_fn returned {type(module).__name__}, not a torch.nn.Module")
    want = module.state_dict()
    missing = sorted(set(want) - set(stored))
    unexpected = sorted(set(stored) - set(want))
    if missing or unexpected:
        raise CheckpointError(
            f"checkpoint {wpath} does not fit the model built from its config: "
            f"missing keys {missing[:5]}{' ...' if len(missing) > 5 else ''}, "
            f"unexpected keys {unexpected[:5]}{' ...' if len(unexpected) > 5 else ''}"
        )
    store = STORAGE_DTYPES[cfg["storage_dtype"]]
    out = {}
    for k, ref in want.items():
        t = stored[k]
        if tuple(t.shape) != tuple(ref.shape):
            raise CheckpointError(
                f"checkpoint {wpath}: tensor {k!r} has shape {tuple(t.shape)}, the model expects "
                f"{tuple(ref.shape)}"
            )
        expected_dtype = store if ref.is_floating_point() else ref.dtype
        if t.dtype != expected_dtype:
            raise CheckpointError(
                f"checkpoint {wpath}: tensor {k!r} is stored as {t.dtype}, expected {expected_dtype} "
                f"(storage_dtype {cfg['storage_dtype']!r}, model dtype {ref.dtype})"
            )
        out[k] = t.to(ref.dtype)
    module.load_state_dict(out, strict=True)
    module.to(device)
    module.checkpoint_config = cfg
    return module
