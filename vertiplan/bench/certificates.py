"""Physics certificates: a primitive search in MuJoCo finds a run that reaches the goal; replay checks it."""

from __future__ import annotations

import heapq
import math
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from vertiplan.bench.records import read_records
from vertiplan.bench.suite import Task, build_task
from vertiplan.machine import isa_tag
from vertiplan.sim import Simulator
from vertiplan.types import DT


class _Snapshot:
    """Everything a :class:`~vertiplan.sim.Simulator` needs to continue an episode from here."""

    def __init__(self, sim: Any) -> None:
        self.phys = sim.get_physics_state()
        self.steps = sim._steps
        self.state = sim.state
        self.failure = sim.failure
        self.xy = list(sim._recent_xy)
        self.thr = list(sim._recent_thr)

    def restore(self, sim: Any) -> None:
        sim.set_physics_state(self.phys)
        sim._steps = self.steps
        sim.state = self.state
        sim.failure = self.failure
        sim._recent_xy.clear()
        sim._recent_xy.extend(self.xy)
        sim._recent_thr.clear()
        sim._recent_thr.extend(self.thr)


PRIMITIVES = tuple((thr, st) for thr in (0.6, 0.35) for st in (-1.0, -0.5, 0.0, 0.5, 1.0)) + ((-0.4, 0.0),)
"""(throttle, steering) motion primitives of :func:`certify`, each held for PRIMITIVE_STEPS steps."""
PRIMITIVE_STEPS = 5


