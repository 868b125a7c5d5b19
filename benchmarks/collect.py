"""Data-collection throughput of `vertiplan collect`: 1 worker vs 2 workers.

Collects the same small dataset (same seed, so the same episodes) twice into temporary folders, with
1 and with 2 worker processes, and reports simulated seconds per wall second and the 2-vs-1 ratio.
Wall time covers the whole `collect` call (process start-up, simulation, writing episodes,
statistics); the ratio is at most 2 on 2 free cores, less when the machine is shared (the load
average is recorded next to the numbers). CPU seconds (this process + worker processes) give the
load-independent throughput per core.

    .venv/bin/python benchmarks/collect.py            # ~2 x 2 simulated minutes
    .venv/bin/python benchmarks/collect.py --quick    # ~2 x 0.6 simulated minutes

Writes benchmarks/results/collect.json, collect.md and collect.png.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks._common import write_results  # noqa: E402
from vertiplan.data.collect import collect  # noqa: E402


def _cpu() -> float:
    """CPU seconds of this process plus its finished children (the worker processes)."""
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller dataset")
    ap.add_argument("--minutes-rock", type=float, default=None)
    ap.add_argument("--minutes-flat", type=float, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out-dir", default=None, help="results folder (default benchmarks/results)")
    args = ap.parse_args(argv)
    rock = args.minutes_rock if args.minutes_rock is not None else (0.4 if args.quick else 1.5)
    flat = args.minutes_flat if args.minutes_flat is not None else (0.2 if args.quick else 0.5)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            load0 = os.getloadavg()[0]
            c0 = _cpu()
            t0 = time.perf_counter()
            s = collect(
                Path(tmp) / f"w{workers}",
                minutes_rock=rock,
                minutes_flat=flat,
                workers=workers,
                seed=args.seed,
                episode_seconds=15.0,
                progress=False,
            )
            wall = time.perf_counter() - t0
            cpu = _cpu() - c0
            rows.append(
                {
                    "workers": workers,
                    "episodes": s["episodes"],
                    "simulated_s": round(s["simulated_now_s"], 1),
                    "wall_s": round(wall, 2),
                    "sim_s_per_wall_s": round(s["simulated_now_s"] / wall, 3),
                    "cpu_s": round(cpu, 2),
                    "sim_s_per_cpu_s": round(s["simulated_now_s"] / cpu, 3),
                    "load_avg_before": round(load0, 2),
                }
            )
            print(rows[-1], flush=True)
    ratio = rows[1]["sim_s_per_wall_s"] / rows[0]["sim_s_per_wall_s"]
    for r in rows:
        r["ratio_vs_1_worker"] = round(r["sim_s_per_wall_s"] / rows[0]["sim_s_per_wall_s"], 3)

    def plot(ax, rows):
        ax.bar(
            [str(r["workers"]) for r in rows], [r["sim_s_per_wall_s"] for r in rows], color=["#888", "#2a7"]
        )
        ax.set_xlabel("worker processes")
        ax.set_ylabel("simulated s / wall s")

    paths = write_results(
        "collect",
        rows,
        "vertiplan collect throughput, 1 vs 2 workers",
        plot,
        meta={"minutes_rock": rock, "minutes_flat": flat, "seed": args.seed, "ratio_2_vs_1": round(ratio, 3)},
        notes=(
            f"Same dataset ({rock} min rock testbed @ 1 cm + {flat} min flat, seed {args.seed}, 15 s "
            f"episodes) collected with 1 and with 2 worker processes; ratio 2 vs 1 = **{ratio:.2f}**. "
            f"{os.cpu_count()} CPUs, shared with other jobs (see load): when the load average is "
            "above the core count, a second worker cannot get a second core and the wall-clock "
            "ratio says more about the machine than about vertiplan; sim_s_per_cpu_s (simulated "
            "seconds per CPU second of all collect processes) is the load-independent figure."
        ),
        out_dir=args.out_dir,
    )
    print(f"ratio 2 vs 1 workers: {ratio:.2f}; wrote {paths['md']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
