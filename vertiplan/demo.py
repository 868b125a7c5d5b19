"""The demo (`vertiplan demo`): plan across a generated rock testbed, closed loop in the MuJoCo simulator.

    vertiplan demo                                   # verticoder-latent-mppi, shipped weights, real time
    vertiplan demo --planner verticoder-mppi         # the exact VertiCoder rollout (seconds a plan)
    vertiplan demo --planner kinematic-mppi --seed 1 --out demo.rrd
    rerun demo.rrd                                   # open the recording (viewer ships with rerun-sdk)

Generates the terrain (``--terrain``, seeded by ``--seed``), resets the simulator at one end
(x = x_min + 0.3 m, mid-width, heading +x; (0.3, 0.65) on the 3.1 x 1.3 m rock testbed), drives the
planner to the other end (x = x_max - 0.3 m: (2.8, 0.65)) until the goal, a failure (rollover, stuck,
off the map) or ``--max-time`` simulated seconds, prints a summary and writes a rerun recording.

The demo runs in real time by default (``latency="real"``, :func:`vertiplan.sim.run_episode`): the
simulated robot keeps executing the previous plan while the planner thinks, as on a robot, so a
planner slower than the 10 Hz control rate drives on stale plans; the summary prints the plan rate
against that control rate. ``latency="lockstep"`` (``--latency lockstep``) makes the world wait.

The same as a function: :func:`run_demo`.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from vertiplan.bag_writer import BagRecorder
from vertiplan.planners.pipelines import MPPI_PIPELINES, make_planner, mppi_budget
from vertiplan.planners.trackers import GlobalTracker
from vertiplan.sim import Simulator, run_episode
from vertiplan.terrain import GENERATORS, generate
from vertiplan.types import DT, Goal

DEFAULT_PLANNER = "verticoder-latent-mppi"
"""The demo's pipeline: VertiCoder's context token once per plan, a GRU unrolls the K samples. It plans
the same model as ``verticoder-mppi`` (the exact rollout, ~2.3 s a plan on a 2-core CPU) in ~70 ms."""
DEFAULT_LATENCY = "real"
"""The demo's :func:`vertiplan.sim.run_episode` latency mode: the world does not wait for the planner."""
# Per-pipeline sample budget: a learned model's rollout costs one transformer/CNN call per horizon step
# for all K samples, so learned pipelines get fewer samples to finish in minutes on a small CPU.
# oracle-mppi rolls MuJoCo itself out (K x H physics steps x 50 substeps per plan): seconds per plan.
# verticoder-latent-mppi took the learned budget, K = 64, through round 3: on a 2-core Xeon K = 128
# cost about the same (72 ms a plan: a fixed per-step cost dominates), but on a 2-core AVX2-only EPYC
# (fp32, no native bf16) K = 128 took 110 ms, missed the 100 ms control step and the demo rolled over
# in the rocks at 1.7 s; K = 64 planned in 84 ms there and reached the goal in real time. The round-4
# cell reads a 2 cm patch through convolutions: 1.28-1.34x the plan time of the round-3 cell at
# K 64 / 48 (interleaved, one thread, Zen 5), ~110 ms at K 64 on that AVX2 CPU by the same ratio;
# K = 48 plans as round 3's K = 64 did.
DEMO_BUDGET = {
    "kinematic-mppi": dict(K=128, H=20),
    "oracle-mppi": dict(K=16, H=10),
    "verticoder-latent-mppi": dict(K=48, H=20),
}
LEARNED_BUDGET = dict(K=64, H=20)
CONTROL_RATE_HZ = 1.0 / DT
"""The rate (Hz) a planner must keep up with to plan every control step."""


def demo_endpoints(m: Any, margin: float = 0.3) -> tuple[tuple[float, float, float], Goal]:
    """Start pose (x, y, yaw) and goal for driving the length of map ``m`` (along +x, mid-width)."""
    x0, x1, y0, y1 = m.bounds
    if x1 - x0 <= 2 * margin + 0.5:
        raise ValueError(f"map is too short ({x1 - x0:.2f} m along x) for a demo drive")
    yc = 0.5 * (y0 + y1)
    return (x0 + margin, yc, 0.0), Goal(x1 - margin, yc)


