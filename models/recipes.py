"""The training recipes of the model stages: one table, :data:`STAGES`, that says for every stage
what it trains, on what data, with which defaults, what it loads from earlier stages and which
training loop runs it. ``vertiplan train`` (its stage choices and help), the stage code
(:mod:`vertiplan.models.stages`, :mod:`~vertiplan.models.multistep_train`,
:mod:`~vertiplan.models.verticoder_latent_train`) and the option defaults all read it;
:class:`TrainOptions` are the options a run overrides it with.

=====================  ===========================================  ===================================
stage                  trains                                       loads (``needs``)
=====================  ===========================================  ===================================
``swae``               SWAE patch autoencoder                       --
``verticoder``         VertiCoder pretext (masked tokens + next     ``swae`` (a trained SWAE)
                       patch embedding)
``fkd`` ``ikd``        heads on ctx, frozen backbone (default) or   ``backbone`` (a trained VertiCoder)
``bc`` ``pr``          ``finetune=True``
``e2e``                ResNet + MLP end-to-end, ``task``            --
                       fkd|ikd|bc|pr, ``depth``, ``width``
``tal``                TAL 6-DoF FKD                                --
``wmvct``              WM-VCT footprint model (z, roll, pitch)      --
``verticoder-latent``  latent rollout cell on an N-step unrolled    ``backbone`` (a VertiCoder or a
                       loss; ``finetune``: backbone and cell        fine-tuned FKD); ``init`` (a cell,
                                                                    with ``finetune``)
=====================  ===========================================  ===================================

Defaults are AdamW with a cosine schedule and gradient clipping at 1.0, the VertiCoder paper's batch
sizes and learning rates, but epoch counts sized for a 2-core CPU (the paper trains the pretext for
300 epochs and the heads for 50 on a GPU). SWAE's learning rate is 1e-3 instead of the public code's
5e-5, because 5e-5 does not converge in the few epochs a CPU affords.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from vertiplan.models.verticoder import ORDERINGS

HEAD_STAGES = ("fkd", "ikd", "bc", "pr")
E2E_TASKS = ("fkd", "ikd", "bc", "pr")
MAX_HORIZON = 20
"""The longest unrolled horizon a multi-step loss trains on (the model history: 2 s)."""

DATA: dict[str, str] = {
    "patches": "the distinct terrain patches of the windows (one per window)",
    "latents": "windows with the SWAE latent of every distinct patch (computed once)",
    "head": "windows with SWAE latents; a frozen head on each window's ctx (computed once, cacheable)",
    "last_patch": "windows with their last patch and the next one",
    "tal": "windows with TAL's world-aligned map window under p_t",
    "unrolled": "windows with the N recorded future actions and poses, crops from the episode maps",
}
"""What a stage trains on (a recipe's ``data``), built by :func:`vertiplan.models.stages.prepare_dataset`
(``unrolled``: by the multi-step loops)."""


@dataclass(frozen=True)
class StageSpec:
    """One stage's recipe: its name and help line, the training-loop defaults (epochs sized for a
    CPU, global batch, AdamW lr and weight decay, warm-up fraction, gradient clip), what it trains on
    (``data``, a :data:`DATA` key), the options naming the earlier-stage checkpoints it loads
    (``needs``), the loop that trains it (``loop``: "stage" -- :func:`~vertiplan.models.stages.train_stage`
    -- or "latent" -- :mod:`~vertiplan.models.verticoder_latent_train`), whether ``--horizon`` trains it
    on the unrolled loss (``multistep``) and its default horizon, the option that names its variant in
    the training state (``variant``: "task" or "finetune"), and the defaults of a ``--finetune`` run
    where they differ (``finetune_epochs``, ``finetune_lr``)."""

    name: str
    help: str
    epochs: int
    batch_size: int
    lr: float
    weight_decay: float
    warmup_frac: float = 0.05
    grad_clip: float = 1.0
    data: str = "latents"
    needs: tuple[str, ...] = ()
    loop: str = "stage"
    multistep: bool = False
    horizon: int | None = None
    variant: str | None = None
    finetune_epochs: int | None = None
    finetune_lr: float | None = None


def _head(name: str, what: str) -> StageSpec:
    return StageSpec(name, f"{what} head (needs --backbone)", 10, 32, 1e-3, 0.01, data="head",
                     needs=("backbone",), variant="finetune")  # fmt: skip


STAGES: dict[str, StageSpec] = {
    "swae": StageSpec("swae", "SWAE patch autoencoder", 8, 256, 1e-3, 1e-4, data="patches"),
    "verticoder": StageSpec(
        "verticoder", "VertiCoder pretext (needs --swae)", 6, 512, 5e-4, 0.05, needs=("swae",)
    ),
    "fkd": _head("fkd", "forward-kinodynamics"),
    "ikd": _head("ikd", "inverse-kinodynamics"),
    "bc": _head("bc", "behaviour-cloning"),
    "pr": _head("pr", "patch-reconstruction"),
    "e2e": StageSpec(
        "e2e",
        "ResNet + MLP end-to-end baseline (--task)",
        6,
        32,
        1e-3,
        0.01,
        data="last_patch",
        multistep=True,
        variant="task",
    ),  # fmt: skip
    "tal": StageSpec(
        "tal", "TAL terrain-attentive 6-DoF FKD", 10, 64, 1e-3, 0.01, data="tal", multistep=True
    ),
    "wmvct": StageSpec(
        "wmvct",
        "WM-VCT footprint model on planar kinematics",
        10,
        64,
        1e-3,
        0.01,
        data="last_patch",
        multistep=True,
    ),  # fmt: skip
    # its own loop on precomputed ctx (--finetune: backbone and cell together, on SWAE latents)
    "verticoder-latent": StageSpec(
        "verticoder-latent",
        "VertiCoder latent rollout, N-step loss (--backbone)",
        12,
        128,
        2e-3,
        1e-4,
        data="unrolled",
        needs=("backbone",),
        loop="latent",
        horizon=MAX_HORIZON,
        finetune_epochs=10,
        finetune_lr=1e-3,
    ),  # fmt: skip
}

MULTISTEP_KINDS = tuple(name for name, spec in STAGES.items() if spec.multistep)
"""Stages with a multi-step (``--horizon``) option besides ``verticoder-latent``."""


def check_stage(stage: str) -> None:
    """ValueError for a stage name that is not in :data:`STAGES`."""
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; expected one of {sorted(STAGES)}")


def stages_needing(option: str) -> list[str]:
    """The stages whose recipe loads the checkpoint named by ``option`` ("swae", "backbone")."""
    return [name for name, spec in STAGES.items() if option in spec.needs]


@dataclass
class TrainOptions:
    """The options of one training stage (``vertiplan train STAGE``'s options, by the same names
    with underscores). None means the stage's default (its :data:`STAGES` recipe).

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
    fkd), tal, wmvct (the recipes with ``multistep``) train on the N-step unrolled pose error when it
    is given (:mod:`vertiplan.models.multistep_train`), else on their 1-step loss.
    ``branched`` (verticoder-latent, and the multi-step loss of e2e / tal / wmvct): branched-rollout
    folders (train split) whose samples join the windows (:func:`vertiplan.models.unrolled.branched_futures`).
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
    branched: tuple[str, ...] | None = None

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


