"""Planning benchmarks: rollout throughput per model, VertiCoder FLOP/s vs the measured matmul peak,
optimised vs reference VertiCoder rollout, MPPI overhead, a pytorch_mppi peer, and closed loop.
Section "knobs": the VertiCoder rollout's samples per transformer pass (``chunk``) and attention kernel,
the measurements behind verticoder_dynamics.CHUNK and ATTENTION.

    .venv/bin/python benchmarks/planning.py --quick      # a few minutes on 2 shared cores
    .venv/bin/python benchmarks/planning.py              # more repeats and episodes

Writes benchmarks/results/planning_{throughput,mppi,closed_loop,knobs}.{json,md,png}. Models without
shipped weights (models/weights/) are randomly initialised for the timing sections (said in the
output); the closed-loop section runs only models with weights (a random model cannot plan).
All timings on this machine with ``--threads`` torch threads (default 1: on a shared 2-core box one
thread is much faster than two for these batch sizes).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import vertiplan as vp  # noqa: E402
from benchmarks._common import episode_columns, time_call, write_results  # noqa: E402
from vertiplan.costs import CostContext, CostFunction, default_costs  # noqa: E402
from vertiplan.models.verticoder_dynamics import VerticoderDynamics  # noqa: E402
from vertiplan.planners.pipelines import MPPI_DEFAULTS, make_planner  # noqa: E402

MODELS = ["verticoder", "tal", "wmvct", "e2e", "kinematic"]
START = (0.3, 0.65, 0.0)
GOAL = vp.Goal(2.8, 0.65)


# ------------------------------------------------------------------------------------------ models
def load_model(name: str, device: str = "cpu") -> tuple[Any, str]:
    """(Dynamics, source) with source "shipped" or "random-init"."""
    if name == "kinematic":
        from vertiplan.models.kinematic import KinematicDynamics

        return KinematicDynamics(device=device), "analytic"
    try:
        from vertiplan.models import load_default

        return load_default(name, device=device), "shipped"
    except (ValueError, FileNotFoundError, OSError):
        pass
    torch.manual_seed(0)
    if name == "verticoder":
        from vertiplan.models.heads import FKD
        from vertiplan.models.verticoder import VertiCoder

        return FKD(VertiCoder()).dynamics(device=device), "random-init"
    if name == "e2e":
        from vertiplan.models.e2e import E2E

        return E2E().dynamics(device=device), "random-init"
    if name == "tal":
        from vertiplan.models.tal import TAL

        return TAL().dynamics(device=device), "random-init"
    from vertiplan.models.wmvct import WMVCT

    return WMVCT().dynamics(device=device), "random-init"


def rock_state(seed: int = 100) -> tuple[vp.ElevationMap, vp.State]:
    """A held-out rock testbed and a State at rest at the start (from the simulator, so the
    history is a real settled pose)."""
    m = vp.terrain.generate("rock_testbed", seed=seed)
    sim = vp.sim.Simulator(m, seed=0)
    return m, sim.reset(START)


def random_actions(K: int, H: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(K, H, 2, generator=g) * 2 - 1
    a[..., 0] = a[..., 0].abs()  # mostly forward, as MPPI samples are
    return a


# ------------------------------------------------------------------------------------------ peak
def matmul_peak(dtype: torch.dtype, n: int = 1024, seconds: float = 1.0) -> float:
    """Measured matmul FLOP/s (2 n^3 per product) for ``dtype`` on this machine, best of a few."""
    a = torch.randn(n, n, dtype=dtype)
    b = torch.randn(n, n, dtype=dtype)
    a @ b
    best = 0.0
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        t0 = time.perf_counter()
        for _ in range(4):
            a @ b
        best = max(best, 4 * 2 * n**3 / (time.perf_counter() - t0))
    return best


# ------------------------------------------------------------------------------------------ sections
def throughput(quick: bool, log) -> tuple[list[dict], dict]:
    m, st = rock_state()
    peaks = {"fp32": matmul_peak(torch.float32), "bf16": matmul_peak(torch.bfloat16)}
    log(f"matmul peak: fp32 {peaks['fp32'] / 1e9:.1f} GFLOP/s, bf16 {peaks['bf16'] / 1e9:.1f} GFLOP/s")
    rows = []
    sources = {}
    for name in MODELS:
        dyn, src = load_model(name)
        sources[name] = src
        dyn.rollout(st, random_actions(4, 2), m)  # warm-up (lazy init, caches)
        for K in (64, 256, 1024):
            for H in (10, 20):
                a = random_actions(K, H)
                slow = name in ("verticoder", "e2e") and K * H >= 5120
                reps = 1 if (quick or slow) else 3
                t = time_call(lambda d=dyn, a=a: d.rollout(st, a, m), repeats=reps, warmup=0)
                row = {
                    "model": name,
                    "weights": src,
                    "K": K,
                    "H": H,
                    "wall_s": t["wall_s"],
                    "sample_steps_per_s": K * H / t["wall_s"],
                }
                if isinstance(dyn, VerticoderDynamics):
                    fl = dyn.flops_per_step(K) * H / t["wall_s"]
                    row["GFLOP_per_s"] = fl / 1e9
                    row["dtype"] = dyn.dtype
                    row["frac_fp32_peak"] = fl / peaks["fp32"]
                    row["frac_bf16_peak"] = fl / peaks["bf16"]
                rows.append(row)
                log(
                    f"  {name:10s} K={K:4d} H={H:2d}: {row['sample_steps_per_s']:9.0f} sample-steps/s ({src})"
                )
    return rows, {"matmul_peak_GFLOP_per_s": {k: v / 1e9 for k, v in peaks.items()}, "weights": sources}


def verticoder_vs_reference(K: int, H: int, log) -> list[dict]:
    """Optimised VertiCoder rollout (its default dtype, and fp32) vs the plain reference, same inputs."""
    from vertiplan.geometry import wrap_angle

    m, st = rock_state()
    dyn, src = load_model("verticoder")
    a = random_actions(K, H)
    t0 = time.perf_counter()
    ref = dyn.reference_rollout(st, a, m)
    t_ref = time.perf_counter() - t0
    variants = [(dyn.dtype, dyn)]
    if dyn.dtype != "fp32":
        variants.append(("fp32", VerticoderDynamics(dyn.backbone, dyn.head, device=dyn.device, dtype="fp32")))
    rows = []
    for dtype, d in variants:
        d.rollout(st, a[:4, :2], m)  # warm-up
        t0 = time.perf_counter()
        fast = d.rollout(st, a, m)
        t_opt = time.perf_counter() - t0
        rows.append(
            {
                "K": K,
                "H": H,
                "weights": src,
                "dtype": dtype,
                "optimised_s": t_opt,
                "reference_s": t_ref,
                "speedup": t_ref / t_opt,
                "max_abs_diff_xyz_m": float((fast[..., :3] - ref[..., :3]).abs().max()),
                "max_abs_diff_rpy_rad": float(wrap_angle(fast[..., 3:] - ref[..., 3:]).abs().max()),
                "max_abs_diff_step1_xyz_m": float((fast[:, 0, :3] - ref[:, 0, :3]).abs().max()),
            }
        )
        log(
            f"  VertiCoder optimised ({dtype}) {t_opt:.2f} s vs reference {t_ref:.2f} s: x{t_ref / t_opt:.2f}"
        )
    return rows


def mppi_overhead(model: str, K: int, H: int, log, repeats: int = 2) -> dict:
    m, st = rock_state()
    dyn, src = load_model(model)
    pl = make_planner(f"{model}-mppi", map=m, seed=0, dynamics=dyn, K=K, H=H)
    pl.plan(st, GOAL)  # warm-up
    tot = dyn_s = cost_s = 0.0
    for _ in range(repeats):
        p = pl.plan(st, GOAL)
        s = p.info.seconds
        tot, dyn_s, cost_s = tot + s.total, dyn_s + s.dynamics, cost_s + s.costs
    row = {
        "section": "MPPI overhead (outside Dynamics.rollout)",
        "model": model,
        "weights": src,
        "K": K,
        "H": H,
        "plan_s": tot / repeats,
        "dynamics_s": dyn_s / repeats,
        "costs_s": cost_s / repeats,
        "overhead_share": (tot - dyn_s) / tot,
    }
    log(f"  MPPI overhead {model}: {100 * row['overhead_share']:.1f}% of {row['plan_s']:.3f} s per plan")
    return row


def peer(model: str, K: int, H: int, iterations: int, log) -> list[dict]:
    """The same dynamics and costs driven by pytorch_mppi and by ours, equal K, H, lambda, sigma.

    pytorch_mppi steps its dynamics one action at a time; our Dynamics roll out whole sequences (a
    learned model needs the whole window), so the adapter gives pytorch_mppi a no-op per-step
    dynamics and does the rollout + all cost terms in its ``terminal_state_cost``, which receives
    the K full (clamped) action sequences. White Gaussian noise and the full control-cost term
    (gamma = 1) on our side, to match pytorch_mppi's algorithm."""
    from pytorch_mppi import MPPI as PeerMPPI

    m, st = rock_state()
    dyn, src = load_model(model)
    costs = CostFunction(default_costs())
    ctx = CostContext(goal=GOAL, map=m, state=st)
    lam, sigma = MPPI_DEFAULTS["temperature"], MPPI_DEFAULTS["sigma"]

    def score(V: torch.Tensor) -> torch.Tensor:
        with torch.inference_mode():
            return costs(dyn.rollout(st, V, m), V, ctx).total

    def terminal(states, actions):
        return score(actions[0].clamp(-1, 1))

    torch.manual_seed(0)
    peer_ctl = PeerMPPI(
        lambda s, u, t: s,
        lambda s, u, t: torch.zeros(s.shape[0]),
        nx=1,
        noise_sigma=torch.diag(torch.tensor(sigma) ** 2),
        num_samples=K,
        horizon=H,
        lambda_=lam,
        u_min=torch.tensor([-1.0, -1.0]),
        u_max=torch.tensor([1.0, 1.0]),
        U_init=torch.zeros(H, 2),
        terminal_state_cost=terminal,
        step_dependent_dynamics=True,
    )
    x0 = torch.zeros(1)
    peer_ctl.command(x0, shift_nominal_trajectory=False)  # warm-up
    peer_ctl.U = torch.zeros(H, 2)
    t0 = time.perf_counter()
    for _ in range(iterations):
        peer_ctl.command(x0, shift_nominal_trajectory=False)
    t_peer = (time.perf_counter() - t0) / iterations
    peer_cost = float(score(peer_ctl.U.clamp(-1, 1)[None])[0])

    rows = []
    for label, kw in (
        ("vertiplan MPPI (gaussian, gamma=1: as pytorch_mppi)", dict(noise="gaussian", control_cost=1.0)),
        ("vertiplan MPPI (defaults: smooth, gamma=0.05)", {}),
    ):
        pl = make_planner(f"{model}-mppi", map=m, seed=0, dynamics=dyn, K=K, H=H, iterations=iterations, **kw)
        pl.plan(st, GOAL)  # warm-up
        pl.reset()
        t0 = time.perf_counter()
        p = pl.plan(st, GOAL)
        t_ours = (time.perf_counter() - t0) / iterations
        ours_cost = float(score(torch.as_tensor(p.actions, dtype=torch.float32)[None])[0])
        rows.append(
            {
                "section": "peer: pytorch_mppi",
                "model": model,
                "weights": src,
                "K": K,
                "H": H,
                "iterations": iterations,
                "planner": label,
                "s_per_iter": t_ours,
                "final_plan_cost": ours_cost,
                "pytorch_mppi_s_per_iter": t_peer,
                "pytorch_mppi_final_plan_cost": peer_cost,
                "time_ratio_ours_over_peer": t_ours / t_peer,
            }
        )
        log(f"  peer {model} [{label}]: {t_ours:.3f} vs {t_peer:.3f} s/iter")
        log(f"    final plan cost {ours_cost:.3f} (ours) vs {peer_cost:.3f} (pytorch_mppi)")
    return rows


