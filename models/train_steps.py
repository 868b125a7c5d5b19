"""The arithmetic of a training run (:mod:`vertiplan.models.train`): seeding, the process group, the
learning-rate schedule, the optimiser's parameter groups, moving a batch, the loss contract, the
autocast and the AMP choice; plus the parameter count and data fingerprint a checkpoint records."""

from __future__ import annotations

import contextlib
import copy
import hashlib
import math
import os
import random
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn

from vertiplan.machine import native_bf16
from vertiplan.models.train_config import TrainConfig
from vertiplan.models.train_state import rng_state, set_rng_state


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (CPU and CUDA) RNGs."""
    random.seed(seed)
    np.random.seed(seed % (2**32))  # noqa: NPY002 (the legacy global RNG is what user code draws from)
    torch.manual_seed(seed)


def dist_info() -> tuple[int, int, int]:
    """(rank, world_size, local_rank) of this process (0, 1, 0 outside torchrun)."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0))
    return 0, 1, 0


def init_distributed(device: torch.device) -> bool:
    """Join the process group torchrun describes in the environment (WORLD_SIZE > 1).

    gloo on CPU, nccl on CUDA. Returns True when this process is part of a group of more than one.
    """
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return False
    if not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        dist.init_process_group(backend=backend)
    return dist.get_world_size() > 1


def lr_at(step: int, total: int, cfg: TrainConfig) -> float:
    """Learning rate of optimiser step ``step`` (0-based) of ``total``: linear warm-up, cosine decay."""
    warm = int(round(cfg.warmup_frac * total))
    if step < warm:
        return cfg.lr * (step + 1) / warm
    span = max(total - warm, 1)
    progress = min(max(step - warm, 0) / span, 1.0)
    floor = cfg.min_lr_frac
    return cfg.lr * (floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress)))


def make_optimizer(module: nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW over the trainable parameters; no weight decay on vectors (biases, norms, tokens).

    A module with a method ``lr_scale(name) -> float`` gets its parameters grouped by that factor
    (e.g. a fine-tuned backbone at 0.1x the head's learning rate): each group's ``lr_scale`` multiplies
    the scheduled rate (:meth:`Trainer.step`). The groups of factor 1 come first."""
    scale_of = getattr(module, "lr_scale", None)
    groups: dict[tuple[float, bool], list[nn.Parameter]] = {}
    for name, p in sorted(module.named_parameters(), key=lambda kv: kv[0]):
        if not p.requires_grad:
            continue
        scale = float(scale_of(name)) if callable(scale_of) else 1.0
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"lr_scale of {name} must be a finite positive number, got {scale}")
        groups.setdefault((scale, p.ndim >= 2), []).append(p)
    if not groups:
        raise ValueError("the module has no trainable parameters (everything is frozen)")
    order = sorted(groups, key=lambda k: (k[0] != 1.0, -k[0], not k[1]))
    param_groups = []
    for scale, decay in order:
        g: dict[str, Any] = {
            "params": groups[(scale, decay)],
            "weight_decay": cfg.weight_decay if decay else 0.0,
        }
        if scale != 1.0:
            g["lr_scale"] = scale
        param_groups.append(g)
    return torch.optim.AdamW(param_groups, lr=cfg.lr)


def count_parameters(module: nn.Module) -> tuple[int, int]:
    """(learnable, total) parameter counts."""
    total = sum(p.numel() for p in module.parameters())
    learn = sum(p.numel() for p in module.parameters() if p.requires_grad)
    return learn, total


def data_fingerprint(root: str | os.PathLike | None) -> str | None:
    """sha256 (first 16 hex) of a dataset folder's meta.json and its episode file names and sizes."""
    if root is None:
        return None
    root = Path(root)
    h = hashlib.sha256()
    meta = root / "meta.json"
    if meta.is_file():
        h.update(meta.read_bytes())
    ep_dir = root / "episodes"
    if ep_dir.is_dir():
        for f in sorted(ep_dir.iterdir()):
            h.update(f"{f.name}:{f.stat().st_size};".encode())
    return h.hexdigest()[:16]


def to_device(batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: (v.to(device, non_blocking=True) if isinstance(v, Tensor) else v) for k, v in batch.items()}


def _loss_of(module: nn.Module, batch: dict[str, Any]) -> tuple[Tensor, dict[str, float]]:
    out = module.loss(batch)  # type: ignore[operator]
    if not (isinstance(out, tuple) and len(out) == 2 and isinstance(out[0], Tensor)):
        raise ValueError(f"{type(module).__name__}.loss(batch) must return (Tensor, dict), got {type(out)}")
    loss, metrics = out
    if loss.ndim != 0:
        raise ValueError(f"{type(module).__name__}.loss returned a loss of shape {tuple(loss.shape)}")
    return loss, dict(metrics)


class LossForward(nn.Module):
    """Wraps a module so that ``forward(batch) == module.loss(batch)``: DDP synchronises gradients
    only through ``forward``, and vertiplan modules train through ``loss``."""

    def __init__(self, module: nn.Module) -> None:
        super().__init__()
        self.module = module

    def forward(self, batch: dict[str, Any]) -> tuple[Tensor, dict[str, float]]:
        return _loss_of(self.module, batch)


def amp_autocast(device: torch.device, amp: str):
    if amp == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


# ----------------------------------------------------------------------------------------------
# AMP choice


def _time_steps(module: nn.Module, batch: dict[str, Any], device: torch.device, amp: str, n: int) -> float:
    m = copy.deepcopy(module)
    m.train()
    opt = torch.optim.AdamW([p for p in m.parameters() if p.requires_grad], lr=1e-6)
    times = []
    for i in range(n + 1):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        with amp_autocast(device, amp):
            loss, _ = _loss_of(m, batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        if i > 0:  # the first step pays one-off costs (allocations, kernel selection)
            times.append(time.perf_counter() - t0)
    return float(np.median(times))


def choose_amp(
    module: nn.Module, batch: dict[str, Any], device: torch.device, mode: str, n: int = 3
) -> tuple[str, dict[str, float]]:
    """Resolve ``mode`` ('auto' | 'bf16' | 'off') to 'bf16' or 'off'.

    'auto' on CUDA: bf16 when supported. 'auto' on a CPU without native bf16
    (:func:`vertiplan.machine.native_bf16`): 'off', untimed (emulated bf16 measured 2-3x slower than
    fp32 on an AVX2-only EPYC, stage after stage). 'auto' on a CPU with it: time ``n`` training steps
    of a deep copy of the module on ``batch`` with and without bf16 autocast and keep bf16 only if it
    is >= 10% faster. The module, and every RNG, are left exactly as they were. Returns (choice,
    {mode: s/step}).
    """
    if mode != "auto":
        return mode, {}
    if device.type == "cuda":
        return ("bf16" if torch.cuda.is_bf16_supported() else "off"), {}
    if not native_bf16():
        return "off", {}
    rng_t, rng_s = rng_state()
    try:
        timing = {a: _time_steps(module, batch, device, a, n) for a in ("off", "bf16")}
    finally:
        set_rng_state(rng_t, rng_s)
    choice = "bf16" if timing["bf16"] < 0.9 * timing["off"] else "off"
    return choice, timing
