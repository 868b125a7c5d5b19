"""Training of the VertiCoder latent rollout (:mod:`vertiplan.models.verticoder_latent`) on an unrolled
multi-step error.

For every training window at step t of an episode (the WindowDataset's windows):

- ctx = backbone(window with a_t masked) -- the backbone is FROZEN, so ctx is computed once for all
  windows (SWAE latents of each distinct patch once, then the transformer) and cached on disk;
- the cell unrolls the N recorded actions a_t .. a_{t+N-1} (N = ``horizon``, up to 20) from the
  recorded pose p_t, cropping the coarse patch under its OWN predicted pose at every step from the
  episode's terrain (as in deployment: no teacher forcing of poses or patches);
- loss = mean over the valid steps (those before the episode's end) of
  Huber((pos_pred - pos_true) / 5 cm) + Huber(wrap(rpy_pred - rpy_true) / 0.05 rad)
  + Huber(nd_pred - nd_true) (the normalised per-step delta, a short-range anchor).

Training goes through :func:`vertiplan.models.train.fit` (resumable from ``OUT/train_state``; the
exported checkpoint is ``OUT/model``); the command is ``vertiplan train verticoder-latent``, and
:func:`export_latent` copies a run into models/weights/ (models/weights/TRAIN.sh).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vertiplan.geometry import pose_delta, wrap_angle
from vertiplan.models.verticoder import DELTA_SCALE_MIN, VertiCoder
from vertiplan.models.verticoder_latent import (
    LatentCell,
    LatentConfig,
    backbone_of,
    save_latent,
)
from vertiplan.terrain import MapGrid
from vertiplan.terrain.patches import CLIP, PATCH_LENGTH, PATCH_WIDTH

POS_SCALE = 0.05
"""Position errors are divided by this (metres) inside the Huber loss."""
ANG_SCALE = 0.05
"""Angle errors are divided by this (radians, ~3 deg) inside the Huber loss."""
MAX_HORIZON = 20
FT_EPOCHS = 10
"""Default epochs of a ``--finetune`` run (it starts from a trained cell and backbone)."""
FT_LR = 1e-3
"""Default cell learning rate of a ``--finetune`` run (the backbone's is :data:`BACKBONE_LR_SCALE` of it)."""


class MultiMapCropper:
    """Coarse patches under poses on MANY maps in one batched call: ``crop(poses (B, 6), map_id (B,))``.

    The same function as :func:`vertiplan.terrain.extract_patches` (bilinear on cell centres, border
    clamp, heights relative to z, clipped to +-0.5 m / 0.5) -- tested against it -- but each pose
    reads its own map from a zero-padded (M, NX, NY) stack, so a training batch drawn from many
    episodes needs one gather per step instead of one call per terrain."""

    def __init__(
        self,
        grids: Sequence[MapGrid],
        shape: tuple[int, int],
        length: float = PATCH_LENGTH,
        width: float = PATCH_WIDTH,
    ) -> None:
        if not grids:
            raise ValueError("MultiMapCropper needs at least one map")
        nx = max(g.shape[0] for g in grids)
        ny = max(g.shape[1] for g in grids)
        self.heights = torch.zeros(len(grids), nx, ny, dtype=torch.float32)
        for i, g in enumerate(grids):
            self.heights[i, : g.shape[0], : g.shape[1]] = g.heights.cpu()
        self.flat = self.heights.reshape(-1)
        self.nx = torch.tensor([g.shape[0] for g in grids], dtype=torch.float64)
        self.ny = torch.tensor([g.shape[1] for g in grids], dtype=torch.float64)
        self.res = torch.tensor([g.resolution for g in grids], dtype=torch.float64)
        self.x0 = torch.tensor([g.origin[0] + 0.5 * g.resolution for g in grids], dtype=torch.float64)
        self.y0 = torch.tensor([g.origin[1] + 0.5 * g.resolution for g in grids], dtype=torch.float64)
        self.NX, self.NY = nx, ny
        self.shape = (int(shape[0]), int(shape[1]))
        self.length, self.width = float(length), float(width)
        self.a, self.b = self._offsets(self.shape, self.length, self.width)

    @staticmethod
    def _offsets(shape: tuple[int, int], length: float, width: float) -> tuple[Tensor, Tensor]:
        """Body-frame sample offsets (n_i,), (n_j,) along / across the heading (cell centres)."""
        ni, nj = shape
        a = (torch.arange(ni, dtype=torch.float64) + 0.5) * (length / ni) - 0.5 * length
        b = (torch.arange(nj, dtype=torch.float64) + 0.5) * (width / nj) - 0.5 * width
        return a, b

    def __call__(
        self,
        poses: Tensor,
        map_id: Tensor,
        *,
        length: float | None = None,
        width: float | None = None,
        shape: tuple[int, int] | None = None,
    ) -> Tensor:
        """(B, n_i, n_j) patches under ``poses`` (B, 6), pose b on map ``map_id[b]``. ``length`` /
        ``width`` (m) / ``shape`` override the cropper's own (as :func:`extract_patches`' keywords,
        e.g. TAL's world-aligned map window)."""
        p = poses.detach().double()
        m = map_id.long()
        c, s = torch.cos(p[:, 5])[:, None, None], torch.sin(p[:, 5])[:, None, None]
        if length is None and width is None and shape is None:
            a, b = self.a, self.b
        else:
            a, b = self._offsets(
                self.shape if shape is None else (int(shape[0]), int(shape[1])),
                self.length if length is None else float(length),
                self.width if width is None else float(width),
            )
        a, b = a[None, :, None], b[None, None, :]
        x = p[:, 0, None, None] + c * a - s * b  # (B, ni, nj)
        y = p[:, 1, None, None] + s * a + c * b
        nx, ny = self.nx[m][:, None, None], self.ny[m][:, None, None]
        res = self.res[m][:, None, None]
        u = ((x - self.x0[m][:, None, None]) / res).clamp(min=0.0).minimum(nx - 1)
        v = ((y - self.y0[m][:, None, None]) / res).clamp(min=0.0).minimum(ny - 1)
        i0 = u.floor().minimum(nx - 2).clamp(min=0)
        j0 = v.floor().minimum(ny - 2).clamp(min=0)
        fu, fv = (u - i0).float(), (v - j0).float()
        base = m[:, None, None] * (self.NX * self.NY) + i0.long() * self.NY + j0.long()
        f = self.flat
        h00, h10 = f[base], f[base + self.NY]
        h01, h11 = f[base + 1], f[base + self.NY + 1]
        h = (1 - fu) * ((1 - fv) * h00 + fv * h01) + fu * ((1 - fv) * h10 + fv * h11)
        return (h - p[:, 2, None, None].float()).clamp(-CLIP, CLIP) / CLIP


class MultiStepTrainee(nn.Module):
    """The cell plus what its loss needs (the cropper is data, not parameters)."""

    def __init__(self, cell: LatentCell, cropper: MultiMapCropper, delta_weight: float = 1.0) -> None:
        super().__init__()
        self.cell = cell
        self.cropper = cropper
        self.delta_weight = float(delta_weight)

    def loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        for k in ("ctx", "pose0", "nd_prev", "actions", "poses", "mask", "map_id"):
            if k not in batch:
                raise ValueError(f"MultiStepTrainee.loss needs batch[{k!r}]")
        mid = batch["map_id"]
        pred, nd = self.cell.unroll(
            batch["ctx"], batch["pose0"], batch["nd_prev"], batch["actions"], lambda p: self.cropper(p, mid)
        )
        return unrolled_pose_loss(
            pred, nd, batch["pose0"], batch["poses"], batch["mask"], self.cell.scale(), self.delta_weight
        )


def unrolled_pose_loss(
    pred: Tensor,
    nd: Tensor,
    pose0: Tensor,
    true: Tensor,
    mask: Tensor,
    scale: Tensor,
    delta_weight: float = 1.0,
) -> tuple[Tensor, dict[str, float]]:
    """The multi-step loss of an N-step unroll (module docstring), shared by every forward model
    trained on it: ``pred`` (B, N, 6) predicted poses, ``nd`` (B, N, 6) the predicted per-step
    body-frame deltas divided by ``scale`` (6,), ``pose0`` (B, 6) the recorded start p_t, ``true``
    (B, N, 6) the recorded p_{t+1}..p_{t+N}, ``mask`` (B, N) the steps before the episode's end.
    Returns (loss, metrics incl. the mean position error at steps 10 and 20, m)."""
    mask = mask.float()
    prev = torch.cat([pose0[:, None], true[:, :-1]], 1)
    nd_true = pose_delta(prev, true) / scale
    pos = (pred[..., :3] - true[..., :3]) / POS_SCALE
    ang = wrap_angle(pred[..., 3:] - true[..., 3:]) / ANG_SCALE
    w = mask[..., None]
    denom = mask.sum().clamp_min(1.0) * 3

    def huber(e: Tensor) -> Tensor:
        return (F.huber_loss(e, torch.zeros_like(e), reduction="none", delta=1.0) * w).sum() / denom

    lp, la = huber(pos), huber(ang)
    ld = (F.huber_loss(nd, nd_true, reduction="none", delta=1.0) * w).sum() / (denom * 2)
    total = lp + la + delta_weight * ld
    with torch.no_grad():
        perr = (pred[..., :3] - true[..., :3]).norm(dim=-1)
        info = {"loss": float(total.detach()), "pos": float(lp), "ang": float(la), "delta": float(ld)}
        for h in (10, 20):
            if pred.shape[1] >= h and mask[:, h - 1].sum() > 0:
                sel = mask[:, h - 1] > 0
                info[f"pos{h}_m"] = float(perr[sel, h - 1].mean())
    return total, info


# ----------------------------------------------------------------------------------------------
# data


class TensorRows(torch.utils.data.Dataset):
    """Sample i = {k: v[i]} over a dict of equally long tensors."""

    def __init__(self, tensors: dict[str, Tensor]) -> None:
        lens = {k: int(v.shape[0]) for k, v in tensors.items()}
        if not lens or len(set(lens.values())) != 1:
            raise ValueError(f"need equally long tensors, got lengths {lens}")
        self.tensors, self.n = tensors, next(iter(lens.values()))

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        return {k: v[i] for k, v in self.tensors.items()}


@torch.no_grad()
def window_contexts(
    backbone: VertiCoder, cache: Any, batch_size: int = 256, progress: bool = False
) -> Tensor:
    """ctx (N, d) of every window of a :class:`~vertiplan.models.stages.WindowCache`, a_t masked
    (:func:`~vertiplan.models.verticoder_latent.window_ctx`), fp32, eval mode: each distinct patch
    goes through the SWAE once."""
    from vertiplan.models.stages import encode_patches

    bb = backbone.eval()
    lat = encode_patches(bb.swae, cache.patches, progress=progress)
    t = cache.history
    out = []
    for i in range(0, len(cache), batch_size):
        idx = cache.index[i : i + batch_size, :t]
        acts = cache.small["actions"][i : i + batch_size]
        x, _ = bb.embed(lat[idx], cache.small["deltas"][i : i + batch_size], acts, mask_last_action=True)
        out.append(bb.transformer(x)[:, 0])
    return torch.cat(out)


def future_arrays(dataset: Any, horizon: int) -> dict[str, Tensor]:
    """Per window of ``dataset`` (a WindowDataset): the recorded future -- ``pose0`` (N, 6) p_t,
    ``actions`` (N, H, 2) a_t..a_{t+H-1}, ``poses`` (N, H, 6) p_{t+1}..p_{t+H}, ``mask`` (N, H) bool
    (False past the episode's end; those steps hold copies of the last pose), ``episode`` (N,)."""
    ep_idx, ts = dataset.window_index()
    n = len(ts)
    pose0 = np.zeros((n, 6))
    acts = np.zeros((n, horizon, 2), np.float32)
    poses = np.zeros((n, horizon, 6))
    mask = np.zeros((n, horizon), bool)
    for i, (e, t) in enumerate(zip(ep_idx, ts)):
        ep = dataset.episodes[int(e)]
        steps = ep.actions.shape[0]
        k = min(horizon, steps - int(t))
        pose0[i] = ep.poses[t]
        acts[i, :k] = ep.actions[t : t + k]
        poses[i, :k] = ep.poses[t + 1 : t + 1 + k]
        poses[i, k:] = ep.poses[t + k]
        mask[i, :k] = True
    return {
        "pose0": torch.as_tensor(pose0, dtype=torch.float32),
        "actions": torch.as_tensor(acts).clamp(-1.0, 1.0),
        "poses": torch.as_tensor(poses, dtype=torch.float32),
        "mask": torch.as_tensor(mask),
        "episode": torch.as_tensor(ep_idx, dtype=torch.int64),
    }


def map_ids(dataset: Any) -> tuple[list[MapGrid], Tensor]:
    """Distinct terrain grids of ``dataset``'s episodes and each episode's index into them."""
    from vertiplan.data.cache import episode_maps

    maps = episode_maps(dataset)
    grids: list[MapGrid] = []
    seen: dict[int, int] = {}
    ids = []
    for m in maps:
        if id(m) not in seen:
            seen[id(m)] = len(grids)
            grids.append(MapGrid.from_map(m))
        ids.append(seen[id(m)])
    return grids, torch.as_tensor(ids, dtype=torch.int64)


def _sha_of(stem: str | Path) -> str:
    from vertiplan.models.checkpoint import checkpoint_paths, file_sha256

    return file_sha256(checkpoint_paths(stem)[0])


def prepare(
    dataset: Any, backbone_stem: str | Path, out: Path, horizon: int, progress: bool = False
) -> dict[str, Tensor]:
    """All per-window training tensors (ctx cached in ``out/ctx_cache.safetensors``, keyed by the
    backbone's sha256 and the window count)."""
    from safetensors.torch import load_file, save_file

    from vertiplan.data.cache import build_window_cache

    fut = future_arrays(dataset, horizon)
    n = fut["pose0"].shape[0]
    key = f"{_sha_of(backbone_stem)}:{n}"
    path = out / "ctx_cache.safetensors"
    ctx = None
    if path.is_file():
        from safetensors import safe_open

        with safe_open(str(path), "pt") as f:
            if (f.metadata() or {}).get("key") == key:
                ctx = load_file(str(path))["ctx"]
    cache = None
    if ctx is None:
        t0 = time.perf_counter()
        cache = build_window_cache(dataset, progress=progress)
        ctx = window_contexts(backbone_of(backbone_stem), cache, progress=progress)
        out.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        save_file({"ctx": ctx.contiguous()}, str(tmp), metadata={"key": key})
        tmp.replace(path)
        print(f"[latent] ctx of {n} windows in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    # the last real delta of each window (p_{t-1} -> p_t; zero at an at-rest start), normalised later
    deltas = cache.small["deltas"][:, -1] if cache is not None else _last_deltas(dataset)
    _, ep_map = map_ids(dataset)
    return {**fut, "ctx": ctx.float(), "last_delta": deltas.float(), "map_id": ep_map[fut["episode"]]}


def _last_deltas(dataset: Any) -> Tensor:
    ep_idx, ts = dataset.window_index()
    out = torch.zeros(len(ts), 6)
    for i, (e, t) in enumerate(zip(ep_idx, ts)):
        ep = dataset.episodes[int(e)]
        if t >= 1:
            p = torch.as_tensor(ep.poses[t - 1 : t + 1], dtype=torch.float64)
            out[i] = pose_delta(p[0], p[1]).float()
    return out


# ----------------------------------------------------------------------------------------------
# entry point


def train_latent(
    data: str | Path,
    out: str | Path,
    backbone: str | Path,
    *,
    horizon: int = MAX_HORIZON,
    epochs: int = 12,
    batch_size: int = 128,
    lr: float = 2e-3,
    weight_decay: float = 1e-4,
    seed: int = 0,
    max_steps: int | None = None,
    threads: int | None = None,
    arch: dict[str, Any] | None = None,
    delta_weight: float = 1.0,
    progress: bool = False,
    stop_after: int | None = None,
) -> Any:
    """Train a latent rollout cell on the dataset folder ``data`` (train split) into ``out``
    (resumable); ``backbone``: a VertiCoder checkpoint stem (pretext or fine-tuned FKD), kept frozen.
    Returns :class:`vertiplan.models.train.TrainResult`; the checkpoint is ``out/model``."""
    from vertiplan.data import WindowDataset
    from vertiplan.models.train import fit, seed_everything

    if not 1 <= int(horizon) <= MAX_HORIZON:
        raise ValueError(f"horizon must be in 1..{MAX_HORIZON}, got {horizon!r}")
    if threads:
        torch.set_num_threads(int(threads))
    out = Path(out)
    try:
        ds = WindowDataset(data, split="train", cache="disk")
    except OSError:  # read-only dataset folder
        ds = WindowDataset(data, split="train")
    t = prepare(ds, backbone, out, int(horizon), progress=progress)
    bb = backbone_of(backbone)
    seed_everything(seed)
    cfg_arch = LatentConfig.from_dict({"d_ctx": bb.config.d_model, **(arch or {})})
    cell = LatentCell(cfg_arch, stats={"delta_scale": bb.delta_scale.tolist()})
    scale = bb.delta_scale.clamp_min(DELTA_SCALE_MIN)
    grids, _ = map_ids(ds)
    trainee = MultiStepTrainee(cell, MultiMapCropper(grids, cfg_arch.patch_shape), delta_weight)
    tensors = {k: t[k] for k in ("ctx", "pose0", "actions", "poses", "mask", "map_id")}
    tensors["nd_prev"] = t["last_delta"] / scale
    dataset = TensorRows(tensors)
    cfg, extra, dhash = _run_config(
        data,
        ds,
        epochs,
        batch_size,
        lr,
        weight_decay,
        seed,
        max_steps,
        progress,
        horizon,
        delta_weight,
        frozen=True,
    )

    def export(m: nn.Module, stem: Path) -> None:
        inner = m.cell if hasattr(m, "cell") else m
        save_latent(stem, inner, backbone, extra)

    res = fit(
        trainee,
        dataset,
        out,
        cfg,
        stage=f"verticoder-latent-h{int(horizon)}",
        export=export,
        meta={"data_hash": dhash},
        stop_after=stop_after,
    )
    res.module = trainee.cell
    return res


def train_from_options(data: str | Path, out: str | Path, options: Any) -> Any:
    """``vertiplan train verticoder-latent``: a :class:`~vertiplan.models.registry.TrainOptions` ->
    :func:`train_latent` (the stage's defaults where an option is None)."""
    from vertiplan.models.registry import STAGES

    spec = STAGES["verticoder-latent"]
    if not options.backbone:
        raise ValueError("verticoder-latent needs --backbone (a VertiCoder or fine-tuned FKD checkpoint)")

    def pick(v: Any, default: Any) -> Any:
        return default if v is None else v

    if options.finetune:  # backbone + cell together (train_latent_ft)
        return train_latent_ft(
            data,
            out,
            options.backbone,
            options.init,
            horizon=pick(options.horizon, MAX_HORIZON),
            epochs=pick(options.epochs, FT_EPOCHS),
            batch_size=pick(options.batch_size, spec.batch_size),
            lr=pick(options.lr, FT_LR),
            weight_decay=pick(options.weight_decay, spec.weight_decay),
            seed=options.seed,
            max_steps=options.max_steps,
            threads=options.threads,
            arch=options.arch_kw() or None,
            progress=options.progress,
        )
    if options.init:
        raise ValueError("verticoder-latent --init starts a fine-tune run: it needs --finetune")
    return train_latent(
        data,
        out,
        options.backbone,
        horizon=pick(options.horizon, MAX_HORIZON),
        epochs=pick(options.epochs, spec.epochs),
        batch_size=pick(options.batch_size, spec.batch_size),
        lr=pick(options.lr, spec.lr),
        weight_decay=pick(options.weight_decay, spec.weight_decay),
        seed=options.seed,
        max_steps=options.max_steps,
        threads=options.threads,
        arch=options.arch_kw() or None,
        progress=options.progress,
    )


def export_latent(
    run_stem: str | Path, dest_stem: str | Path, backbone_stem: str | Path | None = None
) -> None:
    """Copy a trained latent checkpoint to ``dest_stem`` in fp16 (for models/weights/), pointing at
    ``backbone_stem`` (default: the backbone it was trained with), which must be the SAME weights
    (sha256 checked: a latent cell is only valid on the backbone whose ctx it was trained on)."""
    from vertiplan.models.checkpoint import load_checkpoint, read_config
    from vertiplan.models.verticoder_latent import build_cell, load_latent

    cfg = read_config(run_stem)
    load_latent(run_stem)  # checks that the backbone it names is there and unchanged
    trained_with = Path(cfg["backbone"]["stem"])
    if not trained_with.is_absolute():
        trained_with = Path(run_stem).parent / trained_with
    target = Path(backbone_stem) if backbone_stem is not None else trained_with
    if _sha_of(target) != cfg["backbone"]["sha256"]:
        raise ValueError(f"{target} is not the backbone {run_stem} was trained on (sha256 differs)")
    cell = load_checkpoint(run_stem, build_cell)
    keep = {k: v for k, v in cfg.items() if k in ("stage", "data_hash", "robot", "train")}
    save_latent(dest_stem, cell, target, {**keep, "exported_from": str(run_stem)}, dtype="fp16")


# ----------------------------------------------------------------------------------------------
# the fine-tuned variant: backbone and cell trained together on the same unrolled loss

BACKBONE_LR_SCALE = 0.3
"""The fine-tuned backbone's learning rate as a fraction of the cell's: it starts trained and moves
every window's ctx at once (with the default cell rate 1e-3 it gets 3e-4, the rate the shipped
fine-tuned FKD was trained at)."""


class FineTuneTrainee(nn.Module):
    """Backbone (transformer, tokens, input projections) + cell trained on the unrolled loss; the SWAE
    stays frozen and its latents of every distinct patch are precomputed (``latents`` (U, d), a plain
    attribute: data, not state). A batch's windows are ``idx`` (B, T) into ``latents`` with their
    recorded ``win_deltas`` (B, T, 6) and ``win_actions`` (B, T, 2) (the last one masked as in
    deployment), plus what :class:`MultiStepTrainee` needs except ``ctx``."""

    def __init__(
        self,
        model: Any,
        cropper: MultiMapCropper,
        latents: Tensor,
        backbone_lr_scale: float = BACKBONE_LR_SCALE,
        delta_weight: float = 1.0,
    ) -> None:
        super().__init__()
        self.model = model  # a verticoder_latent.LatentFT
        self.cropper = cropper
        self.latents = latents
        self.backbone_lr_scale = float(backbone_lr_scale)
        self.delta_weight = float(delta_weight)
        bb = model.backbone
        bb.swae.requires_grad_(False)
        # the pretext's own output heads take no part in this loss: keep them out of the optimiser
        bb.next_patch_head.requires_grad_(False)
        bb.recon_head.requires_grad_(False)

    def lr_scale(self, name: str) -> float:
        """Read by :func:`vertiplan.models.train.make_optimizer`: the backbone at a lower rate."""
        return self.backbone_lr_scale if name.startswith("model.backbone.") else 1.0

    def loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        for k in (
            "idx",
            "win_deltas",
            "win_actions",
            "pose0",
            "nd_prev",
            "actions",
            "poses",
            "mask",
            "map_id",
        ):
            if k not in batch:
                raise ValueError(f"FineTuneTrainee.loss needs batch[{k!r}]")
        bb, cell = self.model.backbone, self.model.cell
        lat = self.latents[batch["idx"]]
        x, _ = bb.embed(lat, batch["win_deltas"], batch["win_actions"], mask_last_action=True)
        ctx = bb.transformer(x)[:, 0]
        mid = batch["map_id"]
        pred, nd = cell.unroll(
            ctx, batch["pose0"], batch["nd_prev"], batch["actions"], lambda p: self.cropper(p, mid)
        )
        return unrolled_pose_loss(
            pred, nd, batch["pose0"], batch["poses"], batch["mask"], cell.scale(), self.delta_weight
        )


@torch.no_grad()
def cached_latents(backbone: VertiCoder, cache: Any, key: str, path: Path, progress: bool = False) -> Tensor:
    """SWAE latents (U, d) of the cache's distinct patches, computed once and kept in ``path``
    (reused while its metadata ``key`` matches: the SWAE is frozen, so they never change)."""
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    from vertiplan.models.stages import encode_patches

    if path.is_file():
        with safe_open(str(path), "pt") as f:
            if (f.metadata() or {}).get("key") == key:
                return load_file(str(path))["latents"]
    t0 = time.perf_counter()
    lat = encode_patches(backbone.swae, cache.patches, progress=progress).float().contiguous()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    save_file({"latents": lat}, str(tmp), metadata={"key": key})
    tmp.replace(path)
    print(
        f"[latent-ft] SWAE latents of {lat.shape[0]} patches in {time.perf_counter() - t0:.1f} s",
        file=sys.stderr,
        flush=True,
    )
    return lat


def train_latent_ft(
    data: str | Path,
    out: str | Path,
    backbone: str | Path,
    init: str | Path | None = None,
    *,
    horizon: int = MAX_HORIZON,
    epochs: int = FT_EPOCHS,
    batch_size: int = 128,
    lr: float = FT_LR,
    backbone_lr_scale: float = BACKBONE_LR_SCALE,
    weight_decay: float = 1e-4,
    seed: int = 0,
    max_steps: int | None = None,
    threads: int | None = None,
    arch: dict[str, Any] | None = None,
    delta_weight: float = 1.0,
    progress: bool = False,
    stop_after: int | None = None,
) -> Any:
    """Fine-tune ``backbone`` (a VertiCoder checkpoint stem: pretext or fine-tuned FKD) together with
    a latent cell on the N-step unrolled loss over the train split of ``data`` into ``out``
    (resumable, through :func:`vertiplan.models.train.fit`). ``init``: a ``verticoder-latent``
    checkpoint whose cell to start from; it must have been trained on this very backbone (sha256;
    ValueError otherwise). The cell's rate is ``lr``, the backbone's ``lr * backbone_lr_scale``; the
    SWAE stays frozen (its latents are computed once per distinct patch and cached in ``out``).
    Returns the :class:`~vertiplan.models.train.TrainResult` (``module`` = the
    :class:`~vertiplan.models.verticoder_latent.LatentFT`); the checkpoint is ``out/model``
    (self-contained; :func:`export_latent_ft` ships it without the SWAE)."""
    from vertiplan.data import WindowDataset
    from vertiplan.data.cache import build_window_cache
    from vertiplan.models.checkpoint import read_config
    from vertiplan.models.train import fit, seed_everything
    from vertiplan.models.verticoder_latent import LatentFT, build_cell, save_latent_ft

    if not 1 <= int(horizon) <= MAX_HORIZON:
        raise ValueError(f"horizon must be in 1..{MAX_HORIZON}, got {horizon!r}")
    if not (np.isfinite(backbone_lr_scale) and backbone_lr_scale > 0):
        raise ValueError(f"backbone_lr_scale must be a finite positive number, got {backbone_lr_scale!r}")
    if threads:
        torch.set_num_threads(int(threads))
    out = Path(out)
    from vertiplan.models.checkpoint import checkpoint_paths

    for what, stem in (("--backbone", backbone), ("--init", init)):
        if stem is not None and not checkpoint_paths(stem)[0].is_file():
            raise ValueError(
                f"{what} {stem}: no such checkpoint ({checkpoint_paths(stem)[0]} does not exist)"
            )
    bsha = _sha_of(backbone)
    if init is not None:
        ref = read_config(init).get("backbone") or {}
        if ref.get("sha256") != bsha:
            raise ValueError(
                f"--init {init} is a latent cell trained on another backbone than {backbone} (sha256 "
                "differs): a cell is only valid on the backbone whose ctx it learnt"
            )
    try:
        ds = WindowDataset(data, split="train", cache="disk")
    except OSError:  # read-only dataset folder
        ds = WindowDataset(data, split="train")
    t0 = time.perf_counter()
    fut = future_arrays(ds, int(horizon))
    cache = build_window_cache(ds, progress=progress)
    if len(cache) != fut["pose0"].shape[0]:
        raise RuntimeError(f"window cache has {len(cache)} windows, the dataset {fut['pose0'].shape[0]}")
    bb = backbone_of(backbone)
    lat = cached_latents(
        bb, cache, f"{bsha}:{cache.patches.shape[0]}", out / "latent_cache.safetensors", progress
    )
    print(f"[latent-ft] data ready in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    seed_everything(seed)
    if init is not None:
        from vertiplan.models.checkpoint import load_checkpoint

        if arch:
            raise ValueError("--arch does not apply with --init (the cell's architecture is the init's)")
        cell = load_checkpoint(init, build_cell, expect={"arch": {"kind": "verticoder-latent"}})
    else:
        cell_cfg = LatentConfig.from_dict({"d_ctx": bb.config.d_model, **(arch or {})})
        cell = LatentCell(cell_cfg, stats={"delta_scale": bb.delta_scale.tolist()})
    model = LatentFT(bb, cell)
    grids, ep_map = map_ids(ds)
    trainee = FineTuneTrainee(
        model, MultiMapCropper(grids, cell.config.patch_shape), lat, backbone_lr_scale, delta_weight
    )
    t = cache.history
    scale = bb.delta_scale.clamp_min(DELTA_SCALE_MIN)
    tensors = {k: fut[k] for k in ("pose0", "actions", "poses", "mask")}
    tensors.update(
        idx=cache.index[:, :t].contiguous(),
        win_deltas=cache.small["deltas"].float(),
        win_actions=cache.small["actions"].float(),
        nd_prev=cache.small["deltas"][:, -1].float() / scale,
        map_id=ep_map[fut["episode"]],
    )
    cfg, extra, dhash = _run_config(
        data,
        ds,
        epochs,
        batch_size,
        lr,
        weight_decay,
        seed,
        max_steps,
        progress,
        horizon,
        delta_weight,
        frozen=False,
        backbone_lr_scale=float(backbone_lr_scale),
        backbone_init=str(backbone),
        backbone_init_sha256=bsha,
        init=None if init is None else str(init),
    )
    res = fit(
        trainee,
        TensorRows(tensors),
        out,
        cfg,
        stage=f"verticoder-latent-ft-h{int(horizon)}",
        export=lambda m, stem: save_latent_ft(stem, m.model, extra),
        meta={"data_hash": dhash},
        stop_after=stop_after,
    )
    res.module = trainee.model
    return res


def export_latent_ft(run_stem: str | Path, dest_stem: str | Path, swae_stem: str | Path) -> int:
    """Copy a finished fine-tuned latent run (``RUN/model``) to ``dest_stem`` in fp16 without its
    frozen SWAE, which it then takes from ``swae_stem`` (checked equal now, by sha256 on load).
    Returns the weights file's size in bytes."""
    from vertiplan.models.checkpoint import read_config
    from vertiplan.models.registry import check_finished
    from vertiplan.models.verticoder_latent import load_latent_ft, save_latent_ft

    check_finished(run_stem)
    model = load_latent_ft(run_stem)
    keep = {k: v for k, v in read_config(run_stem).items() if k in ("stage", "data_hash", "robot", "train")}
    save_latent_ft(
        dest_stem, model, {**keep, "exported_from": str(run_stem)}, dtype="fp16", swae_stem=swae_stem
    )
    dest = Path(dest_stem)
    return dest.with_name(dest.name + ".safetensors").stat().st_size


def _run_config(
    data: str | Path,
    ds: Any,
    epochs: int,
    batch_size: int,
    lr: float,
    weight_decay: float,
    seed: int,
    max_steps: int | None,
    progress: bool,
    horizon: int,
    delta_weight: float,
    **train: Any,
) -> tuple[Any, dict, str]:
    """The latent stage's TrainConfig (CPU, fp32), the checkpoint metadata both of its variants
    store (``train`` adds the variant's own keys after the shared ones) and the data fingerprint."""
    from vertiplan.models.train import TrainConfig, data_fingerprint

    cfg = TrainConfig(
        epochs=epochs,
        batch_size=batch_size,
        lr=lr,
        weight_decay=weight_decay,
        seed=seed,
        max_steps=max_steps,
        device="cpu",
        amp="off",
        progress=progress,
    )
    dhash = data_fingerprint(data)
    extra = {
        "stage": "verticoder-latent",
        "data_hash": dhash,
        "robot": ds.meta.get("robot"),
        "train": {**cfg.to_dict(), "horizon": int(horizon), "delta_weight": float(delta_weight), **train},
    }
    return cfg, extra, dhash
