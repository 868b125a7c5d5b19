"""Building and loading the models of the training stages: the factory that builds a freshly
initialised model for a stage (:data:`BUILDERS`, one builder per stage of the
:data:`~vertiplan.models.recipes.STAGES` recipes trained by the 1-step loop) and the loaders of the
checkpoints the stages write. The recipes (defaults, data, dependencies) and :class:`TrainOptions`
are :mod:`vertiplan.models.recipes`, re-exported here.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from torch import nn

from vertiplan.models.baselines_common import load_baseline
from vertiplan.models.checkpoint import checkpoint_paths, load_checkpoint, read_config
from vertiplan.models.e2e import E2E
from vertiplan.models.heads import HEADS, build_from_config
from vertiplan.models.recipes import (
    E2E_TASKS,
    HEAD_STAGES,
    STAGES,
    StageSpec,
    TrainOptions,
    check_stage,
)
from vertiplan.models.swae import SWAE, SWAEConfig
from vertiplan.models.tal import TAL
from vertiplan.models.verticoder import ORDERINGS, VertiCoder, VertiCoderConfig
from vertiplan.models.verticoder_dynamics import VerticoderDynamics
from vertiplan.models.wmvct import WMVCT

__all__ = [
    "BASELINE_KINDS",
    "BUILDERS",
    "E2E_TASKS",
    "HEAD_STAGES",
    "ORDERINGS",
    "STAGES",
    "StageSpec",
    "TrainOptions",
    "build_stage_module",
    "check_finished",
    "check_stage",
    "load_finished",
    "load_fkd_dynamics",
    "load_trained",
]

BASELINE_KINDS = ("e2e", "tal", "wmvct")


# ----------------------------------------------------------------------------------------------
# loading trained checkpoints


def check_finished(path: str | Path) -> None:
    """ValueError when the checkpoint ``path`` belongs to a training run that has not finished
    (its folder's train_state.json says so): every epoch exports a checkpoint, and building on a
    half-trained dependency would silently give a worse model."""
    state = checkpoint_paths(path)[1].parent / "train_state.json"
    if state.is_file():
        info = json.loads(state.read_text())
        if not info.get("final", False):
            raise ValueError(
                f"{path} is from an unfinished training run ({state}: step {info.get('global_step')} of "
                f"{info.get('total_steps')}); finish it first"
            )


def load_finished(path: str | Path, kind: str) -> nn.Module:
    """The VertiCoder-family checkpoint ``path`` of ``kind`` ("swae", "verticoder", a head), from a
    finished training run (:func:`check_finished`)."""
    check_finished(path)
    return load_checkpoint(path, build_from_config, expect={"arch": {"kind": kind}})


def load_trained(path: str | Path, device: str = "cpu") -> nn.Module:
    """Load any checkpoint written by a training stage (its kind is read from the config)."""
    cfg = read_config(path)
    arch = cfg.get("arch")
    kind = arch.get("kind") if isinstance(arch, dict) else None
    if kind is None:
        raise ValueError(f"checkpoint {path} has no arch.kind in its config")
    if kind in BASELINE_KINDS:
        return load_baseline(path, device=device, kind=kind)
    return load_checkpoint(path, build_from_config, device=device)


def load_fkd_dynamics(stem: Any, device: Any = "cpu", dtype: str = "auto") -> VerticoderDynamics:
    """The FKD checkpoint at ``stem`` (``<stem>.safetensors`` + ``.json``) as a VerticoderDynamics
    (the ``load_dynamics`` builder of the "verticoder" model)."""
    fkd = load_checkpoint(stem, build_from_config, expect={"arch": {"kind": "fkd"}})
    return fkd.dynamics(device=device, dtype=dtype)


# ----------------------------------------------------------------------------------------------
# building a fresh model for a stage


def _build_swae(stage: str, opt: TrainOptions, stats: Mapping[str, Any] | None) -> nn.Module:
    return SWAE(SWAEConfig(**opt.arch_kw()))


def _build_verticoder(stage: str, opt: TrainOptions, stats: Mapping[str, Any] | None) -> nn.Module:
    if not opt.swae:
        raise ValueError("stage 'verticoder' needs --swae CKPT (a trained SWAE: run 'train swae' first)")
    swae = load_finished(opt.swae, "swae")
    kw = {"swae": swae.config, **opt.arch_kw()}
    if opt.mask_ratio is not None:
        kw["mask_ratio"] = opt.mask_ratio
    if opt.ordering is not None:
        kw["ordering"] = opt.ordering
    return VertiCoder(VertiCoderConfig(**kw), swae=swae, stats=dict(stats or {}))


def _build_head(stage: str, opt: TrainOptions, stats: Mapping[str, Any] | None) -> nn.Module:
    if not opt.backbone:
        raise ValueError(
            f"stage {stage!r} needs --backbone CKPT (a trained VertiCoder: run 'train verticoder' first)"
        )
    backbone = load_finished(opt.backbone, "verticoder")
    # the head keeps the backbone's delta_scale (the pretext saw deltas in those units); goal_scale
    # (BC) comes from the data
    head_stats = {**backbone.stats(), **{k: v for k, v in dict(stats or {}).items() if k == "goal_scale"}}
    return HEADS[stage](backbone, frozen=not opt.finetune, stats=head_stats, **opt.arch_kw())


def _build_e2e(stage: str, opt: TrainOptions, stats: Mapping[str, Any] | None) -> nn.Module:
    kw = {"task": opt.task, **opt.arch_kw()}
    if opt.depth is not None:
        kw["depth"] = opt.depth
    if opt.width is not None:
        kw["width"] = opt.width
    return E2E.from_stats(stats, **kw)


def _build_tal(stage: str, opt: TrainOptions, stats: Mapping[str, Any] | None) -> nn.Module:
    return TAL.from_stats(stats, **opt.arch_kw())


def _build_wmvct(stage: str, opt: TrainOptions, stats: Mapping[str, Any] | None) -> nn.Module:
    return WMVCT.from_stats(stats, **opt.arch_kw())


BUILDERS: dict[str, Callable[[str, TrainOptions, Mapping[str, Any] | None], nn.Module]] = {
    "swae": _build_swae,
    "verticoder": _build_verticoder,
    **{h: _build_head for h in HEAD_STAGES},
    "e2e": _build_e2e,
    "tal": _build_tal,
    "wmvct": _build_wmvct,
}
"""stage -> ``builder(stage, options, stats)`` returning a freshly initialised model for it."""


def build_stage_module(
    stage: str, options: TrainOptions, stats: Mapping[str, Any] | None = None
) -> nn.Module:
    """A freshly initialised model for ``stage`` (seed the RNG first); ``stats``: the dataset's
    normalisation statistics (``delta_scale``, ``goal_scale``)."""
    check_stage(stage)
    return BUILDERS[stage](stage, options, stats)