def closed_loop(quick: bool, log, terrain_params: dict | None = None) -> tuple[list[dict], dict]:
    """Each pipeline on held-out rock testbeds (seeds 100+), from one end to the other.

    ``terrain_params`` go to the rock_testbed generator, e.g. ``{"corridor_max_height": 0.2}`` puts
    climbable-but-risky rocks into the otherwise easy corridor (a harder, more telling test)."""
    terrain_params = dict(terrain_params or {})
    from vertiplan.sim.episode import run_episode

    seeds = [100, 101] if quick else [100, 101, 102, 103, 104]
    settings = dict(K=64, H=15) if quick else dict(K=128, H=20)
    # MuJoCo rollouts cost ~K*H*50 physics steps per plan (~4 s at K=16, H=10 on 2 shared cores), so the
    # oracle gets fewer samples, fewer episodes and less time.
    oracle_settings = dict(K=16, H=10)
    oracle_seeds = seeds[:1]
    oracle_max_time = 8.0 if quick else 30.0
    max_time = 30.0
    rows = []
    names = [
        "kinematic-mppi",
        "pure-pursuit",
        "oracle-mppi",
        "verticoder-mppi",
        "tal-mppi",
        "wmvct-mppi",
        "e2e-mppi",
    ]
    for name in names:
        for seed in oracle_seeds if name == "oracle-mppi" else seeds:
            m = vp.terrain.generate("rock_testbed", seed=seed, **terrain_params)
            sim = vp.sim.Simulator(m, seed=seed)
            kw: dict[str, Any] = {}
            if name == "oracle-mppi":
                kw = dict(sim=sim, **oracle_settings)
            elif name.endswith("-mppi"):
                kw = dict(settings)
            try:
                pl = make_planner(name, map=m, seed=seed, **kw)
            except ValueError as e:
                why = "no shipped weights" if "shipped" in str(e) else str(e)[:100]
                rows.append({"pipeline": name, "seed": seed, "success": None, "reason": f"not run: {why}"})
                log(f"  {name} seed {seed}: not run ({str(e)[:80]})")
                continue
            t0 = time.perf_counter()
            t_max = oracle_max_time if name == "oracle-mppi" else max_time
            r = run_episode(sim, pl, GOAL, max_time=t_max, seed=seed, start=START)
            rows.append(
                {
                    "pipeline": name,
                    "seed": seed,
                    "K": kw.get("K"),
                    "H": kw.get("H"),
                    **episode_columns(r),
                    "mean_plan_s": float(np.mean(r.plan_seconds)) if len(r.plan_seconds) else float("nan"),
                    "wall_s": time.perf_counter() - t0,
                }
            )
            log(f"  {name} seed {seed}: {r.reason} in {r.time:.1f} s (x={r.poses[-1][0]:.2f})")
    meta = {"seeds": seeds, "settings": settings, "max_time": max_time, "terrain_params": terrain_params}
    meta.update(oracle_settings=oracle_settings, oracle_seeds=oracle_seeds, oracle_max_time=oracle_max_time)
    return rows, meta


