"""VertiCoder-FKD as a planner :class:`~vertiplan.dynamics.Dynamics`: the batched autoregressive
rollout (the planner's hot path) and a plain reference implementation used by the tests.

Rollout from a :class:`~vertiplan.types.State` (20-step history) and K action sequences (K, H, 2):
the window at step h holds, for its 20 steps, the patch under each pose, the body-frame delta into
each pose and the action applied at each pose (the actions of the window at step h are
``concat(State.actions[1:], candidate[:h+1])``: ``State.actions[k]`` is the action that ended at
``State.poses[k]``). The FKD head predicts the delta p -> p_next, which is
composed onto the current pose; the patch under the new pose is cropped from the map and the window
slides by one step.

What the optimised :meth:`VerticoderDynamics.rollout` does differently from
:func:`reference_rollout` (same function, within floating-point tolerance):

- the history's 20 patches are cropped and SWAE-encoded once for all K samples (not K x H times);
  each horizon step crops and encodes only the K new patches (one batched call each);
- the transformer runs ``chunk`` (64) samples per pass, so intermediates stay cache-resident and
  are not page-faulted in fresh from the OS at every op (see ``CHUNK``);
- on CPU, every linear layer and convolution is one oneDNN call with prepacked weights and the
  bias / exact GELU / LeakyReLU fused; the SWAE's first conv (1 channel) is an im2col GEMM and its
  last conv (3x3 -> 2x2) one dense GEMM (see :class:`FastEncoder`);
- all action tokens are computed once; tokens live in preallocated (K, 20 + H, d) buffers and the
  window is a sliding view copied into one preallocated (K, 61, d) sequence buffer;
- BatchNorm folded into the SWAE convolutions; weights pre-cast to the compute dtype;
- the last transformer layer is computed for the ctx query only: K and V still need every token,
  but Q, the attention output, the output projection and the feed-forward run on one row instead
  of 61 (about 5/6 of that layer's FLOPs saved);
- optional bf16 compute (``dtype="bf16"``; LayerNorm statistics, softmax internals and GEMM
  accumulation are fp32, the FKD head and the pose composition run in fp32), which uses AMX on CPUs
  that have it;
- one transformer call per horizon step and chunk of samples, no Python loop over samples, no
  autograd.
"""

from __future__ import annotations

import copy
import threading
import time
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vertiplan.dynamics import check_actions, per_sample_states
from vertiplan.geometry import compose_delta, pose_delta
from vertiplan.machine import native_bf16
from vertiplan.models.common import DELTA_SCALE_MIN, MLPHead
from vertiplan.models.verticoder import VertiCoder, stats_tensor
from vertiplan.models.verticoder_kernels import (
    FastEncoder,
    FastLayer,
    mkldnn_fused_ops_available,
)
from vertiplan.terrain import MapGrid, extract_patches
from vertiplan.types import ElevationMap, State

COMPUTE_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}
DEFAULT_DTYPE = "bf16"
"""Compute dtype of ``dtype="auto"`` on a CPU with native bf16 (AMX or AVX512-BF16, where bf16 GEMMs
run in hardware; benchmarks/planning.py times both); other CPUs get fp32. On CUDA, bf16 when supported."""
BF16_TOLERANCE_M = 0.02
"""Documented bound on |bf16 - fp32| predicted positions over H=20 steps that tests check (metres)."""


def _state_tensors(
    state: State | list[State], history: int, device: torch.device, k: int
) -> tuple[Tensor, Tensor]:
    """History poses (B, T, 6) and actions (B, T, 2), float32 on ``device``: B = 1 for one State
    (shared by the K samples), B = K for a list of K States (one start per sample)."""
    states = per_sample_states(state, k)
    for s in [state] if states is None else states:
        if s.poses.shape[0] != history:
            raise ValueError(f"state history has {s.poses.shape[0]} steps, the model needs exactly {history}")
    states = [state] if states is None else states
    poses = torch.as_tensor(np.stack([s.poses for s in states]), dtype=torch.float32, device=device)
    acts = torch.as_tensor(np.stack([s.actions for s in states]), dtype=torch.float32, device=device)
    return poses, acts


