"""Global planning: solve time and path cost per algorithm, trackers' per-step time, and a cul-de-sac.

Part 1 (solve): the 3.1 x 1.3 m rock testbed at 1 cm and a 10 x 10 m boulder field at 2 cm, one
core. For each algorithm: the traversability map build (once per map, cached), three solves (the
first also grows and caches the PRM* roadmap; ``solve_s`` / ``solve_cpu_s`` = median wall / process
CPU seconds of the other two; ``successes``: how many returned a traversable path), the path's cost
(edge-cost units: length + 2 x integral of the traversability cost) and length, or the reason it
failed. ``prm-roadmap`` is the deterministic default; BIT* / RRT* run OMPL's ``solve`` with a
Python objective and an iteration budget; FMT* the C++ path-length objective over soft motions.
With ``--model verticoder,tal`` also the model-scored (lazy) roadmap with those models on the rock
testbed (issue target <= 10 s with the exact VertiCoder), edges rolled out one call per edge
(before) and batched (one call per lazy iteration), same run.

Part 0 (first-solve): a map the process has not seen, CPU of the traversability map + the first
solve (target <= 0.5 s on the 10 x 10 m map at 2 cm), with same-run baselines.

Part 2 (trackers): time per control step of the NMPC (CasADi / IPOPT) and IKD trackers on the rock
testbed while following the global path in MuJoCo (targets: NMPC <= 20 ms per solve, IKD <= 30 ms
per step).

Part 3 (cul-de-sac, closed loop in MuJoCo): a U of 0.45 m rocks opening towards the robot on a
6 x 3 m map (``vertiplan.terrain.generate("cul_de_sac")``), start (0.5, 1.5), goal (5.5, 1.5), 40 s:
``kinematic-mppi`` (K=64, H=15) against ``ompl-kinematic-mppi`` and ``ompl-nmpc`` (map-scored).

    .venv/bin/python benchmarks/global_planning.py            # ~3 min
    .venv/bin/python benchmarks/global_planning.py --quick    # part 1 on the rock testbed only + part 3

Writes benchmarks/results/global_planning.json, .md and .png.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import vertiplan as vp  # noqa: E402
from benchmarks._common import write_results  # noqa: E402
from vertiplan.planners.global_planner import GlobalPlanner, ModelEdgeScorer, NoPathError  # noqa: E402
from vertiplan.sim import Simulator, run_episode  # noqa: E402
from vertiplan.traversability import _CACHE, traversability_map  # noqa: E402

ALGOS = [
    ("prm-roadmap", {}),
    ("bitstar", {"iterations": 1}),
    ("bitstar", {"iterations": 3}),
    ("rrtstar", {"iterations": 1500}),
    ("fmt", {"iterations": 1000}),
]


def _nearest_free(tm, xy) -> tuple[float, float]:
    xs, ys = tm.centres()
    free = np.argwhere(~tm.hard_any())
    pts = np.stack([xs[free[:, 0]], ys[free[:, 1]]], -1)
    return tuple(pts[np.argmin(np.hypot(*(pts - np.asarray(xy)).T))])


def part_solve(quick: bool, model: str | None) -> list[dict]:
    rows = []
    maps = [
        (
            "rock testbed 3.1x1.3 m @1 cm",
            vp.terrain.generate("rock_testbed", seed=3),
            (0.3, 0.65),
            (2.8, 0.65),
        )
    ]
    if not quick:
        bf = vp.terrain.generate("boulder_field", seed=1, length=10.0, width=10.0, resolution=0.02)
        maps.append(("boulder field 10x10 m @2 cm", bf, (5.0, 5.0), (9.3, 9.3)))
    for label, m, start, goal in maps:
        _CACHE.pop(m, None)
        t0 = time.perf_counter()
        tm = traversability_map(m)
        t_trav = time.perf_counter() - t0
        start, goal = _nearest_free(tm, start), _nearest_free(tm, goal)
        for alg, kw in ALGOS:
            row = {
                "part": "solve",
                "map": label,
                "algorithm": alg,
                "budget": kw.get("iterations", "-"),
                "traversability_s": round(t_trav, 3),
            }
            gp = GlobalPlanner(m, algorithm=alg, seed=0, time_limit=20.0, **kw)
            walls, cpus, costs, lengths, reasons = [], [], [], [], []
            for _ in range(3):  # the first prm-roadmap solve also grows (and caches) the roadmap
                t0, c0 = time.perf_counter(), time.process_time()
                try:
                    p = gp.solve(start, vp.Goal(*goal))
                    costs.append(p.cost)
                    lengths.append(p.length)
                except NoPathError as e:
                    reasons.append(e.reason)
                walls.append(time.perf_counter() - t0)
                cpus.append(time.process_time() - c0)
            row.update(
                first_solve_s=round(walls[0], 3),
                first_solve_cpu_s=round(cpus[0], 3),
                solve_s=round(float(np.median(walls[1:])), 3),
                solve_cpu_s=round(float(np.median(cpus[1:])), 3),
                successes=f"{len(costs)}/3",
                cost=round(min(costs), 3) if costs else None,
                length_m=round(lengths[int(np.argmin(costs))], 3) if costs else None,
                ok=bool(costs),
                reason=", ".join(sorted(set(reasons))),
            )
            rows.append(row)
            print(row, flush=True)
        if model and label.startswith("rock"):
            from vertiplan.models import load_default

            for name in model.split(","):
                dyn = load_default(name)
                # batch=1: one rollout call per edge (before); default: every edge of a lazy
                # iteration in one call, each sample from its own start state
                for batch in (1, 256):
                    sc = ModelEdgeScorer(dyn, batch=batch)
                    gp = GlobalPlanner(m, seed=0, scorer=sc)  # fresh planner: no model scores cached
                    t0, c0 = time.perf_counter(), time.process_time()
                    p = gp.solve(start, vp.Goal(*goal))
                    dt, dc = time.perf_counter() - t0, time.process_time() - c0
                    t0 = time.perf_counter()
                    gp.solve((start[0] + 0.2, start[1]), vp.Goal(*goal))
                    dt2 = time.perf_counter() - t0
                    rows.append(
                        {
                            "part": "solve",
                            "map": label,
                            "algorithm": f"prm-roadmap, {name}-scored (lazy), "
                            + ("one rollout per edge" if batch == 1 else "edges batched"),
                            "budget": gp.lazy_iterations,
                            "first_solve_s": round(dt, 2),
                            "first_solve_cpu_s": round(dc, 2),
                            "solve_s": round(dt2, 2),
                            "model_s": round(p.timings.get("model", 0.0), 2),
                            "cost": round(p.cost, 3),
                            "length_m": round(p.length, 3),
                            "ok": True,
                            "reason": f"{p.info['lazy']}, {sc.edges} edges in {sc.calls} rollout calls",
                        }
                    )
                    print(rows[-1], flush=True)
    return rows


def _grid_pose_by_pose(m: vp.ElevationMap, n_yaw: int = 16, chunk: int = 200_000) -> float:
    """Baseline for the same run: the traversability terms evaluated pose by pose with MPPI's own
    terms (terrain_attitude, then one TrajectoryBatch with one shared map query for the high-centre
    and steep-face terms per chunk of (heading, cell) poses: how main built the grid before the
    lattice build). Returns process CPU seconds."""
    from vertiplan.costs import CostContext, HighCentreCost, RolloverCost, SteepFaceCost, TrajectoryBatch
    from vertiplan.terrain import MapGrid, rest_height_of, terrain_attitude
    from vertiplan.terrain.grid import Workspace

    c0 = time.process_time()
    robot = vp.RobotSpec.v4w()
    res = max(float(m.resolution), 0.04)
    x0, x1, y0, y1 = m.bounds
    nx, ny = int(np.ceil((x1 - x0) / res - 1e-9)), int(np.ceil((y1 - y0) / res - 1e-9))
    grid = MapGrid.from_map(m)
    xs = x0 + (torch.arange(nx, dtype=torch.float32) + 0.5) * res
    ys = y0 + (torch.arange(ny, dtype=torch.float32) + 0.5) * res
    yaws = torch.arange(n_yaw, dtype=torch.float32) * (2 * np.pi / n_yaw)
    ctx = CostContext(goal=vp.Goal(x0, y0), map=grid, state=vp.State.at_rest(np.zeros(6)), robot=robot)
    rollover, high, steep = RolloverCost(), HighCentreCost(), SteepFaceCost()
    work = Workspace()
    YAW, X, Y = torch.meshgrid(yaws, xs, ys, indexing="ij")
    fx, fy, fyaw = X.reshape(-1), Y.reshape(-1), YAW.reshape(-1)
    total = torch.empty(fx.numel())
    with torch.inference_mode():
        for s in range(0, fx.numel(), chunk):
            e = min(fx.numel(), s + chunk)
            xy = torch.stack([fx[s:e], fy[s:e]], -1)
            z, roll, pitch = terrain_attitude(grid, xy, fyaw[s:e], robot, rest_height_of(robot))
            poses = torch.stack([xy[:, 0], xy[:, 1], z, roll, pitch, fyaw[s:e]], -1)[:, None]
            acts = torch.zeros(e - s, 1, 2)
            acts[..., 0] = 0.5
            batch = TrajectoryBatch(poses, acts, ctx, (high, steep), work)
            total[s:e] = sum(t.score(batch, ctx)[0] for t in (rollover, high, steep))
    return time.process_time() - c0


def part_first_solve(quick: bool) -> list[dict]:
    """First solve on a map the process has not seen (fresh map object: no cached grid, roadmap or
    edge costs): process CPU of building the traversability map + the first solve (target <= 0.5 s on
    the 10 x 10 m map at 2 cm), with same-run baselines: the pose-by-pose grid build and costing
    every roadmap edge up front (what the first solve did before)."""
    from vertiplan.planners.global_planner import GlobalPlanner as GP
    from vertiplan.traversability import segment_cost

    rows = []
    # warm the imports (scipy.sparse.csgraph, cKDTree, OMPL): a one-time process cost, not a map's
    warm = vp.terrain.generate("rock_testbed", seed=1)
    GP(warm, seed=0).solve((0.3, 0.65), vp.Goal(2.8, 0.65))
    cases = [
        (
            "rock testbed 3.1x1.3 m @1 cm",
            lambda s: vp.terrain.generate("rock_testbed", seed=s),
            (0.3, 0.65),
            (2.8, 0.65),
        )
    ]
    if not quick:
        cases.append(
            (
                "boulder field 10x10 m @2 cm",
                lambda s: vp.terrain.generate(
                    "boulder_field", seed=s, length=10.0, width=10.0, resolution=0.02
                ),
                (5.0, 5.0),
                (9.3, 9.3),
            )
        )
    for label, make, s0, g0 in cases:
        for seed in (1, 2, 3):
            m = make(seed)
            vp.terrain.MapGrid.from_map(m)  # the map's torch copy: part of loading a map, not planning
            c0 = time.process_time()
            gp = GP(m, seed=0)
            c_grid = time.process_time() - c0
            start, goal = _nearest_free(gp.trav, s0), _nearest_free(gp.trav, g0)
            c1 = time.process_time()
            try:
                p = gp.solve(start, vp.Goal(*goal))
            except NoPathError as err:  # a hard testbed may have no soft path: timed all the same
                p = err
            c_solve = time.process_time() - c1
            c2 = time.process_time()
            try:
                gp.solve(start, vp.Goal(*goal))
            except NoPathError:
                pass
            c_repeat = time.process_time() - c2
            base_grid = _grid_pose_by_pose(m)
            v, e, _ = gp.roadmap()
            c3 = time.process_time()
            segment_cost(gp.trav, v[e[:, 0]], v[e[:, 1]])
            base_edges = time.process_time() - c3
            total = c_grid + c_solve
            row = {
                "part": "first-solve",
                "map": label,
                "algorithm": "prm-roadmap",
                "seed": seed,
                "grid_cpu_s": round(c_grid, 3),
                "first_solve_cpu_s": round(c_solve, 3),
                "first_total_cpu_s": round(total, 3),
                "repeat_solve_cpu_s": round(c_repeat, 4),
                "edges_costed": f"{int(gp._edge_cache[1]['done'].sum())}/{len(e)}",
                "baseline_grid_cpu_s": round(base_grid, 3),
                "grid_speedup": round(base_grid / max(c_grid, 1e-9), 1),
                "baseline_all_edges_cpu_s": round(base_edges, 3),
                "cost": round(p.cost, 3) if not isinstance(p, NoPathError) else None,
                "ok": bool(total <= 0.5),
                "reason": ("<= 0.5 s" if total <= 0.5 else "> 0.5 s")
                + (f", {p.reason}" if isinstance(p, NoPathError) else ""),
            }
            rows.append(row)
            print(row, flush=True)
    return rows


def part_trackers() -> list[dict]:
    rows = []
    m = vp.terrain.generate("rock_testbed", seed=3)
    for name in ("ompl-nmpc", "ompl-ikd"):
        planner = vp.planners.make_planner(name, map=m, seed=0, global_scoring="map")
        cpu: list[float] = []
        plan = planner.plan

        def timed(state, goal, plan=plan, cpu=cpu):  # process CPU per call: steady on a shared machine
            c0 = time.process_time()
            out = plan(state, goal)
            cpu.append(time.process_time() - c0)
            return out

        planner.plan = timed
        sim = Simulator(m, seed=0, n_threads=1)
        r = run_episode(sim, planner, vp.Goal(2.8, 0.65), max_time=30.0, start=(0.3, 0.65, 0.0))
        ps = np.asarray(r.plan_seconds[1:])  # the first call also solves the global path
        pc = np.asarray(cpu[1:])
        rows.append(
            {
                "part": "tracker",
                "map": "rock testbed",
                "algorithm": name,
                "ok": bool(r.success),
                "reason": r.reason,
                "step_ms_median": round(1000 * float(np.median(ps)), 1),
                "step_ms_p90": round(1000 * float(np.percentile(ps, 90)), 1),
                "step_cpu_ms_median": round(1000 * float(np.median(pc)), 1),
                "step_cpu_ms_p90": round(1000 * float(np.percentile(pc, 90)), 1),
                "sim_s": round(r.time, 1),
            }
        )
        print(rows[-1], flush=True)
    return rows


def part_cul_de_sac() -> list[dict]:
    rows = []
    m = vp.terrain.generate("cul_de_sac")
    for name, kw in (
        ("kinematic-mppi", {"K": 64, "H": 15}),
        ("ompl-kinematic-mppi", {"K": 64, "H": 15}),
        ("ompl-nmpc", {"global_scoring": "map"}),
    ):
        planner = vp.planners.make_planner(name, map=m, seed=0, **kw)
        sim = Simulator(m, seed=0, n_threads=1)
        t0 = time.perf_counter()
        r = run_episode(sim, planner, vp.Goal(5.5, 1.5), max_time=40.0, start=(0.5, 1.5, 0.0))
        rows.append(
            {
                "part": "cul-de-sac",
                "map": "U of 0.45 m rocks, 6x3 m @2 cm",
                "algorithm": name,
                "ok": bool(r.success),
                "reason": r.reason,
                "sim_s": round(r.time, 1),
                "wall_s": round(time.perf_counter() - t0, 1),
                "step_ms_median": round(1000 * float(np.median(r.plan_seconds)), 1),
            }
        )
        print(rows[-1], flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument(
        "--model", default=None, help="also time the model-scored roadmap with these models (comma-separated)"
    )
    ap.add_argument("--out", default=None)
    ap.add_argument("--parts", default="first-solve,solve,trackers,cul-de-sac", help="comma-separated subset")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    parts = set(a.parts.split(","))
    rows = part_first_solve(a.quick) if "first-solve" in parts else []
    rows += part_solve(a.quick, a.model) if "solve" in parts else []
    if not a.quick and "trackers" in parts:
        rows += part_trackers()
    if "cul-de-sac" in parts:
        rows += part_cul_de_sac()

    def plot(ax, rows):
        first = [r for r in rows if r["part"] == "first-solve"]
        sol = [r for r in rows if r["part"] == "solve" and r.get("ok")]
        labels = [f"first solve (CPU)\n{r['map'].split(' ')[0]} {r['seed']}" for r in first]
        labels += [f"{r['algorithm']}\n{r['map'].split(' ')[0]}" for r in sol]
        vals = [r["first_total_cpu_s"] for r in first] + [r.get("solve_s", 0) for r in sol]
        sol = first + sol
        ax.bar(range(len(sol)), vals)
        ax.set_xticks(range(len(sol)))
        ax.set_xticklabels(labels, rotation=60, fontsize=6)
        ax.axhline(0.5, color="k", ls=":", label="0.5 s target")
        ax.set_ylabel("solve time (s)")
        ax.set_yscale("log")
        ax.legend()

    notes = (
        "First solve on a new map (`first_total_cpu_s` = process CPU of the traversability map + the "
        "first solve, roadmap included; baselines from the same run: the pose-by-pose grid build and "
        "costing every roadmap edge). Global solve (one core; `solve_s` = repeated solve with the "
        "cached roadmap and traversability map, "
        "`first_solve_s` includes growing the roadmap; `traversability_s` = building the grid once per map), "
        "tracker step times in MuJoCo closed loop, and the cul-de-sac closed loop."
    )
    write_results("global_planning", rows, "Global planning", plot, notes=notes, out_dir=a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
