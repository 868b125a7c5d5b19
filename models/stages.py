"""The model stages of ``vertiplan train STAGE``: what each stage builds, on which data, with which
defaults, and what it depends on.

====================  ===========================================  =====================================
stage                 trains                                       needs
====================  ===========================================  =====================================
``swae``              SWAE patch autoencoder                       --
``verticoder``        VertiCoder pretext (masked tokens + next     ``--swae CKPT``
                      patch embedding)
``fkd`` ``ikd``       heads on ctx, ``--frozen`` (default) or      ``--backbone CKPT`` (a VertiCoder)
``bc`` ``pr``         ``--finetune``
``e2e``               ResNet + MLP end-to-end, ``--task``          --
                      fkd|ikd|bc|pr, ``--depth``, ``--width``
``tal``               TAL 6-DoF FKD                                --
``wmvct``             WM-VCT footprint model (z, roll, pitch)      --
====================  ===========================================  =====================================

Defaults (REFERENCE.md section 1) are AdamW with a cosine schedule and gradient clipping at 1.0, the
paper's batch sizes and learning rates, but epoch counts sized for a 2-core CPU (the paper trains the
pretext for 300 epochs and heads for 50 on a GPU). SWAE's learning rate is 1e-3 instead of the public
code's 5e-5, because 5e-5 does not converge in the few epochs a CPU affords.

Speed-ups that do not change the result:
- ``swae`` trains on one patch per window (the patch under p_t): a window's 20 patches are the patches
  of 20 consecutive windows, so the whole window would feed every patch to the SWAE 20 times;
- a ``--frozen`` head does not train its backbone, and the frozen backbone runs in eval mode (no
  masking, no dropout), so ctx is a fixed function of the window: it is computed once per window
  (:class:`FrozenCtxCache`) and the head then trains on the cached ctx, bit for bit the same loss.

Each stage writes ``OUT/model.safetensors`` + ``OUT/model.json`` (vertiplan.models.checkpoint) and the
resumable training state (vertiplan.models.train).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn
from torch.utils.data import Dataset
from vertiplan.models.train import (
    TrainConfig,
    TrainResult,
    collate,
    count_parameters,
    data_fingerprint,
    fit,
    resolve_device,
    seed_everything,
)

HEAD_STAGES = ("fkd", "ikd", "bc", "pr")
E2E_TASKS = ("fkd", "ikd", "bc", "pr")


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
}


# ----------------------------------------------------------------------------------------------
# datasets


class DictTensorDataset(Dataset):
    """A map-style dataset over a dict of equally long tensors: sample i = {k: v[i]}."""

    def __init__(self, tensors: Mapping[str, Tensor]) -> None:
        if not tensors:
            raise ValueError("DictTensorDataset needs at least one tensor")
        lens = {k: int(v.shape[0]) for k, v in tensors.items()}
        if len(set(lens.values())) != 1:
            raise ValueError(f"tensors have different lengths: {lens}")
        self.tensors = dict(tensors)
        self.n = next(iter(lens.values()))

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        return {k: v[i] for k, v in self.tensors.items()}


def _iter_batches(dataset: Dataset, batch_size: int, workers: int = 0):
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=False, collate_fn=collate, num_workers=workers
    )
    yield from loader


def materialize(
    dataset: Dataset,
    keys: tuple[str, ...],
    *,
    last_patch_only: bool = False,
    batch_size: int = 256,
    workers: int = 0,
    desc: str = "loading",
    progress: bool = True,
) -> DictTensorDataset:
    """Read ``keys`` of every sample of ``dataset`` into memory (one pass).

    ``last_patch_only``: keep only ``patches[-1]`` (the patch under p_t) as "patch" (40, 40)."""
    out: dict[str, list[Tensor]] = {}
    bar = _bar(len(dataset), desc, progress)
    for batch in _iter_batches(dataset, batch_size, workers):
        for k in keys:
            if k not in batch:
                raise ValueError(f"dataset samples have no {k!r} (keys: {sorted(batch)})")
            v = batch[k]
            if k == "patches" and last_patch_only:
                out.setdefault("patch", []).append(v[:, -1].contiguous())
            else:
                out.setdefault(k, []).append(v)
        if bar is not None:
            bar.update(len(next(iter(batch.values()))))
    if bar is not None:
        bar.close()
    return DictTensorDataset({k: torch.cat(v) for k, v in out.items()})


def _bar(total: int, desc: str, progress: bool):
    if not progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, leave=False, dynamic_ncols=True)


class PatchDataset(Dataset):
    """One patch per window (the patch under p_t) as {"patches": (40, 40)}, for the SWAE."""

    def __init__(self, base: DictTensorDataset) -> None:
        self.patch = base.tensors["patch"]

    def __len__(self) -> int:
        return int(self.patch.shape[0])

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        return {"patches": self.patch[i]}


_PLACEHOLDER = torch.zeros(())


class FrozenCtxCache(nn.Module):
    """Trains a frozen-backbone head on precomputed ctx.

    ``loss(batch)`` runs the head model's own ``loss`` with its ``ctx`` method answering from
    ``batch["ctx"]`` (computed once by :meth:`compute`), so the loss is exactly the head's, without
    re-encoding every window every epoch. Only valid while the backbone is frozen (eval mode: ctx is
    deterministic); the constructor checks that.
    """

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        if not getattr(model, "frozen", False):
            raise ValueError("FrozenCtxCache needs a head model with a frozen backbone")
        self.model = model

    @torch.no_grad()
    def compute(
        self, dataset: Dataset, batch_size: int = 128, progress: bool = True, device: str = "cpu"
    ) -> Tensor:
        """ctx (N, d) of every window of ``dataset``, with the head's masking (a_t hidden for IKD/BC)."""
        was = self.model.training
        self.model.eval()
        outs = []
        bar = _bar(len(dataset), f"ctx for {self.model.kind}", progress)
        for batch in _iter_batches(dataset, batch_size):
            outs.append(
                self.model.ctx(
                    batch["patches"].to(device), batch["deltas"].to(device), batch["actions"].to(device)
                )
                .float()
                .cpu()
            )
            if bar is not None:
                bar.update(outs[-1].shape[0])
        if bar is not None:
            bar.close()
        self.model.train(was)
        return torch.cat(outs)

    def loss(self, batch: dict[str, Any]) -> tuple[Tensor, dict[str, float]]:
        ctx = batch["ctx"]
        self.model.ctx = lambda patches, deltas, actions: ctx  # instance attribute shadows the method
        try:
            return self.model.loss({**batch, "patches": _PLACEHOLDER})
        finally:
            del self.model.ctx


