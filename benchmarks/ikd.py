"""The two shipped IKD heads compared in one run: the frozen-backbone head (``ikd-frozen``) and the
fine-tuned one (``ikd``: backbone + head fine-tuned together, the default).

1. Held-out IKD MSE (Table I's metric: MSE of the action on the dataset's test split, episodes on
   held-out terrain seeds; the same ``n_eval`` test windows as benchmarks/models.py picks).
2. The IKD tracker (``ompl-ikd``, :class:`vertiplan.planners.trackers.IKDTracker`) in MuJoCo with each
   head, on the tracker test's two maps (tests/test_trackers.py): a straight path on flat ground and a
   curved one round the end of a 0.45 m wall; success, time, mean / max cross-track error to the
   global path, median wall time per control step.

    .venv/bin/python benchmarks/ikd.py --data /work/data/sim_v1
    .venv/bin/python benchmarks/ikd.py --quick      # a few windows and a short drive: tests the script

Writes benchmarks/results/ikd_heads.{json,md,png}.
"""

from __future__ import annotations

import argparse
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

HEADS = {"fine-tuned (ikd, default)": "ikd", "frozen (ikd-frozen)": "ikd-frozen"}


def heldout_mse(data: Path, heads: dict[str, Any], n_eval: int, seed: int) -> dict[str, float]:
    """Test-split IKD MSE of each head on the same windows (SWAE latents precomputed once)."""
    from vertiplan.data import WindowDataset
    from vertiplan.data.cache import CachedWindows, build_window_cache
    from vertiplan.models.evaluate import task_mse
    from vertiplan.models.stages import encode_patches

    try:
        test = WindowDataset(data, "test", cache="disk")
    except OSError:
        test = WindowDataset(data, "test")
    cache = build_window_cache(test, progress=False)
    n = len(cache)
    if n > n_eval:  # the windows benchmarks/models.py evaluates on (its _pick with seed + 1)
        idx = sorted(np.random.default_rng(seed + 1).choice(n, size=n_eval, replace=False).tolist())
        cache = cache.subset(idx)
    swae = next(iter(heads.values())).backbone.swae
    windows = CachedWindows(cache, latents=encode_patches(swae, cache.patches, progress=False))
    return {label: task_mse(h, windows, "ikd") for label, h in heads.items()}


def track_map(curved: bool) -> vp.ElevationMap:
    """tests/test_trackers.py's maps: 3 x 2 m at 2 cm, flat, or with a 0.45 m wall from the bottom
    edge to y = 1.0 that the path must curve round."""
    h = np.zeros((150, 100), dtype=np.float32)
    if curved:
        h[60:70, :50] = 0.45
    return vp.ElevationMap(h, 0.02)


def track(head: Any, curved: bool, max_time: float, seed: int) -> dict[str, Any]:
    from vertiplan.planners.trackers import IKDTracker
    from vertiplan.sim import Simulator, run_episode

    m = track_map(curved)
    tracker = IKDTracker(m, head=head, seed=seed)
    sim = Simulator(m, seed=seed, n_threads=1)
    start, goal = ((0.4, 0.5, 0.0), vp.Goal(2.5, 0.5)) if curved else ((0.4, 1.0, 0.0), vp.Goal(2.2, 1.0))
    r = run_episode(sim, tracker, goal, max_time=max_time, start=start)
    xte = np.array([tracker.path.project(p[:2])[1] for p in r.poses])
    return {
        "success": bool(r.success),
        "reason": r.reason,
        "time_s": round(float(r.time), 2),
        "xte_mean_m": float(xte.mean()),
        "xte_max_m": float(xte.max()),
        "step_ms_median": round(1e3 * float(np.median(r.plan_seconds)), 1),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, help="dataset folder with a test split (held-out MSE)")
    ap.add_argument("--n-eval", type=int, default=4000, help="test windows for the MSE")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="smoke run: few windows, short drives")
    ap.add_argument("--out", type=Path, help="results folder (default benchmarks/results)")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    heads = {label: vp.models.load_default_head(kind) for label, kind in HEADS.items()}
    mse = heldout_mse(a.data, heads, 64 if a.quick else a.n_eval, a.seed) if a.data else {}
    rows = []
    for label, head in heads.items():
        row: dict[str, Any] = {"head": label, "ikd_test_mse": mse.get(label, float("nan"))}
        for name, curved in (("straight", False), ("curved", True)):
            max_time = (2.0 if a.quick else 14.0) if curved else (1.5 if a.quick else 8.0)
            res = track(head, curved, max_time, a.seed)
            for k, v in res.items():
                row[f"{name}_{k}"] = v
            print(f"[ikd] {label} {name}: {res}", file=sys.stderr, flush=True)
        rows.append(row)

    def plot(ax: Any, rows: list[dict[str, Any]]) -> None:
        x = np.arange(len(rows))
        ax.bar(x - 0.2, [r["straight_xte_max_m"] for r in rows], 0.4, label="straight: max cross-track (m)")
        ax.bar(x + 0.2, [r["curved_xte_max_m"] for r in rows], 0.4, label="curved: max cross-track (m)")
        ax.set_xticks(x, [r["head"] for r in rows])
        ax.legend()

    paths = write_results(
        "ikd_heads",
        rows,
        "IKD heads: frozen vs fine-tuned backbone (held-out MSE, IKD tracker in MuJoCo)",
        plot,
        meta={
            "data": str(a.data),
            "n_eval": a.n_eval,
            "seed": a.seed,
            "quick": a.quick,
            "seconds": round(time.perf_counter() - t0, 1),
        },  # fmt: skip
        notes="ikd_test_mse: MSE of the action on the test split (held-out terrains). Tracker: "
        "ompl-ikd at 0.5 m/s on tests/test_trackers.py's straight (flat) and curved (round a wall's "
        "end) paths; xte = distance of the robot to the global path at every control step.",
        out_dir=a.out,
    )
    print(paths["md"].read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