def certify(task: Task, budget: int = 300, seed: int = 0) -> dict[str, Any]:
    """Search for a run that reaches the goal in the simulator (best-first over motion primitives).

    Nodes are simulator snapshots; each expansion tries every primitive in :data:`PRIMITIVES` for
    0.5 s; a child that fails (rollover / stuck / off_map) or lands in an (x, y, yaw) cell already
    visited (20 cm, 45 deg) is dropped; the open node nearest the goal (plus 0.05 m per 0.5 s of
    time, so it prefers short runs) is expanded next, at most ``budget`` times. Returns
    {"certified": bool, "actions": (T, 2) list or None, "expansions", "seconds"}; a certified
    result is always re-verified by replaying the actions from ``reset`` (:func:`verify_certificate`).
    """
    t0 = time.perf_counter()
    world, _, start, goal = build_task(task)
    sim = Simulator(world, seed=seed, n_threads=1)
    sim.reset(start)
    if sim.failure is not None:
        return {"certified": False, "actions": None, "expansions": 0, "seconds": 0.0, "note": "start fails"}
    max_steps = int(round(task.max_time / DT))
    counter = 0
    root = (_Snapshot(sim), [])
    openq: list = [(float(np.hypot(*(sim.state.pose[:2] - goal.xy))), counter, root)]
    seen: set[tuple[int, int, int]] = set()
    expansions = 0
    found = None
    while openq and expansions < budget and found is None:
        _, _, (snap, acts) = heapq.heappop(openq)
        expansions += 1
        for prim in PRIMITIVES:
            snap.restore(sim)
            new = list(acts)
            reached = False
            for _ in range(PRIMITIVE_STEPS):
                st = sim.step(np.asarray(prim))
                new.append(prim)
                if sim.failure is not None:
                    break
                if goal.reached(st.pose):
                    reached = True
                    break
            if reached:
                found = new
                break
            if sim.failure is not None or len(new) >= max_steps:
                continue
            p = sim.state.pose
            key = (int(p[0] // 0.2), int(p[1] // 0.2), int((p[5] % (2 * math.pi)) // (math.pi / 4)))
            if key in seen:
                continue
            seen.add(key)
            counter += 1
            pri = float(np.hypot(*(p[:2] - goal.xy))) + 0.05 * len(new) / PRIMITIVE_STEPS
            heapq.heappush(openq, (pri, counter, (_Snapshot(sim), new)))
    out: dict[str, Any] = {
        "certified": False,
        "actions": None,
        "expansions": expansions,
        "seconds": round(time.perf_counter() - t0, 1),
        "isa": isa_tag(),  # a replay is bit for bit on machines of this CPU feature set (verify_certificate)
    }
    if found is not None and verify_certificate(task, np.asarray(found), seed=seed):
        out["certified"] = True
        out["actions"] = encode_actions(np.asarray(found))
    return out


def encode_actions(actions: np.ndarray) -> list[list[float]]:
    """(T, 2) actions -> run-length list [[throttle, steering, n_steps], ...] (compact certificates)."""
    runs: list[list[float]] = []
    for a in np.asarray(actions, dtype=np.float64):
        if runs and runs[-1][0] == a[0] and runs[-1][1] == a[1]:
            runs[-1][2] += 1
        else:
            runs.append([float(a[0]), float(a[1]), 1])
    return runs


def decode_actions(runs: list[list[float]]) -> np.ndarray:
    """Inverse of :func:`encode_actions`: (T, 2) float64."""
    rows = [[thr, st] for thr, st, n in runs for _ in range(int(n))]
    return np.asarray(rows, dtype=np.float64).reshape(-1, 2)


def verify_certificate(task: Task, actions: np.ndarray, seed: int = 0) -> bool:
    """Replay ``actions`` (T, 2) from ``reset(task.start)``: True iff the goal is reached, no failure.

    The replay is bit for bit on machines of the CPU feature set that found the run (a certificate's
    ``isa``); on another, last-bit differences of the vector math grow in the rocks and an open-loop
    replay may miss (measured: 31 of the first 40 stored certificates, found on AVX-512 machines,
    replay on an AVX2-only EPYC). The task stays drivable: the certificate is evidence, not a path."""
    world, _, start, goal = build_task(task)
    sim = Simulator(world, seed=seed, n_threads=1)
    sim.reset(start)
    for a in np.asarray(actions, dtype=np.float64):
        if sim.failure is not None:
            return False
        if goal.reached(sim.step(a).pose):
            return sim.failure is None
    return False


def certificates_from_records(
    records: Iterable[dict[str, Any]], tasks: dict[str, Task], have: set[str] | None = None
) -> Iterator[dict[str, Any]]:
    """Certificates taken from successful episodes: a pipeline that reached the goal in MuJoCo has
    shown the task passable. For each task in ``tasks`` not in ``have``, the first (in record order)
    lockstep success whose recorded actions replay to the goal (:func:`verify_certificate`, with the
    episode's simulator seed; the simulator is deterministic), stored rounded to 3 or 4 decimals when
    the rounded actions replay to the goal too, yields one certificate record
    {"task", "certified": True, "actions" (run-length), "source": the episode key, "seconds"}.
    Records without ``actions`` (written before they were recorded) are skipped."""
    done = set(have or ())
    for r in records:
        tid = r.get("task")
        if tid in done or tid not in tasks or not r.get("success") or not r.get("actions"):
            continue
        t0 = time.perf_counter()
        exact = np.asarray(r["actions"], dtype=np.float64)
        # the shortest stored form that still replays to the goal: 3 decimals, 4, else exact
        for acts in (np.round(exact, 3), np.round(exact, 4), exact):
            if verify_certificate(tasks[tid], acts, seed=int(r.get("seed", 0))):
                done.add(tid)
                yield {
                    "task": tid,
                    "certified": True,
                    "actions": encode_actions(acts),
                    "seed": int(r.get("seed", 0)),
                    "source": r["key"],
                    "expansions": 0,
                    "seconds": round(time.perf_counter() - t0, 1),
                    "isa": isa_tag(),
                }
                break


def load_certificates(path: str | Path) -> dict[str, dict[str, Any]]:
    """task id -> latest certificate record of a certificates JSON-lines file (absent file: {})."""
    return {r["task"]: r for r in read_records(path, key="task", unique=False)}


def certified_tasks(path: str | Path) -> set[str]:
    """The ids of the tasks whose latest certificate says certified (the file also records the
    tasks the search failed on: those are not in it)."""
    return {tid for tid, c in load_certificates(path).items() if c["certified"]}