class _Progress:
    """Episode logger: forwards to an optional RerunLogger (and the loggers in ``also``, e.g. a
    :class:`vertiplan.bag_writer.BagRecorder`) and advances a tqdm bar over sim time."""

    def __init__(self, rerun_logger: Any, max_time: float, enabled: bool = True, also: tuple = ()) -> None:
        self.viz = rerun_logger
        self.also = tuple(also)
        self.bar = tqdm(
            total=round(max_time, 1),
            unit="s",
            desc="sim time",
            bar_format="{desc}: {n:.1f}/{total:.1f} s |{bar}| {elapsed} wall{postfix}",
            mininterval=1.0,
            disable=not enabled,
            file=sys.stderr,
        )

    def log_step(self, sim: Any, state: Any, plan: Any, goal: Goal) -> None:
        if self.viz is not None:
            self.viz.log_step(sim, state, plan, goal)
        for lg in self.also:
            lg.log_step(sim, state, plan, goal)
        d = math.hypot(state.pose[0] - goal.x, state.pose[1] - goal.y)
        ms = 1e3 * plan.info.seconds.total
        self.bar.set_postfix_str(f"{d:.2f} m to goal, plan {ms:.0f} ms", refresh=False)
        # set n (sim seconds after this step) rather than summing increments: no float drift past total
        self.bar.n = min(self.bar.total, round(state.time + DT, 1))
        self.bar.update(0)  # redraws at most every mininterval

    def log_result(self, result: Any) -> None:
        if self.viz is not None:
            self.viz.log_result(result)
        for lg in self.also:
            lg.log_result(result)
        self.bar.close()


def demo_budget(planner: str, K: int | None = None, H: int | None = None) -> dict[str, int]:
    """The demo's MPPI budget {"K", "H"} for ``planner`` (:data:`DEMO_BUDGET`, else
    :data:`LEARNED_BUDGET`), with ``K`` / ``H`` when given (ValueError for a non-MPPI pipeline)."""
    return {**DEMO_BUDGET.get(planner, LEARNED_BUDGET), **mppi_budget(planner, K, H)}


def run_demo(
    planner: str = DEFAULT_PLANNER,
    seed: int = 0,
    out: str | Path | None = "demo.rrd",
    max_time: float = 40.0,
    terrain: str = "rock_testbed",
    K: int | None = None,
    H: int | None = None,
    top_n: int | None = 32,
    all_rollouts: bool = False,
    spawn: bool = False,
    device: str = "cpu",
    progress: bool = True,
    dynamics: Any = None,
    bag: str | Path | None = None,
    latency: str = DEFAULT_LATENCY,
) -> Any:
    """Run the demo episode; returns the :class:`vertiplan.sim.EpisodeResult` (``info["rrd"]`` = path).

    Args:
        planner: pipeline name (:func:`vertiplan.planners.list_planners`).
        seed: seeds the terrain, the simulator and the planner.
        out: .rrd file to write (None: no recording unless ``spawn``).
        max_time: simulated seconds before the episode times out.
        terrain: generator name (:data:`vertiplan.terrain.GENERATORS`).
        K, H: MPPI samples / horizon (default per pipeline: :data:`DEMO_BUDGET`, else K=64, H=20).
        top_n: rollouts logged per step (lowest cost first); ``all_rollouts`` logs all K.
        spawn: stream to a live rerun viewer as well.
        dynamics: replaces the pipeline's dynamics (e.g. your own trained model, see
            :func:`vertiplan.planners.pipelines.learned_dynamics`).
        bag: also write the run as a robot's bag (.bag, .db3, .mcap;
            :class:`vertiplan.bag_writer.BagRecorder`); ``info["bag_messages"]`` counts what it holds.
        latency: "real" (default: the robot drives on while the planner thinks) or "lockstep" (the
            simulator waits for every plan: same seed, same episode).
    Raises:
        ValueError (PipelineUnavailable for missing weights) on bad settings.
    """
    _check_demo_args(terrain, max_time, out)
    budget = demo_budget(planner, K, H)
    m = generate(terrain, seed=seed)
    start, goal = demo_endpoints(m)
    sim = Simulator(m, seed=seed)
    sim.reset(start)
    kw: dict[str, Any] = dict(device=device, dynamics=dynamics)
    if planner in MPPI_PIPELINES:
        kw.update(budget, return_rollouts=True, n_rollouts=budget["K"] if all_rollouts else (top_n or 32))
    if planner == "oracle-mppi":
        kw["sim"] = sim
    pl = make_planner(planner, map=m, seed=seed, **kw)
    recorder = _bag_recorder(bag, sim)
    viz = None
    if out is not None or spawn:
        from vertiplan.viz import RerunLogger  # lazy: imports rerun (~0.5 s); only when recording

        try:
            viz = RerunLogger(
                out,
                map=m,
                spawn=spawn,
                top_n=None if all_rollouts else top_n,
                robot=sim.robot,
                recording_id=f"vertiplan-demo-{planner}-{terrain}-seed{seed}",
                # ompl-* pipelines: their traversability map as a layer on the terrain
                traversability=pl.global_planner.trav if isinstance(pl, GlobalTracker) else None,
            )
        except BaseException:
            if recorder is not None:
                recorder.abort()
            raise
    result = _drive(sim, pl, goal, max_time, seed, latency, viz, recorder, progress)
    result.info.update(
        planner=planner,
        terrain=terrain,
        seed=seed,
        start=start,
        rrd=None if out is None else str(out),
        **budget,
    )
    return result


