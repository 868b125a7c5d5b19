"""Training loop shared by every vertiplan model stage (``vertiplan train STAGE ...``).

One loop trains anything with ``loss(batch: dict) -> (Tensor, dict[str, float])``:

- AdamW (weight decay on matrices only), linear warm-up then cosine decay of the learning rate
  (computed from the global step, so there is no scheduler object to save), gradient clipping;
- a tqdm progress bar with the running loss, a JSON-lines log ``OUT/log.jsonl``;
- a checkpoint at the end of every epoch (and every ``save_every`` steps, and on SIGTERM/Ctrl-C):
  the module's weights go through ``vertiplan.models.checkpoint`` (``OUT/model.safetensors`` +
  ``OUT/model.json``) and the full training state (weights, AdamW moments, step counters, the torch /
  numpy / python RNG states, the AMP choice) goes to ``OUT/train_state.safetensors`` +
  ``OUT/train_state.json`` -- tensors in safetensors, scalars in JSON, no pickle anywhere;
- resume: if ``OUT`` holds a training state, training continues at the same epoch and step, with the
  same data order and RNG streams, so a run killed and resumed ends with the same weights as an
  uninterrupted one (bit-exact on the same machine and thread count; tests/test_train.py checks);
- ``amp="auto"``: on CPU, time a few steps with and without bf16 autocast on a copy of the module and
  keep the faster (the choice is logged and saved, so a resumed run keeps it); on CUDA, bf16 when the
  card supports it. Being a timing, the choice can differ between machines or loads: pass
  ``amp="off"`` or ``"bf16"`` when two fresh runs must give bit-identical weights;
- data-parallel training under ``torchrun`` (gloo on CPU, nccl on CUDA) with a
  ``DistributedSampler``; ``batch_size`` is the GLOBAL batch (split across processes), so results do
  not depend on the number of processes more than floating point does. Only rank 0 writes files.

Run as ``python -m vertiplan.models.train STAGE ...`` (the same arguments as ``vertiplan train``) --
that is the entry point for ``torchrun --nproc_per_node N -m vertiplan.models.train ...``.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import hashlib
import json
import math
import os
import random
import signal
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from safetensors.torch import load_file, save_file
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset, DistributedSampler

STATE_STEM = "train_state"
MODEL_STEM = "model"
LOG_NAME = "log.jsonl"
STATE_FORMAT = 1

# Config fields that change the result of a run: resuming with different values would silently mix
# two runs, so it is refused. (workers, device, progress and save_every do not change the numbers.)
_RESULT_KEYS = (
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


# ----------------------------------------------------------------------------------------------
# small helpers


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
    """AdamW over the trainable parameters; no weight decay on vectors (biases, norms, tokens)."""
    decay, no_decay = [], []
    for _, p in sorted(module.named_parameters(), key=lambda kv: kv[0]):
        if not p.requires_grad:
            continue
        (decay if p.ndim >= 2 else no_decay).append(p)
    if not decay and not no_decay:
        raise ValueError("the module has no trainable parameters (everything is frozen)")
    groups = [
        {"params": decay, "weight_decay": cfg.weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]
    return torch.optim.AdamW([g for g in groups if g["params"]], lr=cfg.lr)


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


def collate(samples: list[Mapping[str, Any]]) -> dict[str, Any]:
    """Stack a list of dict samples into a batch dict (tensors stacked, other values listed)."""
    if not samples:
        raise ValueError("cannot collate an empty batch")
    out: dict[str, Any] = {}
    for k in samples[0]:
        vals = [s[k] for s in samples]
        if isinstance(vals[0], Tensor):
            out[k] = torch.stack(vals)
        elif isinstance(vals[0], np.ndarray):
            out[k] = torch.from_numpy(np.stack(vals))
        elif isinstance(vals[0], (int, float)) and not isinstance(vals[0], bool):
            out[k] = torch.tensor(vals)
        else:
            out[k] = vals
    return out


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


class _LossForward(nn.Module):
    """Wraps a module so that ``forward(batch) == module.loss(batch)``: DDP synchronises gradients
    only through ``forward``, and vertiplan modules train through ``loss``."""

    def __init__(self, module: nn.Module) -> None:
        super().__init__()
        self.module = module

    def forward(self, batch: dict[str, Any]) -> tuple[Tensor, dict[str, float]]:
        return _loss_of(self.module, batch)


def _autocast(device: torch.device, amp: str):
    if amp == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


# ----------------------------------------------------------------------------------------------
# training state <-> safetensors + JSON (no pickle)


def _rng_tensors() -> tuple[dict[str, Tensor], dict[str, Any]]:
    tensors = {"rng.torch": torch.get_rng_state().clone()}
    np_state = np.random.get_state()  # noqa: NPY002
    tensors["rng.numpy.keys"] = torch.from_numpy(np.asarray(np_state[1], dtype=np.uint32).view(np.int32))
    py_state = random.getstate()
    tensors["rng.python"] = torch.tensor(py_state[1], dtype=torch.int64)
    scalars = {
        "numpy": [str(np_state[0]), int(np_state[2]), int(np_state[3]), float(np_state[4])],
        "python": [int(py_state[0]), py_state[2]],
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng.cuda.{i}"] = s.clone()
    return tensors, scalars


def _set_rng(tensors: Mapping[str, Tensor], scalars: Mapping[str, Any], prefix: str = "rng.") -> None:
    torch.set_rng_state(tensors[prefix + "torch"].to(torch.uint8).cpu())
    name, pos, has_gauss, gauss = scalars["numpy"]
    keys = tensors[prefix + "numpy.keys"].numpy().view(np.uint32)
    np.random.set_state((name, keys, int(pos), int(has_gauss), float(gauss)))  # noqa: NPY002
    version, gauss_next = scalars["python"]
    random.setstate((int(version), tuple(int(v) for v in tensors[prefix + "python"].tolist()), gauss_next))
    cuda = [k for k in tensors if k.startswith(prefix + "cuda.")]
    if cuda and torch.cuda.is_available():
        states = [tensors[f"{prefix}cuda.{i}"].to(torch.uint8).cpu() for i in range(len(cuda))]
        torch.cuda.set_rng_state_all(states[: torch.cuda.device_count()])


def _optimizer_to_flat(opt: torch.optim.Optimizer) -> tuple[dict[str, Tensor], dict[str, Any]]:
    sd = opt.state_dict()
    tensors: dict[str, Tensor] = {}
    scalars: dict[str, Any] = {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if isinstance(v, Tensor):
                tensors[f"optim.{pid}.{k}"] = v.detach().clone().contiguous().cpu()
            else:
                scalars[f"{pid}.{k}"] = v
    groups = []
    for g in sd["param_groups"]:
        gg = {}
        for k, v in g.items():
            gg[k] = list(v) if isinstance(v, tuple) else v
        groups.append(gg)
    return tensors, {"param_groups": groups, "state_scalars": scalars}


def _optimizer_from_flat(
    opt: torch.optim.Optimizer, tensors: Mapping[str, Tensor], meta: Mapping[str, Any]
) -> None:
    state: dict[int, dict[str, Any]] = {}
    for key, v in tensors.items():
        if not key.startswith("optim."):
            continue
        _, pid, name = key.split(".", 2)
        state.setdefault(int(pid), {})[name] = v
    for key, v in meta["state_scalars"].items():
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = v
    groups = []
    for g in meta["param_groups"]:
        gg = dict(g)
        if "betas" in gg:
            gg["betas"] = tuple(gg["betas"])
        groups.append(gg)
    opt.load_state_dict({"state": state, "param_groups": groups})


def _atomic_save_file(tensors: dict[str, Tensor], path: Path, metadata: dict[str, str]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata=metadata)
    os.replace(tmp, path)


def _atomic_write_json(obj: Any, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=True))
    os.replace(tmp, path)


def save_train_state(
    out: Path,
    module: nn.Module,
    opt: torch.optim.Optimizer,
    info: dict[str, Any],
    rank_rngs: list[tuple[dict[str, Tensor], dict[str, Any]]] | None = None,
) -> None:
    """Write ``out/train_state.safetensors`` (weights, optimiser moments, RNG states) and
    ``out/train_state.json`` (counters, config, optimiser scalars). The JSON is written last and names
    the global step stored in the safetensors metadata, so a kill between the two writes is detected."""
    tensors = {f"model.{k}": v.detach().clone().contiguous().cpu() for k, v in module.state_dict().items()}
    opt_t, opt_meta = _optimizer_to_flat(opt)
    tensors.update(opt_t)
    if rank_rngs is None:
        rank_rngs = [_rng_tensors()]
    rng_scalars = []
    for r, (rt, rs) in enumerate(rank_rngs):
        for k, v in rt.items():
            tensors[f"rank{r}.{k}"] = v
        rng_scalars.append(rs)
    step = str(info["global_step"])
    _atomic_save_file(tensors, out / f"{STATE_STEM}.safetensors", {"global_step": step})
    _atomic_write_json(
        {**info, "format": STATE_FORMAT, "optimizer": opt_meta, "rng": rng_scalars},
        out / f"{STATE_STEM}.json",
    )


def load_train_state(out: Path) -> tuple[dict[str, Tensor], dict[str, Any]] | None:
    """Read a training state written by :func:`save_train_state`; None when ``out`` has none.

    Raises ValueError when the two files disagree (a write was interrupted) or the format is unknown.
    """
    jpath, spath = out / f"{STATE_STEM}.json", out / f"{STATE_STEM}.safetensors"
    if not jpath.is_file() and not spath.is_file():
        return None
    if not (jpath.is_file() and spath.is_file()):
        raise ValueError(f"incomplete training state in {out}: need both {jpath.name} and {spath.name}")
    meta = json.loads(jpath.read_text())
    if meta.get("format") != STATE_FORMAT:
        raise ValueError(f"{jpath}: unknown training-state format {meta.get('format')!r}")
    from safetensors import safe_open

    with safe_open(str(spath), framework="pt") as f:
        step = (f.metadata() or {}).get("global_step")
    if step != str(meta["global_step"]):
        raise ValueError(
            f"{out}: {spath.name} is at step {step} but {jpath.name} at step {meta['global_step']} "
            "(a checkpoint write was interrupted); delete both to start over"
        )
    return load_file(str(spath)), meta


def _gather_rngs(world: int) -> list[tuple[dict[str, Tensor], dict[str, Any]]]:
    """Every rank's RNG state, on every rank (in-memory object exchange, nothing written)."""
    mine = _rng_tensors()
    if world == 1:
        return [mine]
    gathered: list[Any] = [None] * world
    dist.all_gather_object(gathered, mine)
    return gathered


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
        with _autocast(device, amp):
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

    'auto' on CUDA: bf16 when supported. 'auto' on CPU: time ``n`` training steps of a deep copy of
    the module on ``batch`` with and without bf16 autocast and keep bf16 only if it is >= 10% faster.
    The module, and every RNG, are left exactly as they were. Returns (choice, {mode: s/step}).
    """
    if mode != "auto":
        return mode, {}
    if device.type == "cuda":
        return ("bf16" if torch.cuda.is_bf16_supported() else "off"), {}
    rng_t, rng_s = _rng_tensors()
    try:
        timing = {a: _time_steps(module, batch, device, a, n) for a in ("off", "bf16")}
    finally:
        _set_rng(rng_t, rng_s)
    choice = "bf16" if timing["bf16"] < 0.9 * timing["off"] else "off"
    return choice, timing


# ----------------------------------------------------------------------------------------------
# the loop


def fit(
    module: nn.Module,
    train_set: Dataset,
    out: str | os.PathLike,
    cfg: TrainConfig,
    *,
    stage: str = "custom",
    export: Callable[[nn.Module, Path], None] | None = None,
    meta: Mapping[str, Any] | None = None,
    stop_after: int | None = None,
    log: Callable[[str], None] | None = None,
) -> TrainResult:
    """Train ``module`` (anything with ``loss(batch) -> (Tensor, dict)``) on ``train_set`` (a map-style
    dataset of dict samples) and write checkpoints to ``out``.

    Resumes automatically when ``out`` already holds a training state of the same stage and
    configuration (ValueError when it does not match). ``export(module, stem)`` (optional) writes the
    module's own checkpoint (``vertiplan.models.checkpoint.save_checkpoint``) at every checkpoint;
    ``meta`` (e.g. data hash) is stored in the
    training state. ``stop_after`` (testing aid) stops -- after saving -- once this many global steps
    are done, as a kill would, without changing the schedule.
    Under torchrun (WORLD_SIZE > 1) the module is wrapped in DistributedDataParallel.
    """
    t_start = time.perf_counter()
    out = Path(out)
    device = resolve_device(cfg.device)
    distributed = init_distributed(device)
    rank, world, local_rank = dist_info()
    if device.type == "cuda" and distributed:
        device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
    is_main = rank == 0
    say = log or (lambda s: print(s, file=sys.stderr, flush=True))
    if not is_main:
        say = lambda s: None  # noqa: E731
    if not hasattr(module, "loss"):
        raise ValueError(f"{type(module).__name__} has no loss(batch) method; it cannot be trained")
    n = len(train_set)  # type: ignore[arg-type]
    if cfg.batch_size % world != 0:
        raise ValueError(f"batch_size {cfg.batch_size} must be divisible by the {world} processes")
    local_bs = cfg.batch_size // world
    if n < cfg.batch_size:
        raise ValueError(f"the training set has {n} samples, fewer than one batch of {cfg.batch_size}")
    sampler = DistributedSampler(
        train_set, num_replicas=world, rank=rank, shuffle=True, seed=cfg.seed, drop_last=True
    )
    steps_per_epoch = len(sampler) // local_bs  # drop the ragged last batch (BatchNorm needs > 1)
    total = cfg.epochs * steps_per_epoch
    if cfg.max_steps is not None:
        total = min(total, int(cfg.max_steps))

    if is_main:
        out.mkdir(parents=True, exist_ok=True)
    if distributed:
        dist.barrier()
    seed_everything(cfg.seed + rank)
    module.to(device)
    opt = make_optimizer(module, cfg)

    config = cfg.to_dict()
    start_epoch, start_step, global_step, amp = 0, 0, 0, None
    resume_sum, resume_n = 0.0, 0
    history: list[dict[str, Any]] = []
    resumed = False
    loaded = load_train_state(out)
    if loaded is not None:
        tensors, smeta = loaded
        if smeta.get("stage") != stage:
            raise ValueError(f"{out} holds a '{smeta.get('stage')}' training state, not '{stage}'")
        old = smeta["config"]
        diff = [k for k in _RESULT_KEYS if old.get(k) != config.get(k)]
        if diff:
            detail = ", ".join(f"{k}: {old.get(k)!r} -> {config.get(k)!r}" for k in diff)
            raise ValueError(f"cannot resume {out}: the configuration changed ({detail}); use a new --out")
        if smeta.get("world_size", 1) != world:
            raise ValueError(f"{out} was trained with {smeta.get('world_size')} processes, now {world}")
        model_sd = {k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")}
        missing, unexpected = module.load_state_dict(model_sd, strict=False)
        if missing or unexpected:
            raise ValueError(
                f"{out}: training state does not fit the module (missing {missing}, unexpected {unexpected})"
            )
        _optimizer_from_flat(opt, tensors, smeta["optimizer"])
        prefix = f"rank{rank}.rng."
        _set_rng(tensors, smeta["rng"][rank], prefix=prefix)
        start_epoch, start_step = int(smeta["epoch"]), int(smeta["step_in_epoch"])
        global_step, amp = int(smeta["global_step"]), smeta["amp"]
        history = list(smeta.get("history", []))
        resume_sum, resume_n = float(smeta.get("epoch_loss_sum", 0.0)), int(smeta.get("epoch_loss_n", 0))
        resumed = True
        say(
            f"[train] resuming {stage} from {out} at epoch {start_epoch} step {start_step} "
            f"(global step {global_step}/{total})"
        )
        if global_step >= total:
            say(f"[train] {stage}: already complete ({global_step} steps)")
            return TrainResult(
                module,
                out / MODEL_STEM,
                [h["loss"] for h in history],
                global_step,
                amp,
                time.perf_counter() - t_start,
                True,
                history,
            )

    def batches(epoch: int, skip: int) -> Iterator[dict[str, Any]]:
        sampler.set_epoch(epoch)
        idx = list(sampler)
        chunks = [idx[i * local_bs : (i + 1) * local_bs] for i in range(steps_per_epoch)][skip:]
        # a dedicated generator: DataLoader otherwise draws its worker base seed from the global RNG,
        # which would shift the dropout / masking streams between a straight and a resumed run
        gen = torch.Generator().manual_seed(cfg.seed * 1000003 + epoch)
        loader = DataLoader(
            train_set,
            batch_sampler=chunks,
            collate_fn=collate,
            num_workers=cfg.workers,
            generator=gen,
            persistent_workers=False,
        )
        yield from loader

    if amp is None:
        probe = to_device(next(iter(batches(0, 0))), device)
        amp, timing = choose_amp(module, probe, device, cfg.amp)
        if distributed:  # every replica must use the same arithmetic
            obj = [amp]
            dist.broadcast_object_list(obj, src=0)
            amp = obj[0]
        if timing:
            say(
                f"[train] amp=auto on {device}: fp32 {timing['off'] * 1e3:.1f} ms/step, "
                f"bf16 {timing['bf16'] * 1e3:.1f} ms/step -> {amp}"
            )
        else:
            say(f"[train] amp={amp} on {device}")

    trainer: nn.Module = _LossForward(module)
    if distributed:
        from torch.nn.parallel import DistributedDataParallel as DDP

        trainer = DDP(
            trainer,
            device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=True,
        )

    learn, tot = count_parameters(module)
    say(
        f"[train] {stage}: {n} samples, {steps_per_epoch} steps/epoch x {cfg.epochs} epochs "
        f"(total {total} steps), batch {cfg.batch_size} on {world} process(es), device {device}, "
        f"params {learn / 1e6:.3f}M learnable / {tot / 1e6:.3f}M total"
    )

    partial = {"sum": 0.0, "n": 0}  # running loss of the epoch in progress (mid-epoch checkpoints)

    def result() -> TrainResult:
        took = time.perf_counter() - t_start
        return TrainResult(module, out / MODEL_STEM, epoch_losses, global_step, amp, took, resumed, history)

    def checkpoint(epoch: int, step_in_epoch: int, final: bool) -> None:
        rngs = _gather_rngs(world) if distributed else None
        if not is_main:
            return
        info = {
            "stage": stage,
            "epoch": epoch,
            "step_in_epoch": step_in_epoch,
            "global_step": global_step,
            "total_steps": total,
            "steps_per_epoch": steps_per_epoch,
            "amp": amp,
            "config": config,
            "world_size": world,
            "history": history,
            "meta": dict(meta or {}),
            "final": final,
            "epoch_loss_sum": partial["sum"] if step_in_epoch else 0.0,
            "epoch_loss_n": partial["n"] if step_in_epoch else 0,
        }
        save_train_state(out, module, opt, info, rngs)
        if export is not None:
            export(module, out / MODEL_STEM)

    stop = {"flag": False}
    old_handler = None
    if is_main and not distributed and _in_main_thread():

        def _on_term(signum, frame):  # save at the next step boundary, then exit
            stop["flag"] = True

        old_handler = signal.signal(signal.SIGTERM, _on_term)

    epoch_losses = [h["loss"] for h in history]
    gnorm: Tensor = torch.zeros(())
    metrics: dict[str, float] = {}
    try:
        epoch = start_epoch
        while epoch < cfg.epochs and global_step < total:
            trainer.train()
            skip = start_step if epoch == start_epoch else 0
            run_sum, run_n = (resume_sum, resume_n) if epoch == start_epoch else (0.0, 0)
            t_epoch = time.perf_counter()
            remaining = min(steps_per_epoch - skip, total - global_step)
            bar = None
            if cfg.progress and is_main:
                from tqdm.auto import tqdm

                bar = tqdm(
                    total=remaining, desc=f"{stage} {epoch + 1}/{cfg.epochs}", leave=False, dynamic_ncols=True
                )
            step_in_epoch = skip
            ema = None
            for batch in batches(epoch, skip):
                if global_step >= total:
                    break
                batch = to_device(batch, device)
                for g in opt.param_groups:
                    g["lr"] = lr_at(global_step, total, cfg)
                with _autocast(device, amp):
                    loss, metrics = trainer(batch)
                if not torch.isfinite(loss):
                    raise FloatingPointError(
                        f"{stage}: non-finite loss {loss.item()} at epoch {epoch} step {step_in_epoch}"
                    )
                opt.zero_grad(set_to_none=True)
                loss.backward()
                params = [p for p in module.parameters() if p.grad is not None]
                gnorm = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip) if params else torch.zeros(())
                opt.step()
                global_step += 1
                step_in_epoch += 1
                lv = float(loss.detach())
                run_sum += lv
                run_n += 1
                partial["sum"], partial["n"] = run_sum, run_n
                ema = lv if ema is None else 0.9 * ema + 0.1 * lv
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{ema:.4g}", lr=f"{opt.param_groups[0]['lr']:.2e}")
                if stop_after is not None and global_step >= stop_after:
                    stop["flag"] = True
                if stop["flag"] and _agree(stop["flag"], distributed):
                    checkpoint(epoch, step_in_epoch, final=False)
                    say(f"[train] {stage}: stopped at global step {global_step}; rerun to resume")
                    return result()
                if cfg.save_every and global_step % cfg.save_every == 0 and step_in_epoch < steps_per_epoch:
                    checkpoint(epoch, step_in_epoch, final=False)
            if bar is not None:
                bar.close()
            mean = run_sum / max(run_n, 1)
            if distributed:
                t = torch.tensor([mean], dtype=torch.float64, device=device)
                dist.all_reduce(t)
                mean = float(t.item()) / world
            rec = {
                "epoch": epoch + 1,
                "loss": mean,
                "lr": opt.param_groups[0]["lr"],
                "steps": global_step,
                "seconds": time.perf_counter() - t_epoch,
                "grad_norm": float(gnorm),
                **{f"last_{k}": float(v) for k, v in metrics.items()},
            }
            history.append(rec)
            epoch_losses.append(mean)
            if is_main:
                with open(out / LOG_NAME, "a") as f:
                    f.write(json.dumps(rec) + "\n")
            say(
                f"[train] {stage} epoch {epoch + 1}/{cfg.epochs}: loss {mean:.5g} "
                f"({rec['seconds']:.1f} s, step {global_step}/{total})"
            )
            epoch += 1
            done = epoch >= cfg.epochs or global_step >= total
            # the state of a finished epoch points at the start of the next one
            checkpoint(epoch, 0, final=done)
    finally:
        if old_handler is not None:
            signal.signal(signal.SIGTERM, old_handler)
    return result()


def _in_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _agree(flag: bool, distributed: bool) -> bool:
    """In DDP every rank must stop at the same step: stop if any rank wants to."""
    if not distributed:
        return flag
    t = torch.tensor([1.0 if flag else 0.0])
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


# ----------------------------------------------------------------------------------------------
# CLI


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``vertiplan train``."""
    from vertiplan.models.stages import add_stage_arguments

    p = subparsers.add_parser(
        "train",
        help="train one model stage (swae, verticoder, fkd, ikd, bc, pr, e2e, tal, wmvct)",
        description="Train one model stage on a dataset folder; resumes when --out holds a checkpoint. "
        "Multi-process: torchrun --nproc_per_node N -m vertiplan.models.train STAGE ...",
    )
    add_stage_arguments(p)
    return p


def run(args: argparse.Namespace) -> int:
    from vertiplan.models.stages import run_stage

    run_stage(args)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m vertiplan.models.train")
    sub = parser.add_subparsers(dest="command")
    add_parser(sub)
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(["train", *argv])
    try:
        return run(args)
    finally:
        if dist.is_available() and dist.is_initialized():
            dist.destroy_process_group()


if __name__ == "__main__":
    sys.exit(main())
