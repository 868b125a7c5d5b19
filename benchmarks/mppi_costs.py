"""MPPI's own work, before and after the shared map query: sample-steps/s of kinematic-mppi end to end
and per part (dynamics, costs, sampling, weights), and the learned pipelines' plan times.

"Before" is the frozen reference (benchmarks/reference_v0/: the cost terms each querying the map, the
kinematic model, the noise sampler and MPPI as they were); "after" is the current code. Both run in
the same process, interleaved repeat by repeat, on the same map, state, actions and seed, with one
torch thread; times are process CPU seconds (the machine is shared: wall time is not comparable).

    .venv/bin/python benchmarks/mppi_costs.py            # K = 256 and 1024, H = 20; learned pipelines
    .venv/bin/python benchmarks/mppi_costs.py --quick    # K = 256 only, fewer repeats, TAL only

Sections (``--sections``):
- ``parts``: per K (H = 20), sample-steps/s (K * H / CPU s) of ``plan()`` of kinematic-mppi (and,
  ``after_read_ms``, of a plan whose ``cost`` / ``info.costs`` / ``info.mean_costs`` are then read:
  they are computed on first read) and of its parts: ``dynamics`` (KinematicDynamics.rollout of
  the K samples), ``costs`` (the default CostFunction on them), ``sampling`` (MPPI.sample_noise),
  ``weights`` (the rest of one MPPI iteration: perturbation, importance-sampling term, softmax,
  update), each before / after.
- ``learned``: the learned ``*-mppi`` pipelines (shipped weights) at K = 256, H = 20: CPU ms per
  ``plan()`` of everything but the model (its rollouts recorded once and replayed: the model did
  not change, and its 100+ ms would drown the difference), before / after, plus the model's own
  rollouts (K = 256 and the K = 1 of the chosen plan) measured alone; plan = the two summed.

Writes benchmarks/results/mppi_costs_{parts,learned}.{json,md,png}.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parent.parent
if __package__ in (None, ""):
    sys.path.insert(0, str(ROOT))

import vertiplan as vp  # noqa: E402
from benchmarks._common import log, write_results  # noqa: E402
from benchmarks.reference_v0 import costs_v0, kinematic_v0, mppi_v0  # noqa: E402
from vertiplan.costs import CostContext, CostFunction  # noqa: E402
from vertiplan.models.kinematic import KinematicDynamics  # noqa: E402
from vertiplan.planners.mppi import MPPI, Evaluation, MPPIPlanner  # noqa: E402

SECTIONS = ("parts", "learned")
START = (0.3, 0.65, 0.0)
GOAL = vp.Goal(2.8, 0.65)
LEARNED = ("tal", "wmvct", "verticoder-latent", "e2e", "verticoder")


def cpu_times(
    fns: dict[str, Callable[[], Any]], repeats: int, warmup: int = 2
) -> dict[str, dict[str, float]]:
    """Median and minimum process-CPU seconds per call of each function, calls interleaved (one of
    each per round), so load changes on a shared machine hit every variant alike."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    got: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            c0 = time.process_time()
            fn()
            got[k].append(time.process_time() - c0)
    return {k: {"median_s": statistics.median(v), "min_s": min(v)} for k, v in got.items()}


def scene(seed: int = 100) -> tuple[vp.ElevationMap, vp.State]:
    """A held-out rock testbed and a settled state at its start (as benchmarks/planning.py)."""
    m = vp.terrain.generate("rock_testbed", seed=seed)
    return m, vp.sim.Simulator(m, seed=0).reset(START)


def _read(plan: vp.Plan) -> float:
    """Read every value the planner fills when first asked (the chosen plan's cost terms)."""
    return plan.cost + sum(plan.info.costs.values()) + sum(plan.info.mean_costs.values())


def _stub(ev: Evaluation) -> Callable[[torch.Tensor], Evaluation]:
    return lambda V: ev


