"""vertiplan.models: SWAE, VertiCoder and heads, E2E / TAL / WM-VCT baselines, training, checkpoints.

Shipped default models (``models/weights/``), all loaded here: ``load_default(name)`` -> a
:class:`~vertiplan.dynamics.Dynamics` built from ``<name>.safetensors`` + ``<name>.json``;
``list_defaults()`` lists the names; ``load_dynamics(name, stem)`` builds the same kind of Dynamics
from your own checkpoint; ``load_default_head(kind)`` gives a shipped VertiCoder head as a module.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

from vertiplan.models.baselines_common import load_baseline
from vertiplan.models.checkpoint import read_config
from vertiplan.models.export import load_head

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"

# name -> "module:function". The function is called as fn(stem: Path, device=..., **kwargs) with
# stem = the checkpoint stem and returns a Dynamics. A new model adds one line here.
DEFAULTS: dict[str, str] = {
    "verticoder": "vertiplan.models.registry:load_fkd_dynamics",
    "e2e": "vertiplan.models.baselines_common:load_default_dynamics",
    "tal": "vertiplan.models.baselines_common:load_default_dynamics",
    "wmvct": "vertiplan.models.baselines_common:load_default_dynamics",
    "verticoder-latent": "vertiplan.models.verticoder_latent:load_default",
    # backbone fine-tuned with the cell on the same multi-step loss (--finetune): its own backbone
    "verticoder-latent-ft": "vertiplan.models.verticoder_latent:load_default_ft",
    # the same baselines fine-tuned on the multi-step (unrolled) loss (vertiplan.models.multistep_train)
    "tal-ms": "vertiplan.models.baselines_common:load_default_dynamics",
    "wmvct-ms": "vertiplan.models.baselines_common:load_default_dynamics",
    "e2e-ms": "vertiplan.models.baselines_common:load_default_dynamics",
}


def list_defaults() -> list[str]:
    """Names accepted by :func:`load_default` (whether or not their weights are present)."""
    return sorted(DEFAULTS)


def weights_stem(name: str) -> Path:
    """``models/weights/<name>`` (the checkpoint stem of a shipped default)."""
    return WEIGHTS_DIR / name


def load_dynamics(name: str, stem: str | Path | None = None, device: Any = "cpu", **kwargs: Any):
    """The model ``name`` (a :func:`list_defaults` name) as a Dynamics on ``device``, from the checkpoint
    ``stem`` (``<stem>.safetensors`` + ``<stem>.json``; a path ending in either suffix is accepted;
    default: the shipped weights). Extra kwargs go to the model's builder, e.g. ``dtype="fp32"`` for
    VertiCoder. ValueError for an unknown name or missing files."""
    if name not in DEFAULTS:
        raise ValueError(f"unknown default model {name!r}; available: {list_defaults()}")
    if stem is None:
        stem = weights_stem(name)
        missing = [e for e in (".safetensors", ".json") if not stem.with_name(name + e).is_file()]
        if missing:
            raise ValueError(
                f"no shipped weights for {name!r} at {stem}.safetensors/.json; train them with "
                f"`vertiplan train ...` (see README) and export the checkpoint there"
            )
    else:
        stem = Path(stem)
        if stem.suffix in (".safetensors", ".json"):
            stem = stem.with_suffix("")
        for ext in (".safetensors", ".json"):
            if not stem.with_name(stem.name + ext).is_file():
                raise ValueError(f"checkpoint file {stem}{ext} does not exist")
    _check_kind(name, stem)
    modname, fn = DEFAULTS[name].split(":")
    builder = getattr(importlib.import_module(modname), fn)
    return builder(stem, device=device, **kwargs)


KINDS: dict[str, str] = {
    "verticoder": "fkd",
    "e2e": "e2e",
    "tal": "tal",
    "wmvct": "wmvct",
    "tal-ms": "tal",
    "wmvct-ms": "wmvct",
    "e2e-ms": "e2e",
}
"""Model name -> the ``arch.kind`` its checkpoints carry (a VertiCoder dynamics is its FKD head)."""


def _check_kind(name: str, stem: Path) -> None:
    """ValueError unless the checkpoint at ``stem`` is a ``name`` model by its own ``arch.kind``: the
    checkpoint decides what it is, whatever its file is called, and a wrong one is never run as
    another (TAL weights under ``tal-mppi``, not WM-VCT labelled as TAL)."""
    arch = read_config(stem).get("arch")
    kind = arch.get("kind") if isinstance(arch, dict) else None
    want = KINDS.get(name)
    if want is None:  # a model whose loader checks its own checkpoint (e.g. verticoder-latent)
        return
    if kind != want:
        fits = [n for n, k in KINDS.items() if k == kind]
        hint = f"; it is a {fits[0]!r} model (use it with {fits[0]}-mppi)" if fits else ""
        raise ValueError(
            f"checkpoint {stem} holds arch.kind {kind!r}, but the {name!r} model needs {want!r}{hint}"
        )


def load_default(name: str, device: Any = "cpu", **kwargs: Any):
    """The shipped default model ``name`` as a Dynamics on ``device`` (extra kwargs go to its
    builder, e.g. ``dtype="fp32"`` for VertiCoder). ValueError for an unknown name or missing weights."""
    return load_dynamics(name, None, device=device, **kwargs)


HEAD_KINDS = ("fkd", "ikd", "bc", "pr", "ikd-frozen")


def load_default_head(kind: str, device: Any = "cpu"):
    """A shipped VertiCoder head ("fkd", "ikd", "bc", "pr" or "ikd-frozen") as a trained module in
    eval mode (not a Dynamics): FKD -> next pose, IKD -> action from ctx and a desired next pose, BC ->
    action towards a robot-frame goal, PR -> next patch. The FKD model ships as "verticoder" (fine-tuned
    backbone + head), IKD as "verticoder_ikd" (fine-tuned: its own backbone + head, the frozen SWAE
    from "swae"), the frozen-backbone IKD as "verticoder_ikd_frozen" and BC / PR as
    "verticoder_<kind>" (head only, on the backbone checkpoint named in its config). Every head runs on
    the backbone it was trained with; a changed one is refused (hash check)."""
    if kind not in HEAD_KINDS:
        raise ValueError(f"kind must be one of {HEAD_KINDS}, got {kind!r}")
    name = "verticoder" if kind == "fkd" else "verticoder_" + kind.replace("-", "_")
    return load_head(weights_stem(name), device=device)


POLICIES: dict[str, str] = {"e2e-bc": "e2e_bc"}
"""Shipped non-VertiCoder policies (not Dynamics) -> their weights file in models/weights/."""


def load_default_policy(name: str, device: Any = "cpu"):
    """A shipped policy model by name ("e2e-bc": the E2E ResNet BC model, robot-frame goal -> action)
    as a trained module in eval mode. ValueError for an unknown name, missing weights or weights of
    another model."""
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; available: {sorted(POLICIES)}")
    stem = weights_stem(POLICIES[name])
    if not stem.with_name(stem.name + ".json").is_file():
        raise ValueError(f"no shipped weights for {name!r} at {stem}.json (see models/weights/TRAIN.sh)")
    task = ((read_config(stem).get("arch") or {}).get("config") or {}).get("task")
    if task != "bc":
        raise ValueError(f"{stem} holds an E2E model of task {task!r}, not the BC policy {name!r} needs")
    return load_baseline(stem, device=device, kind="e2e")