def rollout_knobs(K: int, H: int, quick: bool, log) -> list[dict]:
    """VertiCoder rollout time for each ``chunk`` (samples per transformer pass) with both attention
    kernels, bf16 where the CPU has native bf16 else fp32, as ratios to the module defaults."""
    from vertiplan.models.verticoder_dynamics import ATTENTION, CHUNK, VerticoderDynamics

    m, st = rock_state()
    dyn, src = load_model("verticoder")
    a = random_actions(K, H)
    chunks = (32, 64, 128) if quick else (16, 32, 48, 64, 96, 128)
    rows = []
    for attention in ("matmul", "sdpa"):
        for chunk in chunks:
            d = VerticoderDynamics(dyn.backbone, dyn.head, dtype=dyn.dtype, attention=attention, chunk=chunk)
            d.rollout(st, a[:, :2], m)  # warm-up (allocator, oneDNN kernels for this K)
            t = time_call(lambda d=d: d.rollout(st, a, m), repeats=1 if quick else 3, warmup=0)
            rows.append({"K": K, "H": H, "dtype": d.dtype, "weights": src, "attention": attention,
                         "chunk": chunk, "rollout_s": t["wall_s"]})  # fmt: skip
            log(f"  attention {attention}, chunk {chunk}: {t['wall_s']:.3f} s")
    default = next(r["rollout_s"] for r in rows if r["attention"] == ATTENTION and r["chunk"] == CHUNK)
    for r in rows:
        r["vs_default"] = r["rollout_s"] / default
    return rows