def _bag_recorder(bag: str | Path | None, sim: Simulator) -> Any:
    """The bag recorder for ``bag`` (None: none), opened before the recording so that a bad --bag is
    refused before anything is written."""
    if bag is None:
        return None
    return BagRecorder(bag, robot=sim.robot)


def _check_demo_args(terrain: str, max_time: float, out: str | Path | None) -> None:
    """ValueError naming the first bad demo argument (before any work starts)."""
    if terrain not in GENERATORS:
        raise ValueError(f"unknown terrain {terrain!r}; choose one of {', '.join(GENERATORS)}")
    if not (math.isfinite(max_time) and max_time > 0):
        raise ValueError(f"max_time must be a positive number of seconds, got {max_time}")
    if out is not None and Path(out).suffix != ".rrd":
        raise ValueError(f"--out must be an .rrd file, got {str(out)!r}")


def _drive(
    sim: Simulator,
    pl: Any,
    goal: Goal,
    max_time: float,
    seed: int,
    latency: str,
    viz: Any,
    recorder: Any,
    progress: bool,
) -> Any:
    """The episode, logged to ``viz`` (or None; a failed run keeps an earlier recording at its path)
    and to the bag ``recorder`` (or None; removed if the run fails: no half-written bag);
    ``info["bag"]`` / ``info["bag_messages"]`` when a bag was written."""
    logger = _Progress(viz, max_time, enabled=progress, also=() if recorder is None else (recorder,))
    try:
        result = run_episode(sim, pl, goal, max_time=max_time, seed=seed, logger=logger, latency=latency)
    except BaseException:
        if recorder is not None:
            recorder.abort()  # no half-written bag
        if viz is not None:
            viz.abort()  # no half-written recording: an earlier one at ``out`` stays as it was
        raise
    finally:
        logger.bar.close()
        if viz is not None:
            viz.close()
    if recorder is not None:
        recorder.close()
        result.info.update(bag=str(recorder.path), bag_messages=dict(recorder.counts))
    return result


def plan_rate_line(plan_seconds: Any, latency: str | None = None, steps_per_plan: Any = None) -> str:
    """``plan rate:`` line of the summary: plans per wall second (1 / mean plan time) against the
    10 Hz control rate; ``plan_seconds`` (N,) wall seconds per plan; ``steps_per_plan`` (N,) the
    control steps each plan took in ``latency="real"`` (1 = ready within its control step)."""
    ps = np.asarray(plan_seconds, dtype=np.float64)
    if len(ps) == 0 or not np.all(np.isfinite(ps)) or ps.mean() <= 0:
        return "plan rate:     - (no plans)"
    rate = 1.0 / ps.mean()
    verdict = "fast enough" if rate >= CONTROL_RATE_HZ else f"{CONTROL_RATE_HZ / rate:.1f}x too slow"
    line = f"plan rate:     {rate:.1f} Hz vs the {CONTROL_RATE_HZ:.0f} Hz control rate ({verdict}"
    if steps_per_plan is not None and len(steps_per_plan):
        n = np.asarray(steps_per_plan)
        line += f"; {int((n == 1).sum())} of {len(n)} plans ready within one control step"
    return line + (f", latency {latency})" if latency else ")")


def format_summary(result: Any) -> str:
    """Human-readable multi-line summary of a demo episode."""
    i = result.info
    ps = np.asarray(result.plan_seconds) * 1e3
    failure = result.reason if result.reason in ("rollover", "stuck", "off_map") else "none"
    lines = [
        f"planner:       {i.get('planner')}"
        + (f" (K={i['K']}, H={i['H']})" if str(i.get("planner", "")).endswith("-mppi") else ""),
        f"terrain:       {i.get('terrain')} seed {i.get('seed')}, "
        f"start {tuple(round(v, 2) for v in i['start'])} -> goal ({result.goal.x:.2f}, {result.goal.y:.2f})",
        f"success:       {'yes' if result.success else 'no'} (reason: {result.reason})",
        f"time:          {result.time:.1f} s simulated, {result.wall_time:.1f} s wall",
        f"rollover/stuck: {failure}",
        f"final distance: {result.final_distance:.2f} m to goal, path {result.path_length:.2f} m",
        f"mean |roll|:   {math.degrees(result.mean_abs_roll):.1f} deg "
        f"(max {math.degrees(result.max_abs_roll):.1f})",
        f"mean |pitch|:  {math.degrees(result.mean_abs_pitch):.1f} deg "
        f"(max {math.degrees(result.max_abs_pitch):.1f})",
        f"plan time:     mean {ps.mean() if len(ps) else 0:.1f} ms, max {ps.max() if len(ps) else 0:.1f} ms"
        f" over {len(ps)} {'plans' if i.get('latency') == 'real' else 'steps'}",
        plan_rate_line(result.plan_seconds, i.get("latency"), i.get("steps_per_plan")),
    ]
    return "\n".join(lines)