# ----------------------------------------------------------------------------------------------
# building and exporting modules


def _load_vc_family(path: str | Path, kind: str) -> nn.Module:
    from vertiplan.models.checkpoint import load_checkpoint
    from vertiplan.models.heads import build_from_config

    return load_checkpoint(path, build_from_config, expect={"arch": {"kind": kind}})


BASELINE_KINDS = ("e2e", "tal", "wmvct")


def load_trained(path: str | Path, device: str = "cpu") -> nn.Module:
    """Load any checkpoint written by a training stage (its kind is read from the config)."""
    from vertiplan.models.checkpoint import read_config

    cfg = read_config(path)
    arch = cfg.get("arch")
    kind = arch.get("kind") if isinstance(arch, dict) else None
    if kind is None:
        raise ValueError(f"checkpoint {path} has no arch.kind in its config")
    if kind in BASELINE_KINDS:
        from vertiplan.models.baselines_common import load_baseline

        return load_baseline(path, device=device, kind=kind)
    from vertiplan.models.checkpoint import load_checkpoint
    from vertiplan.models.heads import build_from_config

    return load_checkpoint(path, build_from_config, device=device)


def export_config(module: nn.Module, extra: Mapping[str, Any]) -> dict[str, Any]:
    """Checkpoint config: ``extra`` (stage, data hash, robot, training settings); ``arch`` and
    ``stats`` come from the module's own ``arch()`` / ``stats()`` (added by save_checkpoint)."""
    if not hasattr(module, "arch"):
        raise ValueError(f"{type(module).__name__} has no arch(); it cannot be checkpointed")
    return dict(extra)