# ------------------------------------------------------------------------------------------ main
RANDOM_NOTE = (
    "Models marked random-init have no shipped weights yet: their timings are real, their plans are not."
)


def _section_throughput(args: argparse.Namespace, log) -> None:
    log("== rollout throughput")
    rows, meta = throughput(args.quick, log)
    meta["threads"] = args.threads

    def plot(ax, rows):
        for name in MODELS:
            for H, ls in ((10, "--"), (20, "-")):
                r = [x for x in rows if x["model"] == name and x["H"] == H]
                ax.plot(
                    [x["K"] for x in r],
                    [x["sample_steps_per_s"] for x in r],
                    ls,
                    marker="o",
                    label=f"{name} H={H}",
                )
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("K (samples)")
        ax.set_ylabel("sample-steps / s")
        ax.legend(fontsize=6, ncol=2)

    peak = meta["matmul_peak_GFLOP_per_s"]
    write_results(
        "planning_throughput",
        rows,
        "Rollout throughput per model",
        plot,
        meta=meta,
        notes=f"Matmul peak measured in this run: fp32 {peak['fp32']:.1f} GFLOP/s, bf16 "
        f"{peak['bf16']:.1f} GFLOP/s ({args.threads} thread(s)). {RANDOM_NOTE}",
        out_dir=args.out_dir,
    )


