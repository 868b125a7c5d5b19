"""VertiCoder-FKD as a planner :class:`~vertiplan.dynamics.Dynamics`: the batched autoregressive
rollout (the planner's hot path) and a plain reference implementation used by the tests.

Rollout from a :class:`~vertiplan.types.State` (20-step history) and K action sequences (K, H, 2):
the window at step h holds, for its 20 steps, the patch under each pose, the body-frame delta into
each pose and the action applied at each pose (CONTRACT window alignment: the actions are
``concat(State.actions[1:], candidate[:h+1])``). The FKD head predicts the delta p -> p_next, which is
composed onto the current pose; the patch under the new pose is cropped from the map and the window
slides by one step.

What the optimised :meth:`VerticoderDynamics.rollout` does differently from
:func:`reference_rollout` (same function, within floating-point tolerance):

- the history's 20 patches are cropped and SWAE-encoded once for all K samples (not K x H times);
  each horizon step crops and encodes only the K new patches (one batched call each);
- all action tokens are computed once; tokens live in preallocated (K, 20 + H, d) buffers and the
  window is a sliding view copied into one preallocated (K, 61, d) sequence buffer;
- BatchNorm folded into the SWAE convolutions; weights pre-cast to the compute dtype;
- the last transformer layer is computed for the ctx query only: K and V still need every token,
  but Q, the attention output, the output projection and the feed-forward run on one row instead
  of 61 (about 5/6 of that layer's FLOPs saved);
- optional bf16 compute (``dtype="bf16"``; LayerNorm statistics, softmax, the FKD head and the pose
  composition stay fp32), which uses AMX on CPUs that have it;
- one transformer call per horizon step for all K windows, no Python loop over samples, no autograd.
"""

from __future__ import annotations

import copy
import math
import time
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from vertiplan.models.heads import MLPHead
from vertiplan.models.verticoder import DELTA_SCALE_MIN, VertiCoder, stats_tensor

from vertiplan.dynamics import check_actions
from vertiplan.geometry import compose_delta, pose_delta
from vertiplan.terrain import MapGrid, extract_patches
from vertiplan.types import ElevationMap, State

COMPUTE_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}
DEFAULT_DTYPE = "bf16"
"""Compute dtype of ``dtype="auto"`` on a CPU with native bf16 (AMX or AVX512-BF16; measured ~2x
faster than fp32 here, see benchmark()); other CPUs get fp32. On CUDA, bf16 when supported."""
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


def _state_tensors(state: State, history: int, device: torch.device) -> tuple[Tensor, Tensor]:
    if not isinstance(state, State):
        raise ValueError(f"state must be a vertiplan.State, got {type(state).__name__}")
    if state.poses.shape[0] != history:
        raise ValueError(f"state history has {state.poses.shape[0]} steps, the model needs exactly {history}")
    poses = torch.as_tensor(state.poses, dtype=torch.float32, device=device)
    acts = torch.as_tensor(state.actions, dtype=torch.float32, device=device)
    return poses, acts


def _grid(map: ElevationMap | MapGrid, device: torch.device) -> MapGrid:
    if isinstance(map, MapGrid):
        return map if map.device == device else map.to(device)
    if isinstance(map, ElevationMap):
        return MapGrid.from_map(map, device)
    raise ValueError(f"map must be an ElevationMap or MapGrid, got {type(map).__name__}")


def _check_inputs(actions: Tensor, device: torch.device) -> Tensor:
    check_actions(actions)
    return actions.to(device=device, dtype=torch.float32)


ATTENTION = "sdpa"
"""Attention kernel of the fast path: "sdpa" (torch's fused CPU/CUDA kernel, no padding) or
"matmul" (two batched matmuls, token axis padded to a multiple of 8, -inf bias on the pad keys,
fp32 softmax). Chosen by measurement (see the report); both are tested against the reference."""


def _attention(q: Tensor, k: Tensor, v: Tensor, key_bias: Tensor | None) -> Tensor:
    """softmax(q k^T + key_bias) v with q already scaled by 1/sqrt(hd). ``key_bias`` None: fused
    SDPA; else the padded matmul form (CPU softmax over 64 is ~5x faster than over 61)."""
    if key_bias is None:
        return F.scaled_dot_product_attention(q, k, v, scale=1.0)
    s = torch.matmul(q, k.transpose(-1, -2)).float() + key_bias
    return torch.matmul(torch.softmax(s, -1).to(q.dtype), v)


