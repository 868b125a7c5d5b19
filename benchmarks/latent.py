"""VertiCoder latent rollout vs the exact VertiCoder rollout: throughput, plan time, multi-step
accuracy on held-out terrains, closed loop. Every comparison is measured in ONE run of this script.

    .venv/bin/python benchmarks/latent.py --data /work/data/sim_v1 \
        --single-step runs/latent_h1/model          # optional: the 1-step-trained cell, for its row
    .venv/bin/python benchmarks/latent.py --quick   # a smoke run of every section (tests the script)

Sections (``--sections``):
- ``throughput``: sample-steps/s of ``Dynamics.rollout`` at K = 256 and 1024, H = 20 for the exact
  VertiCoder (fp32 and the auto dtype), the latent rollout (fp32, bf16) and TAL; ratios to the exact
  rollout and to TAL from the same run.
- ``plan``: wall time per ``plan()`` of ``verticoder-latent-mppi`` at K = 256, H = 20 (one torch
  thread), beside ``tal-mppi`` and ``verticoder-mppi`` at the same settings.
- ``multistep``: the multi-step FKD protocol of benchmarks/models.py (150 random starts on the
  dataset's held-out test episodes, recorded actions, mean 3-D position / orientation error after
  1, 5, 10, 20 steps) for the shipped exact fine-tuned VertiCoder, the latent model (multi-step
  trained, backbone frozen), the same with its backbone fine-tuned on that loss (``--latent-ft``),
  the single-step-trained latent model (``--single-step``), the shipped TAL, E2E and
  WM-VCT (trained on one-step error), the same fine-tuned on the N-step unrolled loss
  (``--multistep-run``, e.g. ``tal=runs/tal_h20/model`` or ``tal-ms``), the kinematic model and
  constant velocity.
- ``closed``: ``verticoder-latent-mppi`` vs ``verticoder-mppi`` on held-out rock testbeds
  (seeds 100+), from one end to the other, lockstep.

Writes benchmarks/results/latent_{throughput,plan,multistep,closed_loop}.{json,md,png}.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import vertiplan as vp  # noqa: E402
from benchmarks._common import episode_columns, log, time_call, write_results  # noqa: E402
from benchmarks.planning import GOAL, START, random_actions, rock_state  # noqa: E402

SECTIONS = ("throughput", "plan", "multistep", "closed")


def _latent(stem: str | None, dtype: str = "fp32") -> Any:
    from vertiplan.models.verticoder_latent import load_default

    if stem is None:
        return vp.models.load_default("verticoder-latent", dtype=dtype)
    return load_default(stem, dtype=dtype)


def throughput(latent: str | None, quick: bool, log) -> tuple[list[dict], dict]:
    m, st = rock_state()
    ks = (64,) if quick else (256, 1024)
    horizon = 20
    models: dict[str, Any] = {
        "verticoder exact (fp32)": vp.models.load_default("verticoder", dtype="fp32"),
        "verticoder exact (auto)": vp.models.load_default("verticoder"),
        "verticoder-latent (fp32)": _latent(latent, "fp32"),
        "verticoder-latent (bf16)": _latent(latent, "bf16"),
        "tal": vp.models.load_default("tal"),
    }
    rows = []
    for name, dyn in models.items():
        dyn.rollout(st, random_actions(4, 2), m)  # warm-up
        for k in ks:
            if name.startswith("verticoder exact") and k > 256:
                continue  # ~100 MFLOP per sample-step: K = 256 is the comparison the targets name
            a = random_actions(k, horizon)
            slow = name.startswith("verticoder exact")
            reps = 1 if (quick or slow) else 5
            t = time_call(lambda d=dyn, a=a: d.rollout(st, a, m), repeats=reps, warmup=0 if slow else 1)
            rows.append(
                {
                    "model": name,
                    "dtype": getattr(dyn, "dtype", "fp32"),
                    "K": k,
                    "H": horizon,
                    "cpu_s": t["cpu_s"],
                    "wall_s": t["wall_s"],
                    # per CPU-second: on a shared machine the process's CPU time is the steady figure
                    "sample_steps_per_cpu_s": k * horizon / t["cpu_s"],
                    "sample_steps_per_wall_s": k * horizon / t["wall_s"],
                }
            )
            log(f"  {name:26s} K={k:4d}: {rows[-1]['sample_steps_per_cpu_s']:10.0f} sample-steps per CPU-s")
    # ratios to the exact rollout at K = 256 and to TAL at the same K, per CPU-second
    by = {(r["model"], r["K"]): r["sample_steps_per_cpu_s"] for r in rows}
    for r in rows:
        r["x_exact_auto_K256"] = r["sample_steps_per_cpu_s"] / by[("verticoder exact (auto)", ks[0])]
        r["x_exact_fp32_K256"] = r["sample_steps_per_cpu_s"] / by[("verticoder exact (fp32)", ks[0])]
        r["x_tal"] = r["sample_steps_per_cpu_s"] / by[("tal", r["K"])]
    return rows, {"horizon": horizon}


def plan_time(latent: str | None, quick: bool, log) -> tuple[list[dict], dict]:
    from vertiplan.planners.pipelines import make_planner

    m, st = rock_state()
    k, horizon = (64, 10) if quick else (256, 20)
    rows = []
    for name, dyn, reps in (
        ("verticoder-latent-mppi", _latent(latent, "fp32"), 10),
        ("verticoder-latent-mppi (bf16)", _latent(latent, "bf16"), 10),
        ("tal-mppi", None, 5),
        ("verticoder-mppi", None, 2),
    ):
        base = name.split(" ")[0]
        pl = make_planner(base, map=m, seed=0, K=k, H=horizon, dynamics=dyn)
        t = time_call(lambda pl=pl: pl.plan(st, GOAL), repeats=1 if quick else reps, warmup=1)
        rows.append(
            {
                "pipeline": name,
                "K": k,
                "H": horizon,
                "plan_cpu_ms": t["cpu_s"] * 1e3,
                "plan_wall_ms": t["wall_s"] * 1e3,
            }
        )
        log(f"  {name:30s} K={k} H={horizon}: {rows[-1]['plan_cpu_ms']:.1f} CPU-ms per plan")
    return rows, {"K": k, "H": horizon}


MULTISTEP_LABELS = {"tal": "TAL", "e2e": "E2E-18 slim FKD", "wmvct": "WM-VCT"}


def _multistep_trained(spec: str) -> tuple[str, Any]:
    """``KIND=STEM`` (``--multistep-run``) or a shipped name (``tal-ms``) -> (row label, Dynamics) of
    a forward model trained on the unrolled loss (vertiplan.models.multistep_train)."""
    from vertiplan.models.checkpoint import read_config

    if "=" in spec:
        kind, stem = spec.split("=", 1)
        dyn, where = vp.models.load_dynamics(kind, stem), "run"
    else:
        kind, stem = spec.removesuffix("-ms"), vp.models.weights_stem(spec)
        dyn, where = vp.models.load_default(spec), "shipped"
    if kind not in MULTISTEP_LABELS:
        raise ValueError(f"--multistep-run: {kind!r} is not one of {sorted(MULTISTEP_LABELS)}")
    h = (read_config(stem).get("train") or {}).get("horizon")
    if h is None:
        raise ValueError(f"{stem} was not trained on a multi-step loss (no train.horizon in its config)")
    return f"{MULTISTEP_LABELS[kind]} ({h}-step loss, fine-tuned, {where})", dyn


def _latent_ft(spec: str) -> tuple[str, Any]:
    """``--latent-ft``: "shipped" (verticoder-latent-ft) or a run's checkpoint stem -> (label, Dynamics)."""
    if spec == "shipped":
        return "VertiCoder latent, 20-step loss, backbone fine-tuned (shipped)", vp.models.load_default(
            "verticoder-latent-ft"
        )
    dyn = vp.models.load_dynamics("verticoder-latent-ft", spec)
    return "VertiCoder latent, 20-step loss, backbone fine-tuned (run)", dyn