def _section_mppi(args: argparse.Namespace, log) -> None:
    log("== MPPI: optimised vs reference, overhead, peer")
    ref_rows = verticoder_vs_reference(256, 20, log)
    over_rows = [
        mppi_overhead("verticoder", 256, 20, log, repeats=1 if args.quick else 2),
        mppi_overhead("kinematic", 256, 20, log, repeats=5),
    ]
    peer_rows = peer("verticoder", 256, 20, 1 if args.quick else 2, log) + peer("kinematic", 256, 20, 5, log)

    def plot(ax, rows):
        labels = [f"{x['model']}: {x['planner'].split('(')[1].rstrip(')')[:20]}" for x in rows]
        y = np.arange(len(rows))
        ax.barh(y - 0.2, [x["s_per_iter"] for x in rows], 0.4, label="vertiplan MPPI")
        ax.barh(y + 0.2, [x["pytorch_mppi_s_per_iter"] for x in rows], 0.4, label="pytorch_mppi")
        ax.set_yticks(y, labels, fontsize=6)
        ax.set_xscale("log")
        ax.set_xlabel("seconds per iteration (K=256, H=20)")
        ax.legend(fontsize=7)

    meta = {"threads": args.threads, "mppi_defaults": dict(MPPI_DEFAULTS)}
    write_results(
        "planning_rollout_reference",
        ref_rows,
        "VertiCoder rollout: optimised vs plain reference (same inputs)",
        meta=meta,
        notes="Same random actions and rock-testbed state for both; differences are per output, angles "
        "wrapped. " + RANDOM_NOTE,
        out_dir=args.out_dir,
    )
    write_results(
        "planning_overhead",
        over_rows,
        "MPPI overhead: share of plan() outside Dynamics.rollout",
        meta=meta,
        notes="Outside = noise sampling, cost terms, weighting, bookkeeping; learned models crop their "
        "patches inside rollout, so patches count as dynamics. Target <= 15% at K=256, H=20. " + RANDOM_NOTE,
        out_dir=args.out_dir,
    )
    write_results(
        "planning_peer",
        peer_rows,
        "Peer: the same dynamics and costs driven by pytorch_mppi",
        plot,
        meta=meta,
        notes="Equal K, H, lambda, sigma, bounds, same start state; final plan cost = the shared cost "
        "function on each planner's returned action sequence. A randomly initialised model predicts "
        "infeasible motion for every sample (cost ~1e6 for both planners). " + RANDOM_NOTE,
        out_dir=args.out_dir,
    )


