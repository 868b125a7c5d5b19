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
import contextlib
import json
import os
import sys
import time
from collections.abc import Mapping, Sequence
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


def _bar(total: int, desc: str, progress: bool):
    if not progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, leave=False, dynamic_ncols=True)


SMALL_KEYS = ("poses", "deltas", "actions", "target_delta", "next_pose", "goal", "target_action", "episode")


@dataclass
class WindowCache:
    """A whole window dataset in memory with every distinct patch stored once.

    ``small``: per-window tensors (N, ...) of the :data:`SMALL_KEYS` the data has;
    ``patches`` (U, 40, 40): the distinct patches; ``index`` (N, T+1) int64: window i's patches are
    ``patches[index[i, :T]]`` and its next patch ``patches[index[i, T]]``. Consecutive windows share
    T-1 patches, so U is about N and the cache is ~T times smaller than the windows.
    """

    small: dict[str, Tensor]
    patches: Tensor
    index: Tensor

    def __len__(self) -> int:
        return int(self.index.shape[0])

    @property
    def history(self) -> int:
        return int(self.index.shape[1]) - 1

    def subset(self, idx: Sequence[int] | Tensor) -> WindowCache:
        """The windows ``idx`` (sharing the patch store)."""
        idx = torch.as_tensor(idx, dtype=torch.int64)
        return WindowCache({k: v[idx] for k, v in self.small.items()}, self.patches, self.index[idx])


def build_window_cache(dataset: Dataset, *, progress: bool = True, workers: int = 0) -> WindowCache:
    """Read every window of ``dataset`` once; patches are deduplicated by their exact bytes."""
    import hashlib

    seen: dict[bytes, int] = {}
    uniq: list[Tensor] = []
    small: dict[str, list[Tensor]] = {}
    index: list[Tensor] = []
    bar = _bar(len(dataset), "reading windows", progress)
    for batch in _iter_batches(dataset, 256, workers):
        if "patches" not in batch or "next_patch" not in batch:
            raise ValueError("the dataset has no patches (WindowDataset(..., patches=True) is needed)")
        allp = torch.cat([batch["patches"], batch["next_patch"][:, None]], 1).float().contiguous()
        arr = allp.numpy()
        idx = torch.empty(allp.shape[:2], dtype=torch.int64)
        for i in range(arr.shape[0]):
            for j in range(arr.shape[1]):
                key = hashlib.blake2b(arr[i, j].tobytes(), digest_size=16).digest()
                k = seen.get(key)
                if k is None:
                    k = seen[key] = len(uniq)
                    uniq.append(allp[i, j].clone())
                idx[i, j] = k
        index.append(idx)
        for k in SMALL_KEYS:
            if k in batch:
                small.setdefault(k, []).append(batch[k])
        if bar is not None:
            bar.update(allp.shape[0])
    if bar is not None:
        bar.close()
    if not index:
        raise ValueError("the dataset is empty")
    return WindowCache({k: torch.cat(v) for k, v in small.items()}, torch.stack(uniq), torch.cat(index))


class PatchDataset(Dataset):
    """Each distinct patch once, as {"patches": (40, 40)} (the SWAE's training data)."""

    def __init__(self, patches: Tensor) -> None:
        self.patch = patches

    def __len__(self) -> int:
        return int(self.patch.shape[0])

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        return {"patches": self.patch[i]}


class CachedWindows(Dataset):
    """Windows served from a :class:`WindowCache`.

    ``latents`` (U, d): samples carry "patch_latents" (T, d) and "next_latent" (d,) (for
    :class:`LatentInjected`); ``with_patches``: "patches" (T, 40, 40) and "next_patch";
    ``last_patch_only``: "patches" is the patch under p_t repeated T times (a broadcast view, for
    E2E and WM-VCT, which read only ``patches[:, -1]``); ``next_patch``: add "next_patch";
    ``extra``: more per-window tensors (N, ...) to add (e.g. "ctx")."""

    def __init__(
        self,
        cache: WindowCache,
        *,
        latents: Tensor | None = None,
        with_patches: bool = False,
        last_patch_only: bool = False,
        next_patch: bool = False,
        extra: Mapping[str, Tensor] | None = None,
    ) -> None:
        self.cache, self.latents = cache, latents
        self.with_patches, self.last_only, self.next_patch = with_patches, last_patch_only, next_patch
        self.extra = dict(extra or {})

    def __len__(self) -> int:
        return len(self.cache)

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        c, t = self.cache, self.cache.history
        s = {k: v[i] for k, v in c.small.items()}
        idx = c.index[i]
        if self.latents is not None:
            s["patch_latents"] = self.latents[idx[:t]]
            s["next_latent"] = self.latents[idx[t]]
        if self.with_patches:
            s["patches"] = c.patches[idx[:t]]
        elif self.last_only:
            s["patches"] = c.patches[idx[t - 1]].expand(t, *c.patches.shape[1:])
        if self.next_patch or self.with_patches:
            s["next_patch"] = c.patches[idx[t]]
        for k, v in self.extra.items():
            s[k] = v[i]
        return s