def multistep(
    data: Path,
    latent: str | None,
    single: str | None,
    n_starts: int,
    seed: int,
    log,
    multistep_runs: list[str] | None = None,
    latent_ft: str | None = None,
) -> tuple[list[dict], dict]:
    from vertiplan.data import WindowDataset
    from vertiplan.models.evaluate import ConstantVelocity, episodes_of, multistep_errors, start_points
    from vertiplan.models.kinematic import KinematicDynamics
    from vertiplan.types import RobotSpec

    test = WindowDataset(data, "test", patches=False)
    eps = episodes_of(test)
    horizons = (1, 5, 10, 20)
    starts = start_points(eps, max(horizons), n_starts, seed=seed)
    robot = test.meta.get("robot")
    forward: dict[str, Any] = {
        "VertiCoder FKD fine-tuned, exact rollout (shipped)": vp.models.load_default(
            "verticoder", dtype="fp32"
        ),
        "VertiCoder latent, 20-step loss, backbone frozen": _latent(latent),
    }
    if latent_ft:
        label, dyn = _latent_ft(latent_ft)
        forward[label] = dyn
    if single:
        forward["VertiCoder latent, 1-step loss"] = _latent(single)
    forward["TAL (1-step loss, shipped)"] = vp.models.load_default("tal")
    forward["E2E-18 slim FKD (1-step loss, shipped)"] = vp.models.load_default("e2e")
    forward["WM-VCT (1-step loss, shipped)"] = vp.models.load_default("wmvct")
    for spec in multistep_runs or []:  # the same models fine-tuned on the unrolled loss, same starts
        label, dyn = _multistep_trained(spec)
        forward[label] = dyn
    forward["kinematic"] = KinematicDynamics(RobotSpec.from_dict(robot) if robot else RobotSpec.v4w())
    forward["constant velocity"] = ConstantVelocity()
    rows = []
    for label, dyn in forward.items():
        t0 = time.perf_counter()
        err = multistep_errors(dyn, eps, starts, horizons)
        row: dict[str, Any] = {"model": label}
        for h in horizons:
            row[f"pos_{h}_m"] = err["pos_m"][h]
        for h in horizons:
            row[f"rot_{h}_deg"] = err["rot_deg"][h]
        row["n_starts"] = err["n"]
        row["eval_s"] = round(time.perf_counter() - t0, 1)
        rows.append(row)
        log(
            f"  {label:50s} pos10 {row['pos_10_m']:.3f} m, pos20 {row['pos_20_m']:.3f} m, "
            f"rot20 {row['rot_20_deg']:.1f} deg"
        )
    return rows, {"data": str(data), "n_starts": len(starts), "episodes": len(eps), "seed": seed}


