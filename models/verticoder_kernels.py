"""The fast-path kernels of the VertiCoder rollout (:mod:`vertiplan.models.verticoder_dynamics`):
pre-cast (and on CPU oneDNN-prepacked) linear layers, the BN-folded SWAE encoder, one pre-norm
transformer layer with a padded-bmm attention, and the CPU feature probes that choose between them.
Each is the same function as the eager module it replaces (tests/test_rollout.py, test_verticoder.py).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def padded_heads(ws: dict[tuple[int, ...], Tensor], x: Tensor, n_pad: int) -> Tensor:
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


def softmax_attention(q: Tensor, k: Tensor, v: Tensor, n: int) -> Tensor:
    """softmax(q k^T) v over batched heads (B, Nq, hd) x (B, n_pad, hd), keys >= ``n`` masked; q
    already scaled by 1/sqrt(hd). The key axis is padded to a multiple of 8 because CPU bmm and
    softmax kernels are much faster on aligned rows than at 61; the pad columns are set to -inf (a
    fill over 3 of 64 columns, cheaper than adding a bias over all of them)."""
    s = torch.bmm(q, k.transpose(1, 2))
    if s.shape[-1] > n:
        s[:, :, n:] = -math.inf
    # bf16 softmax: torch computes it in fp32 internally and rounds once, like .float() -> .to(bf16)
    return torch.bmm(torch.softmax(s, -1), v)


def mkldnn_fused_ops_available(device: torch.device, dtype: str = "fp32") -> bool:
    """True when the rollout can use oneDNN's fused, weight-prepacked ops (CPU builds with mkldnn):
    GEMM + bias + activation in one call, no per-call weight reorder, no bias broadcast copy. In
    ``dtype`` "bf16" oneDNN also needs AVX512-BW/VL/DQ or AVX-NE-CONVERT (an AVX2-only CPU refuses
    to prepack a bf16 weight)."""
    return (
        device.type == "cpu"
        and torch.backends.mkldnn.is_available()
        and hasattr(torch.ops.mkldnn, "_linear_pointwise")
        and hasattr(torch.ops.mkldnn, "_convolution_pointwise")
        and (dtype != "bf16" or bool(torch.ops.mkldnn._is_mkldnn_bf16_supported()))
    )


class FastLinear:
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


def conv_as_dense(w: Tensor, in_hw: tuple[int, int], stride: int, padding: int) -> Tensor:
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
            self.first = FastLinear(first.weight.reshape(first.out_channels, 9), first.bias, dt, True,
                                 "leaky_relu", self.slope)  # fmt: skip
        # the last conv as a dense GEMM when its matrix costs no more than 1.5x the conv's FLOPs
        (h, w), (ho, wo) = sizes[-2], sizes[-1]
        self.dense = None
        if h * w <= 1.5 * 9 * ho * wo and len(convs) > 1:
            wd = conv_as_dense(last.weight, (h, w), 2, 1)
            self.dense = FastLinear(
                wd, last.bias.detach().repeat(ho * wo), dt, True, "leaky_relu", self.slope
            )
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
        self.fc_fused = FastLinear(fw, fc.bias, dt, True)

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


class FastLayer:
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
        self.qkv = FastLinear(w_qkv, b_qkv, dtype, fused)
        self.q = FastLinear(w_qkv[:d], b_qkv[:d], dtype, fused)
        self.kv = FastLinear(w_qkv[d:], b_qkv[d:], dtype, fused)
        self.o = FastLinear(att.out_proj.weight, att.out_proj.bias, dtype, fused)
        if not isinstance(layer.activation, nn.GELU) and layer.activation is not F.gelu:
            raise ValueError("the fast rollout implements GELU layers only")
        self.ff1 = FastLinear(layer.linear1.weight, layer.linear1.bias, dtype, fused, "gelu")
        self.ff2 = FastLinear(layer.linear2.weight, layer.linear2.bias, dtype, fused)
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
            q, kk, v = padded_heads(ws, qkv, n_pad).unbind(0)
            a = softmax_attention(q, kk, v, n).view(k, nh, n_pad, hd)[:, :, :n]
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
            kk, v = padded_heads(ws, kv, n_pad).unbind(0)
            a = softmax_attention(q, kk, v, n).reshape(k, d)
        x0 = x[:, 0] + self.o(a)
        return x0 + self._ff(x0)
