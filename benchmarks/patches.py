"""Patch-extraction throughput: ``vertiplan.terrain.extract_patches`` on K x H = 1024 x 20 poses.

The hot path of every model rollout. Measured on the CPU (and on CUDA when present), on the
3.1 x 1.3 m rock testbed at 1 cm, once on the clean map and once with sensor holes (NaN), which adds
the unknown-cell check. Each case is compared with one plain ``torch.nn.functional.grid_sample``
call producing the same output size (20480 x 40 x 40, bilinear, same map, sampling grid prepared
beforehand), timed in the same run: the ratio says how much the work around the raw sampling costs
(building the grid, relative heights, clipping, validity). Poses are random over the map; ``MapGrid``
is built once up front (its one-off build time is reported separately).

Wall-clock and process-CPU medians are both reported; on a shared machine CPU time is the steadier
figure (it sums the threads used).

    .venv/bin/python benchmarks/patches.py            # ~1 min
    .venv/bin/python benchmarks/patches.py --quick    # ~15 s

Writes benchmarks/results/patches.json, patches.md and patches.png.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._common import time_call, write_results  # noqa: E402
from vertiplan.terrain import MapGrid, add_sensor_artifacts, extract_patches, generate  # noqa: E402

K, H = 1024, 20


def random_poses(m, n: int, seed: int, device: str) -> torch.Tensor:
    """(n, 6) float32 poses uniform over the map (patches partly off the edges), random yaw."""
    rng = np.random.default_rng(seed)
    x0, x1, y0, y1 = m.bounds
    p = np.zeros((n, 6), np.float32)
    p[:, 0] = rng.uniform(x0, x1, n)
    p[:, 1] = rng.uniform(y0, y1, n)
    p[:, 2] = rng.uniform(0.0, 0.3, n)
    p[:, 3:5] = rng.normal(0.0, 0.1, (n, 2))
    p[:, 5] = rng.uniform(-math.pi, math.pi, n)
    return torch.as_tensor(p, device=device)


def bench_case(label: str, m, device: str, threads: int, repeats: int, seed: int) -> dict:
    torch.set_num_threads(threads)
    sync = torch.cuda.synchronize if device.startswith("cuda") else None
    t0 = time.perf_counter()
    grid = MapGrid.from_map(m, device)
    build_s = time.perf_counter() - t0
    poses = random_poses(m, K * H, seed, device).view(K, H, 6)
    patches, valid = extract_patches(grid, poses)
    assert patches.shape == (K, H, 40, 40) and bool(torch.isfinite(patches).all())
    ours = time_call(lambda: extract_patches(grid, poses), repeats=repeats, sync=sync)
    # A rollout loop can hand its buffers back in (out=): no fresh 131 MB output per call.
    buf = (torch.empty_like(patches), torch.empty_like(valid))
    reuse = time_call(lambda: extract_patches(grid, poses, out=buf), repeats=repeats, sync=sync)

    # Baseline: one plain grid_sample of the same output size on a ready-made grid.
    nx, ny = grid.shape
    gen = torch.Generator(device="cpu").manual_seed(seed)
    g = (torch.rand(K * H, 40, 40, 2, generator=gen) * 2.0 - 1.0).to(device)
    img = grid.heights[None, None].expand(K * H, 1, nx, ny)
    plain = time_call(
        lambda: F.grid_sample(img, g, mode="bilinear", padding_mode="border", align_corners=True),
        repeats=repeats,
        sync=sync,
    )
    n = K * H
    return {
        "case": label,
        "device": device,
        "threads": threads if device == "cpu" else "-",
        "poses": n,
        "valid_fraction": round(float(valid.float().mean()), 3),
        "extract_ms": ours["wall_s"] * 1e3,
        "extract_cpu_ms": ours["cpu_s"] * 1e3,
        "poses_per_s": n / ours["wall_s"],
        "poses_per_cpu_s": n / ours["cpu_s"] if ours["cpu_s"] > 0 else float("nan"),
        "extract_out_ms": reuse["wall_s"] * 1e3,
        "extract_out_cpu_ms": reuse["cpu_s"] * 1e3,
        "grid_sample_ms": plain["wall_s"] * 1e3,
        "grid_sample_cpu_ms": plain["cpu_s"] * 1e3,
        "ratio_wall": ours["wall_s"] / plain["wall_s"],
        "ratio_cpu": ours["cpu_s"] / plain["cpu_s"] if plain["cpu_s"] > 0 else float("nan"),
        "mapgrid_build_ms": build_s * 1e3,
    }


def _plot(ax, rows: list[dict]) -> None:
    labels = [f"{r['case']}\n{r['device']} x{r['threads']}" for r in rows]
    x = np.arange(len(rows))
    ours = [r["poses_per_s"] / 1e3 for r in rows]
    plain = [r["poses"] / (r["grid_sample_ms"] / 1e3) / 1e3 for r in rows]
    reuse = [r["poses"] / (r["extract_out_ms"] / 1e3) / 1e3 for r in rows]
    ax.bar(x - 0.27, ours, 0.27, label="extract_patches")
    ax.bar(x, reuse, 0.27, label="extract_patches(out=...)")
    ax.bar(x + 0.27, plain, 0.27, label="plain grid_sample (same output)")
    ax.set_xticks(x, labels, fontsize=7)
    ax.set_ylabel("thousand poses / s (wall)")
    ax.legend(fontsize=8)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats (3 instead of 10)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="results folder (default benchmarks/results)")
    args = ap.parse_args(argv)
    repeats = 3 if args.quick else 10

    clean = generate("rock_testbed", seed=args.seed)
    holey = add_sensor_artifacts(clean, seed=args.seed, hole_fraction=0.05)
    cases = [("rock_testbed", clean), ("rock_testbed + 5% NaN", holey)]
    threads = sorted({1, os.cpu_count() or 1})
    rows = []
    for label, m in cases:
        for t in threads:
            rows.append(bench_case(label, m, "cpu", t, repeats, args.seed))
            print({k: (round(v, 3) if isinstance(v, float) else v) for k, v in rows[-1].items()}, flush=True)
    if torch.cuda.is_available():
        for label, m in cases:
            rows.append(bench_case(label, m, "cuda", 1, repeats, args.seed))
            print(rows[-1], flush=True)
    notes = (
        f"`extract_patches` on K x H = {K} x {H} poses (40 x 40 patches, 0.8 x 0.32 m), median of "
        f"{repeats} runs after a warm-up. `ratio` = extract time / time of one plain "
        "`F.grid_sample` call with the same output size (the raw sampling cost), measured in the same "
        "run. `extract_out` reuses preallocated output buffers (`out=`). A ratio below 1 is possible: "
        "extract_patches samples in chunks of 512 poses per thread that stay in "
        "cache, while the single plain call streams a 262 MB grid through memory."
    )
    paths = write_results(
        "patches",
        rows,
        "Patch extraction throughput (1024 x 20 poses)",
        _plot,
        meta={"K": K, "H": H, "repeats": repeats, "seed": args.seed},
        notes=notes,
        out_dir=args.out,
    )
    print("wrote", ", ".join(str(p) for p in paths.values()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
