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


def _sphere_tyres(model) -> None:
    """Tyres as spheres of the wheel radius (cheaper native CCD: a point core, no EPA)."""
    import mujoco

    for n in ("fl", "fr", "rl", "rr"):
        g = model.geom(f"tyre_{n}")
        r = float(g.size[0])
        g.type = mujoco.mjtGeom.mjGEOM_SPHERE
        g.size[:] = [r, 0.0, 0.0]
        model.geom_rbound[g.id] = r


def _libccd(model) -> None:
    import mujoco

    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_NATIVECCD)


def _elliptic(model) -> None:
    import mujoco

    model.opt.cone = int(mujoco.mjtCone.mjCONE_ELLIPTIC)


def _ccd_iterations_10(model) -> None:
    model.opt.ccd_iterations = 10


def _no_shell(model) -> None:
    """Chassis collisions off: not a lever (the robot cannot high-centre), the upper bound of one."""
    for i in range(model.ngeom):
        if model.geom(i).name.startswith("chassis"):
            model.geom_contype[i] = 0
            model.geom_conaffinity[i] = 0


VARIANTS: dict[str, dict] = {
    "before": {"kw": {"collision_resolution": None}},
    "after": {"kw": {}},
    "ellipsoid tyres (rejected)": {"kw": {"tyre_shape": "ellipsoid"}, "rock_only": True},
    "sphere tyres (rejected)": {"kw": {}, "edit": _sphere_tyres, "rock_only": True},
    "physics_dt 4 ms (rejected)": {"kw": {"physics_dt": 0.004}, "rock_only": True},
    "libccd MPR (no gain)": {"kw": {}, "edit": _libccd, "rock_only": True},
    "ccd_iterations 10 (no gain)": {"kw": {}, "edit": _ccd_iterations_10, "rock_only": True},
    "elliptic cone (slower)": {"kw": {}, "edit": _elliptic, "rock_only": True},
    "no chassis collision (bound)": {"kw": {}, "edit": _no_shell, "rock_only": True},
}
"""Simulator settings compared in one run. "before" collides against the map at its own resolution
(the simulator up to 2026-12-16), "after" is the default (2 cm collision hfield). The others are the
levers measured for issue 12's 3x target on top of "after" (``edit`` changes the compiled model):
each rejected one fails physical tests in tests/test_sim.py (README, "Terrain, simulator,
collection"); "no chassis collision" is no lever at all but bounds what any chassis-collision lever
(cheaper shell shape, colliding only near the ground) could gain."""


def _make_sim(m: vp.ElevationMap, seed: int, spec: dict) -> Simulator:
    sim = Simulator(m, seed=seed, **spec.get("kw", {}))
    if spec.get("edit") is not None:
        spec["edit"](sim.model)
    return sim


def bench_timers(m: vp.ElevationMap, seconds: float, seed: int, spec: dict) -> dict:
    """MuJoCo's own timers (mjTIMER_*) over ``seconds`` of the weaving drive: microseconds per
    physics step in the step, in narrow-phase collision and in the constraint solver. The timer
    callback is Python's ``time.perf_counter``, which adds its own cost to each timed section, so
    the shares are what to compare, not the absolute microseconds."""
    import mujoco

    sim = _make_sim(m, seed, spec)
    x0, x1, y0, y1 = m.bounds
    start = (x0 + 0.4, 0.5 * (y0 + y1), 0.0)
    sim.reset(start)
    for t in sim.data.timer:
        t.duration, t.number = 0.0, 0
    mujoco.set_mjcb_time(time.perf_counter)
    try:
        for k in range(int(round(seconds / vp.DT))):
            if sim.failure is not None:
                sim.reset(start)
            sim.step(np.array([0.5, math.sin(0.07 * k)]))
    finally:
        mujoco.set_mjcb_time(None)
    T = mujoco.mjtTimer
    n = max(1, sim.data.timer[T.mjTIMER_STEP].number)

    def us(t: int) -> float:
        return 1e6 * sim.data.timer[t].duration / n

    step = us(T.mjTIMER_STEP)
    return {
        "timer_step_us": round(step, 1),
        "timer_narrow_us": round(us(T.mjTIMER_COL_NARROW), 1),
        "timer_constraint_us": round(us(T.mjTIMER_CONSTRAINT), 1),
        "narrow_share": round(us(T.mjTIMER_COL_NARROW) / step, 3) if step > 0 else float("nan"),
    }