@torch.no_grad()
def encode_patches(swae: nn.Module, patches: Tensor, batch_size: int = 512, progress: bool = True) -> Tensor:
    """SWAE latents (U, d) of patches (U, 40, 40), eval mode, fp32."""
    was = swae.training
    swae.eval()
    out = []
    bar = _bar(patches.shape[0], "SWAE latents", progress)
    for i in range(0, patches.shape[0], batch_size):
        out.append(swae.encode(patches[i : i + batch_size].float()))
        if bar is not None:
            bar.update(out[-1].shape[0])
    if bar is not None:
        bar.close()
    swae.train(was)
    return torch.cat(out)


def _swae_of(model: nn.Module) -> nn.Module:
    return model.backbone.swae if hasattr(model, "backbone") else model.swae


@contextlib.contextmanager
def swae_latents(model: nn.Module, window: Tensor, nxt: Tensor | None):
    """While active, the model's frozen SWAE answers ``encode`` with precomputed latents: ``window``
    (B, T, d) for a (B, T, 40, 40) input, ``nxt`` (B, d) for a (B, 40, 40) one. VertiCoder keeps its
    SWAE frozen and in eval mode, so this is the same function minus the convolutions."""
    swae = _swae_of(model)

    def encode(patches: Tensor) -> Tensor:
        if patches.ndim == 4 and tuple(patches.shape[:2]) == tuple(window.shape[:2]):
            return window
        if patches.ndim == 3 and nxt is not None and patches.shape[0] == nxt.shape[0]:
            return nxt
        raise ValueError(f"no cached latents for patches of shape {tuple(patches.shape)}")

    swae.encode = encode  # an instance attribute shadows the method
    try:
        yield
    finally:
        del swae.encode


def _placeholder_patches(latents: Tensor, patch_shape: tuple[int, ...]) -> Tensor:
    # a zero-stride view of the right shape: passes the models' shape checks, costs no memory
    return torch.zeros((), device=latents.device).expand(*latents.shape[:-1], *patch_shape)


