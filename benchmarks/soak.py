"""Soak test: many consecutive replans with a moving state and a map replaced every N plans.

Memory (RSS) and plan time must stay flat over a long run: nothing may accumulate per plan (caches
keyed on maps, warm-start buffers, rollout tensors, recorded info) or per map (torch grids of maps
already dropped).

    .venv/bin/python benchmarks/soak.py                      # 10,000 plans per planner (~minutes)
    .venv/bin/python benchmarks/soak.py --plans 500 --planners kinematic-mppi   # a quick look

The robot drives: each plan's first predicted pose becomes the next state (its history shifted), and
it starts over at the start when it reaches the goal or the map edge. Every ``--replace-every`` plans
a freshly generated rock testbed (another seed) replaces the map (``planner.set_map``). RSS is read
from /proc/self/statm; "start" figures are the median plan time and the RSS over the first window
after the warm-up window, "end" over the last window. Writes benchmarks/results/soak.{json,md,png}.
"""

from __future__ import annotations

import argparse
import gc
import os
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

START = (0.3, 0.65, 0.1, 0.0, 0.0, 0.0)
GOAL = vp.Goal(2.8, 0.65)


def rss_mb() -> float:
    """Resident set size of this process, MB (Linux /proc)."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 1e6


def next_state(state: vp.State, plan: vp.Plan) -> vp.State:
    """The state one control step later, if the robot did what the plan predicts."""
    pose = plan.poses[0]
    poses = np.concatenate([state.poses[1:], pose[None]], 0)
    actions = np.concatenate([state.actions[1:], plan.actions[:1]], 0)
    return vp.State(pose=pose, poses=poses, actions=actions, time=state.time + vp.DT)


def soak(
    name: str,
    plans: int,
    replace_every: int,
    window: int,
    seed: int,
    K: int | None,
    origin: tuple[float, float] = (0.0, 0.0),
) -> dict[str, Any]:
    """Run ``plans`` consecutive plans of pipeline ``name`` on maps placed at ``origin``; one result row."""

    def maps(i: int) -> vp.ElevationMap:
        m = vp.terrain.generate("rock_testbed", seed=seed + i)
        return m.replace(origin=origin) if origin != (0.0, 0.0) else m

    start_pose = (START[0] + origin[0], START[1] + origin[1], *START[2:])
    goal = vp.Goal(GOAL.x + origin[0], GOAL.y + origin[1])
    kw = {} if K is None else {"K": K}
    planner = vp.planners.make_planner(name, map=maps(0), seed=seed, **kw)
    state = vp.State.at_rest(start_pose)
    times = np.empty(plans)
    cpu = np.empty(plans)  # process CPU time per plan: steadier than wall time on a shared machine
    rss = []
    restarts = safe_stops = 0
    for i in range(plans):
        if i and i % replace_every == 0:
            planner.set_map(maps(i // replace_every))
        t0, c0 = time.perf_counter(), time.process_time()
        plan = planner.plan(state, goal)
        times[i] = time.perf_counter() - t0
        cpu[i] = time.process_time() - c0
        safe_stops += plan.info.safety is not None
        state = next_state(state, plan)
        x0, x1, y0, y1 = planner.map.bounds
        x, y = state.pose[:2]
        if goal.reached(state.pose) or not (x0 + 0.2 < x < x1 - 0.2 and y0 + 0.2 < y < y1 - 0.2):
            state = vp.State.at_rest(start_pose, time=state.time)
            planner.reset()
            restarts += 1
        if (i + 1) % window == 0:
            gc.collect()
            rss.append((i + 1, rss_mb()))
    start = slice(window, 2 * window) if plans >= 3 * window else slice(0, window)
    return {
        "planner": name,
        "origin": f"({origin[0]:g}, {origin[1]:g})",
        "plans": plans,
        "maps": 1 + (plans - 1) // replace_every,
        "restarts": restarts,
        "safe_stops": safe_stops,
        "plan_ms_start": 1e3 * float(np.median(times[start])),
        "plan_ms_end": 1e3 * float(np.median(times[-window:])),
        "plan_time_end_over_start": float(np.median(times[-window:]) / np.median(times[start])),
        "plan_cpu_ms_start": 1e3 * float(np.median(cpu[start])),
        "plan_cpu_ms_end": 1e3 * float(np.median(cpu[-window:])),
        "plan_cpu_end_over_start": float(np.median(cpu[-window:]) / np.median(cpu[start])),
        "rss_mb_start": rss[1][1] if len(rss) > 2 else rss[0][1],
        "rss_mb_end": rss[-1][1],
        "rss_growth_mb": rss[-1][1] - (rss[1][1] if len(rss) > 2 else rss[0][1]),
        "rss_series": rss,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--plans", type=int, default=10_000)
    ap.add_argument("--replace-every", type=int, default=100)
    ap.add_argument("--window", type=int, default=500, help="plans per RSS sample / timing window")
    ap.add_argument("--planners", nargs="+", default=["kinematic-mppi"])
    ap.add_argument("--K", type=int, default=None, help="MPPI samples (default: the pipeline's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--origin", type=float, nargs=2, default=(0.0, 0.0), metavar=("X", "Y"),
        help="place every map (and the robot) here, e.g. 5e5 4e6 for a UTM-sized frame",
    )  # fmt: skip
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out-dir", default=None)
    args = ap.parse_args(argv)
    if args.plans < args.window or args.window < 1 or args.replace_every < 1:
        ap.error("need --plans >= --window >= 1 and --replace-every >= 1")
    torch.set_num_threads(args.threads)
    rows = []
    for name in args.planners:
        row = soak(name, args.plans, args.replace_every, args.window, args.seed, args.K, tuple(args.origin))
        rows.append(row)
        print(
            f"{name}: {row['plans']} plans on {row['maps']} maps: plan {row['plan_ms_start']:.2f} -> "
            f"{row['plan_ms_end']:.2f} ms wall (x{row['plan_time_end_over_start']:.2f}), "
            f"{row['plan_cpu_ms_start']:.2f} -> {row['plan_cpu_ms_end']:.2f} ms CPU "
            f"(x{row['plan_cpu_end_over_start']:.2f}), RSS "
            f"{row['rss_mb_start']:.1f} -> {row['rss_mb_end']:.1f} MB ({row['rss_growth_mb']:+.1f} MB)",
            flush=True,
        )

    series = {r["planner"]: r["rss_series"] for r in rows}

    def plot(ax: Any, table: list[dict[str, Any]]) -> None:
        for r in table:
            n, mb = zip(*series[r["planner"]])
            ax.plot(n, mb, marker=".", label=r["planner"])
        ax.set_xlabel("plans")
        ax.set_ylabel("RSS (MB)")
        ax.legend()

    table = [{k: v for k, v in r.items() if k != "rss_series"} for r in rows]
    notes = (
        f"{args.plans} consecutive plans per planner, the map replaced every {args.replace_every} plans, "
        f"the state moving along the plans; start = plans {args.window}-{2 * args.window}, end = the "
        f"last {args.window}. torch threads {args.threads}."
    )
    paths = write_results(
        "soak", table, "Soak: RSS and plan time over consecutive replans", plot, notes=notes,
        meta={"args": vars(args), "rss_series": series},
        out_dir=args.out_dir,
    )  # fmt: skip
    print(f"wrote {paths['md']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