def build_stage_module(stage: str, args: argparse.Namespace, stats: Mapping[str, Any] | None) -> nn.Module:
    """A freshly initialised module for ``stage`` (seed the RNG first)."""
    if stage == "swae":
        from vertiplan.models.swae import SWAE, SWAEConfig

        return SWAE(SWAEConfig(**_json_kw(args.arch)))
    if stage == "verticoder":
        from vertiplan.models.verticoder import VertiCoder, VertiCoderConfig

        if not args.swae:
            raise ValueError("stage 'verticoder' needs --swae CKPT (a trained SWAE: run 'train swae' first)")
        swae = _load_vc_family(args.swae, "swae")
        kw = {"swae": swae.config, **_json_kw(args.arch)}
        if args.mask_ratio is not None:
            kw["mask_ratio"] = args.mask_ratio
        if args.ordering is not None:
            kw["ordering"] = args.ordering
        return VertiCoder(VertiCoderConfig(**kw), swae=swae, stats=dict(stats or {}))
    if stage in HEAD_STAGES:
        from vertiplan.models.heads import HEADS

        if not args.backbone:
            raise ValueError(
                f"stage {stage!r} needs --backbone CKPT (a trained VertiCoder: run 'train verticoder' first)"
            )
        backbone = _load_vc_family(args.backbone, "verticoder")
        kw = _json_kw(args.arch)
        # the head keeps the backbone's delta_scale (the pretext saw deltas in those units); goal_scale
        # (BC) comes from the data
        head_stats = {**backbone.stats(), **{k: v for k, v in dict(stats or {}).items() if k == "goal_scale"}}
        return HEADS[stage](backbone, frozen=not args.finetune, stats=head_stats, **kw)
    if stage == "e2e":
        from vertiplan.models.e2e import E2E

        kw = {"task": args.task, **_json_kw(args.arch)}
        if args.depth is not None:
            kw["depth"] = args.depth
        if args.width is not None:
            kw["width"] = args.width
        return E2E.from_stats(stats, **kw)
    if stage == "tal":
        from vertiplan.models.tal import TAL

        return TAL.from_stats(stats, **_json_kw(args.arch))
    if stage == "wmvct":
        from vertiplan.models.wmvct import WMVCT

        return WMVCT.from_stats(stats, **_json_kw(args.arch))
    raise ValueError(f"unknown stage {stage!r}; expected one of {sorted(STAGES)}")


def _json_kw(text: str | None) -> dict[str, Any]:
    if not text:
        return {}
    try:
        kw = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"--arch must be a JSON object, got {text!r}: {e}") from e
    if not isinstance(kw, dict):
        raise ValueError(f"--arch must be a JSON object, got {text!r}")
    return kw


# keys each stage's loss reads (what :func:`prepare_dataset` keeps in memory)
_KEYS = {
    "e2e": ("patches", "deltas", "poses", "actions", "target_delta", "goal", "target_action", "next_patch"),
    "wmvct": ("patches", "poses", "next_pose", "next_patch"),
    "tal": ("poses", "deltas", "actions", "target_delta", "next_pose"),
}
_HEAD_KEYS = ("deltas", "actions", "target_delta", "target_action", "goal", "next_patch")


class _LastPatchWindows(Dataset):
    """Samples whose "patches" is the last patch repeated over the window (a broadcast view, no copy):
    for models that read only ``patches[:, -1]`` (E2E, WM-VCT), so only one patch per window is held
    in memory. ``test_stages`` checks the loss equals the full-window loss."""

    def __init__(self, base: DictTensorDataset, history: int = 20) -> None:
        self.base, self.history = base, history

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        s = self.base[i]
        p = s.pop("patch")
        s["patches"] = p.expand(self.history, *p.shape)
        return s


def prepare_dataset(
    stage: str,
    module: nn.Module,
    data: Dataset,
    *,
    map_of: Callable[[int], Any] | None = None,
    progress: bool = True,
    device: str = "cpu",
    workers: int = 0,
) -> tuple[nn.Module, Dataset]:
    """(module to train, dataset to train it on) for ``stage``: wraps frozen heads in
    :class:`FrozenCtxCache`, reduces the SWAE's data to one patch per window, adds TAL's map windows."""
    if stage == "swae":
        return module, PatchDataset(
            materialize(
                data, ("patches",), last_patch_only=True, desc="patches", progress=progress, workers=workers
            )
        )
    if stage in HEAD_STAGES and getattr(module, "frozen", False):
        wrapper = FrozenCtxCache(module)
        keys = tuple(k for k in _HEAD_KEYS if k != "next_patch" or stage == "pr")
        small = materialize(data, keys, desc="windows", progress=progress, workers=workers)
        small.tensors["ctx"] = wrapper.compute(data, progress=progress)
        return wrapper, small
    if stage in ("e2e", "wmvct"):
        small = materialize(
            data, _KEYS[stage], last_patch_only=True, desc="windows", progress=progress, workers=workers
        )
        return module, _LastPatchWindows(small)
    if stage == "tal":
        if map_of is None:
            raise ValueError("stage 'tal' needs the terrain map of every sample (map_of)")
        from vertiplan.models.tal import TALWindows

        return module, materialize(
            TALWindows(data, map_of, module.config),
            (*_KEYS["tal"], "tal_window", "tal_offset"),
            desc="TAL windows",
            progress=progress,
            workers=workers,
        )
    return module, data