def parts(K: int, H: int, repeats: int, log) -> list[dict]:
    m, st = scene()
    new = MPPIPlanner(KinematicDynamics(), CostFunction(), map=m, seed=0, K=K, H=H)
    ref = mppi_v0.MPPIPlanner(
        kinematic_v0.KinematicDynamics(), costs_v0.CostFunction(), map=m, seed=0, K=K, H=H
    )
    V = new.optimizer.sample_noise().clamp(-1.0, 1.0)
    ctx_kw = dict(goal=GOAL, map=new._grid, state=st, robot=new.robot, bounds=new._local_map.bounds)
    ctx_n, ctx_r = CostContext(**ctx_kw), costs_v0.CostContext(**ctx_kw)
    poses = new.dynamics.rollout(st, V, new._local_map)
    res = new.costs(poses, V, ctx_n)
    ev = Evaluation(cost=res.total, infeasible=res.infeasible)
    opt_n, opt_r = MPPI(seed=0, K=K, H=H), mppi_v0.MPPI(seed=0, K=K, H=H)
    fns = {
        "plan/after": lambda: new.plan(st, GOAL),
        # the chosen plan's terms are scored when first read: a caller that reads them pays this
        "plan+read/after": lambda: _read(new.plan(st, GOAL)),
        "plan/before": lambda: ref.plan(st, GOAL),
        "dynamics/after": lambda: new.dynamics.rollout(st, V, new._local_map),
        "dynamics/before": lambda: ref.dynamics.rollout(st, V, ref._local_map),
        "costs/after": lambda: new.costs(poses, V, ctx_n),
        "costs/before": lambda: ref.costs(poses, V, ctx_r),
        "sampling/after": opt_n.sample_noise,
        "sampling/before": opt_r.sample_noise,
        # one iteration without the evaluation (a stub returns fixed costs): sampling + weights
        "iteration/after": lambda: opt_n.optimize(_stub(ev)),
        "iteration/before": lambda: opt_r.optimize(_stub(ev)),
    }
    t = cpu_times(fns, repeats)
    rows = []
    for part in ("plan", "dynamics", "costs", "sampling", "weights"):
        row: dict[str, Any] = {"section": "kinematic-mppi parts", "part": part, "K": K, "H": H}
        for when in ("before", "after"):
            if part == "weights":  # the iteration minus its sampling
                s = t[f"iteration/{when}"]["median_s"] - t[f"sampling/{when}"]["median_s"]
            else:
                s = t[f"{part}/{when}"]["median_s"]
            row[f"{when}_ms"] = 1e3 * s
            row[f"{when}_sample_steps_per_s"] = K * H / s if s > 0 else float("inf")
        if part == "plan":
            row["after_min_ms"] = 1e3 * t["plan/after"]["min_s"]
            row["after_best_sample_steps_per_s"] = K * H / t["plan/after"]["min_s"]
            row["after_read_ms"] = 1e3 * t["plan+read/after"]["median_s"]
            row["after_read_min_ms"] = 1e3 * t["plan+read/after"]["min_s"]
        row["speedup"] = row["before_ms"] / row["after_ms"] if row["after_ms"] > 0 else float("inf")
        rows.append(row)
        if part == "plan":
            log(
                f"  K={K} plan, reading cost, info.costs, info.mean_costs: {row['after_read_ms']:8.3f} ms "
                f"(best {row['after_read_min_ms']:.3f}; plan alone best {row['after_min_ms']:.3f})"
            )
        log(
            f"  K={K} {part:9s} before {row['before_ms']:8.3f} ms  after {row['after_ms']:8.3f} ms  "
            f"x{row['speedup']:.2f}  ({row['after_sample_steps_per_s'] / 1e6:.2f}M sample-steps/s after)"
        )
    # the plan's parts as shares of its time, after (what is left to optimise)
    plan_ms = rows[0]["after_ms"]
    for r in rows[1:]:
        r["after_share_of_plan"] = r["after_ms"] / plan_ms
    return rows


class _Replay:
    """A Dynamics that hands back recorded rollouts in call order: the planner's own work can then be
    timed without the model (its rollouts cost the same before and after)."""

    def __init__(self, dyn: Any) -> None:
        self.name, self.device, self.dyn = dyn.name, dyn.device, dyn
        self.recorded: list[torch.Tensor] = []
        self.i = 0

    def rollout(self, state, actions, map):  # noqa: A002
        if self.dyn is not None:  # recording
            self.recorded.append(self.dyn.rollout(state, actions, map))
            return self.recorded[-1]
        out = self.recorded[self.i % len(self.recorded)]
        self.i += 1
        return out