def pick(value: Any, default: Any) -> Any:
    """``value`` where an option is given, else the recipe's ``default``."""
    return default if value is None else value


def stage_defaults(stage: str, options: TrainOptions) -> dict[str, Any]:
    """The loop settings ``stage`` runs with: ``options`` where given, else the recipe's defaults
    (those of its ``--finetune`` run where the recipe has them)."""
    spec = STAGES[stage]
    o = options
    epochs, lr = spec.epochs, spec.lr
    if o.finetune and spec.finetune_epochs is not None:
        epochs = spec.finetune_epochs
    if o.finetune and spec.finetune_lr is not None:
        lr = spec.finetune_lr
    return {
        "epochs": pick(o.epochs, epochs),
        "batch_size": pick(o.batch_size, spec.batch_size),
        "lr": pick(o.lr, lr),
        "weight_decay": pick(o.weight_decay, spec.weight_decay),
        "warmup_frac": pick(o.warmup_frac, spec.warmup_frac),
        "grad_clip": pick(o.grad_clip, spec.grad_clip),
        "horizon": pick(o.horizon, spec.horizon),
    }


def stage_id(stage: str, options: TrainOptions) -> str:
    """The name stored in the training state: a resumed run must be the same stage and variant."""
    variant = STAGES[stage].variant
    if variant == "task":
        return f"{stage}-{options.task}"
    if variant == "finetune":
        return f"{stage}-{'finetune' if options.finetune else 'frozen'}"
    return stage