# ----------------------------------------------------------------------------------------------
# running a stage


def config_from_args(stage: str, args: argparse.Namespace) -> TrainConfig:
    spec = STAGES[stage]

    def pick(name: str, default: Any) -> Any:
        v = getattr(args, name, None)
        return default if v is None else v

    return TrainConfig(
        epochs=pick("epochs", spec.epochs),
        batch_size=pick("batch_size", spec.batch_size),
        lr=pick("lr", spec.lr),
        weight_decay=pick("weight_decay", spec.weight_decay),
        warmup_frac=pick("warmup_frac", spec.warmup_frac),
        grad_clip=pick("grad_clip", 1.0),
        seed=pick("seed", 0),
        max_steps=pick("max_steps", None),
        device=pick("device", "auto"),
        amp=pick("amp", "auto"),
        workers=pick("workers", 0),
        save_every=pick("save_every", 0),
        progress=not getattr(args, "no_progress", False),
    )


def train_stage(
    stage: str,
    args: argparse.Namespace,
    train_data: Dataset,
    out: str | Path,
    *,
    stats: Mapping[str, Any] | None = None,
    map_of: Callable[[int], Any] | None = None,
    data_hash: str | None = None,
    robot: Mapping[str, Any] | None = None,
    stop_after: int | None = None,
) -> TrainResult:
    """Build, train and export one stage on an in-memory dataset (the CLI's work minus data loading).

    ``args`` carries the CLI options (see :func:`add_stage_arguments`; missing ones take the stage
    defaults). Returns the :class:`TrainResult`; the checkpoint is ``OUT/model``."""
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; expected one of {sorted(STAGES)}")
    cfg = config_from_args(stage, args)
    if stage == "e2e" and getattr(args, "task", None) not in E2E_TASKS:
        raise ValueError(f"stage 'e2e' needs --task one of {E2E_TASKS}, got {getattr(args, 'task', None)!r}")
    seed_everything(cfg.seed)
    module = build_stage_module(stage, args, stats)
    if getattr(args, "init", None):
        init = load_trained(args.init)
        missing, unexpected = module.load_state_dict(init.state_dict(), strict=False)
        if missing or unexpected:
            raise ValueError(
                f"--init {args.init} does not fit the {stage} model (missing {missing[:5]}, "
                f"unexpected {unexpected[:5]})"
            )
    device = str(resolve_device(cfg.device))
    trainee, dataset = prepare_dataset(
        stage, module, train_data, map_of=map_of, progress=cfg.progress, device="cpu", workers=cfg.workers
    )
    learn, total = count_parameters(module)
    extra = {
        "stage": stage,
        "data_hash": data_hash,
        "robot": dict(robot) if robot is not None else None,
        "train": {**cfg.to_dict(), "device": device},
        "params": {"learnable": learn, "total": total},
    }
    if stage in HEAD_STAGES:
        extra["backbone_checkpoint"] = str(args.backbone)
    if stage == "verticoder":
        extra["swae_checkpoint"] = str(args.swae)

    def export(m: nn.Module, stem: Path) -> None:
        from vertiplan.models.checkpoint import save_checkpoint

        inner = m.model if isinstance(m, FrozenCtxCache) else m
        save_checkpoint(stem, inner, export_config(inner, extra))

    t0 = time.perf_counter()
    res = fit(
        trainee,
        dataset,
        out,
        cfg,
        stage=_stage_id(stage, args),
        export=export,
        meta={"data_hash": data_hash},
        stop_after=stop_after,
    )
    if isinstance(res.module, FrozenCtxCache):
        res.module = res.module.model
    res.seconds = time.perf_counter() - t0
    return res