CLOSED_CONFIGS = {
    "latent256": ("verticoder-latent-mppi", dict(K=256, H=20)),
    "latent128": ("verticoder-latent-mppi", dict(K=128, H=20)),
    "exact128": ("verticoder-mppi", dict(K=128, H=20)),
}
"""Closed-loop configurations (``--closed``): the latent pipeline at its real-time K = 256 and at the
exact pipeline's K = 128 (the non-quick setting of benchmarks/planning.py), and the exact one."""


def closed_loop(
    latent: str | None,
    quick: bool,
    log,
    terrain_params: dict,
    seeds: list[int],
    max_time: float,
    which: list[str] | tuple[str, ...] = tuple(CLOSED_CONFIGS),
) -> tuple[list[dict], dict]:
    from vertiplan.planners.pipelines import make_planner
    from vertiplan.sim.episode import run_episode

    if quick:
        seeds, max_time = seeds[:1], 3.0
    configs = [CLOSED_CONFIGS[c] for c in which]
    if quick:  # a smoke run of the section: small K and H for every pipeline
        configs = [(name, dict(K=32, H=10)) for name in dict.fromkeys(n for n, _ in configs)]
    rows = []
    for name, kw in configs:
        for s in seeds:
            m = vp.terrain.generate("rock_testbed", seed=s, **terrain_params)
            sim = vp.sim.Simulator(m, seed=s)
            dyn = _latent(latent) if name.startswith("verticoder-latent") else None
            pl = make_planner(name, map=m, seed=s, dynamics=dyn, **kw)
            t0 = time.perf_counter()
            r = run_episode(sim, pl, GOAL, max_time=max_time, seed=s, start=START)
            rows.append(
                {
                    "pipeline": name,
                    "K": kw["K"],
                    "H": kw["H"],
                    "seed": s,
                    **episode_columns(r),
                    "mean_plan_ms": float(np.mean(r.plan_seconds)) * 1e3
                    if len(r.plan_seconds)
                    else float("nan"),
                    "wall_s": round(time.perf_counter() - t0, 1),
                }
            )
            log(
                f"  {name} K={kw['K']} seed {s}: {r.reason} in {r.time:.1f} s (x={r.poses[-1][0]:.2f}), "
                f"{rows[-1]['mean_plan_ms']:.0f} ms/plan"
            )
    return rows, {
        "seeds": seeds,
        "max_time": max_time,
        "terrain_params": terrain_params,
        "configs": list(which),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, help="dataset folder (its test split) for the multistep section")
    ap.add_argument("--latent", help="latent checkpoint stem (default: the shipped verticoder-latent)")
    ap.add_argument("--single-step", help="a latent checkpoint trained with --horizon 1, for its row")
    ap.add_argument(
        "--latent-ft",
        help="multistep: the backbone-fine-tuned latent model for its row: 'shipped' "
        "(verticoder-latent-ft) or a run's checkpoint stem (verticoder-latent --finetune)",
    )
    ap.add_argument(
        "--multistep-run",
        action="append",
        help="multistep: a forward model trained with --horizon, for its row: KIND=STEM (a run, e.g. "
        "tal=runs/tal_h20/model) or a shipped name (tal-ms); repeatable",
    )
    ap.add_argument("--sections", nargs="+", choices=SECTIONS, default=list(SECTIONS))
    ap.add_argument("--n-starts", type=int, default=150)
    ap.add_argument("--seeds", default="100,101,102,103", help="closed loop: rock testbed seeds")
    ap.add_argument("--max-time", type=float, default=20.0, help="closed loop: simulated seconds")
    ap.add_argument("--terrain-params", default="{}", help="closed loop: rock_testbed options (JSON)")
    ap.add_argument("--closed", nargs="+", choices=list(CLOSED_CONFIGS), default=list(CLOSED_CONFIGS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", type=Path, help="results folder (default benchmarks/results)")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)

    base = {"latent": a.latent or "shipped", "torch_threads": torch.get_num_threads(), "quick": a.quick}
    if "throughput" in a.sections:
        rows, meta = throughput(a.latent, a.quick, log)

        def plot(ax, rows):
            ks = sorted({r["K"] for r in rows})
            names = list(dict.fromkeys(r["model"] for r in rows))
            w = 0.8 / len(names)
            for i, n in enumerate(names):
                ax.bar(
                    [j + i * w for j in range(len(ks))],
                    [
                        next(
                            (r["sample_steps_per_cpu_s"] for r in rows if r["model"] == n and r["K"] == k), 0
                        )
                        for k in ks
                    ],
                    w,
                    label=n,
                )
            ax.set_xticks([j + 0.4 - w / 2 for j in range(len(ks))], [f"K={k}" for k in ks])
            ax.set_yscale("log")
            ax.set_ylabel("sample-steps per CPU-second (H=20)")
            ax.legend(fontsize=7)

        p = write_results(
            "latent_throughput",
            rows,
            "Rollout throughput, latent vs exact VertiCoder vs TAL",
            plot,
            meta={**base, **meta},
            out_dir=a.out,
            notes="One run, same machine, 1 torch thread; throughput per process CPU-second (the machine "
            "is shared: wall time is also given); x_exact_* = ratio to the exact rollout at K=256, "
            "x_tal = ratio to TAL at the same K, all in this run.",
        )
        log(f"throughput: {p['md']}")
    if "plan" in a.sections:
        rows, meta = plan_time(a.latent, a.quick, log)

        def plot(ax, rows):
            ax.barh([r["pipeline"] for r in rows], [r["plan_cpu_ms"] for r in rows])
            ax.set_xscale("log")
            ax.set_xlabel("CPU-ms per plan")

        p = write_results(
            "latent_plan",
            rows,
            "Plan time per call (median process CPU time and wall, 1 torch thread)",
            plot,
            meta={**base, **meta},
            out_dir=a.out,
        )
        log(f"plan: {p['md']}")
    if "multistep" in a.sections and a.data is None and a.quick:
        log("multistep: skipped (needs --data, a dataset folder with a test split)")
    elif "multistep" in a.sections:
        if a.data is None:
            ap.error("--data is required for the multistep section")
        rows, meta = multistep(
            a.data,
            a.latent,
            a.single_step,
            8 if a.quick else a.n_starts,
            a.seed,
            log,
            a.multistep_run,
            a.latent_ft,
        )

        def plot(ax, rows):
            hs = (1, 5, 10, 20)
            for r in rows:
                ax.plot(hs, [max(r[f"pos_{h}_m"], 1e-5) for h in hs], "o-", label=r["model"])
            ax.set_yscale("log")
            ax.set_xlabel("steps (0.1 s)")
            ax.set_ylabel("mean position error (m)")
            ax.legend(fontsize=7)

        p = write_results(
            "latent_multistep",
            rows,
            "Multi-step FKD error on held-out episodes (recorded actions)",
            plot,
            meta={**base, **meta},
            out_dir=a.out,
            notes="Protocol of benchmarks/models.py (same start points for every row).",
        )
        log(f"multistep: {p['md']}")
    if "closed" in a.sections:
        seeds = [int(s) for s in a.seeds.split(",")]
        rows, meta = closed_loop(
            a.latent, a.quick, log, json.loads(a.terrain_params), seeds, a.max_time, a.closed
        )

        def plot(ax, rows):
            names = list(dict.fromkeys(f"{r['pipeline']} K={r['K']}" for r in rows))
            ax.bar(
                names,
                [np.mean([r["success"] for r in rows if f"{r['pipeline']} K={r['K']}" == n]) for n in names],
            )
            ax.set_ylabel("success rate")
            ax.tick_params(axis="x", labelsize=6)

        p = write_results(
            "latent_closed_loop",
            rows,
            "Closed loop on held-out rock testbeds (lockstep)",
            plot,
            meta={**base, **meta},
            out_dir=a.out,
        )
        log(f"closed loop: {p['md']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
