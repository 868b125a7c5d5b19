"""The two behaviour-cloning pipelines compared in one run, as the VertiCoder paper's deployment test
(BC across the rock testbed: VertiCoder BC 8/10, E2E BC 7/10 on the real robot): ``verticoder-bc``
(the frozen-backbone VertiCoder BC head) and ``e2e-bc`` (the E2E-18 slim BC model).

1. Held-out BC MSE (Table I's metric, the action on the dataset's test split; the same ``n_eval``
   windows as benchmarks/models.py picks).
2. Closed loop in MuJoCo across held-out rock testbeds (seeds 100+), start (0.3, 0.65) -> goal
   (2.8, 0.65), lockstep: success, time, reason, mean |roll| / |pitch|.

    .venv/bin/python benchmarks/bc.py --data /work/data/sim_v1
    .venv/bin/python benchmarks/bc.py --quick      # a short drive on one map: tests the script

Writes benchmarks/results/bc_pipelines.{json,md,png}.
"""

from __future__ import annotations

import argparse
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
from benchmarks._common import write_results  # noqa: E402

PIPELINES = ("verticoder-bc", "e2e-bc")
START = (0.3, 0.65, 0.0)
GOAL = vp.Goal(2.8, 0.65)


def heldout_mse(data: Path, n_eval: int, seed: int) -> dict[str, float]:
    """Test-split BC MSE of the two shipped BC models on the same windows."""
    from vertiplan.data import WindowDataset
    from vertiplan.data.cache import CachedWindows, build_window_cache
    from vertiplan.models.evaluate import task_mse
    from vertiplan.models.stages import encode_patches

    try:
        test = WindowDataset(data, "test", cache="disk")
    except OSError:
        test = WindowDataset(data, "test")
    cache = build_window_cache(test, progress=False)
    if len(cache) > n_eval:  # benchmarks/models.py's test windows (its _pick with seed + 1)
        idx = np.random.default_rng(seed + 1).choice(len(cache), size=n_eval, replace=False)
        cache = cache.subset(sorted(idx.tolist()))
    vc = vp.models.load_default_head("bc")
    e2e = vp.models.load_default_policy("e2e-bc")
    lat = CachedWindows(cache, latents=encode_patches(vc.backbone.swae, cache.patches, progress=False))
    return {
        "verticoder-bc": task_mse(vc, lat, "bc"),
        "e2e-bc": task_mse(e2e, CachedWindows(cache, with_patches=True), "bc"),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, help="dataset folder with a test split (held-out MSE)")
    ap.add_argument("--n-eval", type=int, default=4000, help="test windows for the MSE")
    ap.add_argument("--seeds", default="100,101,102,103,104,105,106,107,108,109", help="rock testbeds")
    ap.add_argument("--max-time", type=float, default=20.0, help="simulated seconds per episode")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", type=Path, help="results folder (default benchmarks/results)")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    seeds = [int(s) for s in a.seeds.split(",")]
    max_time = a.max_time
    if a.quick:
        seeds, max_time = seeds[:1], 2.0
    mse = heldout_mse(a.data, 64 if a.quick else a.n_eval, a.seed) if a.data else {}
    rows, episodes = [], []
    for name in PIPELINES:
        res = []
        for s in seeds:
            m = vp.terrain.generate("rock_testbed", seed=s)
            planner = vp.planners.make_planner(name, map=m, seed=a.seed)
            sim = vp.sim.Simulator(m, seed=s, n_threads=1)
            r = vp.sim.run_episode(sim, planner, GOAL, max_time=max_time, start=START)
            res.append(r)
            episodes.append({"pipeline": name, "terrain_seed": s, "success": bool(r.success),
                             "reason": r.reason, "time_s": round(float(r.time), 2)})  # fmt: skip
            print(f"[bc] {name} seed {s}: {r.reason} in {r.time:.1f} s", file=sys.stderr, flush=True)
        ok = [r for r in res if r.success]
        times = [float(r.time) for r in ok]
        reasons: dict[str, int] = {}
        for r in res:
            reasons[r.reason] = reasons.get(r.reason, 0) + 1
        rows.append(
            {
                "pipeline": name,
                "bc_test_mse": mse.get(name, math.nan),
                "success": f"{len(ok)}/{len(res)}",
                "time_s_mean": float(np.mean(times)) if times else math.nan,
                "time_s_std": float(np.std(times)) if times else math.nan,
                "outcomes": ", ".join(f"{k} {v}" for k, v in sorted(reasons.items())),
                "mean_abs_roll_deg": float(np.degrees(np.mean([r.mean_abs_roll for r in res]))),
                "mean_abs_pitch_deg": float(np.degrees(np.mean([r.mean_abs_pitch for r in res]))),
                "step_ms_median": round(
                    1e3 * float(np.median(np.concatenate([r.plan_seconds for r in res]))), 1
                ),
            }
        )

    def plot(ax: Any, rows: list[dict[str, Any]]) -> None:
        ax.bar([r["pipeline"] for r in rows], [int(r["success"].split("/")[0]) for r in rows])
        ax.set_ylabel(f"goals reached of {len(seeds)}")

    paths = write_results(
        "bc_pipelines",
        rows,
        "Behaviour cloning across the rock testbed: verticoder-bc vs e2e-bc",
        plot,
        meta={
            "data": str(a.data),
            "seeds": seeds,
            "max_time": max_time,
            "quick": a.quick,
            "episodes": episodes,
            "seconds": round(time.perf_counter() - t0, 1),
        },  # fmt: skip
        notes=f"Held-out rock testbeds (seeds {seeds[0]}-{seeds[-1]}), start {START[:2]} -> goal "
        f"({GOAL.x}, {GOAL.y}), {max_time:g} s, lockstep. Paper (real robot): VertiCoder BC 8/10, "
        "14.47 +- 1.81 s; E2E BC 7/10, 12.28 +- 2.69 s. bc_test_mse: the action on the test split.",
        out_dir=a.out,
    )
    print(paths["md"].read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
