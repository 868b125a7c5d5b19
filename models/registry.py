"""The trainable model stages: their defaults, their typed options, and the factory that builds a
freshly initialised model for a stage (and loads any trained one back).

====================  ===========================================  =====================================
stage                 trains                                       needs
====================  ===========================================  =====================================
``swae``              SWAE patch autoencoder                       --
``verticoder``        VertiCoder pretext (masked tokens + next     ``swae`` (a trained SWAE)
                      patch embedding)
``fkd`` ``ikd``       heads on ctx, frozen backbone (default) or   ``backbone`` (a trained VertiCoder)
``bc`` ``pr``         ``finetune=True``
``e2e``               ResNet + MLP end-to-end, ``task``            --
                      fkd|ikd|bc|pr, ``depth``, ``width``
``tal``               TAL 6-DoF FKD                                --
``wmvct``             WM-VCT footprint model (z, roll, pitch)      --
====================  ===========================================  =====================================

Defaults are AdamW with a cosine schedule and gradient clipping at 1.0, the VertiCoder paper's batch
sizes and learning rates, but epoch counts sized for a 2-core CPU (the paper trains the pretext for
300 epochs and the heads for 50 on a GPU). SWAE's learning rate is 1e-3 instead of the public code's
5e-5, because 5e-5 does not converge in the few epochs a CPU affords.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torch import nn

from vertiplan.models.verticoder import ORDERINGS

HEAD_STAGES = ("fkd", "ikd", "bc", "pr")
E2E_TASKS = ("fkd", "ikd", "bc", "pr")
BASELINE_KINDS = ("e2e", "tal", "wmvct")


@dataclass(frozen=True)
class StageSpec:
    """Defaults of one stage: epochs (sized for a CPU), global batch, AdamW lr and weight decay."""

    name: str
    help: str
    epochs: int
    batch_size: int
    lr: float
    weight_decay: float
    warmup_frac: float = 0.05


STAGES: dict[str, StageSpec] = {
    "swae": StageSpec("swae", "SWAE patch autoencoder", 8, 256, 1e-3, 1e-4),
    "verticoder": StageSpec("verticoder", "VertiCoder pretext (needs --swae)", 6, 512, 5e-4, 0.05),
    "fkd": StageSpec("fkd", "forward-kinodynamics head (needs --backbone)", 10, 32, 1e-3, 0.01),
    "ikd": StageSpec("ikd", "inverse-kinodynamics head (needs --backbone)", 10, 32, 1e-3, 0.01),
    "bc": StageSpec("bc", "behaviour-cloning head (needs --backbone)", 10, 32, 1e-3, 0.01),
    "pr": StageSpec("pr", "patch-reconstruction head (needs --backbone)", 10, 32, 1e-3, 0.01),
    "e2e": StageSpec("e2e", "ResNet + MLP end-to-end baseline (--task)", 6, 32, 1e-3, 0.01),
    "tal": StageSpec("tal", "TAL terrain-attentive 6-DoF FKD", 10, 64, 1e-3, 0.01),
    "wmvct": StageSpec("wmvct", "WM-VCT footprint model on planar kinematics", 10, 64, 1e-3, 0.01),
    # trained by vertiplan.models.verticoder_latent_train (its own loop on precomputed ctx)
    "verticoder-latent": StageSpec(
        "verticoder-latent", "VertiCoder latent rollout, N-step loss (--backbone)", 12, 128, 2e-3, 1e-4
    ),
}


@dataclass
class TrainOptions:
    """The options of one training stage (``vertiplan train STAGE``'s options, by the same names
    with underscores). None means the stage's default (:data:`STAGES`).

    Optimisation: ``epochs``, ``batch_size`` (global, split across DDP processes), ``lr`` (peak),
    ``weight_decay`` (matrices only), ``warmup_frac``, ``grad_clip`` (default 1.0), ``max_steps`` (a
    cap on the optimiser steps), ``max_windows`` (train on a seeded random subset of the windows),
    ``seed`` (initialisation, data order, masking).
    Dependencies: ``swae`` (verticoder: a trained SWAE checkpoint stem), ``backbone`` (heads: a
    trained VertiCoder), ``init`` (start from this checkpoint's weights), ``finetune`` (heads: train
    the backbone too; default frozen).
    Architecture: ``task`` (e2e: fkd|ikd|bc|pr), ``depth`` / ``width`` (e2e ResNet), ``mask_ratio`` /
    ``ordering`` (verticoder), ``arch`` (further architecture fields, a dict or a JSON object text).
    Running: ``device`` (auto|cpu|cuda|cuda:N), ``amp`` (auto|bf16|off), ``workers`` (DataLoader
    processes), ``threads`` (torch CPU threads), ``cache_dir`` (frozen heads: where the backbone's
    ctx is cached), ``save_every`` (also checkpoint every N steps), ``resume`` (require a training
    state to continue from), ``progress`` (progress bars).
    Multi-step loss: ``horizon`` (unrolled steps, 1-20): verticoder-latent (default 20); e2e (task
    fkd), tal, wmvct train on the N-step unrolled pose error when it is given
    (:mod:`vertiplan.models.multistep_train`), else on their 1-step loss.
    """

    epochs: int | None = None
    batch_size: int | None = None
    lr: float | None = None
    weight_decay: float | None = None
    warmup_frac: float | None = None
    grad_clip: float | None = None
    seed: int = 0
    finetune: bool = False
    swae: str | None = None
    backbone: str | None = None
    init: str | None = None
    task: str = "fkd"
    depth: int | None = None
    width: int | None = None
    mask_ratio: float | None = None
    ordering: str | None = None
    arch: str | dict[str, Any] | None = None
    device: str = "auto"
    amp: str = "auto"
    max_steps: int | None = None
    max_windows: int | None = None
    workers: int = 0
    threads: int | None = None
    cache_dir: str | None = None
    save_every: int = 0
    resume: bool = False
    progress: bool = True
    horizon: int | None = None

    def __post_init__(self) -> None:
        if self.task not in E2E_TASKS:
            raise ValueError(f"task must be one of {E2E_TASKS}, got {self.task!r}")
        if self.ordering is not None and self.ordering not in ORDERINGS:
            raise ValueError(f"ordering must be one of {ORDERINGS}, got {self.ordering!r}")
        self.arch_kw()  # validates the JSON

    @classmethod
    def from_dict(cls, options: Mapping[str, Any]) -> TrainOptions:
        """The options named in ``options``; ValueError naming any option that does not exist."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ValueError(f"unknown training option(s) {unknown}; known: {sorted(known)}")
        return cls(**options)

    def arch_kw(self) -> dict[str, Any]:
        """``arch`` as a dict (ValueError when it is not a JSON object)."""
        if not self.arch:
            return {}
        if isinstance(self.arch, Mapping):
            return dict(self.arch)
        try:
            kw = json.loads(self.arch)
        except json.JSONDecodeError as e:
            raise ValueError(f"--arch must be a JSON object, got {self.arch!r}: {e}") from e
        if not isinstance(kw, dict):
            raise ValueError(f"--arch must be a JSON object, got {self.arch!r}")
        return kw