def bench_stepping(m: vp.ElevationMap, seconds: float, seed: int, spec: dict | None = None) -> dict:
    """Drive for ``seconds`` of simulated time with the settings ``spec`` (a ``VARIANTS`` value;
    default: the default simulator); return timing numbers."""
    sim = _make_sim(m, seed, spec or {})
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


def tall_rock_spin_probe(seed: int = 0) -> dict:
    """How often the wheel-spin assertion of tests/test_sim.py's tall-steep-rock test holds under
    perturbations that should not matter (tyre friction x 0.995 ... 1.005, start y +-2 mm), on the
    unchanged default physics. The rear wheels stick-slip while the robot is stuck, so the speed
    sampled on the step "stuck" is declared is close to a coin toss: any change to the contact
    physics can flip that assertion whether or not the physics got worse. Returns pass counts."""
    res = 0.02
    x = (np.arange(150) + 0.5) * res
    y = (np.arange(60) + 0.5) * res
    X, Y = np.meshgrid(x, y, indexing="ij")
    d = np.hypot((X - 1.5) / 0.2, (Y - 0.6) / 0.5)
    m = vp.ElevationMap(0.30 * np.sqrt(np.clip(1.0 - d**2, 0.0, 1.0)), res)
    out = {}
    cases = [(f, 0.6) for f in (0.995, 0.999, 1.0, 1.001, 1.005)]
    cases += [(1.0, y0) for y0 in (0.598, 0.599, 0.601, 0.602)]
    for shape in ("ellipsoid", "capsules"):
        passed, speeds = 0, []
        for fr, y0 in cases:
            sim = Simulator(m, robot=vp.RobotSpec(friction=fr), seed=seed, chassis_shape=shape)
            sim.reset((0.6, y0, 0.0))
            for _ in range(80):
                if sim.failure is not None:
                    break
                sim.step(np.array([1.0, 0.0]))
            w = min(float(sim.data.qvel[sim.model.joint(f"wheel_{n}").dofadr[0]]) for n in ("rl", "rr"))
            speeds.append(round(w, 1))
            w_cmd = sim.robot.max_speed / sim.robot.wheel_radius
            passed += int(sim.failure == "stuck" and 3.0 <= sim.time <= 6.0 and w > 0.5 * w_cmd)
        out[shape] = {"passed": passed, "cases": len(cases), "rear_wheel_speed_rad_s": speeds}
        print(f"tall-rock wheel-spin assertion, {shape} chassis: {passed}/{len(cases)} runs pass", flush=True)
    return out


def _stepping_row(m: vp.ElevationMap, desc: str, secs: float, seed: int, variant: str, spec: dict) -> dict:
    r = bench_stepping(m, secs, seed, spec)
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
        for variant, spec in VARIANTS.items():
            if spec.get("rock_only") and name != "rock_testbed":
                continue
            r = _stepping_row(m, desc, secs, seed, variant, spec)
            if name == "rock_testbed":
                r.update(bench_timers(m, secs / 4, seed, spec))
            rows.append(r)
        base = next(r for r in rows if r["terrain"] == desc and r["variant"] == "before")
        after = next(r for r in rows if r["terrain"] == desc and r["variant"] == "after")
        speedups[desc] = round(base["ms_per_control_step_cpu"] / after["ms_per_control_step_cpu"], 2)
        for r in rows:
            if r["terrain"] == desc:
                r["x_before"] = round(base["ms_per_control_step_cpu"] / r["ms_per_control_step_cpu"], 2)
        print(f"{desc:36s} speed-up after/before {speedups[desc]:.2f}x (CPU time)", flush=True)
    probe = None if quick else tall_rock_spin_probe(seed)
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
        'x_before = CPU time per control step of "before" / this row\'s (same terrain, same run). '
        "timer_* = MuJoCo's own timers (mjTIMER_STEP, COL_NARROW, CONSTRAINT) in us per 2 ms physics "
        "step on a quarter-length run; the Python timer callback inflates them, compare the shares. "
        'Levers marked rejected fail physical tests in tests/test_sim.py; "no chassis collision" '
        "bounds any chassis-collision lever.\n\n"
        + (
            "Tall-rock wheel-spin assertion on the unchanged physics under harmless perturbations "
            "(friction x 0.995-1.005, start y +-2 mm): "
            + ", ".join(f"{k} chassis {v['passed']}/{v['cases']} pass" for k, v in probe.items())
            + ".\n\n"
            if probe
            else ""
        )
        + "Oracle `Simulator.rollout` (mujoco.rollout, K sequences x H control steps from one state):\n\n"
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
    meta["tall_rock_spin_probe"] = probe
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