def _stage_id(stage: str, args: argparse.Namespace) -> str:
    """The name stored in the training state: a resumed run must be the same stage and variant."""
    if stage == "e2e":
        return f"e2e-{args.task}"
    if stage in HEAD_STAGES:
        return f"{stage}-{'finetune' if getattr(args, 'finetune', False) else 'frozen'}"
    return stage


def load_window_data(root: str | Path, split: str = "train", **kw: Any):
    """(WindowDataset, map_of(index) or None) for a dataset folder."""
    from vertiplan.data import WindowDataset

    ds = WindowDataset(root, split=split, **kw)
    map_of = getattr(ds, "map_of", None)
    return ds, map_of


def run_stage(args: argparse.Namespace) -> TrainResult:
    """The ``vertiplan train`` command: load ``--data``, train ``args.stage`` into ``--out``."""
    stage = args.stage
    data, map_of = load_window_data(args.data, "train")
    stats = getattr(data, "stats", None)
    meta_robot = getattr(data, "robot", None)
    t0 = time.perf_counter()
    res = train_stage(
        stage,
        args,
        data,
        args.out,
        stats=stats,
        map_of=map_of,
        data_hash=data_fingerprint(args.data),
        robot=meta_robot.to_dict() if hasattr(meta_robot, "to_dict") else meta_robot,
    )
    losses = ", ".join(f"{v:.4g}" for v in res.epoch_losses[-3:])
    print(
        f"{_stage_id(stage, args)}: {res.steps} steps, amp {res.amp}, {time.perf_counter() - t0:.1f} s; "
        f"last epoch losses {losses}; checkpoint {Path(args.out) / 'model'}.safetensors",
        file=sys.stderr,
    )
    return res


def add_stage_arguments(p: argparse.ArgumentParser) -> None:
    """The ``vertiplan train`` options."""
    p.add_argument("stage", choices=sorted(STAGES), help="which model to train")
    p.add_argument("--data", required=True, help="dataset folder (vertiplan collect)")
    p.add_argument("--out", required=True, help="output folder: model.safetensors/json + training state")
    p.add_argument("--epochs", type=int, help="epochs (default: per stage, see models/stages.py)")
    p.add_argument("--batch-size", type=int, help="global batch size (split across DDP processes)")
    p.add_argument("--lr", type=float, help="peak AdamW learning rate")
    p.add_argument("--weight-decay", type=float, help="AdamW weight decay (matrices only)")
    p.add_argument("--warmup-frac", type=float, help="fraction of steps of linear warm-up")
    p.add_argument("--grad-clip", type=float, help="gradient-norm clip (default 1.0)")
    p.add_argument("--seed", type=int, default=0, help="seed of initialisation, data order, masking")
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--frozen", dest="finetune", action="store_false", help="heads: freeze VertiCoder (default)"
    )
    g.add_argument("--finetune", dest="finetune", action="store_true", help="heads: fine-tune VertiCoder too")
    p.set_defaults(finetune=False)
    p.add_argument("--swae", help="verticoder: trained SWAE checkpoint (stem or .safetensors path)")
    p.add_argument("--backbone", help="heads: trained VertiCoder checkpoint")
    p.add_argument("--init", help="start from this checkpoint's weights (same architecture)")
    p.add_argument("--task", choices=E2E_TASKS, default="fkd", help="e2e: which task (default fkd)")
    p.add_argument("--depth", type=int, help="e2e: ResNet depth 18|34|50")
    p.add_argument("--width", type=int, help="e2e: ResNet width (64 = paper, 16 = shipped slim)")
    p.add_argument("--mask-ratio", type=float, help="verticoder: fraction of masked tokens (0.75)")
    p.add_argument("--ordering", choices=("sequential", "interleaved"), help="verticoder: token order")
    p.add_argument("--arch", help="extra architecture options as a JSON object, e.g. '{\"d_model\": 64}'")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    p.add_argument("--amp", default="auto", choices=("auto", "bf16", "off"), help="bf16 autocast")
    p.add_argument("--max-steps", type=int, help="cap on the total optimiser steps")
    p.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument("--save-every", type=int, default=0, help="also checkpoint every N steps")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