class _FastEncoder:
    """The BN-folded SWAE encoder with pre-cast weights; bf16 runs in channels-last layout (oneDNN's
    fast path for bf16 convolutions here: ~2x), fp32 in the default layout (faster for fp32)."""

    def __init__(self, fused: nn.Module, dtype: torch.dtype) -> None:
        self.dtype = dtype
        self.channels_last = dtype == torch.bfloat16
        fmt = torch.channels_last if self.channels_last else torch.contiguous_format
        convs = [m for m in fused.conv if isinstance(m, nn.Conv2d)]
        self.slope = next(m for m in fused.conv if isinstance(m, nn.LeakyReLU)).negative_slope
        self.convs = [
            (m.weight.detach().to(dtype).contiguous(memory_format=fmt), m.bias.detach().to(dtype))
            for m in convs
        ]
        self.fc = (fused.fc.weight.detach().to(dtype), fused.fc.bias.detach().to(dtype))
        self.patch_shape = fused.patch_shape

    def __call__(self, patches: Tensor) -> Tensor:
        """(..., 40, 40) -> (..., latent) in the compute dtype."""
        lead = patches.shape[:-2]
        x = patches.reshape(-1, 1, *self.patch_shape).to(self.dtype)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        for w, b in self.convs:
            x = F.leaky_relu(F.conv2d(x, w, b, 2, 1), self.slope)
        return F.linear(x.flatten(1), *self.fc).reshape(*lead, -1)


