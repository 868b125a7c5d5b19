"""Simulator speed: simulated seconds per wall second (real-time factor) for one robot.

Terrains: the 3.1 x 1.3 m rock testbed at 1 cm (``vertiplan.terrain.generate("rock_testbed")``), a
10 x 10 m boulder field at 2 cm, and flat ground at 2 cm for reference. The robot drives a smooth
weaving command (throttle 0.5, steering a slow sine); after a failure it is reset at the start (reset
and settling time are reported separately, not counted as simulated time). Also measures the oracle
``Simulator.rollout`` (K x H control steps from one state) throughput.

Both wall-clock and process CPU time are reported: the real-time factor "on one core" is simulated
seconds per CPU second of this single-threaded process (the stepping loop uses one thread), which
does not depend on what else the machine is running; the wall-clock factor does.

    .venv/bin/python benchmarks/sim.py            # ~1 min
    .venv/bin/python benchmarks/sim.py --quick    # ~15 s

Writes benchmarks/results/sim.json, sim.md and sim.png.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

import vertiplan as vp
from vertiplan.sim import Simulator

TARGET_RTF = 10.0
"""Issue target: at least 10x real time on the rock testbed on one core."""


def _terrain(name: str, seed: int) -> tuple[vp.ElevationMap, str]:
    if name == "flat_2cm":
        return vp.ElevationMap(np.zeros((200, 200)), 0.02), "flat 4 x 4 m @ 2 cm"
    try:
        from vertiplan.terrain import generate
    except ImportError:  # terrain generators not installed: a bumpy map of the same size
        generate = None
    if name == "rock_testbed":
        if generate is not None:
            m = generate("rock_testbed", seed=seed)
        else:
            x, y = np.meshgrid(np.arange(310) * 0.01, np.arange(130) * 0.01, indexing="ij")
            m = vp.ElevationMap(0.1 + 0.08 * np.sin(7 * x) * np.cos(9 * y), 0.01)
        return m, "rock testbed 3.1 x 1.3 m @ 1 cm"
    if name == "boulder_field":
        if generate is not None:
            m = generate("boulder_field", seed=seed, length=10.0, width=10.0, resolution=0.02)
        else:
            x, y = np.meshgrid(np.arange(500) * 0.02, np.arange(500) * 0.02, indexing="ij")
            m = vp.ElevationMap(0.15 + 0.1 * np.sin(3 * x) * np.cos(2 * y), 0.02)
        return m, "boulder field 10 x 10 m @ 2 cm"
    raise ValueError(f"unknown benchmark terrain {name!r}")


def bench_stepping(m: vp.ElevationMap, seconds: float, seed: int) -> dict:
    """Drive for ``seconds`` of simulated time; return timing numbers."""
    sim = Simulator(m, seed=seed)
    x0, x1, y0, y1 = m.bounds
    start = (x0 + 0.4, 0.5 * (y0 + y1), 0.0)
    t_reset = time.perf_counter()
    sim.reset(start)
    reset_s = time.perf_counter() - t_reset
    n_steps = int(round(seconds / vp.DT))
    wall = cpu = 0.0
    resets, failures, ncon = 0, {}, []
    k = 0
    while k < n_steps:
        if sim.failure is not None:
            failures[sim.failure] = failures.get(sim.failure, 0) + 1
            sim.reset(start)
            resets += 1
        a = np.array([0.5, math.sin(0.07 * k)])
        w0, c0 = time.perf_counter(), time.process_time()
        sim.step(a)
        wall += time.perf_counter() - w0
        cpu += time.process_time() - c0
        ncon.append(sim.data.ncon)
        k += 1
    sim_s = n_steps * vp.DT
    return {
        "simulated_s": sim_s,
        "wall_s": wall,
        "cpu_s": cpu,
        "rtf_wall": sim_s / wall,
        "rtf_cpu": sim_s / cpu,
        "ms_per_control_step_cpu": 1e3 * cpu / n_steps,
        "reset_wall_s": reset_s,
        "resets": resets,
        "failures": failures,
        "mean_contacts": float(np.mean(ncon)),
        "cells": int(m.heights.size),
    }


def bench_rollout(m: vp.ElevationMap, K: int, H: int, n_threads: int, seed: int) -> dict:
    """Oracle rollout throughput: K sequences of H control steps from one state."""
    sim = Simulator(m, seed=seed, n_threads=n_threads)
    x0, x1, y0, y1 = m.bounds
    sim.reset((x0 + 0.4, 0.5 * (y0 + y1), 0.0))
    rng = np.random.default_rng(seed)
    acts = np.clip(rng.normal([0.5, 0.0], [0.3, 0.5], size=(K, H, 2)), -1, 1)
    sim.rollout(acts[:2, :2])  # warm-up (thread data allocation)
    w0 = time.perf_counter()
    sim.rollout(acts)
    wall = time.perf_counter() - w0
    return {
        "K": K,
        "H": H,
        "threads": n_threads,
        "wall_s": wall,
        "control_steps_per_s": K * H / wall,
        "rtf_wall": K * H * vp.DT / wall,
    }


def run(quick: bool = False, seed: int = 0, out_dir: Path | str | None = None) -> dict:
    """Run the benchmark; write JSON/markdown/PNG into ``out_dir`` (default benchmarks/results)."""
    seconds = {"rock_testbed": 10.0, "boulder_field": 10.0, "flat_2cm": 5.0}
    if quick:
        seconds = {k: v / 4 for k, v in seconds.items()}
    results: dict = {
        "benchmark": "sim",
        "seed": seed,
        "quick": quick,
        "machine": {
            "cpu_count": os.cpu_count(),
            "load_avg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
            "python": sys.version.split()[0],
            "platform": platform.platform(),
        },
        "target_rtf_rock_testbed": TARGET_RTF,
        "stepping": {},
    }
    import mujoco

    results["machine"]["mujoco"] = mujoco.__version__
    for name, secs in seconds.items():
        m, desc = _terrain(name, seed)
        r = bench_stepping(m, secs, seed)
        r["terrain"] = desc
        results["stepping"][name] = r
        print(f"{desc:36s} RTF {r['rtf_cpu']:6.1f}x (CPU)  {r['rtf_wall']:6.1f}x (wall)", flush=True)
    m, _ = _terrain("rock_testbed", seed)
    K, H = (32, 10) if quick else (64, 20)
    results["rollout"] = [bench_rollout(m, K, H, t, seed) for t in sorted({1, os.cpu_count() or 1})]
    for r in results["rollout"]:
        print(f"oracle rollout K={r['K']} H={r['H']} threads={r['threads']}: {r['wall_s']:.2f} s", flush=True)
    rt = results["stepping"]["rock_testbed"]["rtf_cpu"]
    results["meets_target"] = bool(rt >= TARGET_RTF)

    out = Path(out_dir) if out_dir is not None else Path(__file__).resolve().parent / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / "sim.json").write_text(json.dumps(results, indent=2))
    lines = [
        "# Simulator speed (one robot, single-threaded stepping)",
        "",
        f"Load average during the run: {results['machine']['load_avg_1min']}, "
        f"{results['machine']['cpu_count']} CPUs, MuJoCo {mujoco.__version__}.",
        "",
        "| terrain | cells | sim s | RTF (CPU) | RTF (wall) | ms / control step (CPU) | mean contacts |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results["stepping"].values():
        lines.append(
            f"| {r['terrain']} | {r['cells']} | {r['simulated_s']:.1f} | {r['rtf_cpu']:.1f}x | "
            f"{r['rtf_wall']:.1f}x | {r['ms_per_control_step_cpu']:.2f} | {r['mean_contacts']:.1f} |"
        )
    lines += [
        "",
        f"Target: >= {TARGET_RTF:g}x real time on the rock testbed on one core "
        f"({'met' if results['meets_target'] else 'NOT met'}: {rt:.1f}x CPU-time RTF).",
        "",
        "| oracle rollout | threads | wall s | control steps / s | RTF (wall) |",
        "|---|---|---|---|---|",
    ]
    for r in results["rollout"]:
        lines.append(
            f"| K={r['K']} x H={r['H']} | {r['threads']} | {r['wall_s']:.2f} | "
            f"{r['control_steps_per_s']:.0f} | {r['rtf_wall']:.1f}x |"
        )
    (out / "sim.md").write_text("\n".join(lines) + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        names = list(results["stepping"])
        cpu = [results["stepping"][n]["rtf_cpu"] for n in names]
        wall = [results["stepping"][n]["rtf_wall"] for n in names]
        x = np.arange(len(names))
        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.bar(x - 0.2, cpu, 0.4, label="CPU time")
        ax.bar(x + 0.2, wall, 0.4, label="wall clock")
        ax.axhline(TARGET_RTF, color="k", ls="--", lw=1, label=f"target {TARGET_RTF:g}x")
        ax.set_xticks(x, names)
        ax.set_ylabel("simulated s / s")
        ax.set_title("MuJoCo Verti-4-Wheeler real-time factor")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "sim.png", dpi=100)
        plt.close(fig)
    except ImportError:
        pass
    print(f"wrote {out / 'sim.json'}, {out / 'sim.md'}")
    return results


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="4x shorter runs")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="output folder (default benchmarks/results)")
    args = p.parse_args(argv)
    run(quick=args.quick, seed=args.seed, out_dir=args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
