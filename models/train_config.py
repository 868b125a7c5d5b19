"""The settings of one training run (:class:`TrainConfig`), what it returns (:class:`TrainResult`)
and the names of what it writes (:mod:`vertiplan.models.train` describes the loop)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

MODEL_STEM = "model"
LOG_NAME = "log.jsonl"

# Config fields that change the result of a run: resuming with different values would silently mix
# two runs, so it is refused. (workers, device, progress and save_every do not change the numbers.)
RESULT_KEYS = (
    "epochs",
    "batch_size",
    "lr",
    "weight_decay",
    "warmup_frac",
    "min_lr_frac",
    "grad_clip",
    "seed",
    "max_steps",
)


@dataclass
class TrainConfig:
    """Hyper-parameters of one training run.

    ``batch_size`` is the global batch (split across DDP processes). ``warmup_frac`` of the total steps
    ramp the learning rate linearly from 0 to ``lr``; the rest follow a cosine down to
    ``min_lr_frac * lr``. ``max_steps`` (optional) caps the total number of optimiser steps (the
    schedule is sized to the cap). ``amp`` in {"auto", "bf16", "off"}; ``device`` in {"auto", "cpu",
    "cuda", "cuda:N"}. ``save_every`` (steps, 0 = only at epoch ends) adds mid-epoch checkpoints.
    """

    epochs: int = 10
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup_frac: float = 0.05
    min_lr_frac: float = 0.01
    grad_clip: float = 1.0
    seed: int = 0
    max_steps: int | None = None
    device: str = "auto"
    amp: str = "auto"
    workers: int = 0
    save_every: int = 0
    progress: bool = True

    def __post_init__(self) -> None:
        if int(self.epochs) < 1:
            raise ValueError(f"epochs must be >= 1, got {self.epochs}")
        if int(self.batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        for name in ("lr", "grad_clip"):
            v = float(getattr(self, name))
            if not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be a finite positive number, got {v}")
        if not (math.isfinite(float(self.weight_decay)) and float(self.weight_decay) >= 0):
            raise ValueError(f"weight_decay must be >= 0, got {self.weight_decay}")
        if not 0.0 <= float(self.warmup_frac) < 1.0:
            raise ValueError(f"warmup_frac must be in [0, 1), got {self.warmup_frac}")
        if not 0.0 <= float(self.min_lr_frac) <= 1.0:
            raise ValueError(f"min_lr_frac must be in [0, 1], got {self.min_lr_frac}")
        if self.max_steps is not None and int(self.max_steps) < 1:
            raise ValueError(f"max_steps must be >= 1 (or None), got {self.max_steps}")
        if self.amp not in ("auto", "bf16", "off"):
            raise ValueError(f"amp must be 'auto', 'bf16' or 'off', got {self.amp!r}")
        if int(self.workers) < 0:
            raise ValueError(f"workers must be >= 0, got {self.workers}")
        if int(self.save_every) < 0:
            raise ValueError(f"save_every must be >= 0, got {self.save_every}")
        resolve_device(self.device)  # validates the name

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class TrainResult:
    """What :func:`fit` returns: the trained module, its checkpoint stem, per-epoch mean losses,
    the number of optimiser steps, the AMP choice, wall time (s) of this call, and whether it resumed."""

    module: nn.Module
    checkpoint: Path | None
    epoch_losses: list[float]
    steps: int
    amp: str
    seconds: float
    resumed: bool
    history: list[dict[str, Any]] = field(default_factory=list)


def resolve_device(name: str) -> torch.device:
    """'auto' -> cuda when available else cpu; 'cpu'; 'cuda' / 'cuda:N' (ValueError if unavailable)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda" or (name.startswith("cuda:") and name[5:].isdigit()):
        if not torch.cuda.is_available():
            raise ValueError(f"device {name!r} requested but CUDA is not available on this machine")
        return torch.device(name)
    raise ValueError(f"device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {name!r}")