def _section_closed_loop(args: argparse.Namespace, log) -> None:
    log("== closed loop (held-out rock testbeds)")
    rows, meta = closed_loop(args.quick, log, args.terrain_params)

    def plot(ax, rows):
        names = list(dict.fromkeys(r["pipeline"] for r in rows))
        rate = []
        for n in names:
            rs = [r for r in rows if r["pipeline"] == n and r["success"] is not None]
            rate.append(np.mean([r["success"] for r in rs]) if rs else math.nan)
        ax.bar(range(len(names)), rate)
        ax.set_xticks(range(len(names)), names, rotation=30, fontsize=7)
        ax.set_ylabel("success rate")
        ax.set_ylim(0, 1)

    write_results(
        "planning_closed_loop",
        rows,
        "Closed loop on held-out rock testbeds",
        plot,
        meta=meta,
        notes=f"Start {START[:2]}, goal ({GOAL.x}, {GOAL.y}) +- {GOAL.tolerance} m, max "
        f"{meta['max_time']} s simulated. MPPI pipelines K={meta['settings']['K']}, "
        f"H={meta['settings']['H']} (oracle-mppi K={meta['oracle_settings']['K']}, "
        f"H={meta['oracle_settings']['H']}, seeds {meta['oracle_seeds']}, "
        f"max {meta['oracle_max_time']} s: "
        "MuJoCo rollouts are slow on 2 cores). Learned "
        "pipelines without shipped weights are listed as not run.",
        out_dir=args.out_dir,
    )


def _section_knobs(args: argparse.Namespace, log) -> None:
    log("== VertiCoder rollout knobs (chunk, attention)")
    rows = rollout_knobs(256, 5 if args.quick else 20, args.quick, log)

    def plot(ax, rows):
        for att in ("matmul", "sdpa"):
            r = [x for x in rows if x["attention"] == att]
            ax.plot([x["chunk"] for x in r], [x["rollout_s"] for x in r], marker="o", label=att)
        ax.set_xlabel("chunk (samples per transformer pass)")
        ax.set_ylabel("rollout s")
        ax.legend()

    write_results(
        "planning_knobs",
        rows,
        "VertiCoder rollout: chunk and attention kernel",
        plot,
        meta={"threads": args.threads},
        notes="vs_default: time relative to the module defaults (CHUNK, ATTENTION), same run.",
        out_dir=args.out_dir,
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one repeat, 2 episodes per pipeline")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--sections", default="throughput,mppi,closed_loop,knobs", help="comma-separated subset")
    ap.add_argument("--out-dir", default=None, help="results folder (default benchmarks/results)")
    ap.add_argument(
        "--terrain-params",
        type=json.loads,
        default=None,
        help="closed loop: rock_testbed parameters as JSON, e.g. '{\"corridor_max_height\": 0.2}'",
    )
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    sections = set(args.sections.split(","))
    bad = sections - {"throughput", "mppi", "closed_loop", "knobs"}
    if bad:
        raise ValueError(f"unknown sections {sorted(bad)}")

    def log(msg: str) -> None:
        print(msg, flush=True)

    if "throughput" in sections:
        _section_throughput(args, log)
    if "mppi" in sections:
        _section_mppi(args, log)
    if "closed_loop" in sections:
        _section_closed_loop(args, log)
    if "knobs" in sections:
        _section_knobs(args, log)
    return 0


if __name__ == "__main__":
    sys.exit(main())
