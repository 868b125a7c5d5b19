"""What every training run of a stage does around its loop: its :class:`TrainConfig` from the recipe
(:data:`~vertiplan.models.recipes.STAGES`) and the options, the ``--resume`` check, starting from an
earlier checkpoint (``--init``), where a frozen head's ctx is cached, and what its checkpoint
config records."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from vertiplan.data.cache import ctx_cache_path
from vertiplan.models.checkpoint import read_config
from vertiplan.models.export import load_head
from vertiplan.models.recipes import STAGES, TrainOptions, stage_defaults
from vertiplan.models.registry import check_finished, load_trained
from vertiplan.models.train import TrainConfig, count_parameters, resolve_device


def train_config(stage: str, options: TrainOptions) -> TrainConfig:
    """The training-loop settings of ``stage``: ``options`` where given, else the recipe's defaults."""
    d = stage_defaults(stage, options)
    o = options
    return TrainConfig(
        epochs=d["epochs"],
        batch_size=d["batch_size"],
        lr=d["lr"],
        weight_decay=d["weight_decay"],
        warmup_frac=d["warmup_frac"],
        grad_clip=d["grad_clip"],
        seed=o.seed,
        max_steps=o.max_steps,
        device=o.device,
        amp=o.amp,
        workers=o.workers,
        save_every=o.save_every,
        progress=o.progress,
    )


def begin_run(stage: str, options: TrainOptions, out: str | Path) -> TrainConfig:
    """What every training run does first: its TrainConfig, the ``--resume`` check (``out`` must
    hold a training state to continue from) and the torch thread count."""
    cfg = train_config(stage, options)
    if options.resume and not (Path(out) / "train_state.json").is_file():
        raise ValueError(f"--resume: {out} holds no training state to continue from")
    if options.threads:
        torch.set_num_threads(int(options.threads))
    return cfg


def init_from(module: nn.Module, stage: str, path: str, backbone: str | None = None) -> None:
    """Copy the weights of the finished checkpoint ``path`` into ``module`` (same architecture).
    ``backbone``: the stage's ``--backbone``; a head stored without its backbone must have been
    trained on that one (its backbone weights are copied too, so another would be silently replaced)."""
    check_finished(path)
    cfg = read_config(path)
    if cfg.get("head_only") and backbone is not None:
        if read_config(backbone).get("weights_sha256") != cfg.get("backbone_sha256"):
            raise ValueError(
                f"--init {path} is a head trained on the backbone {cfg['backbone_weights']!r}, "
                f"not on --backbone {backbone}; pass that backbone"
            )
    if cfg.get("head_only") or cfg.get("without_swae"):
        # a shipped head stored without its backbone / SWAE (models/weights/verticoder_<kind>) loads
        # with the checkpoint it names beside it, so a fine-tune can start from the shipped weights
        source = load_head(path)
    else:
        source = load_trained(path)
    missing, unexpected = module.load_state_dict(source.state_dict(), strict=False)
    if missing or unexpected:
        raise ValueError(
            f"--init {path} does not fit the {stage} model (missing {missing[:5]}, "
            f"unexpected {unexpected[:5]})"
        )


def ctx_cache_of(
    stage: str, module: nn.Module, options: TrainOptions, data_hash: str | None, n: int
) -> Path | None:
    """Where a frozen head's ctx is cached (None: not cached)."""
    if STAGES[stage].data != "head" or options.finetune or options.cache_dir is None:
        return None
    sha = read_config(options.backbone)["weights_sha256"]
    return ctx_cache_path(options.cache_dir, sha, bool(module.mask_last_action), data_hash, n)


def checkpoint_config(
    stage: str, options: TrainOptions, cfg: TrainConfig, module: nn.Module, provenance: Mapping[str, Any]
) -> dict[str, Any]:
    """What a stage's checkpoint config records besides ``arch`` / ``stats`` (which
    ``save_checkpoint`` takes from the module): the stage, data hash, robot, training settings."""
    learn, total = count_parameters(module)
    extra = {
        **provenance,
        "stage": stage,
        "train": {**cfg.to_dict(), "device": str(resolve_device(cfg.device))},
        "params": {"learnable": learn, "total": total},
    }
    for need in STAGES[stage].needs:  # the earlier-stage checkpoints it was built on
        extra[f"{need}_checkpoint"] = str(getattr(options, need))
    return extra
