"""vertiplan.models: SWAE, VertiCoder and heads, E2E / TAL / WM-VCT baselines, training, checkpoints.

Shipped default models: ``load_default(name)`` -> a :class:`~vertiplan.dynamics.Dynamics` built from
``models/weights/<name>.safetensors`` + ``<name>.json``; ``list_defaults()`` lists the names.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"

# name -> "module:function". The function is called as fn(stem: Path, device=..., **kwargs) with
# stem = WEIGHTS_DIR / name and returns a Dynamics. Each model owner adds ONE line here.
DEFAULTS: dict[str, str] = {
    "verticoder": "vertiplan.models.verticoder_dynamics:load_default",
    "e2e": "vertiplan.models.baselines_common:load_default_dynamics",
    "tal": "vertiplan.models.baselines_common:load_default_dynamics",
    "wmvct": "vertiplan.models.baselines_common:load_default_dynamics",
}


def list_defaults() -> list[str]:
    """Names accepted by :func:`load_default` (whether or not their weights are present)."""
    return sorted(DEFAULTS)


def weights_stem(name: str) -> Path:
    """``models/weights/<name>`` (the checkpoint stem of a shipped default)."""
    return WEIGHTS_DIR / name


def load_default(name: str, device: Any = "cpu", **kwargs: Any):
    """The shipped default model ``name`` as a Dynamics on ``device`` (extra kwargs go to its
    builder, e.g. ``dtype="fp32"`` for VertiCoder). ValueError for an unknown name or missing weights."""
    if name not in DEFAULTS:
        raise ValueError(f"unknown default model {name!r}; available: {list_defaults()}")
    stem = weights_stem(name)
    if not stem.with_name(name + ".safetensors").is_file() or not stem.with_name(name + ".json").is_file():
        raise ValueError(
            f"no shipped weights for {name!r} at {stem}.safetensors/.json; train them with "
            f"`vertiplan train ...` (see README) and export the checkpoint there"
        )
    modname, fn = DEFAULTS[name].split(":")
    return getattr(importlib.import_module(modname), fn)(stem, device=device, **kwargs)


def load_default_head(kind: str, device: Any = "cpu"):
    """A shipped VertiCoder head ("fkd", "ikd", "bc" or "pr") as a trained module (not a Dynamics):
    IKD -> action from ctx and a desired next pose, BC -> action towards a robot-frame goal,
    PR -> next patch. See :func:`vertiplan.models.stages.load_default_head`."""
    from vertiplan.models.stages import load_default_head as _load

    return _load(kind, device=device)
