"""One training run: :class:`Trainer` (resume, step, epoch, checkpoint) and :func:`fit`, which runs
it (:mod:`vertiplan.models.train` describes the loop)."""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, DistributedSampler
from tqdm.auto import tqdm

from vertiplan.data.cache import collate
from vertiplan.models.train_config import (
    LOG_NAME,
    MODEL_STEM,
    RESULT_KEYS,
    TrainConfig,
    TrainResult,
    resolve_device,
)
from vertiplan.models.train_state import (
    gather_rngs,
    load_train_state,
    optimizer_from_flat,
    save_train_state,
    set_rng_state,
)
from vertiplan.models.train_steps import (
    LossForward,
    amp_autocast,
    choose_amp,
    count_parameters,
    dist_info,
    init_distributed,
    lr_at,
    make_optimizer,
    seed_everything,
    to_device,
)


def _model_weights(tensors: Mapping[str, Tensor], module: nn.Module) -> dict[str, Tensor]:
    """The module's weights in a training state. States written while the stages trained through
    wrapper modules hold each weight under one more "model." prefix; those load too."""
    sd = {k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")}
    want = set(module.state_dict())
    if set(sd) != want and all(k.startswith("model.") for k in sd):
        inner = {k[len("model.") :]: v for k, v in sd.items()}
        if set(inner) == want:
            return inner
    return sd


class Trainer:
    """One training run of ``module`` (anything with ``loss(batch) -> (Tensor, dict)``) on
    ``train_set`` (a map-style dataset of dict samples), writing checkpoints to ``out``.

    :meth:`resume` continues from the training state in ``out`` (when there is one), :meth:`step`
    runs one optimiser step, :meth:`run_epoch` one epoch, :meth:`checkpoint` writes the state, and
    :meth:`fit` does all of it (see :func:`fit`). The counters (``epoch``, ``step_in_epoch``,
    ``global_step``, the running loss of the epoch in progress) are what a checkpoint stores.
    """

    def __init__(
        self,
        module: nn.Module,
        train_set: Dataset,
        out: str | os.PathLike,
        cfg: TrainConfig,
        *,
        stage: str = "custom",
        export: Callable[[nn.Module, Path], None] | None = None,
        meta: Mapping[str, Any] | None = None,
        log: Callable[[str], None] | None = None,
    ) -> None:
        self.t_start = time.perf_counter()
        self.module, self.train_set, self.out, self.cfg = module, train_set, Path(out), cfg
        self.stage, self.export, self.meta = stage, export, dict(meta or {})
        self._setup_processes(log)
        if not hasattr(module, "loss"):
            raise ValueError(f"{type(module).__name__} has no loss(batch) method; it cannot be trained")
        self._setup_schedule()
        if self.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
        if self.distributed:
            dist.barrier()
        seed_everything(cfg.seed + self.rank)
        module.to(self.device)
        self.opt = make_optimizer(module, cfg)
        self.epoch = self.step_in_epoch = self.global_step = 0
        self.loss_sum, self.loss_n = 0.0, 0  # running loss of the epoch in progress
        self.amp: str | None = None
        self.history: list[dict[str, Any]] = []
        self.resumed = False
        self.stop_requested = False
        self.grad_norm: Tensor = torch.zeros(())
        self.metrics: dict[str, float] = {}
        self.wrapped: nn.Module = LossForward(module)

    def _setup_processes(self, log: Callable[[str], None] | None) -> None:
        device = resolve_device(self.cfg.device)
        self.distributed = init_distributed(device)
        self.rank, self.world, local_rank = dist_info()
        if device.type == "cuda" and self.distributed:
            device = torch.device("cuda", local_rank)
            torch.cuda.set_device(device)
        self.device = device
        self.is_main = self.rank == 0
        say = log or (lambda s: print(s, file=sys.stderr, flush=True))
        self.say: Callable[[str], None] = say if self.is_main else (lambda s: None)

    def _setup_schedule(self) -> None:
        cfg, world = self.cfg, self.world
        self.n = len(self.train_set)  # type: ignore[arg-type]
        if cfg.batch_size % world != 0:
            raise ValueError(f"batch_size {cfg.batch_size} must be divisible by the {world} processes")
        self.local_bs = cfg.batch_size // world
        if self.n < cfg.batch_size:
            raise ValueError(
                f"the training set has {self.n} samples, fewer than one batch of {cfg.batch_size}"
            )
        self.sampler = DistributedSampler(
            self.train_set, num_replicas=world, rank=self.rank, shuffle=True, seed=cfg.seed, drop_last=True
        )
        self.steps_per_epoch = len(self.sampler) // self.local_bs  # drop the ragged last batch (BatchNorm)
        self.total = cfg.epochs * self.steps_per_epoch
        if cfg.max_steps is not None:
            self.total = min(self.total, int(cfg.max_steps))

    # -- resume -------------------------------------------------------------------------------
    def resume(self) -> bool:
        """Continue from the training state in ``out``, if any: weights, optimiser, RNG streams,
        counters. ValueError when it is of another stage, configuration or process count."""
        loaded = load_train_state(self.out)
        if loaded is None:
            return False
        tensors, smeta = loaded
        if smeta.get("stage") != self.stage:
            raise ValueError(f"{self.out} holds a '{smeta.get('stage')}' training state, not '{self.stage}'")
        old, config = smeta["config"], self.cfg.to_dict()
        diff = [k for k in RESULT_KEYS if old.get(k) != config.get(k)]
        if diff:
            detail = ", ".join(f"{k}: {old.get(k)!r} -> {config.get(k)!r}" for k in diff)
            raise ValueError(
                f"cannot resume {self.out}: the configuration changed ({detail}); use a new --out"
            )
        if smeta.get("world_size", 1) != self.world:
            raise ValueError(
                f"{self.out} was trained with {smeta.get('world_size')} processes, now {self.world}"
            )
        missing, unexpected = self.module.load_state_dict(_model_weights(tensors, self.module), strict=False)
        if missing or unexpected:
            raise ValueError(
                f"{self.out}: training state does not fit the module (missing {missing}, "
                f"unexpected {unexpected})"
            )
        optimizer_from_flat(self.opt, tensors, smeta["optimizer"])
        set_rng_state(tensors, smeta["rng"][self.rank], prefix=f"rank{self.rank}.rng.")
        self.epoch, self.step_in_epoch = int(smeta["epoch"]), int(smeta["step_in_epoch"])
        self.global_step, self.amp = int(smeta["global_step"]), smeta["amp"]
        self.history = list(smeta.get("history", []))
        self.loss_sum, self.loss_n = (
            float(smeta.get("epoch_loss_sum", 0.0)),
            int(smeta.get("epoch_loss_n", 0)),
        )
        self.resumed = True
        self.say(
            f"[train] resuming {self.stage} from {self.out} at epoch {self.epoch} step {self.step_in_epoch} "
            f"(global step {self.global_step}/{self.total})"
        )
        return True

    @property
    def done(self) -> bool:
        return self.epoch >= self.cfg.epochs or self.global_step >= self.total

    # -- data and arithmetic ------------------------------------------------------------------
    def batches(self, epoch: int, skip: int) -> Iterator[dict[str, Any]]:
        """The batches of ``epoch`` from its ``skip``-th on (the same order in every run)."""
        self.sampler.set_epoch(epoch)
        idx = list(self.sampler)
        bs = self.local_bs
        chunks = [idx[i * bs : (i + 1) * bs] for i in range(self.steps_per_epoch)][skip:]
        # a dedicated generator: DataLoader otherwise draws its worker base seed from the global RNG,
        # which would shift the dropout / masking streams between a straight and a resumed run
        gen = torch.Generator().manual_seed(self.cfg.seed * 1000003 + epoch)
        yield from DataLoader(
            self.train_set,
            batch_sampler=chunks,
            collate_fn=collate,
            num_workers=self.cfg.workers,
            generator=gen,
            persistent_workers=False,
        )

    def choose_amp(self) -> str:
        """Settle the AMP choice (kept from the training state on resume; see :func:`choose_amp`)."""
        if self.amp is not None:
            return self.amp
        probe = to_device(next(iter(self.batches(0, 0))), self.device)
        amp, timing = choose_amp(self.module, probe, self.device, self.cfg.amp)
        if self.distributed:  # every replica must use the same arithmetic
            obj = [amp]
            dist.broadcast_object_list(obj, src=0)
            amp = obj[0]
        if timing:
            self.say(
                f"[train] amp=auto on {self.device}: fp32 {timing['off'] * 1e3:.1f} ms/step, "
                f"bf16 {timing['bf16'] * 1e3:.1f} ms/step -> {amp}"
            )
        else:
            self.say(f"[train] amp={amp} on {self.device}")
        self.amp = amp
        return amp

    def _wrap_ddp(self) -> None:
        if self.distributed:
            self.wrapped = DistributedDataParallel(
                LossForward(self.module),
                device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=True,
            )

    def step(self, batch: dict[str, Any]) -> float:
        """One optimiser step on ``batch`` at the scheduled learning rate; returns the loss."""
        batch = to_device(batch, self.device)
        lr = lr_at(self.global_step, self.total, self.cfg)
        for g in self.opt.param_groups:
            g["lr"] = lr * g.get("lr_scale", 1.0)
        with amp_autocast(self.device, self.amp or "off"):
            loss, self.metrics = self.wrapped(batch)
        if not torch.isfinite(loss):
            raise FloatingPointError(
                f"{self.stage}: non-finite loss {loss.item()} at epoch {self.epoch} step {self.step_in_epoch}"
            )
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        params = [p for p in self.module.parameters() if p.grad is not None]
        self.grad_norm = (
            torch.nn.utils.clip_grad_norm_(params, self.cfg.grad_clip) if params else torch.zeros(())
        )
        self.opt.step()
        self.global_step += 1
        self.step_in_epoch += 1
        lv = float(loss.detach())
        self.loss_sum += lv
        self.loss_n += 1
        return lv

    # -- checkpoints --------------------------------------------------------------------------
    def checkpoint(self, final: bool = False) -> None:
        """Write the training state (and the module's own checkpoint through ``export``) at the
        current counters. Only rank 0 writes; under DDP every rank must call it."""
        rngs = gather_rngs(self.world) if self.distributed else None
        if not self.is_main:
            return
        mid = self.step_in_epoch > 0
        info = {
            "stage": self.stage,
            "epoch": self.epoch,
            "step_in_epoch": self.step_in_epoch,
            "global_step": self.global_step,
            "total_steps": self.total,
            "steps_per_epoch": self.steps_per_epoch,
            "amp": self.amp,
            "config": self.cfg.to_dict(),
            "world_size": self.world,
            "history": self.history,
            "meta": self.meta,
            "final": final,
            "epoch_loss_sum": self.loss_sum if mid else 0.0,
            "epoch_loss_n": self.loss_n if mid else 0,
        }
        save_train_state(self.out, self.module, self.opt, info, rngs)
        if self.export is not None:
            self.export(self.module, self.out / MODEL_STEM)

    # -- epochs -------------------------------------------------------------------------------
    def run_epoch(self, stop_after: int | None = None) -> bool:
        """Train the rest of the current epoch; False when it stopped early (after a checkpoint)
        because of SIGTERM or ``stop_after``."""
        self.wrapped.train()
        skip = self.step_in_epoch
        bar = self._bar(min(self.steps_per_epoch - skip, self.total - self.global_step))
        t_epoch = time.perf_counter()
        ema = None
        for batch in self.batches(self.epoch, skip):
            if self.global_step >= self.total:
                break
            lv = self.step(batch)
            ema = lv if ema is None else 0.9 * ema + 0.1 * lv
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{ema:.4g}", lr=f"{self.opt.param_groups[0]['lr']:.2e}")
            if stop_after is not None and self.global_step >= stop_after:
                self.stop_requested = True
            if self.stop_requested and _agree(self.stop_requested, self.distributed):
                self.checkpoint(final=False)
                self.say(f"[train] {self.stage}: stopped at global step {self.global_step}; rerun to resume")
                return False
            every = self.cfg.save_every
            if every and self.global_step % every == 0 and self.step_in_epoch < self.steps_per_epoch:
                self.checkpoint(final=False)
        if bar is not None:
            bar.close()
        self._end_epoch(time.perf_counter() - t_epoch)
        return True

    def _bar(self, total: int) -> Any:
        if not (self.cfg.progress and self.is_main):
            return None
        desc = f"{self.stage} {self.epoch + 1}/{self.cfg.epochs}"
        return tqdm(total=total, desc=desc, leave=False, dynamic_ncols=True)

    def _end_epoch(self, seconds: float) -> None:
        """Record the finished epoch (log line, history) and checkpoint at the start of the next."""
        mean = self.loss_sum / max(self.loss_n, 1)
        if self.distributed:
            t = torch.tensor([mean], dtype=torch.float64, device=self.device)
            dist.all_reduce(t)
            mean = float(t.item()) / self.world
        rec = {
            "epoch": self.epoch + 1,
            "loss": mean,
            "lr": self.opt.param_groups[0]["lr"],
            "steps": self.global_step,
            "seconds": seconds,
            "grad_norm": float(self.grad_norm),
            **{f"last_{k}": float(v) for k, v in self.metrics.items()},
        }
        self.history.append(rec)
        if self.is_main:
            with open(self.out / LOG_NAME, "a") as f:
                f.write(json.dumps(rec) + "\n")
        self.say(
            f"[train] {self.stage} epoch {self.epoch + 1}/{self.cfg.epochs}: loss {mean:.5g} "
            f"({seconds:.1f} s, step {self.global_step}/{self.total})"
        )
        self.epoch += 1
        self.step_in_epoch, self.loss_sum, self.loss_n = 0, 0.0, 0
        self.checkpoint(final=self.done)

    def result(self) -> TrainResult:
        return TrainResult(
            self.module,
            self.out / MODEL_STEM,
            [h["loss"] for h in self.history],
            self.global_step,
            self.amp or "off",
            time.perf_counter() - self.t_start,
            self.resumed,
            self.history,
        )

    def fit(self, stop_after: int | None = None) -> TrainResult:
        """Resume if ``out`` holds a state, then train to the end (or to ``stop_after`` steps)."""
        if self.resume() and self.global_step >= self.total:
            self.say(f"[train] {self.stage}: already complete ({self.global_step} steps)")
            return self.result()
        self.choose_amp()
        self._wrap_ddp()
        learn, tot = count_parameters(self.module)
        self.say(
            f"[train] {self.stage}: {self.n} samples, {self.steps_per_epoch} steps/epoch x {self.cfg.epochs} "
            f"epochs (total {self.total} steps), batch {self.cfg.batch_size} on {self.world} process(es), "
            f"device {self.device}, params {learn / 1e6:.3f}M learnable / {tot / 1e6:.3f}M total"
        )
        old_handler = None
        if self.is_main and not self.distributed and _in_main_thread():

            def _on_term(signum, frame):  # save at the next step boundary, then exit
                self.stop_requested = True

            old_handler = signal.signal(signal.SIGTERM, _on_term)
        try:
            while not self.done:
                if not self.run_epoch(stop_after):
                    break
        finally:
            if old_handler is not None:
                signal.signal(signal.SIGTERM, old_handler)
        return self.result()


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
    dataset of dict samples) and write checkpoints to ``out`` (a :class:`Trainer` run).

    Resumes automatically when ``out`` already holds a training state of the same stage and
    configuration (ValueError when it does not match). ``export(module, stem)`` (optional) writes the
    module's own checkpoint (``vertiplan.models.checkpoint.save_checkpoint``) at every checkpoint;
    ``meta`` (e.g. data hash) is stored in the training state. ``stop_after`` (testing aid) stops --
    after saving -- once this many global steps are done, as a kill would, without changing the
    schedule. Under torchrun (WORLD_SIZE > 1) the module is wrapped in DistributedDataParallel.
    """
    trainer = Trainer(module, train_set, out, cfg, stage=stage, export=export, meta=meta, log=log)
    return trainer.fit(stop_after)


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def _agree(flag: bool, distributed: bool) -> bool:
    """In DDP every rank must stop at the same step: stop if any rank wants to."""
    if not distributed:
        return flag
    t = torch.tensor([1.0 if flag else 0.0])
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)