def learned(names: tuple[str, ...], repeats: int, log) -> list[dict]:
    from vertiplan.models import load_default

    m, st = scene()
    rows = []
    for name in names:
        try:
            dyn = load_default(name)
        except (ValueError, FileNotFoundError, OSError) as e:
            log(f"  {name}: no shipped weights ({e}); skipped")
            continue
        planners = {}
        for when, mppi, cf in (
            ("after", MPPIPlanner, CostFunction),
            ("before", mppi_v0.MPPIPlanner, costs_v0.CostFunction),
        ):
            rep = _Replay(dyn)
            pl = mppi(rep, cf(), map=m, seed=0, K=256, H=20)
            pl.plan(st, GOAL)  # records this plan's rollouts (the same samples every time: reset below)
            rep.dyn = None
            planners[when] = pl

        def solve(pl=None):
            pl.reset()
            pl.plan(st, GOAL)

        V = planners["after"].optimizer.sample_noise().clamp(-1.0, 1.0)
        fns = {
            "after": lambda p=planners["after"]: solve(p),
            "before": lambda p=planners["before"]: solve(p),
            "model": lambda d=dyn, V=V: (d.rollout(st, V, m), d.rollout(st, V[:1], m)),
        }
        t = cpu_times(fns, repeats, 1)
        model = 1e3 * t["model"]["median_s"]
        b, a = 1e3 * t["before"]["median_s"], 1e3 * t["after"]["median_s"]
        row = {
            "section": "learned pipelines",
            "pipeline": f"{name}-mppi",
            "K": 256,
            "H": 20,
            "model_rollouts_ms": model,
            "mppi_costs_before_ms": b,
            "mppi_costs_after_ms": a,
            "mppi_costs_speedup": b / a,
            "plan_before_ms": model + b,
            "plan_after_ms": model + a,
            "plan_speedup": (model + b) / (model + a),
            "repeats": repeats,
        }
        rows.append(row)
        log(
            f"  {name}-mppi: model {model:.1f} ms + MPPI/costs {b:.2f} -> {a:.2f} ms per plan "
            f"(x{b / a:.2f}); plan {model + b:.1f} -> {model + a:.1f} ms"
        )
    return rows


def _before_after_bars(ax, rows: list[dict], labels: list[str], key: str, ylabel: str, fontsize: int) -> None:
    """One pair of bars per row: ``rows[i][key.format("before")]`` and ``...format("after")``."""
    x = range(len(rows))
    for side, dx in (("before", -0.2), ("after", 0.2)):
        ax.bar([i + dx for i in x], [r[key.format(side)] for r in rows], 0.4, label=side)
    ax.set_xticks(list(x), labels, fontsize=fontsize)
    ax.set_ylabel(ylabel)
    ax.legend()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sections", nargs="+", choices=SECTIONS, default=list(SECTIONS))
    ap.add_argument("--K", type=int, nargs="+", help="sample counts of the parts section (default 256 1024)")
    ap.add_argument("--repeats", type=int, help="interleaved repeats per measurement")
    ap.add_argument(
        "--learned", nargs="+", choices=LEARNED, help="learned models (default: all but verticoder)"
    )
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", type=Path, help="results folder (default benchmarks/results)")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)

    notes = (
        "Before = the frozen reference (benchmarks/reference_v0/), after = the current code, interleaved in "
        "one "
        f"process, {a.threads} torch thread(s); median process-CPU time per call. sample-steps/s = K * H / s."
    )

    def write(name: str, rows: list[dict], title: str, plot, reps: int) -> None:
        paths = write_results(
            name, rows, title, plot, meta={"quick": a.quick, "repeats": reps}, notes=notes, out_dir=a.out
        )
        log(f"wrote {paths['md']}")

    if "parts" in a.sections:
        Ks = a.K or ([256] if a.quick else [256, 1024])
        reps = a.repeats or (15 if a.quick else 60)
        rows = []
        for K in Ks:
            log(f"== parts K={K} H=20 ({reps} repeats)")
            rows += parts(K, 20, reps if K <= 256 else max(5, reps // 3), log)

        def plot(ax, rows):
            labels = [f"{r['part']}\nK={r['K']}" for r in rows]
            _before_after_bars(ax, rows, labels, "{}_sample_steps_per_s", "sample-steps / CPU s", fontsize=7)
            ax.set_yscale("log")

        title = "kinematic-mppi: sample-steps/s end to end and per part, before / after"
        write("mppi_costs_parts", rows, title, plot, reps)
    if "learned" in a.sections:
        names = tuple(a.learned or (["tal"] if a.quick else [n for n in LEARNED if n != "verticoder"]))
        reps = a.repeats or (3 if a.quick else 20)
        log(f"== learned pipelines ({reps} repeats): {', '.join(names)}")
        rows = learned(names, reps, log)

        def plot(ax, rows):
            labels = [r["pipeline"] for r in rows]
            ylabel = "CPU ms per plan outside the model (K=256, H=20)"
            _before_after_bars(ax, rows, labels, "mppi_costs_{}_ms", ylabel, fontsize=8)

        title = "Learned pipelines: CPU ms per plan outside the model, before / after (K=256, H=20)"
        write("mppi_costs_learned", rows, title, plot, reps)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
