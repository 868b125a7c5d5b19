"""VertiCoder latent rollout: the transformer runs ONCE per plan, a light recurrent cell unrolls H steps.

Why: the exact VertiCoder rollout (:mod:`vertiplan.models.verticoder_dynamics`) re-runs the 4-layer
transformer over 61 tokens and the SWAE on a new 40 x 40 patch at every step of every sample
(~104 MFLOP per sample-step). Here the context token keeps VertiCoder's point -- a summary of the
last 2 s of patches, actions and poses -- but is computed once from the REAL history, shared by all
K samples, and a Dreamer / TD-MPC2-style latent cell carries it forward:

    ctx    = VertiCoder(history patches, deltas, actions with a_t MASKED)    once per plan, (d,)
    h_0    = tanh(W_g ctx + b_g)                                             (hidden,)
    f_k    = PatchEncoder(coarse patch under pose_k)                         (feat,)
    x_k    = [a_k, f_k, sin/cos(roll_k, pitch_k), nd_{k-1}]
    h_k+1  = GRUCell(x_k, h_k)
    nd_k   = Decoder(h_k+1)                   normalised body-frame delta pose_k -> pose_k+1
    pose_k+1 = compose_delta(pose_k, nd_k * delta_scale)   (float64 at inference)

- The last action of the window is masked (the pretext's mask token, as the IKD / BC heads do):
  in the exact model the window's last action is the candidate's first action, which differs per
  sample; masking it makes ctx the same for all K samples, and a_0 enters the cell instead.
- The cell sees a coarse patch (``patch_shape`` = (20, 8) samples over the same 0.8 m x 0.32 m
  footprint, ~4 cm spacing, 10x fewer samples than 40 x 40) cropped from the map under the predicted
  pose in one batched :func:`~vertiplan.terrain.extract_patches` call per step, encoded by a 2-layer
  MLP (~12 kFLOP; the SWAE costs 23 MFLOP per patch).
- nd_{k-1} (the previous normalised delta; at k = 0 the last real one) and the attitude give the cell
  the physical state explicitly, so the latent only has to carry what the history tells beyond it.
- ~0.5 MFLOP per sample-step with ``hidden`` = 256: ~200x less than the exact rollout.

Trained by :mod:`vertiplan.models.verticoder_latent_train` on an unrolled N-step (N up to 20) pose
error with the recorded actions; the backbone is frozen there (its ctx is precomputed once).

Checkpoint: the cell's weights alone (``<stem>.safetensors``, small); the JSON names the backbone
checkpoint (relative to the checkpoint's folder, or absolute) and its sha256, so a shipped latent
model is never silently paired with a different backbone.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from vertiplan.dynamics import check_actions, per_sample_states, rollout_each
from vertiplan.geometry import compose_delta, pose_delta
from vertiplan.models.checkpoint import (
    checkpoint_paths,
    file_sha256,
    load_checkpoint,
    read_config,
    save_checkpoint,
)
from vertiplan.models.config import ConfigDict
from vertiplan.models.export import same_up_to_fp16
from vertiplan.models.heads import build_from_config
from vertiplan.models.registry import load_trained
from vertiplan.models.verticoder import DELTA_SCALE_MIN, VertiCoder, VertiCoderConfig, stats_tensor
from vertiplan.models.verticoder_kernels import FastEncoder, mkldnn_fused_ops_available
from vertiplan.terrain import MapGrid, extract_patches
from vertiplan.terrain.patches import PATCH_LENGTH, PATCH_WIDTH
from vertiplan.types import ElevationMap, State

KIND = "verticoder-latent"


@dataclass
class LatentConfig(ConfigDict):
    """Architecture of :class:`LatentCell`."""

    d_ctx: int = 128
    hidden: int = 256
    patch_shape: tuple[int, int] = (20, 8)
    patch_hidden: int = 64
    patch_feat: int = 32
    decoder_hidden: int = 64
    patch_encoder: str = "mlp"
    """"mlp" (2 layers on the flattened patch, shipped) or "conv" (:class:`ConvPatchEncoder`)."""

    def __post_init__(self) -> None:
        self.patch_shape = tuple(int(s) for s in self.patch_shape)  # type: ignore[assignment]
        if len(self.patch_shape) != 2 or min(self.patch_shape) < 1:
            raise ValueError(f"patch_shape must be two positive ints, got {self.patch_shape!r}")
        if self.patch_encoder not in ("mlp", "conv"):
            raise ValueError(f"patch_encoder must be 'mlp' or 'conv', got {self.patch_encoder!r}")
        if self.patch_encoder == "conv" and min(self.patch_shape) < 4:
            raise ValueError(f"a conv patch encoder needs a patch of at least 4 x 4, got {self.patch_shape}")
        for name in ("d_ctx", "hidden", "patch_hidden", "patch_feat", "decoder_hidden"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")


Cropper = Callable[[Tensor], Tensor]
"""poses (B, 6) -> coarse patches (B, ni, nj) under them (model units)."""


class ConvPatchEncoder(nn.Module):
    """Two strided 3 x 3 convolutions (8, 16 channels; each halves both sides) and a linear layer:
    flattened patches (B, ni * nj) -> features (B, feat). Local, translation-equivariant filters for
    rock edges and steps under the tyres, where the MLP must learn each position on its own."""

    def __init__(self, shape: tuple[int, int], feat: int) -> None:
        super().__init__()
        self.shape = shape
        self.convs = nn.Sequential(
            nn.Conv2d(1, 8, 3, stride=2, padding=1),
            nn.LeakyReLU(0.01),
            nn.Conv2d(8, 16, 3, stride=2, padding=1),
            nn.LeakyReLU(0.01),
        )
        a, b = ((n + 1) // 2 for n in shape)
        c, d = ((n + 1) // 2 for n in (a, b))
        self.macs = 8 * 9 * a * b + 16 * 8 * 9 * c * d  # the convolutions' multiply-adds per patch
        self.head = nn.Sequential(nn.Linear(16 * c * d, feat), nn.LeakyReLU(0.01))

    def forward(self, x: Tensor) -> Tensor:
        y = self.convs(x.reshape(x.shape[0], 1, *self.shape).contiguous())  # dense: see E2E's convs
        return self.head(y.flatten(1))


class LatentCell(nn.Module):
    """The learned part: ctx -> h_0, and one step (h, pose, a, nd_prev, patch) -> (h', nd).

    ``delta_scale`` (6,) buffer: the dataset's max |delta| per dim (the backbone's), saved with the
    weights."""

    def __init__(self, config: LatentConfig | None = None, stats: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.config = cfg = config or LatentConfig()
        n_patch = cfg.patch_shape[0] * cfg.patch_shape[1]
        self.init = nn.Linear(cfg.d_ctx, cfg.hidden)
        if cfg.patch_encoder == "conv":
            self.patch_enc: nn.Module = ConvPatchEncoder(cfg.patch_shape, cfg.patch_feat)
        else:
            self.patch_enc = nn.Sequential(
                nn.Linear(n_patch, cfg.patch_hidden),
                nn.LeakyReLU(0.01),
                nn.Linear(cfg.patch_hidden, cfg.patch_feat),
                nn.LeakyReLU(0.01),
            )
        self.in_dim = 2 + cfg.patch_feat + 4 + 6
        self.cell = nn.GRUCell(self.in_dim, cfg.hidden)
        self.decoder = nn.Sequential(
            nn.Linear(cfg.hidden, cfg.decoder_hidden), nn.LeakyReLU(0.01), nn.Linear(cfg.decoder_hidden, 6)
        )
        self.register_buffer("delta_scale", stats_tensor(stats, "delta_scale", 6))

    def arch(self) -> dict[str, Any]:
        return {"kind": KIND, "cell": self.config.to_dict()}

    def stats(self) -> dict[str, list[float]]:
        return {"delta_scale": self.delta_scale.tolist()}

    def scale(self) -> Tensor:
        return self.delta_scale.clamp_min(DELTA_SCALE_MIN)

    def h0(self, ctx: Tensor) -> Tensor:
        """(B, d_ctx) -> (B, hidden)."""
        return torch.tanh(self.init(ctx))

    def step(
        self, h: Tensor, pose: Tensor, action: Tensor, nd_prev: Tensor, patch: Tensor
    ) -> tuple[Tensor, Tensor]:
        """One step. h (B, hidden), pose (B, 6) (any float dtype), action (B, 2), nd_prev (B, 6),
        patch (B, ni, nj) -> (h' (B, hidden), nd (B, 6) normalised delta pose -> next pose)."""
        f = self.patch_enc(patch.reshape(patch.shape[0], -1).to(h.dtype))
        rp = pose[:, 3:5].to(h.dtype)
        x = torch.cat([action.to(h.dtype), f, torch.sin(rp), torch.cos(rp), nd_prev.to(h.dtype)], -1)
        h = self.cell(x, h)
        return h, self.decoder(h)

    def unroll(
        self, ctx: Tensor, pose: Tensor, nd_prev: Tensor, actions: Tensor, crop: Cropper
    ) -> tuple[Tensor, Tensor]:
        """Unroll ``actions`` (B, H, 2) from ``pose`` (B, 6) with the previous normalised delta
        ``nd_prev`` (B, 6) and ctx (B, d_ctx); ``crop(poses)`` gives the coarse patches. Returns poses
        (B, H, 6) in ``pose``'s dtype and normalised deltas (B, H, 6). Differentiable (training);
        the cropper is not (patches are data, as in deployment)."""
        h = self.h0(ctx)
        scale = self.scale().to(pose.dtype)
        poses, nds = [], []
        for k in range(actions.shape[1]):
            h, nd = self.step(h, pose, actions[:, k], nd_prev, crop(pose.detach()))
            pose = compose_delta(pose, nd.to(pose.dtype) * scale)
            poses.append(pose)
            nds.append(nd)
            nd_prev = nd
        return torch.stack(poses, 1), torch.stack(nds, 1)


def window_ctx(backbone: VertiCoder, patches: Tensor, deltas: Tensor, actions: Tensor) -> Tensor:
    """ctx (B, d) of windows with the LAST action masked (it is the first action of the rollout)."""
    return backbone.encode(patches, deltas, actions, mask_last_action=True)


def state_window(state: State, grid: MapGrid, history: int, device: torch.device) -> tuple[Tensor, ...]:
    """The real history of ``state`` as one window: patches (1, T, 40, 40), physical deltas
    (1, T, 6) (oldest zero), actions (1, T, 2) (``State.actions[1:]`` then a zero placeholder for the
    masked current action), the current pose (6,) float64, the last real delta (6,) float64."""
    if not isinstance(state, State):
        raise ValueError(f"state must be a vertiplan.State, got {type(state).__name__}")
    if state.poses.shape[0] != history:
        raise ValueError(f"state history has {state.poses.shape[0]} steps, the model needs exactly {history}")
    p64 = torch.as_tensor(state.poses, dtype=torch.float64, device=device)
    patches, _ = extract_patches(grid, p64)
    d = torch.zeros_like(p64)
    d[1:] = pose_delta(p64[:-1], p64[1:])
    acts = torch.zeros(history, 2, dtype=torch.float32, device=device)
    acts[:-1] = torch.as_tensor(state.actions[1:], dtype=torch.float32, device=device)
    return patches[None].float(), d[None].float(), acts[None], p64[-1], d[-1]


class LatentDynamics:
    """VertiCoder latent rollout as a planner :class:`~vertiplan.dynamics.Dynamics`.

    ``rollout(state, actions (K, H, 2), map) -> poses (K, H, 6)`` float32: the backbone runs once on
    the real history (fp32), then the cell unrolls all K samples together; per step one batched
    coarse-patch crop. Poses are composed in float64 (offsets of ~1 mm per step over metres stay
    exact), the cell runs in ``dtype`` ("fp32" default; "bf16" for AMX / GPUs).
    ``last_timing`` holds the split of the last call (ctx, patches, cell, total seconds).
    """

    name = KIND

    def __init__(
        self,
        backbone: VertiCoder,
        cell: LatentCell,
        device: str | torch.device = "cpu",
        dtype: str = "fp32",
    ) -> None:
        if not isinstance(backbone, VertiCoder):
            raise ValueError(f"backbone must be a VertiCoder, got {type(backbone).__name__}")
        if not isinstance(cell, LatentCell):
            raise ValueError(f"cell must be a LatentCell, got {type(cell).__name__}")
        if cell.config.d_ctx != backbone.config.d_model:
            raise ValueError(
                f"cell takes a ctx of {cell.config.d_ctx}, the backbone gives {backbone.config.d_model}"
            )
        dtypes = {"fp32": torch.float32, "bf16": torch.bfloat16}
        if dtype not in dtypes:
            raise ValueError(f"dtype must be 'fp32' or 'bf16', got {dtype!r}")
        self.device = torch.device(device)
        self.dtype = dtype
        self._cd = dtypes[dtype]
        self.backbone = copy.deepcopy(backbone).to(self.device).eval()
        self.cell = copy.deepcopy(cell).to(self.device).eval()
        self._cell_cd = copy.deepcopy(self.cell).to(self._cd)
        self.history = backbone.config.history
        self.patch_shape = tuple(cell.config.patch_shape)
        self._scale64 = self.cell.scale().double()
        # the SWAE encoder of the exact rollout's fast path (BN folded, oneDNN-fused on CPU): the 20
        # history patches are ~460 MFLOP, most of a plan's backbone cost (~5x faster than eager)

        with torch.no_grad():
            self._enc = FastEncoder(
                self.backbone.swae.fused_encoder(), torch.float32, mkldnn_fused_ops_available(self.device)
            )
        self.last_timing: dict[str, float] = {}

    def _window_ctx(self, patches: Tensor, deltas: Tensor, actions: Tensor) -> Tensor:
        """:func:`window_ctx` with the fast SWAE encoder (same function within fp32 rounding)."""
        lat = self._enc(patches[0])[None]  # (1, T, d)
        x, _ = self.backbone.embed(lat, deltas, actions, mask_last_action=True)
        return self.backbone.transformer(x)[:, 0]

    def context(self, state: State, map: ElevationMap | MapGrid) -> Tensor:
        """ctx (d,) of ``state``'s real history (what one plan pays for the transformer)."""
        grid = MapGrid.from_map(map, self.device)
        p, d, a, _, _ = state_window(state, grid, self.history, self.device)
        with torch.inference_mode():
            return self._window_ctx(p, d, a)[0]

    def rollout(self, state: State | list[State], actions: Tensor, map: ElevationMap | MapGrid) -> Tensor:
        """``actions`` (K, H, 2) in [-1, 1] -> poses (K, H, 6) float32 on ``device``; a list of K
        States (one start per sample) is one context + rollout per distinct start."""
        check_actions(actions)
        states = per_sample_states(state, actions.shape[0])
        if states is not None:
            return rollout_each(self.rollout, states, actions, map)
        return self._unroll(state, actions, map, keep_hidden=False)[0].float()

    def rollout_latent(
        self, state: State, actions: Tensor, map: ElevationMap | MapGrid
    ) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`rollout` from one state, keeping what the cell computed on the way: poses (K, H, 6)
        float32 (the same values as :meth:`rollout`), ctx (d_ctx,) and the hidden states h_1..h_H
        (K, H, hidden), both float32 -- the features a failure head reads."""
        check_actions(actions)
        if not isinstance(state, State):
            raise ValueError(f"rollout_latent takes one State, got {type(state).__name__}")
        poses, ctx, hidden = self._unroll(state, actions, map, keep_hidden=True)
        return poses.float(), ctx.float(), hidden

    def _unroll(
        self, state: State, actions: Tensor, map: ElevationMap | MapGrid, keep_hidden: bool
    ) -> tuple[Tensor, Tensor, Tensor | None]:
        """The rollout from one state: poses (K, H, 6) float64, ctx (d,), hidden (K, H, hidden)
        float32 when ``keep_hidden`` (else None)."""
        grid = MapGrid.from_map(map, self.device)
        acts = actions.to(device=self.device, dtype=self._cd)
        k, horizon = acts.shape[:2]
        t0 = time.perf_counter()
        t_patch = 0.0
        with torch.inference_mode():
            p, d, a, pose0, d_last = state_window(state, grid, self.history, self.device)
            ctx = self._window_ctx(p, d, a)  # (1, d), fp32
            cell = self._cell_cd
            t_ctx = time.perf_counter() - t0
            h = cell.h0(ctx.to(self._cd)).expand(k, -1)
            nd = (d_last / self._scale64).to(self._cd)[None].expand(k, 6)
            pose = pose0[None].expand(k, 6)
            out = torch.empty(k, horizon, 6, dtype=torch.float64, device=self.device)
            hidden = torch.empty(k, horizon, h.shape[-1], device=self.device) if keep_hidden else None
            buf = (
                torch.empty(k, *self.patch_shape, dtype=torch.float32, device=self.device),
                torch.empty(k, dtype=torch.bool, device=self.device),
            )
            for s in range(horizon):
                tp = time.perf_counter()
                if s == 0:  # every sample starts at the same pose: crop once
                    patch = extract_patches(grid, pose[:1], shape=self.patch_shape)[0].expand(
                        k, *self.patch_shape
                    )
                else:
                    patch = extract_patches(grid, pose, shape=self.patch_shape, out=buf)[0]
                t_patch += time.perf_counter() - tp
                h, nd = cell.step(h, pose, acts[:, s], nd, patch)
                pose = compose_delta(pose, nd.double() * self._scale64)
                out[:, s] = pose
                if hidden is not None:
                    hidden[:, s] = h.float()
        total = time.perf_counter() - t0
        self.last_timing = {
            "total_s": total,
            "ctx_s": t_ctx,
            "patches_s": t_patch,
            "cell_s": total - t_ctx - t_patch,
        }
        return out, ctx[0], hidden

    def flops_per_step(self, k: int) -> float:
        """Matmul FLOPs (2 per multiply-add) of one horizon step for ``k`` samples: patch encoder,
        GRU cell, decoder (h_0 and ctx are once per plan, not per step)."""
        c = self.cell
        macs = sum(
            m.weight.numel()
            for mod in (c.patch_enc, c.decoder)
            for m in mod.modules()
            if isinstance(m, nn.Linear)
        )
        macs += c.cell.weight_ih.numel() + c.cell.weight_hh.numel()
        macs += getattr(c.patch_enc, "macs", 0)
        return float(2 * k * macs)


def coarse_cropper(grid: MapGrid, shape: tuple[int, int]) -> Cropper:
    """``crop(poses (B, 6)) -> (B, ni, nj)`` on one map (:func:`extract_patches` at ``shape``)."""

    def crop(poses: Tensor) -> Tensor:
        return extract_patches(grid, poses, length=PATCH_LENGTH, width=PATCH_WIDTH, shape=shape)[0]

    return crop


# ----------------------------------------------------------------------------------------------
# checkpoints


def backbone_of(stem: str | Path) -> VertiCoder:
    """The VertiCoder backbone of a checkpoint: a pretext ("verticoder") or a head ("fkd", ...)
    checkpoint (its backbone, with the head's fine-tuned weights)."""
    m = load_checkpoint(stem, build_from_config)
    bb = m if isinstance(m, VertiCoder) else getattr(m, "backbone", None)
    if not isinstance(bb, VertiCoder):
        raise ValueError(f"checkpoint {stem} holds no VertiCoder backbone")
    return bb.eval()


def _ref(target: Path, stem: Path) -> str:
    """``target`` relative to ``stem``'s folder when inside it (the folder can move), else absolute."""
    try:
        return str(target.resolve().relative_to(stem.resolve().parent))
    except ValueError:
        return str(target.resolve())


def _named_checkpoint(
    stem: Path, ref: dict[str, Any], label: str, trained: str, sha_required: bool = True
) -> Path:
    """The checkpoint stem that ``stem``'s reference ``ref`` = {"stem": as :func:`_ref` wrote it,
    "sha256": of its weights file} names. ValueError when its weights file is missing or its sha256
    is not the recorded one ("{label} ... is not the one {trained}"); without a recorded sha256 that
    is an error only when ``sha_required``."""
    target = Path(ref["stem"])
    if not target.is_absolute():
        target = stem.parent / target
    wpath, _ = checkpoint_paths(target)
    if not wpath.is_file():
        raise ValueError(f"{stem}: its {label} checkpoint {wpath} does not exist")
    sha = ref.get("sha256")
    if (sha or sha_required) and file_sha256(wpath) != sha:
        raise ValueError(f"{stem}: {label} {wpath} is not the one {trained}")
    return target


def save_latent(
    stem: str | Path,
    cell: LatentCell,
    backbone_stem: str | Path,
    extra: dict[str, Any] | None = None,
    dtype: str = "fp32",
) -> None:
    """Write the cell's checkpoint; the JSON names ``backbone_stem`` (stored relative to the
    checkpoint's folder when it lies inside it) and its weights' sha256."""
    stem, bstem = Path(stem), Path(backbone_stem)
    cfg = {
        **(extra or {}),
        "backbone": {"stem": _ref(bstem, stem), "sha256": file_sha256(checkpoint_paths(bstem)[0])},
    }
    save_checkpoint(stem, cell, cfg, dtype=dtype)


def load_latent(stem: str | Path, device: str | torch.device = "cpu") -> tuple[VertiCoder, LatentCell]:
    """(backbone, cell) of a latent checkpoint; ValueError when the backbone it names is missing or
    is not the one it was trained on (sha256)."""
    stem = Path(stem)
    cfg = read_config(stem)
    ref = cfg.get("backbone") or {}
    if "stem" not in ref:
        raise ValueError(f"{stem}.json names no backbone checkpoint ('backbone': {{'stem': ...}})")
    bstem = _named_checkpoint(
        stem,
        ref,
        "backbone",
        "this latent model was trained on (sha256 differs); retrain it (vertiplan train verticoder-latent)",
        sha_required=False,
    )
    cell = load_checkpoint(stem, build_cell, expect={"arch": {"kind": KIND}}, device=device)
    return backbone_of(bstem).to(device), cell


def build_cell(config: dict[str, Any]) -> LatentCell:
    """``build_fn`` for :func:`vertiplan.models.checkpoint.load_checkpoint`."""
    arch = config.get("arch") or {}
    if arch.get("kind") != KIND:
        raise ValueError(f"not a {KIND} checkpoint (arch kind {arch.get('kind')!r})")
    return LatentCell(LatentConfig.from_dict(arch.get("cell", {})), stats=config.get("stats"))


def load_default(stem: Any, device: str | torch.device = "cpu", dtype: str = "fp32") -> LatentDynamics:
    """The latent checkpoint at ``stem`` as a :class:`LatentDynamics`."""
    backbone, cell = load_latent(stem, device=device)
    return LatentDynamics(backbone, cell, device=device, dtype=dtype)


# ----------------------------------------------------------------------------------------------
# the fine-tuned variant ("verticoder-latent-ft"): its own backbone + cell in one checkpoint

KIND_FT = "verticoder-latent-ft"


class LatentFT(nn.Module):
    """A backbone fine-tuned together with its latent cell (``vertiplan train verticoder-latent
    --finetune``): one module, one checkpoint, so the pair can never be split. The SWAE inside the
    backbone stays frozen (it is the shipped ``swae`` checkpoint bit for bit)."""

    def __init__(self, backbone: VertiCoder, cell: LatentCell) -> None:
        super().__init__()
        if cell.config.d_ctx != backbone.config.d_model:
            raise ValueError(
                f"cell takes a ctx of {cell.config.d_ctx}, the backbone gives {backbone.config.d_model}"
            )
        self.backbone = backbone
        self.cell = cell

    def arch(self) -> dict[str, Any]:
        return {
            "kind": KIND_FT,
            "backbone": self.backbone.config.to_dict(),
            "cell": self.cell.config.to_dict(),
        }

    def stats(self) -> dict[str, list[float]]:
        return self.cell.stats()


class _FTWithoutSWAE(nn.Module):
    """The parameters of a :class:`LatentFT` except the frozen SWAE, sharing storage with it (loading
    into it loads into the model): the shipped form, ~1.2 MB in fp16 instead of ~8.5 MB."""

    def __init__(self, model: LatentFT) -> None:
        super().__init__()
        self.backbone = model.backbone.without_swae()
        self.cell = model.cell


def save_latent_ft(
    stem: str | Path,
    model: LatentFT,
    extra: dict[str, Any] | None = None,
    dtype: str = "fp32",
    swae_stem: str | Path | None = None,
) -> None:
    """Write a :class:`LatentFT` checkpoint. With ``swae_stem`` (a SWAE checkpoint equal to the
    model's frozen SWAE up to fp16, checked now) the SWAE is left out and referenced by path and
    sha256, as the shipped fine-tuned IKD does; without it the checkpoint holds everything."""
    stem = Path(stem)
    cfg = {**(extra or {}), "arch": model.arch(), "stats": model.stats()}
    if swae_stem is None:
        save_checkpoint(stem, model, cfg, dtype=dtype)
        return

    sstem = Path(swae_stem)
    swae = load_trained(sstem)
    if not same_up_to_fp16(swae.state_dict(), model.backbone.swae.state_dict()):
        raise ValueError(f"{sstem} is not the SWAE inside this model (weights differ)")
    cfg["swae"] = {"stem": _ref(sstem, stem), "sha256": file_sha256(checkpoint_paths(sstem)[0])}
    save_checkpoint(stem, _FTWithoutSWAE(model), cfg, dtype=dtype)


def load_latent_ft(stem: str | Path, device: str | torch.device = "cpu") -> LatentFT:
    """The :class:`LatentFT` of a checkpoint written by :func:`save_latent_ft` (eval mode). ValueError
    when it is not a ``verticoder-latent-ft`` checkpoint, or when the SWAE checkpoint it names is
    missing or not the one it was trained with (sha256): the fine-tuned backbone's ctx, and so the
    cell, are only valid on that SWAE's latents."""
    stem = Path(stem)
    cfg = read_config(stem)
    arch = cfg.get("arch") or {}
    if arch.get("kind") != KIND_FT:
        raise ValueError(f"{stem} is not a {KIND_FT} checkpoint (arch kind {arch.get('kind')!r})")
    backbone = VertiCoder(VertiCoderConfig.from_dict(arch["backbone"]), stats=cfg.get("stats"))
    model = LatentFT(backbone, LatentCell(LatentConfig.from_dict(arch["cell"]), stats=cfg.get("stats")))
    ref = cfg.get("swae")
    if ref is None:
        load_checkpoint(stem, lambda c: model, expect={"arch": {"kind": KIND_FT}})
    else:
        sstem = _named_checkpoint(
            stem, ref, "SWAE", "this fine-tuned latent model was trained with (sha256 differs)"
        )
        try:
            model.backbone.swae.load_state_dict(load_trained(sstem).state_dict(), strict=True)
        except RuntimeError as e:
            raise ValueError(f"{stem}: the SWAE {sstem} does not fit its backbone: {e}") from e
        load_checkpoint(stem, lambda c: _FTWithoutSWAE(model), expect={"arch": {"kind": KIND_FT}})
    model.checkpoint_config = cfg
    return model.to(device).eval()


def load_default_ft(stem: Any, device: str | torch.device = "cpu", dtype: str = "fp32") -> LatentDynamics:
    """The fine-tuned latent checkpoint at ``stem`` as a :class:`LatentDynamics` named
    ``verticoder-latent-ft`` (the same interface and batching as ``verticoder-latent``)."""
    model = load_latent_ft(stem, device=device)
    dyn = LatentDynamics(model.backbone, model.cell, device=device, dtype=dtype)
    dyn.name = KIND_FT
    return dyn