# ----------------------------------------------------------------------------------------------
# loading trained checkpoints


def check_finished(path: str | Path) -> None:
    """ValueError when the checkpoint ``path`` belongs to a training run that has not finished
    (its folder's train_state.json says so): every epoch exports a checkpoint, and building on a
    half-trained dependency would silently give a worse model."""
    from vertiplan.models.checkpoint import checkpoint_paths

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
    from vertiplan.models.checkpoint import load_checkpoint
    from vertiplan.models.heads import build_from_config

    check_finished(path)
    return load_checkpoint(path, build_from_config, expect={"arch": {"kind": kind}})


def load_trained(path: str | Path, device: str = "cpu") -> nn.Module:
    """Load any checkpoint written by a training stage (its kind is read from the config)."""
    from vertiplan.models.checkpoint import load_checkpoint, read_config

    cfg = read_config(path)
    arch = cfg.get("arch")
    kind = arch.get("kind") if isinstance(arch, dict) else None
    if kind is None:
        raise ValueError(f"checkpoint {path} has no arch.kind in its config")
    if kind in BASELINE_KINDS:
        from vertiplan.models.baselines_common import load_baseline

        return load_baseline(path, device=device, kind=kind)
    from vertiplan.models.heads import build_from_config

    return load_checkpoint(path, build_from_config, device=device)


# ----------------------------------------------------------------------------------------------
# building a fresh model for a stage


def _build_swae(stage: str, opt: TrainOptions, stats: Mapping[str, Any] | None) -> nn.Module:
    from vertiplan.models.swae import SWAE, SWAEConfig

    return SWAE(SWAEConfig(**opt.arch_kw()))


def _build_verticoder(stage: str, opt: TrainOptions, stats: Mapping[str, Any] | None) -> nn.Module:
    from vertiplan.models.verticoder import VertiCoder, VertiCoderConfig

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
    from vertiplan.models.heads import HEADS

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
    from vertiplan.models.e2e import E2E

    kw = {"task": opt.task, **opt.arch_kw()}
    if opt.depth is not None:
        kw["depth"] = opt.depth
    if opt.width is not None:
        kw["width"] = opt.width
    return E2E.from_stats(stats, **kw)


def _build_tal(stage: str, opt: TrainOptions, stats: Mapping[str, Any] | None) -> nn.Module:
    from vertiplan.models.tal import TAL

    return TAL.from_stats(stats, **opt.arch_kw())


def _build_wmvct(stage: str, opt: TrainOptions, stats: Mapping[str, Any] | None) -> nn.Module:
    from vertiplan.models.wmvct import WMVCT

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


def check_stage(stage: str) -> None:
    """ValueError for a stage name that is not in :data:`STAGES`."""
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; expected one of {sorted(STAGES)}")


def build_stage_module(
    stage: str, options: TrainOptions, stats: Mapping[str, Any] | None = None
) -> nn.Module:
    """A freshly initialised model for ``stage`` (seed the RNG first); ``stats``: the dataset's
    normalisation statistics (``delta_scale``, ``goal_scale``)."""
    check_stage(stage)
    return BUILDERS[stage](stage, options, stats)
