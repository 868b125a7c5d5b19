"""Episodes: one task with one pipeline in a fresh simulator, and the resumable, parallel suite run."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vertiplan.bench.records import append_record, read_records, warn_records
from vertiplan.bench.suite import Task, build_task
from vertiplan.executors import make_executor
from vertiplan.machine import isa_tag
from vertiplan.planners import make_planner
from vertiplan.sim import Simulator, run_episode
from vertiplan.types import ElevationMap


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode to run: a task, a pipeline name, its settings (e.g. K, H), a seed and a latency."""

    task: Task
    pipeline: str
    settings: dict[str, Any] = field(default_factory=dict)
    seed: int = 0
    latency: str = "lockstep"
    speedup: float = 1.0
    config: str = ""
    """Name of the settings row (e.g. "K64-H15"); part of the record key."""

    @property
    def key(self) -> str:
        return f"{self.task.id}|{self.pipeline}|{self.config}|{self.latency}|{self.speedup:g}|{self.seed}"


def _make(spec: EpisodeSpec, sim: Any, seen: ElevationMap) -> Any:
    kw = dict(spec.settings) if spec.pipeline.endswith(("-mppi", "-bc")) else {}
    if spec.pipeline == "oracle-mppi":
        return make_planner(spec.pipeline, sim=sim, seed=spec.seed, **kw)  # plans on the true map
    return make_planner(spec.pipeline, map=seen, seed=spec.seed, sim=sim, **kw)


def run_one(spec: EpisodeSpec, threads: int = 1) -> dict[str, Any]:
    """Run one episode in a fresh simulator; return its record (JSON-ready, no arrays)."""
    torch.set_num_threads(threads)
    cpu0 = time.process_time()
    world, seen, start, goal = build_task(spec.task)
    sim = Simulator(world, seed=spec.seed, n_threads=threads)
    planner = _make(spec, sim, seen)
    res = run_episode(
        sim,
        planner,
        goal,
        max_time=spec.task.max_time,
        seed=spec.seed,
        start=start,
        latency=spec.latency,
        speedup=spec.speedup,
    )
    roll, pitch = np.abs(res.poses[:, 3]), np.abs(res.poses[:, 4])
    ps = np.asarray(res.plan_seconds)
    step = max(1, len(res.poses) // 100)
    return {
        "key": spec.key,
        "task": spec.task.id,
        "level": spec.task.level,
        "pipeline": spec.pipeline,
        "config": spec.config,
        "settings": spec.settings,
        "latency": spec.latency,
        "speedup": spec.speedup,
        "seed": spec.seed,
        "success": bool(res.success),
        "reason": res.reason,
        "time": round(res.time, 3),
        "path_length": round(res.path_length, 4),
        "final_distance": round(res.final_distance, 4),
        "mean_abs_roll": float(roll.mean()),
        "var_abs_roll": float(roll.var()),
        "max_abs_roll": float(roll.max()),
        "mean_abs_pitch": float(pitch.mean()),
        "var_abs_pitch": float(pitch.var()),
        "max_abs_pitch": float(pitch.max()),
        "plan_p50_ms": float(1e3 * np.percentile(ps, 50)) if len(ps) else 0.0,
        "plan_p95_ms": float(1e3 * np.percentile(ps, 95)) if len(ps) else 0.0,
        "plan_calls": len(ps),
        "wall_s": round(res.wall_time, 2),
        "cpu_s": round(time.process_time() - cpu0, 2),
        "isa": isa_tag(),  # outcomes are bit-reproducible per seed on machines of one ISA tag
        "path_xy": np.round(res.poses[::step, :2], 3).tolist(),
        # the executed trajectory, every 0.1 s step: poses (T + 1, 6) x y z roll pitch yaw (m, rad),
        # actions (T, 2) throttle steering; actions[k] was applied at poses[k] (the dataset convention).
        # Actions stay exact: a successful episode's actions are a certificate (replayed bit for bit).
        "poses": np.round(res.poses, 4).tolist(),
        "actions": np.asarray(res.actions, dtype=np.float64).tolist(),
        "plan_ms": np.round(1e3 * ps, 1).tolist(),
    }


OUTCOME_FIELDS = ("success", "reason", "time", "path_length", "final_distance", "path_xy", "poses", "actions")
"""Record fields that depend only on the physics and the planner (not on wall time) in lockstep mode."""


def _run_spec_dict(spec_dict: dict[str, Any]) -> dict[str, Any]:
    return run_one(_spec_from_dict(spec_dict))


def _spec_to_dict(spec: EpisodeSpec) -> dict[str, Any]:
    return {**asdict(spec), "task": asdict(spec.task)}


def _spec_from_dict(d: dict[str, Any]) -> EpisodeSpec:
    return EpisodeSpec(**{**d, "task": Task.from_dict(d["task"])})


def run_suite(
    specs: list[EpisodeSpec],
    out: str | Path,
    workers: int = 1,
    executor: str = "process",
    ray_address: str | None = None,
    log: Callable[[str], None] | None = print,
    warn: Callable[[str], None] | None = warn_records,
) -> list[dict[str, Any]]:
    """Run every spec whose key is not yet in ``out`` (JSON lines); append each record as it ends.

    ``executor``: "process" (a local process pool of ``workers``; 1 = in this process) or "ray"
    (Ray tasks, ``ray.init(address=ray_address)``; None starts a local instance with ``workers``
    CPUs). Only this process writes ``out``. Returns all records in ``out`` afterwards. ``warn``: see
    :func:`read_records`. Ctrl-C (KeyboardInterrupt) stops the workers; the records so far stay.
    """
    if executor not in ("process", "ray"):
        raise ValueError(f"executor must be 'process' or 'ray', got {executor!r}")
    if int(workers) < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    keys = [s.key for s in specs]
    if len(set(keys)) != len(keys):
        raise ValueError("duplicate episode specs")
    done = {r["key"] for r in read_records(out, warn=warn)}
    todo = [s for s in specs if s.key not in done]
    if log:
        log(
            f"closed-loop: {len(specs)} episodes, {len(specs) - len(todo)} already in {out}, "
            f"{len(todo)} to run"
        )
    for i, rec in enumerate(_execute(todo, int(workers), executor, ray_address)):
        append_record(out, rec, warn=warn)
        if log:
            log(
                f"[{i + 1}/{len(todo)}] {rec['key']}: {rec['reason']} t={rec['time']:.1f}s "
                f"plan p50 {rec['plan_p50_ms']:.0f} ms"
            )
    return read_records(out, warn=warn)


def _execute(todo: list[EpisodeSpec], workers: int, executor: str, ray_address: str | None) -> Iterator[dict]:
    """Each record as its episode ends, on the shared executor (:mod:`vertiplan.executors`)."""
    if not todo:
        return

    with make_executor(executor, workers, ray_address=ray_address) as ex:
        pending = [ex.submit(_run_spec_dict, _spec_to_dict(s)) for s in todo]
        try:
            while pending:
                finished, pending = ex.wait(pending)
                for h in finished:
                    yield ex.result(h)
        finally:
            ex.cancel(pending)