class LatentInjected(nn.Module):
    """Trains a VertiCoder or a head model on batches with precomputed SWAE latents
    ("patch_latents" (B, T, d), "next_latent" (B, d)) through the model's own ``loss``
    (see :func:`swae_latents`)."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model
        self.patch_shape = tuple(_swae_of(model).config.patch_shape)

    def loss(self, batch: dict[str, Any]) -> tuple[Tensor, dict[str, float]]:
        lat, nxt = batch["patch_latents"], batch.get("next_latent")
        b = dict(batch)
        b["patches"] = _placeholder_patches(lat, self.patch_shape)
        if "next_patch" not in b and nxt is not None:
            b["next_patch"] = _placeholder_patches(nxt, self.patch_shape)
        with swae_latents(self.model, lat, nxt):
            return self.model.loss(b)

    @torch.no_grad()
    def ctx(self, dataset: Dataset, batch_size: int = 256, progress: bool = True) -> Tensor:
        """ctx (N, d) of every window of a latent ``dataset`` (eval mode, the head's own masking)."""
        was = self.model.training
        self.model.eval()
        outs = []
        bar = _bar(len(dataset), f"ctx for {getattr(self.model, 'kind', 'model')}", progress)
        for batch in _iter_batches(dataset, batch_size):
            lat = batch["patch_latents"]
            with swae_latents(self.model, lat, None):
                patches = _placeholder_patches(lat, self.patch_shape)
                outs.append(self.model.ctx(patches, batch["deltas"], batch["actions"]).float())
            if bar is not None:
                bar.update(lat.shape[0])
        if bar is not None:
            bar.close()
        self.model.train(was)
        return torch.cat(outs)


_PLACEHOLDER = torch.zeros(())


class FrozenCtxCache(nn.Module):
    """Trains a frozen-backbone head on precomputed ctx (batch["ctx"] (B, d)).

    ``loss(batch)`` runs the head model's own ``loss`` with its ``ctx`` method answering from the
    batch, so the loss is exactly the head's without re-encoding every window every epoch. Only
    valid while the backbone is frozen (eval mode: ctx is deterministic); the constructor checks."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        if not getattr(model, "frozen", False):
            raise ValueError("FrozenCtxCache needs a head model with a frozen backbone")
        self.model = model

    def loss(self, batch: dict[str, Any]) -> tuple[Tensor, dict[str, float]]:
        ctx = batch["ctx"]
        self.model.ctx = lambda patches, deltas, actions: ctx  # instance attribute shadows the method
        try:
            return self.model.loss({**batch, "patches": _PLACEHOLDER})
        finally:
            del self.model.ctx


def unwrap(module: nn.Module) -> nn.Module:
    """The model inside a training wrapper (:class:`LatentInjected`, :class:`FrozenCtxCache`)."""
    while isinstance(module, (LatentInjected, FrozenCtxCache)):
        module = module.model
    return module


# ----------------------------------------------------------------------------------------------
# building and exporting modules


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


def _load_vc_family(path: str | Path, kind: str) -> nn.Module:
    from vertiplan.models.checkpoint import load_checkpoint
    from vertiplan.models.heads import build_from_config

    check_finished(path)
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


def tal_tensors(module: nn.Module, cache: WindowCache, maps: Sequence[Any]) -> dict[str, Tensor]:
    """TAL's "tal_window" (N, c, c) and "tal_offset" (N, 4) for every cached window, one batched
    :func:`vertiplan.models.tal.tal_inputs` call per episode (``maps[e]`` = terrain of episode e)."""
    from vertiplan.models.tal import tal_inputs

    if "episode" not in cache.small:
        raise ValueError("TAL needs each window's episode index (WindowDataset's 'episode' key)")
    ep = cache.small["episode"].long()
    pose = cache.small["poses"][:, -1]
    c = module.config.cells
    win = torch.empty(len(cache), c, c)
    off = torch.empty(len(cache), 4)
    for e in torch.unique(ep).tolist():
        sel = (ep == e).nonzero().squeeze(1)
        w, o = tal_inputs(maps[e], pose[sel], module.config)
        win[sel], off[sel] = w.float(), o.float()
    return {"tal_window": win, "tal_offset": off}


def prepare_dataset(
    stage: str,
    module: nn.Module,
    cache: WindowCache,
    *,
    maps: Sequence[Any] | None = None,
    progress: bool = True,
    ctx_cache: Path | None = None,
) -> tuple[nn.Module, Dataset]:
    """(module to train, dataset to train it on) for ``stage`` from a :class:`WindowCache`: the SWAE
    trains on the distinct patches; VertiCoder and fine-tuned heads on precomputed SWAE latents
    (:class:`LatentInjected`); frozen heads on precomputed ctx (:class:`FrozenCtxCache`); E2E and
    WM-VCT on the last patch of each window; TAL on its map windows."""
    if stage == "swae":
        return module, PatchDataset(cache.patches)
    if stage == "verticoder" or stage in HEAD_STAGES:
        lat = encode_patches(_swae_of(module), cache.patches, progress=progress)
        latent_ds = CachedWindows(cache, latents=lat, next_patch=(stage == "pr"))
        wrapper = LatentInjected(module)
        if stage in HEAD_STAGES and getattr(module, "frozen", False):
            ctx = _cached_ctx(wrapper, latent_ds, ctx_cache, progress)
            return FrozenCtxCache(module), CachedWindows(
                cache, next_patch=(stage == "pr"), extra={"ctx": ctx}
            )
        return wrapper, latent_ds
    if stage in ("e2e", "wmvct"):
        return module, CachedWindows(cache, last_patch_only=True, next_patch=True)
    if stage == "tal":
        if maps is None:
            raise ValueError("stage 'tal' needs the terrain map of every episode")
        return module, CachedWindows(cache, extra=tal_tensors(module, cache, maps))
    raise ValueError(f"unknown stage {stage!r}")


def _cached_ctx(wrapper: LatentInjected, dataset: Dataset, path: Path | None, progress: bool) -> Tensor:
    """ctx of every window, read from / written to ``path`` (safetensors) when given."""
    from safetensors.torch import load_file, save_file

    if path is not None and path.is_file():
        ctx = load_file(str(path))["ctx"]
        if ctx.shape[0] == len(dataset):
            return ctx
    ctx = wrapper.ctx(dataset, progress=progress)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        save_file({"ctx": ctx.contiguous()}, str(tmp))
        os.replace(tmp, path)
    return ctx


def ctx_cache_path(
    cache_dir: str | Path | None, backbone: str | Path, mask_last_action: bool, data_hash: str | None, n: int
) -> Path | None:
    """Where a frozen backbone's ctx over a dataset is cached: keyed by the backbone's weights hash,
    the data, the masking (IKD/BC hide a_t) and the number of windows. None without a cache dir or
    without a data hash (data of unknown identity is never cached)."""
    if cache_dir is None or data_hash is None:
        return None
    import hashlib

    from vertiplan.models.checkpoint import read_config

    sha = read_config(backbone)["weights_sha256"]
    key = hashlib.sha256(f"{sha}|{data_hash}|{int(mask_last_action)}|{n}".encode()).hexdigest()[:20]
    return Path(cache_dir) / f"ctx-{key}.safetensors"


def episode_maps(dataset: Any) -> list[Any]:
    """The terrain map of every episode of a WindowDataset (each distinct terrain generated once)."""
    from vertiplan.data.format import terrain_map

    cache: dict[str, Any] = {}
    maps = []
    for ep in dataset.episodes:
        key = json.dumps(ep.terrain, sort_keys=True)
        if key not in cache or ep.terrain.get("embedded"):
            cache[key] = terrain_map(ep)
        maps.append(cache[key])
    return maps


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


def stage_args(stage: str, **options: Any) -> argparse.Namespace:
    """CLI-equivalent options for :func:`train_stage` from Python, e.g.
    ``stage_args("fkd", backbone="runs/vc/model", finetune=True, epochs=3)``."""
    p = argparse.ArgumentParser()
    add_stage_arguments(p)
    args = p.parse_args([stage, "--data", str(options.pop("data", "")), "--out", str(options.pop("out", ""))])
    for k, v in options.items():
        if not hasattr(args, k):
            raise ValueError(f"unknown training option {k!r}")
        setattr(args, k, v)
    return args


def train_stage(
    stage: str,
    args: argparse.Namespace,
    data: Dataset | WindowCache,
    out: str | Path,
    *,
    stats: Mapping[str, Any] | None = None,
    maps: Sequence[Any] | None = None,
    data_hash: str | None = None,
    robot: Mapping[str, Any] | None = None,
    stop_after: int | None = None,
) -> TrainResult:
    """Build, train and export one stage (the CLI's work minus loading the dataset folder).

    ``data``: a window dataset (WindowDataset keys) or a :class:`WindowCache` of one (build it once
    with :func:`build_window_cache` to train several stages); ``maps``: per-episode terrain (TAL).
    ``args``: the CLI options (:func:`stage_args`). Returns the :class:`TrainResult` (``module`` is the
    trained model); the checkpoint is ``OUT/model``."""
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; expected one of {sorted(STAGES)}")
    cfg = config_from_args(stage, args)
    if getattr(args, "resume", False) and not (Path(out) / "train_state.json").is_file():
        raise ValueError(f"--resume: {out} holds no training state to continue from")
    if stage == "e2e" and getattr(args, "task", None) not in E2E_TASKS:
        raise ValueError(f"stage 'e2e' needs --task one of {E2E_TASKS}, got {getattr(args, 'task', None)!r}")
    if getattr(args, "threads", None):
        torch.set_num_threads(int(args.threads))
    t0 = time.perf_counter()
    cache = data if isinstance(data, WindowCache) else build_window_cache(data, progress=cfg.progress)
    max_windows = getattr(args, "max_windows", None)
    if max_windows is not None and len(cache) > max_windows:
        # a seeded random subset of the windows (the same subset for the same seed and data)
        pick = torch.randperm(len(cache), generator=torch.Generator().manual_seed(cfg.seed))[:max_windows]
        cache = cache.subset(pick.sort().values)
    seed_everything(cfg.seed)
    module = build_stage_module(stage, args, stats)
    if getattr(args, "init", None):
        check_finished(args.init)
        init = load_trained(args.init)
        missing, unexpected = module.load_state_dict(init.state_dict(), strict=False)
        if missing or unexpected:
            raise ValueError(
                f"--init {args.init} does not fit the {stage} model (missing {missing[:5]}, "
                f"unexpected {unexpected[:5]})"
            )
    device = str(resolve_device(cfg.device))
    ctx_path = None
    if stage in HEAD_STAGES and not args.finetune:
        ctx_path = ctx_cache_path(
            getattr(args, "cache_dir", None),
            args.backbone,
            bool(getattr(module, "mask_last_action", False)),
            data_hash,
            len(cache),
        )
    trainee, dataset = prepare_dataset(
        stage, module, cache, maps=maps, progress=cfg.progress, ctx_cache=ctx_path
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

        inner = unwrap(m)
        save_checkpoint(stem, inner, export_config(inner, extra))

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
    res.module = unwrap(res.module)
    res.seconds = time.perf_counter() - t0
    return res


def _stage_id(stage: str, args: argparse.Namespace) -> str:
    """The name stored in the training state: a resumed run must be the same stage and variant."""
    if stage == "e2e":
        return f"e2e-{args.task}"
    if stage in HEAD_STAGES:
        return f"{stage}-{'finetune' if getattr(args, 'finetune', False) else 'frozen'}"
    return stage


def run_stage(args: argparse.Namespace) -> TrainResult:
    """The ``vertiplan train`` command: load ``--data``, train ``args.stage`` into ``--out``."""
    from vertiplan.data import WindowDataset

    stage = args.stage
    t0 = time.perf_counter()
    try:  # patches sampled once per episode and kept on disk for the next stage
        data = WindowDataset(args.data, split="train", cache="disk")
    except OSError:  # read-only dataset folder
        data = WindowDataset(args.data, split="train")
    maps = episode_maps(data) if stage == "tal" else None
    robot = data.meta.get("robot")
    res = train_stage(
        stage,
        args,
        data,
        args.out,
        stats=data.stats,
        maps=maps,
        data_hash=data_fingerprint(args.data),
        robot=robot,
    )
    losses = ", ".join(f"{v:.4g}" for v in res.epoch_losses[-3:])
    dist = torch.distributed
    if dist.is_available() and dist.is_initialized() and dist.get_rank() != 0:
        return res  # only rank 0 reports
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
    p.add_argument("--max-windows", type=int, help="train on a seeded random subset of this many windows")
    p.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument("--threads", type=int, help="torch CPU threads (1 is fastest on a busy machine)")
    p.add_argument("--cache-dir", help="frozen heads: cache the backbone's ctx here (shared by stages)")
    p.add_argument("--save-every", type=int, default=0, help="also checkpoint every N steps")
    p.add_argument(
        "--resume",
        action="store_true",
        help="require a checkpoint in --out to continue from (without it, one is used when present)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


# ----------------------------------------------------------------------------------------------
# shipped default weights (models/weights/, see models/weights/TRAIN.sh)


class _HeadPart(nn.Module):
    """The parameters of a head model that are not its backbone (the MLP head, BC's goal scale),
    sharing storage with the model: loading into it loads into the model."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.head = model.head
        if hasattr(model, "goal_scale"):
            self.register_buffer("goal_scale", model.goal_scale)


def save_head_only(
    stem: str | Path, model: nn.Module, backbone_name: str, weights_dir: Path, **kw: Any
) -> None:
    """Write a frozen head model as its head alone (a few kB), referring to the full checkpoint
    ``weights_dir/backbone_name`` whose backbone it was trained on (checked by hash on load)."""
    from vertiplan.models.checkpoint import read_config, save_checkpoint

    if not getattr(model, "frozen", False):
        raise ValueError("only a frozen head can be stored without its backbone")
    cfg = dict(getattr(model, "checkpoint_config", {}))
    cfg = {
        k: v
        for k, v in cfg.items()
        if k not in ("tensors", "weights_sha256", "format_version", "storage_dtype")
    }
    cfg.update(
        arch=model.arch(),
        stats=model.stats(),
        head_only=True,
        backbone_weights=backbone_name,
        backbone_sha256=read_config(weights_dir / backbone_name)["weights_sha256"],
    )
    save_checkpoint(stem, _HeadPart(model), cfg, **kw)


def load_head(stem: str | Path, device: str | torch.device = "cpu") -> nn.Module:
    """Load a head model saved by :func:`save_head_only` (its backbone comes from the checkpoint
    named in its config, next to it) or a full head checkpoint. Returns the model in eval mode."""
    from vertiplan.models.checkpoint import CheckpointError, load_checkpoint, read_config
    from vertiplan.models.heads import HEADS

    stem = Path(stem)
    cfg = read_config(stem)
    if not cfg.get("head_only"):
        return load_trained(stem, device=device).eval()
    bstem = stem.parent / cfg["backbone_weights"]
    bcfg = read_config(bstem)
    if bcfg.get("weights_sha256") != cfg.get("backbone_sha256"):
        raise CheckpointError(f"{stem}: its backbone checkpoint {bstem} has changed (weights hash differs)")
    backbone = load_trained(bstem)
    backbone = backbone.backbone if hasattr(backbone, "backbone") else backbone
    kind = cfg["arch"]["kind"]
    head_cfg = cfg["arch"].get("head", {})
    kw = {"hidden": tuple(head_cfg["hidden"])} if "hidden" in head_cfg else {}
    holder: dict[str, nn.Module] = {}

    def build(c: dict[str, Any]) -> nn.Module:
        holder["model"] = HEADS[kind](
            backbone, frozen=True, stats=c.get("stats"), dropout=head_cfg.get("dropout", 0.1), **kw
        )
        return _HeadPart(holder["model"])

    load_checkpoint(stem, build)
    model = holder["model"].to(device).eval()
    model.checkpoint_config = cfg
    return model


def load_default_head(kind: str, device: str | torch.device = "cpu") -> nn.Module:
    """A shipped VertiCoder head model: kind "fkd", "ikd", "bc" or "pr" (models/weights/)."""
    from vertiplan.models import weights_stem

    if kind not in HEAD_STAGES:
        raise ValueError(f"kind must be one of {HEAD_STAGES}, got {kind!r}")
    return load_head(weights_stem("verticoder" if kind == "fkd" else f"verticoder_{kind}"), device=device)


def export_weights(
    runs_dir: str | Path, weights_dir: str | Path, fkd_run: str = "fkd_finetune"
) -> dict[str, int]:
    """Copy the shipped defaults from a training-runs folder (benchmarks/models.py layout) into
    ``weights_dir`` in fp16: swae, verticoder (the FKD model ``fkd_run``), verticoder_pretext (when
    the FKD model was fine-tuned, the backbone the frozen heads sit on), verticoder_ikd/_bc/_pr (head
    only), e2e (FKD), tal, wmvct. Returns file sizes in bytes."""
    from vertiplan.models.checkpoint import read_config, save_checkpoint

    runs, wd = Path(runs_dir), Path(weights_dir)
    wd.mkdir(parents=True, exist_ok=True)

    def full(run: str, name: str) -> None:
        m = load_trained(runs / run / "model")
        cfg = {
            k: v
            for k, v in read_config(runs / run / "model").items()
            if k not in ("tensors", "weights_sha256", "format_version", "storage_dtype")
        }
        cfg["exported_from"] = run
        save_checkpoint(wd / name, m, cfg, dtype="fp16")

    full("swae", "swae")
    full(fkd_run, "verticoder")
    base = "verticoder"
    if load_trained(runs / fkd_run / "model").frozen is False:
        full("vc", "verticoder_pretext")
        base = "verticoder_pretext"
    for h in ("ikd", "bc", "pr"):
        save_head_only(
            wd / f"verticoder_{h}", load_trained(runs / f"{h}_frozen" / "model"), base, wd, dtype="fp16"
        )
    full("e2e_fkd", "e2e")
    full("tal", "tal")
    full("wmvct", "wmvct")
    return {p.name: p.stat().st_size for p in sorted(wd.iterdir()) if p.suffix in (".safetensors", ".json")}


def _export_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m vertiplan.models.stages",
        description="export trained runs as the shipped default weights",
    )
    p.add_argument("command", choices=["export"])
    p.add_argument("--runs", required=True, help="training runs folder (benchmarks/models.py layout)")
    p.add_argument("--weights", required=True, help="destination, normally models/weights")
    p.add_argument("--fkd", default="fkd_finetune", help="which FKD run ships as 'verticoder'")
    a = p.parse_args(argv)
    sizes = export_weights(a.runs, a.weights, a.fkd)
    for k, v in sizes.items():
        print(f"{v / 1e6:8.3f} MB  {k}")
    print(f"{sum(sizes.values()) / 1e6:8.3f} MB  total")
    return 0


if __name__ == "__main__":
    sys.exit(_export_main())
