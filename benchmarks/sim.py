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
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import vertiplan as vp  # noqa: E402
from benchmarks._common import markdown_table, write_results  # noqa: E402
from vertiplan.sim import Simulator  # noqa: E402

TARGET_SPEEDUP = 3.0
"""Issue 12 target: stepping >= 3x faster than the full-resolution collision hfield on the testbed."""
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


VARIANTS = {
    "before": {"collision_resolution": None},
    "after": {},
    "ellipsoid tyres (rejected)": {"tyre_shape": "ellipsoid"},
}
"""Simulator settings compared in one run: "before" collides against the map at its own resolution
(the simulator up to 2026-12-16), "after" is the default (2 cm collision hfield); the ellipsoid-tyre
variant is faster still but fails physical tests in tests/test_sim.py, so it is not the default."""


def bench_stepping(m: vp.ElevationMap, seconds: float, seed: int, **sim_kwargs) -> dict:
    """Drive for ``seconds`` of simulated time; return timing numbers."""
    sim = Simulator(m, seed=seed, **sim_kwargs)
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


def _stepping_row(m: vp.ElevationMap, desc: str, secs: float, seed: int, variant: str, kw: dict) -> dict:
    r = bench_stepping(m, secs, seed, **kw)
    rtf = f"RTF {r['rtf_cpu']:6.1f}x (CPU)  {r['rtf_wall']:6.1f}x (wall)"
    print(f"{desc:36s} {variant:28s} {rtf}", flush=True)
    return {
        "terrain": desc,
        "variant": variant,
        "cells": r["cells"],
        "sim_s": r["simulated_s"],
        "rtf_cpu": round(r["rtf_cpu"], 2),
        "rtf_wall": round(r["rtf_wall"], 2),
        "ms_per_control_step_cpu": round(r["ms_per_control_step_cpu"], 3),
        "mean_contacts": round(r["mean_contacts"], 1),
        "resets": r["resets"],
        "failures": ", ".join(f"{k} {v}" for k, v in sorted(r["failures"].items())) or "-",
    }


def run(quick: bool = False, seed: int = 0, out_dir: Path | str | None = None) -> dict:
    """Run the benchmark; write sim.json / sim.md / sim.png into ``out_dir`` (default
    benchmarks/results) with :func:`benchmarks._common.write_results`. Returns the JSON payload."""
    import mujoco

    seconds = {"rock_testbed": 10.0, "boulder_field": 10.0, "flat_2cm": 5.0}
    if quick:
        seconds = {k: v / 4 for k, v in seconds.items()}
    rows = []
    speedups = {}
    for name, secs in seconds.items():
        m, desc = _terrain(name, seed)
        for variant, kw in VARIANTS.items():
            if variant.startswith("ellipsoid") and name != "rock_testbed":
                continue
            r = _stepping_row(m, desc, secs, seed, variant, kw)
            rows.append(r)
        base = next(r for r in rows if r["terrain"] == desc and r["variant"] == "before")
        after = next(r for r in rows if r["terrain"] == desc and r["variant"] == "after")
        speedups[desc] = round(base["ms_per_control_step_cpu"] / after["ms_per_control_step_cpu"], 2)
        print(f"{desc:36s} speed-up after/before {speedups[desc]:.2f}x (CPU time)", flush=True)
    m, _ = _terrain("rock_testbed", seed)
    K, H = (32, 10) if quick else (64, 20)
    rollout = [bench_rollout(m, K, H, t, seed) for t in sorted({1, os.cpu_count() or 1})]
    for r in rollout:
        print(f"oracle rollout K={r['K']} H={r['H']} threads={r['threads']}: {r['wall_s']:.2f} s", flush=True)
    rt = next(r["rtf_cpu"] for r in rows if r["variant"] == "after")
    met = rt >= TARGET_RTF
    rock = next(iter(speedups))
    speed_ok = speedups[rock] >= TARGET_SPEEDUP
    notes = (
        "One robot, single-threaded stepping, smooth weaving drive (throttle 0.5), reset at the start "
        "after each failure (resets not counted). RTF = simulated seconds per second; CPU = per CPU "
        "second of this process (the one-core figure, steadier on a shared machine), wall = per "
        f"wall-clock second. MuJoCo {mujoco.__version__}, physics dt 2 ms.\n\n"
        f"Target: >= {TARGET_RTF:g}x real time on the rock testbed on one core: "
        f"{'met' if met else 'NOT met'} ({rt:.1f}x CPU-time RTF).\n\n"
        f"Speed-up of the default simulator over the full-resolution collision hfield (same run, same "
        f"drive, CPU time per control step): "
        + ", ".join(f"{k}: {v:.2f}x" for k, v in speedups.items())
        + f". Issue target >= {TARGET_SPEEDUP:g}x on the rock testbed: "
        + f"{'met' if speed_ok else 'NOT met'}.\n\n"
        "Oracle `Simulator.rollout` (mujoco.rollout, K sequences x H control steps from one state):\n\n"
        + markdown_table(
            [
                {
                    "K": r["K"],
                    "H": r["H"],
                    "threads": r["threads"],
                    "wall_s": round(r["wall_s"], 3),
                    "control_steps_per_s": round(r["control_steps_per_s"], 1),
                    "rtf_wall": round(r["rtf_wall"], 2),
                }
                for r in rollout
            ]
        )
    )

    def plot(ax, rows):
        x = np.arange(len(rows))
        ax.bar(x - 0.2, [r["rtf_cpu"] for r in rows], 0.4, label="per CPU second")
        ax.bar(x + 0.2, [r["rtf_wall"] for r in rows], 0.4, label="per wall second")
        ax.axhline(TARGET_RTF, color="k", ls="--", lw=1, label=f"target {TARGET_RTF:g}x")
        ax.set_xticks(x, [r["terrain"].split(" @")[0] + "\n" + r["variant"] for r in rows], fontsize=7)
        ax.set_ylabel("simulated s / s")
        ax.legend()

    meta = {"seed": seed, "quick": quick, "target_rtf_rock_testbed": TARGET_RTF, "meets_target": met}
    meta["rollout"] = rollout
    meta["speedup_after_over_before"] = speedups
    meta["meets_speedup_target"] = speed_ok
    paths = write_results(
        "sim", rows, "Simulator speed (MuJoCo Verti-4-Wheeler)", plot, meta=meta, notes=notes, out_dir=out_dir
    )
    print("wrote", ", ".join(str(p) for p in paths.values()))
    return {"rows": rows, "meta": meta}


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