def _check_inputs(actions: Tensor, device: torch.device) -> Tensor:
    check_actions(actions)
    return actions.to(device=device, dtype=torch.float32)


CHUNK = 64
"""Samples per transformer pass. A (64, 64, 512) bf16 feed-forward activation is 4 MB: the
intermediates of a pass stay near a typical L2 cache and below glibc's mmap threshold, so they are
neither re-faulted from the OS on every call nor streamed from DRAM (one pass over K=256 spends much
of its time in page faults of fresh 16 MB buffers). benchmarks/planning.py (section "knobs") times
the alternatives."""

ATTENTION = "matmul"
"""Attention kernel of the fast path: "sdpa" (torch's fused CPU/CUDA kernel, no padding) or
"matmul" (two bmm's with heads folded into the batch, token axis padded to a multiple of 8, -inf
bias on the pad keys, softmax in the compute dtype with fp32 internals). At 61 tokens and head
width 32 torch's CPU flash kernel is slower than the two bmm's (benchmarks/planning.py, section
"knobs", times both). Both are tested against the reference."""


class VerticoderDynamics:
    """VertiCoder backbone + FKD head as a batched :class:`~vertiplan.dynamics.Dynamics`.

    Args:
        backbone: a trained :class:`VertiCoder` (copied; the original is left untouched).
        fkd_head: the FKD :class:`MLPHead` (ctx -> normalised body-frame delta, 6).
        stats: optional normalisation statistics overriding the backbone's ``delta_scale``.
        device: where rollouts run ("cpu", "cuda", ...).
        dtype: "fp32", "bf16" or "auto" (bf16 on a CPU with native bf16 (``DEFAULT_DTYPE``), within
            ``BF16_TOLERANCE_M`` of fp32 over a 20-step horizon; bf16 on CUDA when supported).
        attention: "sdpa" or "matmul" (see ``ATTENTION``); None = the module default.
        fused: use oneDNN's fused prepacked ops (see :func:`mkldnn_fused_ops_available`); None =
            wherever available (CPU). Same function either way; False is the portable path.
        chunk: samples per transformer call (see ``CHUNK``); None = the module default.
    """

    name = "verticoder"

    def __init__(
        self,
        backbone: VertiCoder,
        fkd_head: MLPHead,
        stats: dict[str, Any] | None = None,
        device: str | torch.device = "cpu",
        dtype: str = "auto",
        attention: str | None = None,
        fused: bool | None = None,
        chunk: int | None = None,
    ) -> None:
        self.attention = ATTENTION if attention is None else attention
        self.chunk = CHUNK if chunk is None else int(chunk)
        if self.chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {chunk!r}")
        if not isinstance(backbone, VertiCoder):
            raise ValueError(f"backbone must be a VertiCoder, got {type(backbone).__name__}")
        if not isinstance(fkd_head, MLPHead) or fkd_head.out_dim != 6:
            raise ValueError("fkd_head must be an MLPHead with 6 outputs (the FKD head)")
        if fkd_head.in_dim != backbone.config.d_model:
            raise ValueError(f"fkd_head takes {fkd_head.in_dim} inputs, ctx has {backbone.config.d_model}")
        self.device = torch.device(device)
        if dtype == "auto":
            if self.device.type == "cuda":
                dtype = "bf16" if torch.cuda.is_bf16_supported() else "fp32"
            else:
                dtype = DEFAULT_DTYPE if native_bf16() else "fp32"
        if dtype not in COMPUTE_DTYPES:
            raise ValueError(f"dtype must be 'fp32', 'bf16' or 'auto', got {dtype!r}")
        self.dtype = dtype
        self.fused = mkldnn_fused_ops_available(self.device, dtype) if fused is None else bool(fused)
        if self.fused and not mkldnn_fused_ops_available(self.device, dtype):
            need = "oneDNN (mkldnn)" + (" with bf16 support (AVX512-BW/VL/DQ)" if dtype == "bf16" else "")
            raise ValueError(f"fused=True needs a CPU device with {need}, got {self.device}")
        self.backbone = copy.deepcopy(backbone).to(self.device).eval()
        self.head = copy.deepcopy(fkd_head).to(self.device).eval()
        if stats is not None:
            self.backbone.delta_scale.copy_(stats_tensor(stats, "delta_scale", 6))
        self.config = self.backbone.config
        self.history = self.config.history
        self._local = threading.local()
        self._build_fast()
        self.last_timing: dict[str, float] = {}

    def _build_fast(self) -> None:
        cd = COMPUTE_DTYPES[self.dtype]
        bb = self.backbone
        with torch.no_grad():
            self._cd = cd
            self._layers = [FastLayer(layer, cd, self.fused) for layer in bb.encoder.layers]
            self._final_ln = (bb.norm.weight.detach().to(cd), bb.norm.bias.detach().to(cd), bb.norm.eps)
            self._enc = FastEncoder(bb.swae.fused_encoder(), cd, self.fused)
            n = self.config.n_tokens
            if self.attention not in ("sdpa", "matmul"):
                raise ValueError(f"attention must be 'sdpa' or 'matmul', got {self.attention!r}")
            # key-axis length of the bmm attention (None: SDPA)
            self._attn_pad = None if self.attention == "sdpa" else -(-n // 8) * 8
            # zero-padded head-major attention buffers by shape, reused across calls: one set per
            # thread (see _ws), so planners sharing this model in several threads stay exact
            self._pos = bb.pos_embed.detach().to(cd)
            self._scale = bb.delta_scale.clamp_min(DELTA_SCALE_MIN).detach().float()
            ps, as_, ds = bb.slots
            self._slots = (ps, as_, ds)
            step = ds.step or 1
            self._ds_first = ds.start
            self._ds_rest = slice(ds.start + step, ds.stop, ds.step)
            self._pos_p, self._pos_a = self._pos[ps], self._pos[as_]
            self._pos_d_rest = self._pos[self._ds_rest]
            self._ctx_row = (bb.ctx_token.detach() + bb.pos_embed.detach()[0]).to(cd)
            # the oldest delta of a window is always zero, so its token is the tokenizer's bias
            self._pose0_row = (bb.pose_tok.bias.detach() + bb.pos_embed.detach()[ds.start]).to(cd)

    @property
    def _ws(self) -> dict[tuple[int, ...], Tensor]:
        """This thread's attention workspaces (shape -> buffer). Every other piece of the model is
        read-only during a rollout, so one VerticoderDynamics serves any number of threads, each
        rolling out exactly what it would alone (tests/test_verticoder.py, two threads vs serial)."""
        local = self._local
        ws = getattr(local, "ws", None)
        if ws is None:
            ws = local.ws = {}
        return ws

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()  # a thread-local cannot be copied or pickled; a copy starts empty
        state.pop("_local", None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._local = threading.local()

    # -- protocol -----------------------------------------------------------------------------
    def rollout(self, state: State | list[State], actions: Tensor, map: ElevationMap | MapGrid) -> Tensor:
        """Optimised batched rollout: ``actions`` (K, H, 2) -> poses (K, H, 6) float32 on ``device``.
        ``state``: one State (its history encoded once for all K samples) or K States (one start per
        sample: K histories encoded in one batch)."""
        t_hist = self.history
        acts = _check_inputs(actions, self.device)
        hist_poses, hist_acts = _state_tensors(state, t_hist, self.device, acts.shape[0])  # (B, T, .)
        grid = MapGrid.from_map(map, self.device)
        k, horizon = acts.shape[:2]
        cd, d = self._cd, self.config.d_model
        bb = self.backbone
        t0 = time.perf_counter()
        t_patch = t_model = 0.0
        with torch.inference_mode():
            # -- tokens shared by all K samples: the history's patches and deltas, encoded once
            # (B = 1: one start shared by the K samples, or B = K starts)
            patches, _ = extract_patches(grid, hist_poses)  # (B, T, 40, 40)
            lat_hist = self._enc(patches.flatten(0, 1).to(cd)).unflatten(0, patches.shape[:2])  # (B, T, d)
            hist_nd = pose_delta(hist_poses[:, :-1], hist_poses[:, 1:]) / self._scale  # (B, T-1, 6)
            lat_buf = torch.empty(k, t_hist + horizon, d, dtype=cd, device=self.device)
            lat_buf[:, :t_hist] = lat_hist
            pose_buf = torch.empty(k, t_hist + horizon, d, dtype=cd, device=self.device)
            pose_buf[:, 1:t_hist] = bb.pose_tok(hist_nd).to(cd)
            act_full = torch.cat([hist_acts[:, 1:].expand(k, t_hist - 1, 2), acts], 1)  # (K, T-1+H, 2)
            act_tok = bb.action_tok(act_full).to(cd)
            seq = torch.empty(k, self.config.n_tokens, d, dtype=cd, device=self.device)
            seq[:, 0] = self._ctx_row
            seq[:, self._ds_first] = self._pose0_row
            ps, as_, _ = self._slots
            out = torch.empty(k, horizon, 6, dtype=torch.float32, device=self.device)
            pose = hist_poses[:, -1].expand(k, 6)
            t_setup = time.perf_counter() - t0
            for h in range(horizon):
                tm = time.perf_counter()
                torch.add(lat_buf[:, h : h + t_hist], self._pos_p, out=seq[:, ps])
                torch.add(act_tok[:, h : h + t_hist], self._pos_a, out=seq[:, as_])
                torch.add(pose_buf[:, h + 1 : h + t_hist], self._pos_d_rest, out=seq[:, self._ds_rest])
                ctx = self._ctx(seq)
                nd = self.head(ctx.float())  # (K, 6) normalised delta
                pose = compose_delta(pose, nd * self._scale)
                out[:, h] = pose
                t_model += time.perf_counter() - tm
                if h + 1 < horizon:
                    pose_buf[:, t_hist + h] = bb.pose_tok(nd).to(cd)
                    tp = time.perf_counter()
                    new_patches, _ = extract_patches(grid, pose)  # (K, 40, 40), one batched call
                    t_patch += time.perf_counter() - tp
                    tm = time.perf_counter()
                    lat_buf[:, t_hist + h] = self._enc(new_patches.to(cd))
                    t_model += time.perf_counter() - tm
        self.last_timing = {
            "total_s": time.perf_counter() - t0,
            "setup_s": t_setup,
            "patches_s": t_patch,
            "model_s": t_model,
        }
        return out

    def _ctx(self, seq: Tensor) -> Tensor:
        """(K, N, d) sequences -> (K, d) ctx, ``chunk`` samples per transformer pass."""
        c = self.chunk
        if seq.shape[0] <= c:
            return self._ctx_chunk(seq)
        return torch.cat([self._ctx_chunk(seq[i : i + c]) for i in range(0, seq.shape[0], c)])

    def _ctx_chunk(self, seq: Tensor) -> Tensor:
        x = seq
        for layer in self._layers[:-1]:
            x = layer.full(x, self._attn_pad, self._ws)
        x0 = self._layers[-1].ctx_only(x, self._attn_pad, self._ws)
        w, b, eps = self._final_ln
        return F.layer_norm(x0, (x0.shape[-1],), w, b, eps)

    def reference_rollout(self, state: State, actions: Tensor, map: ElevationMap | MapGrid) -> Tensor:
        """The plain implementation (see :func:`reference_rollout`) on this model."""
        return reference_rollout(self.backbone, self.head, state, actions, map, device=self.device)

    def flops_per_step(self, k: int, optimised: bool = True) -> float:
        """Estimated floating-point operations (2 per multiply-add) of one horizon step for ``k``
        samples: SWAE on the new patches, the transformer, the FKD head (see :func:`flops_per_step`)."""
        return flops_per_step(self.backbone, self.head, k, optimised=optimised)


def reference_rollout(
    backbone: VertiCoder,
    head: MLPHead,
    state: State,
    actions: Tensor,
    map: ElevationMap | MapGrid,
    device: str | torch.device = "cpu",
) -> Tensor:
    """Obviously-correct rollout: at every step rebuild the whole (K, 20) window from the poses so
    far (patches cropped and SWAE-encoded for every window step, deltas recomputed from the poses),
    run the full backbone (``VertiCoder.encode``, fp32) and the FKD head. (K, H, 6) float32."""
    device = torch.device(device)
    backbone = backbone.to(device).eval()
    head = head.to(device).eval()
    t_hist = backbone.config.history
    acts = _check_inputs(actions, device)
    hist_poses, hist_acts = _state_tensors(state, t_hist, device, acts.shape[0])  # (B, T, .)
    grid = MapGrid.from_map(map, device)
    k, horizon = acts.shape[:2]
    scale = backbone.delta_scale.clamp_min(DELTA_SCALE_MIN)
    with torch.inference_mode():
        window = hist_poses.expand(k, t_hist, 6).clone()
        act_full = torch.cat([hist_acts[:, 1:].expand(k, t_hist - 1, 2), acts], 1)
        out = []
        for h in range(horizon):
            deltas = torch.cat(
                [torch.zeros_like(window[:, :1]), pose_delta(window[:, :-1], window[:, 1:])], 1
            )
            patches, _ = extract_patches(grid, window)
            ctx = backbone.encode(patches, deltas, act_full[:, h : h + t_hist])
            new = compose_delta(window[:, -1], head(ctx) * scale)
            out.append(new)
            window = torch.cat([window[:, 1:], new[:, None]], 1)
    return torch.stack(out, 1)


def flops_per_step(backbone: VertiCoder, head: MLPHead, k: int, optimised: bool = True) -> float:
    """FLOPs (2 per multiply-add, matmuls and convs only) of one rollout horizon step for ``k``
    samples. ``optimised=True`` counts what :meth:`VerticoderDynamics.rollout` computes (1 new patch
    per sample, ctx-only last layer); ``False`` counts the reference (T patches, full last layer)."""
    cfg = backbone.config
    d, n, dff = cfg.d_model, cfg.n_tokens, cfg.d_ff
    swae = 0
    h, w = cfg.swae.patch_shape
    cin = 1
    for c in cfg.swae.channels:
        h, w = (h - 1) // 2 + 1, (w - 1) // 2 + 1
        swae += 2 * cin * c * 9 * h * w
        cin = c
    swae += 2 * cin * h * w * d
    full_layer = 2 * n * d * 3 * d + 2 * 2 * n * n * d + 2 * n * d * d + 2 * 2 * n * d * dff
    ctx_layer = 2 * n * d * 2 * d + 2 * d * d + 2 * 2 * n * d + 2 * d * d + 2 * 2 * d * dff
    head_f = sum(2 * m.in_features * m.out_features for m in head.modules() if isinstance(m, nn.Linear))
    if optimised:
        per = swae + (cfg.n_layers - 1) * full_layer + ctx_layer + head_f + 2 * 6 * d
    else:
        per = cfg.history * swae + cfg.n_layers * full_layer + head_f + 3 * cfg.history * 2 * 6 * d
    return float(k * per)