class _Layer:
    """One pre-norm encoder layer's weights, pre-cast to the compute dtype."""

    def __init__(self, layer: nn.TransformerEncoderLayer, dtype: torch.dtype) -> None:
        att = layer.self_attn

        def c(t: Tensor) -> Tensor:
            return t.detach().to(dtype, copy=True).contiguous()  # a copy: the model stays untouched

        d = att.embed_dim
        self.n_heads = att.num_heads
        self.ln1 = (c(layer.norm1.weight), c(layer.norm1.bias), layer.norm1.eps)
        self.ln2 = (c(layer.norm2.weight), c(layer.norm2.bias), layer.norm2.eps)
        self.w_qkv, self.b_qkv = c(att.in_proj_weight), c(att.in_proj_bias)
        # 1/sqrt(head dim) folded into the query projection: one multiply less per score
        scale = (d // att.num_heads) ** -0.5
        self.w_qkv[:d] *= scale
        self.b_qkv[:d] *= scale
        self.w_q, self.b_q = self.w_qkv[:d], self.b_qkv[:d]
        self.w_kv, self.b_kv = self.w_qkv[d:].contiguous(), self.b_qkv[d:].contiguous()
        self.w_o, self.b_o = c(att.out_proj.weight), c(att.out_proj.bias)
        self.w1, self.b1 = c(layer.linear1.weight), c(layer.linear1.bias)
        self.w2, self.b2 = c(layer.linear2.weight), c(layer.linear2.bias)
        if not layer.norm_first:
            raise ValueError("the fast rollout implements pre-norm layers only")

    @staticmethod
    def _ln(x: Tensor, p: tuple[Tensor, Tensor, float]) -> Tensor:
        return F.layer_norm(x, (x.shape[-1],), p[0], p[1], p[2])

    def _ff(self, x: Tensor) -> Tensor:
        return F.linear(F.gelu(F.linear(self._ln(x, self.ln2), self.w1, self.b1)), self.w2, self.b2)

    def full(self, x: Tensor, key_bias: Tensor | None) -> Tensor:
        k, n, d = x.shape
        nh = self.n_heads
        qkv = F.linear(self._ln(x, self.ln1), self.w_qkv, self.b_qkv).view(k, n, 3, nh, d // nh)
        q, kk, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # (K, nh, N, hd)
        a = _attention(q, kk, v, key_bias).transpose(1, 2).reshape(k, n, d)
        x = x + F.linear(a, self.w_o, self.b_o)
        return x + self._ff(x)

    def ctx_only(self, x: Tensor, key_bias: Tensor | None) -> Tensor:
        """The layer's output at position 0 only, (K, d): the ctx row is the only query."""
        k, n, d = x.shape
        nh = self.n_heads
        h = self._ln(x, self.ln1)
        q = F.linear(h[:, 0], self.w_q, self.b_q).view(k, nh, 1, d // nh)
        kv = F.linear(h, self.w_kv, self.b_kv).view(k, n, 2, nh, d // nh)
        kk, v = kv.permute(2, 0, 3, 1, 4).unbind(0)
        a = _attention(q, kk, v, key_bias).reshape(k, d)
        x0 = x[:, 0] + F.linear(a, self.w_o, self.b_o)
        return x0 + self._ff(x0)


class VerticoderDynamics:
    """VertiCoder backbone + FKD head as a batched :class:`~vertiplan.dynamics.Dynamics`.

    Args:
        backbone: a trained :class:`VertiCoder` (copied; the original is left untouched).
        fkd_head: the FKD :class:`MLPHead` (ctx -> normalised body-frame delta, 6).
        stats: optional normalisation statistics overriding the backbone's ``delta_scale``.
        device: where rollouts run ("cpu", "cuda", ...).
        dtype: "fp32", "bf16" or "auto" (bf16 on CPU: faster here with AMX, and within
            ``BF16_TOLERANCE_M`` of fp32 over a 20-step horizon; bf16 on CUDA when supported).
        attention: "sdpa" or "matmul" (see ``ATTENTION``); None = the module default.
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
    ) -> None:
        self.attention = ATTENTION if attention is None else attention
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
        self._build_fast()
        self.last_timing: dict[str, float] = {}

    def _build_fast(self) -> None:
        cd = COMPUTE_DTYPES[self.dtype]
        bb = self.backbone
        with torch.no_grad():
            self._cd = cd
            self._layers = [_Layer(layer, cd) for layer in bb.encoder.layers]
            self._final_ln = (bb.norm.weight.detach().to(cd), bb.norm.bias.detach().to(cd), bb.norm.eps)
            self._enc = _FastEncoder(bb.swae.fused_encoder(), cd)
            n = self.config.n_tokens
            if self.attention not in ("sdpa", "matmul"):
                raise ValueError(f"attention must be 'sdpa' or 'matmul', got {self.attention!r}")
            self._n_pad = n if self.attention == "sdpa" else -(-n // 8) * 8
            self._key_bias = None
            if self.attention == "matmul":
                self._key_bias = torch.zeros(self._n_pad, device=self.device)
                self._key_bias[n:] = -math.inf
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

    # -- protocol -----------------------------------------------------------------------------
    def rollout(self, state: State, actions: Tensor, map: ElevationMap | MapGrid) -> Tensor:
        """Optimised batched rollout: ``actions`` (K, H, 2) -> poses (K, H, 6) float32 on ``device``."""
        t_hist = self.history
        hist_poses, hist_acts = _state_tensors(state, t_hist, self.device)
        acts = _check_inputs(actions, self.device)
        grid = _grid(map, self.device)
        k, horizon = acts.shape[:2]
        cd, d = self._cd, self.config.d_model
        bb = self.backbone
        t0 = time.perf_counter()
        t_patch = t_model = 0.0
        with torch.inference_mode():
            # -- tokens shared by all K samples: the history's patches and deltas, encoded once
            patches, _ = extract_patches(grid, hist_poses)  # (T, 40, 40)
            lat_hist = self._enc(patches.to(cd))  # (T, d)
            hist_nd = pose_delta(hist_poses[:-1], hist_poses[1:]) / self._scale  # (T-1, 6)
            lat_buf = torch.empty(k, t_hist + horizon, d, dtype=cd, device=self.device)
            lat_buf[:, :t_hist] = lat_hist
            pose_buf = torch.empty(k, t_hist + horizon, d, dtype=cd, device=self.device)
            pose_buf[:, 1:t_hist] = bb.pose_tok(hist_nd).to(cd)
            act_full = torch.cat([hist_acts[1:].expand(k, t_hist - 1, 2), acts], 1)  # (K, T-1+H, 2)
            act_tok = bb.action_tok(act_full).to(cd)
            seq = torch.zeros(k, self._n_pad, d, dtype=cd, device=self.device)  # pad rows stay 0
            seq[:, 0] = self._ctx_row
            seq[:, self._ds_first] = self._pose0_row
            ps, as_, _ = self._slots
            out = torch.empty(k, horizon, 6, dtype=torch.float32, device=self.device)
            pose = hist_poses[-1].expand(k, 6)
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
        x = seq
        for layer in self._layers[:-1]:
            x = layer.full(x, self._key_bias)
        x0 = self._layers[-1].ctx_only(x, self._key_bias)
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
    hist_poses, hist_acts = _state_tensors(state, t_hist, device)
    acts = _check_inputs(actions, device)
    grid = _grid(map, device)
    k, horizon = acts.shape[:2]
    scale = backbone.delta_scale.clamp_min(DELTA_SCALE_MIN)
    with torch.inference_mode():
        window = hist_poses.expand(k, t_hist, 6).clone()
        act_full = torch.cat([hist_acts[1:].expand(k, t_hist - 1, 2), acts], 1)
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


def benchmark(
    ks: tuple[int, ...] = (64, 256, 1024),
    horizon: int = 20,
    reference_k: int = 256,
    reps: int = 2,
    seed: int = 0,
    log: Any = None,
) -> dict[str, Any]:
    """Time the rollout (random weights of the default architecture, a generated rock testbed):
    samples-steps/s per K and compute dtype, and optimised vs reference at ``reference_k``
    (``reference_k=0`` skips the slow reference). Returns a JSON-able dict; best of ``reps``.
    ``log(str)`` (optional) is called with each result as it is measured."""
    from vertiplan.models.heads import FKD

    from vertiplan.terrain import generate

    torch.manual_seed(seed)
    m = generate("rock_testbed", seed=seed)
    fkd = FKD(VertiCoder(), stats={"delta_scale": [0.1, 0.03, 0.03, 0.05, 0.05, 0.1]}).eval()
    state = State.at_rest([0.4, 0.65, 0.1, 0.0, 0.0, 0.0])
    g = torch.Generator().manual_seed(seed)
    res: dict[str, Any] = {"horizon": horizon, "threads": torch.get_num_threads(), "rollout": []}

    def best(fn) -> float:
        times = []
        for _ in range(reps):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
        return min(times)

    dyns = {dt: fkd.dynamics(dtype=dt) for dt in COMPUTE_DTYPES}
    for k in ks:
        a = torch.rand(k, horizon, 2, generator=g) * 2 - 1
        for dt, dyn in dyns.items():
            dyn.rollout(state, a[:, :2], m)  # warm-up (allocator, oneDNN kernels for this K)
            sec = best(lambda dyn=dyn, a=a: dyn.rollout(state, a, m))
            flops = dyn.flops_per_step(k) * horizon
            res["rollout"].append(
                {"K": k, "dtype": dt, "seconds": sec, "sample_steps_per_s": k * horizon / sec,
                 "gflops_per_s": flops / sec / 1e9, "timing": dict(dyn.last_timing)}
            )  # fmt: skip
            if log:
                log(str(res["rollout"][-1]))
    if reference_k:
        a = torch.rand(reference_k, horizon, 2, generator=g) * 2 - 1
        dyn = dyns["fp32"]
        dyn.reference_rollout(state, a[:, :1], m)  # warm-up
        t = time.perf_counter()
        ref = dyn.reference_rollout(state, a, m)
        t_ref = time.perf_counter() - t
        out = {dt: d.rollout(state, a, m) for dt, d in dyns.items()}
        t_opt = {dt: best(lambda d=d: d.rollout(state, a, m)) for dt, d in dyns.items()}
        res["reference"] = {
            "K": reference_k,
            "reference_fp32_s": t_ref,
            **{f"optimised_{dt}_s": s for dt, s in t_opt.items()},
            **{f"speedup_{dt}": t_ref / s for dt, s in t_opt.items()},
            **{f"max_abs_diff_{dt}": float((o - ref).abs().max()) for dt, o in out.items()},
        }
    return res


if __name__ == "__main__":
    import json
    import sys

    ks = tuple(int(k) for k in sys.argv[1].split(",")) if len(sys.argv) > 1 else (64, 256, 1024)
    ref_k = int(sys.argv[2]) if len(sys.argv) > 2 else 256
    reps = int(sys.argv[3]) if len(sys.argv) > 3 else 2
    print(
        json.dumps(
            benchmark(ks, reference_k=ref_k, reps=reps, log=lambda s: print(s, file=sys.stderr)), indent=1
        )
    )
