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
import math
import threading
import time
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vertiplan.dynamics import check_actions, per_sample_states
from vertiplan.geometry import compose_delta, pose_delta
from vertiplan.models.common import DELTA_SCALE_MIN
from vertiplan.models.heads import MLPHead
from vertiplan.models.verticoder import VertiCoder, stats_tensor
from vertiplan.terrain import MapGrid, extract_patches
from vertiplan.types import ElevationMap, State

COMPUTE_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}
DEFAULT_DTYPE = "bf16"
"""Compute dtype of ``dtype="auto"`` on a CPU with native bf16 (AMX or AVX512-BF16, where bf16 GEMMs
run in hardware; benchmarks/planning.py times both); other CPUs get fp32. On CUDA, bf16 when supported."""
BF16_TOLERANCE_M = 0.02
"""Documented bound on |bf16 - fp32| predicted positions over H=20 steps that tests check (metres)."""


def cpu_has_fast_bf16() -> bool:
    """True when /proc/cpuinfo lists AMX-BF16 or AVX512-BF16 (elsewhere bf16 matmuls are emulated
    and slower than fp32)."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = f.read()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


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


def _padded_heads(ws: dict[tuple[int, ...], Tensor], x: Tensor, n_pad: int) -> Tensor:
    """(m, K, nh, N, hd) (a permuted view of a projection) copied into a cached zero-padded
    (m, K*nh, n_pad, hd) head-major buffer. Only rows < N are ever written, so the pad rows stay 0:
    the token axis is padded for the attention only (the linears, LayerNorms and GELU run on N rows)."""
    m, k, nh, n, hd = x.shape
    key = (m, k, nh, n_pad, hd, x.dtype.itemsize)
    buf = ws.get(key)
    if buf is None or buf.dtype != x.dtype or buf.device != x.device:
        buf = ws[key] = torch.zeros(m, k * nh, n_pad, hd, dtype=x.dtype, device=x.device)
    buf.view(m, k, nh, n_pad, hd)[:, :, :, :n].copy_(x)
    return buf


def _softmax_attention(q: Tensor, k: Tensor, v: Tensor, n: int) -> Tensor:
    """softmax(q k^T) v over batched heads (B, Nq, hd) x (B, n_pad, hd), keys >= ``n`` masked; q
    already scaled by 1/sqrt(hd). The key axis is padded to a multiple of 8 because CPU bmm and
    softmax kernels are much faster on aligned rows than at 61; the pad columns are set to -inf (a
    fill over 3 of 64 columns, cheaper than adding a bias over all of them)."""
    s = torch.bmm(q, k.transpose(1, 2))
    if s.shape[-1] > n:
        s[:, :, n:] = -math.inf
    # bf16 softmax: torch computes it in fp32 internally and rounds once, like .float() -> .to(bf16)
    return torch.bmm(torch.softmax(s, -1), v)


def mkldnn_fused_ops_available(device: torch.device) -> bool:
    """True when the rollout can use oneDNN's fused, weight-prepacked ops (CPU builds with mkldnn):
    GEMM + bias + activation in one call, no per-call weight reorder, no bias broadcast copy."""
    return (
        device.type == "cpu"
        and torch.backends.mkldnn.is_available()
        and hasattr(torch.ops.mkldnn, "_linear_pointwise")
        and hasattr(torch.ops.mkldnn, "_convolution_pointwise")
    )


class _Linear:
    """y = act(x W^T + b) with the weight pre-cast (and on CPU prepacked for oneDNN). ``act``: None,
    "gelu" (exact erf GELU, as trained; fused: computed on the fp32 accumulator, rounded once) or
    "leaky_relu" (``slope``)."""

    def __init__(
        self, w: Tensor, b: Tensor | None, dtype: torch.dtype, fused: bool, act: str | None = None,
        slope: float = 0.0,
    ) -> None:  # fmt: skip
        self.w = w.detach().to(dtype, copy=True).contiguous()
        self.b = None if b is None else b.detach().to(dtype, copy=True).contiguous()
        self.act, self.slope = act, slope
        self.fused = fused
        if fused:
            self.wp = torch.ops.mkldnn._reorder_linear_weight(self.w)
            self.attr = act or "none"
            self.scalars = [slope] if act == "leaky_relu" else []
            self.algo = "none" if act == "gelu" else ""

    def __call__(self, x: Tensor) -> Tensor:
        if self.fused:
            return torch.ops.mkldnn._linear_pointwise(x, self.wp, self.b, self.attr, self.scalars, self.algo)
        y = F.linear(x, self.w, self.b)
        if self.act == "gelu":
            return F.gelu(y)
        if self.act == "leaky_relu":
            return F.leaky_relu(y, self.slope)
        return y


def _conv_as_dense(w: Tensor, in_hw: tuple[int, int], stride: int, padding: int) -> Tensor:
    """The (cout * Ho * Wo, cin * H * W) matrix of a bias-free conv on an H x W input, rows in
    (h, w, c) order and columns in (h, w, c) order (channels-last flattening), float64.

    Built by placing each kernel tap where it lands (exactly the conv of an identity, which took ~2 s
    per model load for a 256-channel 3x3 input)."""
    cout, cin, kh, kw = w.shape
    h, wd = in_hw
    ho = (h + 2 * padding - kh) // stride + 1
    wo = (wd + 2 * padding - kw) // stride + 1
    wt = w.detach().double()
    m = torch.zeros(ho, wo, cout, h, wd, cin, dtype=torch.float64)
    for i in range(ho):
        for j in range(wo):
            for a in range(kh):
                for b in range(kw):
                    y, x = i * stride - padding + a, j * stride - padding + b
                    if 0 <= y < h and 0 <= x < wd:
                        m[i, j, :, y, x, :] = wt[:, :, a, b]
    return m.reshape(ho * wo * cout, h * wd * cin)


class FastEncoder:
    """The BN-folded SWAE encoder with pre-cast weights.

    Fused path (CPU with oneDNN): every layer is one oneDNN call with bias and LeakyReLU fused and
    prepacked weights, channels-last throughout; the first conv (1 input channel, where oneDNN's conv
    is slowest) is an im2col GEMM; the last conv, whose 3x3 -> 2x2 output makes its dense matrix no
    larger than the conv itself, is one dense GEMM (several times faster than the small conv).
    Otherwise: bf16 runs in channels-last layout (oneDNN's fast path for bf16 convolutions), fp32 in
    the default layout."""

    def __init__(self, fused: nn.Module, dtype: torch.dtype, use_mkldnn: bool = False) -> None:
        self.dtype = dtype
        self.channels_last = dtype == torch.bfloat16 or use_mkldnn
        fmt = torch.channels_last if self.channels_last else torch.contiguous_format
        convs = [m for m in fused.conv if isinstance(m, nn.Conv2d)]
        self.slope = next(m for m in fused.conv if isinstance(m, nn.LeakyReLU)).negative_slope
        self.convs = [
            (m.weight.detach().to(dtype).contiguous(memory_format=fmt), m.bias.detach().to(dtype))
            for m in convs
        ]
        self.fc = (fused.fc.weight.detach().to(dtype), fused.fc.bias.detach().to(dtype))
        self.patch_shape = fused.patch_shape
        self.use_mkldnn = use_mkldnn and all(
            m.kernel_size == (3, 3) and m.stride == (2, 2) and m.padding == (1, 1) and m.groups == 1
            for m in convs
        )
        if self.use_mkldnn:
            self._build_mkldnn(convs, fused.fc)

    def _build_mkldnn(self, convs: list[nn.Conv2d], fc: nn.Linear) -> None:
        dt, ops = self.dtype, torch.ops.mkldnn
        sizes = [tuple(self.patch_shape)]
        for _ in convs:
            sizes.append(((sizes[-1][0] - 1) // 2 + 1, (sizes[-1][1] - 1) // 2 + 1))
        first, last = convs[0], convs[-1]
        self.first = None
        if first.in_channels == 1:  # im2col GEMM: (N*Ho*Wo, 9) x (9, c1)
            self.first = _Linear(first.weight.reshape(first.out_channels, 9), first.bias, dt, True,
                                 "leaky_relu", self.slope)  # fmt: skip
        # the last conv as a dense GEMM when its matrix costs no more than 1.5x the conv's FLOPs
        (h, w), (ho, wo) = sizes[-2], sizes[-1]
        self.dense = None
        if h * w <= 1.5 * 9 * ho * wo and len(convs) > 1:
            wd = _conv_as_dense(last.weight, (h, w), 2, 1)
            self.dense = _Linear(wd, last.bias.detach().repeat(ho * wo), dt, True, "leaky_relu", self.slope)
        mid = convs[(1 if self.first else 0) : (len(convs) - 1 if self.dense else len(convs))]
        i0 = 1 if self.first else 0
        self.mid = []
        for j, m in enumerate(mid):
            wgt = m.weight.detach().to(dt).contiguous(memory_format=torch.channels_last)
            size = [1, m.in_channels, *sizes[i0 + j]]
            wp = ops._reorder_convolution_weight(wgt, [1, 1], [2, 2], [1, 1], 1, size)
            self.mid.append((wp, m.bias.detach().to(dt)))
        # fc weight columns from NCHW (c, h, w) flattening to the channels-last (h, w, c) order
        c, (hl, wl) = last.out_channels, sizes[-1]
        fw = fc.weight.detach().view(-1, c, hl, wl).permute(0, 2, 3, 1).reshape(fc.out_features, -1)
        self.fc_fused = _Linear(fw, fc.bias, dt, True)

    def __call__(self, patches: Tensor) -> Tensor:
        """(..., 40, 40) -> (..., latent) in the compute dtype."""
        lead = patches.shape[:-2]
        if self.use_mkldnn:
            return self._mkldnn(patches.reshape(-1, *self.patch_shape)).reshape(*lead, -1)
        x = patches.reshape(-1, 1, *self.patch_shape).to(self.dtype)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        for w, b in self.convs:
            x = F.leaky_relu(F.conv2d(x, w, b, 2, 1), self.slope)
        return F.linear(x.flatten(1), *self.fc).reshape(*lead, -1)

    def _mkldnn(self, p: Tensor) -> Tensor:
        n, h, w = p.shape
        if self.first is not None:
            xp = F.pad(p.to(self.dtype), (1, 1, 1, 1))  # (N, H+2, W+2)
            ho, wo = (h - 1) // 2 + 1, (w - 1) // 2 + 1
            hp, wp = h + 2, w + 2
            cols = xp.as_strided((n, ho, wo, 3, 3), (hp * wp, 2 * wp, 2, wp, 1)).reshape(n * ho * wo, 9)
            x = self.first(cols).view(n, ho, wo, -1).permute(0, 3, 1, 2)  # NCHW view, channels-last
        else:
            x = p.to(self.dtype).reshape(n, 1, h, w).contiguous(memory_format=torch.channels_last)
        for wp_, b in self.mid:
            x = torch.ops.mkldnn._convolution_pointwise(
                x, wp_, b, [1, 1], [2, 2], [1, 1], 1, "leaky_relu", [self.slope], ""
            )
        x = x.permute(0, 2, 3, 1).reshape(n, -1)  # channels-last memory: (h, w, c) flattening
        if self.dense is not None:
            x = self.dense(x)
        return self.fc_fused(x)


class _Layer:
    """One pre-norm encoder layer's weights, pre-cast to the compute dtype."""

    def __init__(self, layer: nn.TransformerEncoderLayer, dtype: torch.dtype, fused: bool = False) -> None:
        att = layer.self_attn

        def c(t: Tensor) -> Tensor:
            return t.detach().to(dtype, copy=True).contiguous()  # a copy: the model stays untouched

        d = att.embed_dim
        self.n_heads = att.num_heads
        self.ln1 = (c(layer.norm1.weight), c(layer.norm1.bias), layer.norm1.eps)
        self.ln2 = (c(layer.norm2.weight), c(layer.norm2.bias), layer.norm2.eps)
        w_qkv, b_qkv = c(att.in_proj_weight), c(att.in_proj_bias)
        # 1/sqrt(head dim) folded into the query projection: one multiply less per score
        scale = (d // att.num_heads) ** -0.5
        w_qkv[:d] *= scale
        b_qkv[:d] *= scale
        self.qkv = _Linear(w_qkv, b_qkv, dtype, fused)
        self.q = _Linear(w_qkv[:d], b_qkv[:d], dtype, fused)
        self.kv = _Linear(w_qkv[d:], b_qkv[d:], dtype, fused)
        self.o = _Linear(att.out_proj.weight, att.out_proj.bias, dtype, fused)
        if not isinstance(layer.activation, nn.GELU) and layer.activation is not F.gelu:
            raise ValueError("the fast rollout implements GELU layers only")
        self.ff1 = _Linear(layer.linear1.weight, layer.linear1.bias, dtype, fused, "gelu")
        self.ff2 = _Linear(layer.linear2.weight, layer.linear2.bias, dtype, fused)
        if not layer.norm_first:
            raise ValueError("the fast rollout implements pre-norm layers only")

    @staticmethod
    def _ln(x: Tensor, p: tuple[Tensor, Tensor, float]) -> Tensor:
        return F.layer_norm(x, (x.shape[-1],), p[0], p[1], p[2])

    def _ff(self, x: Tensor) -> Tensor:
        return self.ff2(self.ff1(self._ln(x, self.ln2)))

    def full(self, x: Tensor, n_pad: int | None, ws: dict) -> Tensor:
        """(K, N, d) -> (K, N, d). ``n_pad`` None: torch's SDPA; else bmm attention with the key
        axis padded to ``n_pad`` in the cached buffers ``ws``."""
        k, n, d = x.shape
        nh = self.n_heads
        hd = d // nh
        qkv = self.qkv(self._ln(x, self.ln1)).view(k, n, 3, nh, hd).permute(2, 0, 3, 1, 4)
        if n_pad is None:
            q, kk, v = qkv.unbind(0)  # (K, nh, N, hd) views: SDPA takes the strides as they are
            a = F.scaled_dot_product_attention(q, kk, v, scale=1.0)
        else:
            # one copy into head-major (3, K*nh, n_pad, hd); bmm then reads k^T through strides
            q, kk, v = _padded_heads(ws, qkv, n_pad).unbind(0)
            a = _softmax_attention(q, kk, v, n).view(k, nh, n_pad, hd)[:, :, :n]
        a = a.transpose(1, 2).reshape(k, n, d)
        x = x + self.o(a)
        return x + self._ff(x)

    def ctx_only(self, x: Tensor, n_pad: int | None, ws: dict) -> Tensor:
        """The layer's output at position 0 only, (K, d): the ctx row is the only query."""
        k, n, d = x.shape
        nh = self.n_heads
        hd = d // nh
        h = self._ln(x, self.ln1)
        kv = self.kv(h).view(k, n, 2, nh, hd).permute(2, 0, 3, 1, 4)
        if n_pad is None:
            q = self.q(h[:, 0]).view(k, nh, 1, hd)
            kk, v = kv.unbind(0)
            a = F.scaled_dot_product_attention(q, kk, v, scale=1.0).reshape(k, d)
        else:
            q = self.q(h[:, 0]).view(k * nh, 1, hd)
            kk, v = _padded_heads(ws, kv, n_pad).unbind(0)
            a = _softmax_attention(q, kk, v, n).reshape(k, d)
        x0 = x[:, 0] + self.o(a)
        return x0 + self._ff(x0)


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
        self.fused = mkldnn_fused_ops_available(self.device) if fused is None else bool(fused)
        if self.fused and not mkldnn_fused_ops_available(self.device):
            raise ValueError(f"fused=True needs a CPU device with oneDNN (mkldnn), got {self.device}")
        if dtype == "auto":
            if self.device.type == "cuda":
                dtype = "bf16" if torch.cuda.is_bf16_supported() else "fp32"
            else:
                dtype = DEFAULT_DTYPE if cpu_has_fast_bf16() else "fp32"
        if dtype not in COMPUTE_DTYPES:
            raise ValueError(f"dtype must be 'fp32', 'bf16' or 'auto', got {dtype!r}")
        self.dtype = dtype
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
            self._layers = [_Layer(layer, cd, self.fused) for layer in bb.encoder.layers]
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


def load_default(stem: Any, device: str | torch.device = "cpu", dtype: str = "auto") -> VerticoderDynamics:
    """The FKD checkpoint at ``stem`` (``<stem>.safetensors`` + ``.json``) as a VerticoderDynamics."""
    from vertiplan.models.checkpoint import load_checkpoint
    from vertiplan.models.heads import build_from_config

    fkd = load_checkpoint(stem, build_from_config, expect={"arch": {"kind": "fkd"}})
    return fkd.dynamics(device=device, dtype=dtype)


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
