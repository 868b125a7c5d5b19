"""Closed-loop benchmark suite: graded terrain tasks as data, physics certificates, resumable runs.

    suite = load_suite("benchmarks/suites/closed_loop_v1.json")    # versioned task list
    task = suite.tasks[0]
    world, seen, start, goal = build_task(task)                    # sim map, planner map, (x,y,yaw), Goal
    cert = certify(task, budget=400)                               # physics search in MuJoCo
    rec = run_one(EpisodeSpec(task, "kinematic-mppi", {"K": 64, "H": 15}, seed=0))
    run_suite(specs, "runs/cl.jsonl", workers=2)                   # resumable, one JSON line per episode
    summary = summarize(records)                                   # Wilson CIs, failure mix, McNemar

A task is (generator, params, seed, start, goal, max_time) plus optional sensor artifacts that only
the planner sees (the simulated world stays the clean map). A task counts towards a pipeline's
score only when it is certified passable: :func:`certify` searches motion primitives in the
simulator itself and stores the actions of a run that reaches the goal; :func:`verify_certificate`
replays them. Uncertified tasks are reported apart.

Records are appended to a JSON-lines file with one ``write`` per record followed by ``fsync``, by the
one process that owns the file; a run killed at any moment loses at most the episodes in flight
(a torn last line is detected and dropped on resume), and a resumed run skips every recorded key.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from vertiplan.types import DT, ElevationMap, Goal

SUITE_FORMAT = 1
FAILURES = ("rollover", "stuck", "off_map", "timeout")


# ----------------------------------------------------------------------------------------- tasks
@dataclass(frozen=True)
class Task:
    """One navigation task. ``start`` (x, y, yaw) m/rad, ``goal`` (x, y) m, ``max_time`` s.

    ``artifacts``: None or keyword arguments of :func:`vertiplan.terrain.add_sensor_artifacts`
    (incl. ``seed``) applied to the map the planner gets; the simulator drives on the clean map.
    """

    id: str
    level: str
    generator: str
    params: dict[str, Any]
    seed: int
    start: tuple[float, float, float]
    goal: tuple[float, float]
    max_time: float
    tolerance: float = 0.2
    artifacts: dict[str, Any] | None = None

    @staticmethod
    def from_dict(d: dict[str, Any]) -> Task:
        try:
            return Task(
                id=str(d["id"]),
                level=str(d["level"]),
                generator=str(d["generator"]),
                params=dict(d.get("params", {})),
                seed=int(d["seed"]),
                start=tuple(float(v) for v in d["start"]),  # type: ignore[arg-type]
                goal=tuple(float(v) for v in d["goal"]),  # type: ignore[arg-type]
                max_time=float(d["max_time"]),
                tolerance=float(d.get("tolerance", 0.2)),
                artifacts=dict(d["artifacts"]) if d.get("artifacts") else None,
            )
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"bad task entry {d!r}: {e}") from e


@dataclass
class Suite:
    """A versioned list of tasks (``version`` names the suite; results of one version compare)."""

    version: str
    levels: list[str]
    tasks: list[Task]
    description: str = ""

    def by_id(self) -> dict[str, Task]:
        return {t.id: t for t in self.tasks}

    def digest(self) -> str:
        """sha256 of the task list (identifies the exact suite content in results)."""
        blob = json.dumps([asdict(t) for t in self.tasks], sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


def load_suite(path: str | Path) -> Suite:
    """Read a suite JSON (format 1). ValueError naming the problem for a malformed file."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"cannot read suite {path}: {e}") from e
    if d.get("format") != SUITE_FORMAT:
        raise ValueError(f"suite {path}: format {d.get('format')!r}, expected {SUITE_FORMAT}")
    tasks = [Task.from_dict(t) for t in d.get("tasks", [])]
    ids = [t.id for t in tasks]
    if len(set(ids)) != len(ids):
        raise ValueError(f"suite {path}: duplicate task ids")
    levels = list(d.get("levels") or dict.fromkeys(t.level for t in tasks))
    bad = sorted({t.level for t in tasks} - set(levels))
    if bad:
        raise ValueError(f"suite {path}: tasks name levels {bad} missing from 'levels'")
    return Suite(version=str(d["version"]), levels=levels, tasks=tasks, description=d.get("description", ""))


def save_suite(suite: Suite, path: str | Path) -> None:
    from vertiplan.files import atomic_write_text

    d = {
        "format": SUITE_FORMAT,
        "version": suite.version,
        "description": suite.description,
        "levels": suite.levels,
        "tasks": [asdict(t) for t in suite.tasks],
    }
    atomic_write_text(Path(path), json.dumps(d, indent=1) + "\n")


@lru_cache(maxsize=8)
def _world(generator: str, params_json: str, seed: int) -> ElevationMap:
    # one generator per name: vertiplan.terrain.GENERATORS serves the suite too (v1's cul-de-sac
    # tasks therefore now build from the same generator as v2's; their v1 certificates were dropped)
    params = json.loads(params_json)
    from vertiplan.terrain import generate

    return generate(generator, seed=seed, **params)


def build_task(task: Task) -> tuple[ElevationMap, ElevationMap, tuple[float, float, float], Goal]:
    """(world map for the simulator, map the planner sees, start (x, y, yaw), goal)."""
    world = _world(task.generator, json.dumps(task.params, sort_keys=True), task.seed)
    seen = world
    if task.artifacts:
        from vertiplan.terrain import add_sensor_artifacts

        seen = add_sensor_artifacts(world, **task.artifacts)
    return world, seen, task.start, Goal(x=task.goal[0], y=task.goal[1], tolerance=task.tolerance)


def _flat_spot(
    m: ElevationMap, xs: Iterable[float], ys: Iterable[float], r: float = 0.35
) -> tuple[float, float]:
    """First (x, y) of the candidates whose disc of radius r is flat (height span < 1 cm)."""
    h = np.nan_to_num(m.heights, nan=0.0)
    n = int(math.ceil(r / m.resolution))
    for x in xs:
        for y in ys:
            ix = int((x - m.origin[0]) / m.resolution)
            iy = int((y - m.origin[1]) / m.resolution)
            win = h[max(0, ix - n) : ix + n + 1, max(0, iy - n) : iy + n + 1]
            if win.size and np.ptp(win) < 0.01:
                return float(x), float(y)
    raise ValueError("no flat spot among the candidates")


def _boulder_start_goal(
    m: ElevationMap, rng: np.random.Generator, rows: int, start_xs: list[float], goal_xs: list[float], i: int
) -> tuple[tuple[float, float, float], tuple[float, float]]:
    """Boulder task ``i``'s start (x, y, yaw facing the goal) and goal (x, y) on the 10 x 10 m field
    ``m``: the first flat spots at ``start_xs`` / ``goal_xs`` over ``rows`` y values from 1 to 9 m in
    an order drawn from ``rng`` (two draws a task, start then goal). The goal must be 8-12 m away."""
    sx, sy = _flat_spot(m, start_xs, 1.0 + 8.0 * rng.permutation(rows) / (rows - 1))
    gx, gy = _flat_spot(m, goal_xs, 1.0 + 8.0 * rng.permutation(rows) / (rows - 1), r=0.2)
    d = math.hypot(gx - sx, gy - sy)
    if not 8.0 <= d <= 12.0:
        raise AssertionError(f"boulder task {i}: goal {d:.1f} m away")
    return (sx, sy, math.atan2(gy - sy, gx - sx)), (gx, gy)


def _add_task(
    tasks: list[Task],
    level: str,
    gen: str,
    params: dict,
    seed: int,
    start,
    goal,
    max_time: float,
    artifacts=None,
) -> None:
    """Append the next task of ``level`` (id ``level/NN``), start and goal rounded to 0.1 mm."""
    i = sum(t.level == level for t in tasks)
    tasks.append(
        Task(
            id=f"{level}/{i:02d}",
            level=level,
            generator=gen,
            params=params,
            seed=seed,
            start=tuple(round(float(v), 4) for v in start),  # type: ignore[arg-type]
            goal=tuple(round(float(v), 4) for v in goal),  # type: ignore[arg-type]
            max_time=max_time,
            artifacts=artifacts,
        )
    )


def make_suite_v1(tasks_per_level: int = 30) -> Suite:
    """The graded suite ``closed-loop-v1`` (deterministic: the same file every time)."""
    tasks: list[Task] = []
    levels: list[str] = []

    def add(level: str, gen: str, params: dict, seed: int, start, goal, max_time: float, artifacts=None):
        if level not in levels:
            levels.append(level)
        _add_task(tasks, level, gen, params, seed, start, goal, max_time, artifacts)

    n = tasks_per_level
    for tag, cmh in (("0.08", 0.08), ("0.15", 0.15), ("0.20", 0.20), ("0.30", 0.30)):
        for i in range(n):
            add(
                f"rock_h{tag}",
                "rock_testbed",
                {"corridor_max_height": cmh},
                1000 + i,
                (0.3, 0.65, 0.0),
                (2.8, 0.65),
                30.0,
            )
    for i in range(n):
        add(
            "rock_nocorridor",
            "rock_testbed",
            {"corridor_width": 0.0},
            1000 + i,
            (0.3, 0.65, 0.0),
            (2.8, 0.65),
            30.0,
        )
    for i in range(n):
        add(
            "rock_h0.15_noisy",
            "rock_testbed",
            {"corridor_max_height": 0.15},
            2000 + i,
            (0.3, 0.65, 0.0),
            (2.8, 0.65),
            30.0,
            artifacts={"seed": 2000 + i, "hole_fraction": 0.08, "noise_std": 0.01},
        )
    rng = np.random.default_rng(12)
    bparams = {"density": 0.12, "max_height": 0.5, "clear_radius": 0.0}
    for i in range(n):
        m = _world("boulder_field", json.dumps(bparams, sort_keys=True), 3000 + i)
        start, goal = _boulder_start_goal(m, rng, 17, [0.8, 1.0, 1.2], [9.2, 9.0, 8.8], i)
        add("boulders", "boulder_field", bparams, 3000 + i, start, goal, 60.0)
    for i in range(n):
        if i % 2 == 0:  # climb a ramp near the robot's limit (traction ~30-35 deg at friction 1)
            deg = 22.0 + 12.0 * (i / max(1, n - 1))
            add(
                "slopes",
                "ramp",
                {"slope_deg": round(float(deg), 2), "ramp_length": 1.2, "length": 4.0},
                i,
                (0.5, 1.0, 0.0),
                (3.6, 1.0),
                30.0,
            )
        else:  # traverse a steepening side slope (tips at ~46 deg); the goal lies along +x
            deg = 30.0 + 20.0 * (i / max(1, n - 1))
            add(
                "slopes",
                "side_slope",
                {"max_deg": round(float(deg), 2), "length": 5.0, "width": 3.0},
                i,
                (0.5, 1.5, 0.0),
                (4.5, 1.5),
                30.0,
            )
    for i in range(n):
        add("cul_de_sac", "cul_de_sac", {}, 4000 + i, (0.5, 1.5, 0.0), (3.4, 1.5), 40.0)
    return Suite(
        version="closed-loop-v1",
        levels=levels,
        tasks=tasks,
        description=(
            "Graded closed-loop suite: rock testbeds (3.1 x 1.3 m @ 1 cm) with corridor rocks up to "
            "0.08/0.15/0.20/0.30 m and none, the 0.15 m testbed seen through holes + noise, 10 x 10 m "
            "boulder fields (goals 8-12 m away), ramps and side slopes near the limits, U-shaped "
            "cul-de-sacs of 0.45 m rocks."
        ),
    )


V2_BOULDERS = {"density": 0.3, "max_height": 0.5, "min_height": 0.12, "clear_radius": 0.0}
"""v2 boulder fields: 2.5x v1's density and no boulder lower than 0.12 m (twice the wheel radius)."""
V2_MAX_TIME = {"rock": 20.0, "boulders": 40.0, "slopes": 25.0, "cul_de_sac": 30.0}
"""v2 time limits (s) per kind of task: about 2.5x the time a 0.5 m/s drive needs (timeouts dominate cost)."""


def make_suite_v2(tasks_per_level: int = 30) -> Suite:
    """The graded suite ``closed-loop-v2`` (deterministic: the same file every time).

    Against v1: the rock levels keep v1's tasks (generator, params, seed, start, goal; v1 certificates
    still apply) with a 20 s limit; boulder fields are denser with taller boulders
    (:data:`V2_BOULDERS`, 40 s); slopes are steeper (ramps of 36-48 deg: pure pursuit climbs 40 deg
    straight on and stalls at 44, so the steeper ones need a diagonal climb on the 3 m wide map; side
    slopes ending at 44-56 deg, the robot tipping at ~46 deg); cul-de-sacs come from
    :func:`vertiplan.terrain.generators.cul_de_sac` with the U's opening, depth, position and axis
    varied per task (30 s).
    """
    v1 = make_suite_v1(tasks_per_level)
    tasks: list[Task] = []
    for t in v1.tasks:
        if t.level.startswith("rock_"):
            tasks.append(replace(t, max_time=V2_MAX_TIME["rock"]))
    n = tasks_per_level

    def add(level: str, gen: str, params: dict, seed: int, start, goal, max_time: float) -> None:
        _add_task(tasks, level, gen, params, seed, start, goal, max_time)

    rng = np.random.default_rng(22)
    for i in range(n):
        m = _world("boulder_field", json.dumps(V2_BOULDERS, sort_keys=True), 5000 + i)
        start, goal = _boulder_start_goal(m, rng, 33, [0.6, 0.8, 1.0, 1.2], [9.4, 9.2, 9.0, 8.8], i)
        add("boulders", "boulder_field", V2_BOULDERS, 5000 + i, start, goal, V2_MAX_TIME["boulders"])
    half = (n + 1) // 2
    # difficulty shuffled over the task index, so that the first k tasks (a run's subset) span the range
    order = np.random.default_rng(33).permutation(half)
    for i in range(n):
        frac = order[i // 2] / max(1, half - 1)
        if i % 2 == 0:  # a ramp at or beyond straight-line traction; a diagonal climb is gentler
            deg = 36.0 + 12.0 * frac
            params = {"slope_deg": round(float(deg), 2), "ramp_length": 1.2, "length": 4.0, "width": 3.0}
            add("slopes", "ramp", params, 6000 + i, (0.5, 1.5, 0.0), (3.6, 1.5), V2_MAX_TIME["slopes"])
        else:  # a side slope steepening along the way to 44-56 deg at the map's end
            deg = 44.0 + 12.0 * frac
            params = {"max_deg": round(float(deg), 2), "length": 5.0, "width": 3.0}
            add("slopes", "side_slope", params, 6000 + i, (0.5, 1.5, 0.0), (4.5, 1.5), V2_MAX_TIME["slopes"])
    crng = np.random.default_rng(44)
    for i in range(n):
        params = {
            "opening": round(float(crng.uniform(1.1, 1.6)), 3),
            "depth": round(float(crng.uniform(0.9, 1.5)), 3),
            "bottom_x": round(float(crng.uniform(3.0, 3.6)), 3),
            "centre_y": round(float(1.5 + crng.uniform(-0.25, 0.25)), 3),
        }
        add(
            "cul_de_sac",
            "cul_de_sac",
            params,
            7000 + i,
            (0.5, 1.5, 0.0),
            (5.5, 1.5),
            V2_MAX_TIME["cul_de_sac"],
        )
    return Suite(
        version="closed-loop-v2",
        levels=list(v1.levels),
        tasks=tasks,
        description=(
            "Graded closed-loop suite v2: v1's rock testbeds (3.1 x 1.3 m @ 1 cm; corridor rocks up to "
            "0.08/0.15/0.20/0.30 m, none, and 0.15 m seen through holes + noise) with 20 s limits; "
            "denser 10 x 10 m boulder fields of 0.12-0.5 m boulders (goals 8-12 m away, 40 s); "
            "ramps of 36-48 deg and side slopes ending at 44-56 deg (25 s); U-shaped cul-de-sacs of "
            "0.45 m rocks from terrain.generators.cul_de_sac with varied U geometry (30 s)."
        ),
    )


# ----------------------------------------------------------------------------------- certificates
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
    import heapq

    from vertiplan.sim import Simulator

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
    """Replay ``actions`` (T, 2) from ``reset(task.start)``: True iff the goal is reached, no failure."""
    from vertiplan.sim import Simulator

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
                }
                break


def load_certificates(path: str | Path) -> dict[str, dict[str, Any]]:
    """task id -> latest certificate record of a certificates JSON-lines file (absent file: {})."""
    return {r["task"]: r for r in read_records(path, key="task", unique=False)}


# ----------------------------------------------------------------------------------------- records
# The records store: one JSON object per line, appended with one write + fsync by one writer. Its
# format rules (tested in tests/test_records.py):
# - every line is a JSON object holding ``key`` (a string); anything else in the middle of the file,
#   a JSON list, a record without its key, is a ValueError naming the line (never guessed around);
# - the last line may be torn (a writer killed mid-line: it does not parse): it is skipped with a
#   warning, and cut by the next append_record; a complete last record without its final newline
#   (e.g. after an edit) is a record like any other, and the next append adds the newline first;
# - the same key twice (runs concatenated for --report-only) counts once: the first record is kept,
#   the others are dropped with a warning.


class RecordsWarning(UserWarning):
    """A records file was read with something dropped: a torn last line or duplicate keys."""


def _warn(message: str) -> None:
    import warnings

    warnings.warn(message, RecordsWarning, stacklevel=3)


def read_records(
    path: str | Path,
    key: str = "key",
    *,
    unique: bool = True,
    warn: Callable[[str], None] | None = _warn,
) -> list[dict[str, Any]]:
    """The records of a JSON-lines file in file order (absent file: []), format rules above.

    ``key``: the field every record must hold (a string). ``unique``: drop later records with a key
    already seen (False: keep all, e.g. certificates, where the latest per task wins). ``warn``:
    called with one line for what was dropped (default: a :class:`RecordsWarning`). A file that
    breaks the format is a ValueError naming it and the line."""
    path = Path(path)
    if not path.exists():
        return []
    if path.is_dir():
        raise ValueError(f"records file {str(path)!r} is a directory")
    lines = path.read_bytes().split(b"\n")
    last = max((i for i, line in enumerate(lines) if line.strip()), default=-1)
    out: list[dict[str, Any]] = []
    seen: set[str] = set()
    dropped = 0
    for i, line in enumerate(lines[: last + 1]):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            if i == last:  # a torn tail: the next append_record cuts it
                if warn:
                    warn(f"{path}: ignoring an incomplete last line {i + 1} (a killed writer?)")
                break
            raise ValueError(f"{path}: corrupt record on line {i + 1} (not the last line)") from None
        if not isinstance(rec, dict):
            raise ValueError(
                f"{path}: line {i + 1} is a JSON {type(rec).__name__}, not a record (one JSON object a line)"
            )
        if not isinstance(rec.get(key), str):
            raise ValueError(f"{path}: the record on line {i + 1} has no {key!r} (not a records file?)")
        if unique and rec[key] in seen:
            dropped += 1
            continue
        seen.add(rec[key])
        out.append(rec)
    if dropped and warn:
        warn(f"{path}: {dropped} record(s) with a key already seen dropped (the first of each kept)")
    return out


def _tail_start(fd: int, size: int, chunk: int = 1 << 16) -> int:
    """Offset just after the last newline before the file's last non-empty line (0 if none)."""
    end = size
    while end > 0:  # skip trailing newlines / blanks
        os.lseek(fd, end - 1, os.SEEK_SET)
        if os.read(fd, 1) not in (b"\n", b"\r", b" ", b"\t"):
            break
        end -= 1
    pos = end
    while pos > 0:
        start = max(0, pos - chunk)
        os.lseek(fd, start, os.SEEK_SET)
        buf = os.read(fd, pos - start)
        nl = buf.rfind(b"\n")
        if nl >= 0:
            return start + nl + 1
        pos = start
    return 0


def append_record(
    path: str | Path, record: dict[str, Any], warn: Callable[[str], None] | None = _warn
) -> None:
    """Append one JSON line with a single write + fsync. The last line first: a torn one (it does
    not parse) is cut (reported through ``warn``); a complete one without its newline gets it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    line = (json.dumps(record, sort_keys=True) + "\n").encode()
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        size = os.fstat(fd).st_size
        if size:
            start = _tail_start(fd, size)
            os.lseek(fd, start, os.SEEK_SET)
            tail = os.read(fd, size - start)
            try:
                json.loads(tail)
                if not tail.endswith(b"\n"):
                    os.write(fd, b"\n")  # a complete record: keep it, end its line
            except (json.JSONDecodeError, UnicodeDecodeError):
                if tail.strip():
                    os.ftruncate(fd, start)  # a writer was killed mid-line: drop the fragment
                    if warn:
                        warn(f"{path}: cut an incomplete last line ({len(tail)} bytes, a killed writer?)")
        os.write(fd, line)
        os.fsync(fd)
    finally:
        os.close(fd)


# ---------------------------------------------------------------------------------------- episodes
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
    from vertiplan.planners import make_planner

    kw = dict(spec.settings) if spec.pipeline.endswith("-mppi") else {}
    if spec.pipeline == "oracle-mppi":
        return make_planner(spec.pipeline, sim=sim, seed=spec.seed, **kw)  # plans on the true map
    return make_planner(spec.pipeline, map=seen, seed=spec.seed, sim=sim, **kw)


def run_one(spec: EpisodeSpec, threads: int = 1) -> dict[str, Any]:
    """Run one episode in a fresh simulator; return its record (JSON-ready, no arrays)."""
    import torch

    from vertiplan.sim import Simulator, run_episode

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
    warn: Callable[[str], None] | None = _warn,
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
    from vertiplan.executors import make_executor

    with make_executor(executor, workers, ray_address=ray_address) as ex:
        pending = [ex.submit(_run_spec_dict, _spec_to_dict(s)) for s in todo]
        try:
            while pending:
                finished, pending = ex.wait(pending)
                for h in finished:
                    yield ex.result(h)
        finally:
            ex.cancel(pending)


# ----------------------------------------------------------------------------------------- metrics
def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score 95 % interval of a binomial proportion k / n ((0, 1) when n = 0)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, c - h), min(1.0, c + h)


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value from the discordant counts b (A only) and c (B only)."""
    n = b + c
    if n == 0:
        return 1.0
    from scipy.stats import binom

    return float(min(1.0, 2.0 * binom.cdf(min(b, c), n, 0.5)))


def row_name(r: dict[str, Any]) -> str:
    """The row a record belongs to: "pipeline config latency", e.g. "tal-mppi K32-H10 lockstep"."""
    lat = r["latency"] if r["latency"] == "lockstep" else f"real x{r['speedup']:g}"
    return f"{r['pipeline']} {r['config']} {lat}".replace("  ", " ").strip()


def on_common_tasks(records: list[dict[str, Any]], rows: Iterable[str]) -> list[dict[str, Any]]:
    """The records of ``rows`` on the (task, seed) episodes that every one of those rows ran."""
    rows = set(rows)
    mine = [r for r in records if row_name(r) in rows]
    have: dict[tuple, set[str]] = {}
    for r in mine:
        have.setdefault((r["task"], r["seed"]), set()).add(row_name(r))
    return [r for r in mine if have[(r["task"], r["seed"])] == rows]


def summarize(records: list[dict[str, Any]], certified: set[str] | None = None) -> dict[str, Any]:
    """Per (level, row) metrics and paired comparisons on certified tasks.

    A row is (pipeline, config, latency, speedup). ``certified``: task ids counted (None = all);
    records of other tasks are summarised apart under "uncertified".
    """

    row_of = row_name
    counted = [r for r in records if certified is None or r["task"] in certified]
    apart = [r for r in records if certified is not None and r["task"] not in certified]
    table: dict[str, dict[str, dict]] = {}
    for r in counted:
        table.setdefault(r["level"], {}).setdefault(row_of(r), []).append(r)  # type: ignore[arg-type]
    out: dict[str, Any] = {"levels": {}, "paired": {}, "uncertified_episodes": len(apart)}
    for level, rows in table.items():
        lv = {name: _row_metrics(rs) for name, rs in rows.items()}
        out["levels"][level] = lv
        pairs = _paired(rows)
        out["paired"][level] = pairs
        out.setdefault("winner", {})[level] = _winner(lv, pairs)
        # among the rows that ran the most tasks of this level (rows run on a subset left out)
        nmax = max(m["n"] for m in lv.values())
        full = {k: m for k, m in lv.items() if m["n"] == nmax}
        fpairs = {k: p for k, p in pairs.items() if all(x in full for x in k.split(" vs "))}
        out.setdefault("winner_most_tasks", {})[level] = {
            "n": nmax,
            "rows": sorted(full),
            "winner": _winner(full, fpairs),
        }
    # pooled over every level: each row against each other on the tasks both ran
    pooled: dict[str, list] = {}
    for r in counted:
        pooled.setdefault(row_of(r), []).append(r)
    out["paired_pooled"] = _paired(pooled)
    out["pooled"] = {name: _row_metrics(rs) for name, rs in sorted(pooled.items())}
    return out


def _row_metrics(rs: list[dict[str, Any]]) -> dict[str, Any]:
    """Success (Wilson 95 %), failure mix, Verti-Bench metrics on successes, plan time, CPU of episodes.

    Plan p50 / p95 are over every plan call of the episodes when they recorded ``plan_ms`` (else the
    median of the episodes' p50 and the 95th percentile of their p95)."""
    n = len(rs)
    k = sum(r["success"] for r in rs)
    lo, hi = wilson(k, n)
    succ = [r for r in rs if r["success"]]

    def mean(f: str) -> float | None:
        return float(np.mean([r[f] for r in succ])) if succ else None

    if all("plan_ms" in r for r in rs) and any(r["plan_ms"] for r in rs):
        calls = np.concatenate([np.asarray(r["plan_ms"], dtype=np.float64) for r in rs])
        p50, p95 = float(np.percentile(calls, 50)), float(np.percentile(calls, 95))
    else:
        p50 = float(np.median([r["plan_p50_ms"] for r in rs]))
        p95 = float(np.percentile([r["plan_p95_ms"] for r in rs], 95))
    return {
        "n": n,
        "success": k,
        "rate": k / n if n else 0.0,
        "wilson95": [lo, hi],
        "failures": {f: sum(r["reason"] == f for r in rs) for f in FAILURES},
        "time_s": mean("time"),
        "path_m": mean("path_length"),
        "mean_abs_roll_deg": _deg(mean("mean_abs_roll")),
        "var_abs_roll_deg2": _deg2(mean("var_abs_roll")),
        "max_abs_roll_deg": _deg(mean("max_abs_roll")),
        "mean_abs_pitch_deg": _deg(mean("mean_abs_pitch")),
        "var_abs_pitch_deg2": _deg2(mean("var_abs_pitch")),
        "max_abs_pitch_deg": _deg(mean("max_abs_pitch")),
        "plan_p50_ms": p50,
        "plan_p95_ms": p95,
        "cpu_s_mean": float(np.mean([r["cpu_s"] for r in rs])) if all("cpu_s" in r for r in rs) else None,
    }


def _paired(rows: dict[str, list[dict]]) -> dict[str, dict]:
    """Exact McNemar for every pair of rows on their common (task, seed) episodes."""
    names = sorted(rows)
    by = {nm: {(r["task"], r["seed"]): r["success"] for r in rows[nm]} for nm in names}
    pairs = {}
    for i, a in enumerate(names):
        for bname in names[i + 1 :]:
            common = sorted(set(by[a]) & set(by[bname]))
            a_only = sum(by[a][t] and not by[bname][t] for t in common)
            b_only = sum(by[bname][t] and not by[a][t] for t in common)
            pairs[f"{a} vs {bname}"] = {
                "n": len(common),
                "a_only": a_only,
                "b_only": b_only,
                "p_mcnemar": mcnemar_exact(a_only, b_only),
            }
    return pairs


def _winner(lv: dict[str, dict], pairs: dict[str, dict], alpha: float = 0.05) -> str:
    """The row with the highest success rate if it beats every other row with p < alpha, else 'none'."""
    if not lv:
        return "none"
    best = max(lv, key=lambda k: lv[k]["rate"])
    for name, p in pairs.items():
        a, b = name.split(" vs ")
        if best not in (a, b):
            continue
        wins = p["a_only"] > p["b_only"] if best == a else p["b_only"] > p["a_only"]
        if not wins or p["p_mcnemar"] >= alpha:
            return "none distinguishable"
    return best


def _deg(x: float | None) -> float | None:
    return None if x is None else math.degrees(x)


def _deg2(x: float | None) -> float | None:
    return None if x is None else math.degrees(1.0) ** 2 * x


def pivot_markdown(summary: dict[str, Any], levels: list[str]) -> str:
    """Compact table: one row per pipeline row, one column per level, cells "k/n (lo-hi)"."""
    levels = [lv for lv in levels if lv in summary["levels"]]
    names = sorted({n for lv in summary["levels"].values() for n in lv})
    out = ["| pipeline | " + " | ".join(levels) + " |", "|---" * (len(levels) + 1) + "|"]
    for n in names:
        cells = []
        for lv in levels:
            m = summary["levels"][lv].get(n)
            cells.append(
                ""
                if m is None
                else f"{m['success']}/{m['n']} ({m['wilson95'][0]:.2f}-{m['wilson95'][1]:.2f})"
            )
        out.append(f"| {n} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def pooled_markdown(summary: dict[str, Any]) -> str:
    """One line per row over every level: success with interval, failure mix, time, roll / pitch,
    plan p50 / p95 (all plan calls) and CPU seconds per episode."""

    def f(x: float | None, d: int = 1) -> str:
        return "-" if x is None else f"{x:.{d}f}"

    out = [
        "| row | success | 95% CI | rollover/stuck/off_map/timeout | time s | mean/max abs roll deg "
        "| mean/max abs pitch deg | plan p50/p95 ms | CPU s/episode |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in sorted(summary.get("pooled", {}).items(), key=lambda kv: -kv[1]["rate"]):
        fm = m["failures"]
        out.append(
            f"| {name} | {m['success']}/{m['n']} | {m['wilson95'][0]:.2f}-{m['wilson95'][1]:.2f} "
            f"| {fm['rollover']}/{fm['stuck']}/{fm['off_map']}/{fm['timeout']} | {f(m['time_s'])} "
            f"| {f(m['mean_abs_roll_deg'])}/{f(m['max_abs_roll_deg'])} "
            f"| {f(m['mean_abs_pitch_deg'])}/{f(m['max_abs_pitch_deg'])} "
            f"| {m['plan_p50_ms']:.0f}/{m['plan_p95_ms']:.0f} | {f(m.get('cpu_s_mean'))} |"
        )
    return "\n".join(out) + "\n"


def markdown(summary: dict[str, Any]) -> str:
    """pipeline x level table: success k/n with Wilson interval, failure mix, time, roll/pitch."""
    lines = [
        "| level | pipeline | success | 95% CI | rollover/stuck/off_map/timeout | time s | path m "
        "| mean/max abs roll deg | mean/max abs pitch deg | plan p50/p95 ms | CPU s/episode |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def f(x: float | None, d: int = 1) -> str:
        return "-" if x is None else f"{x:.{d}f}"

    for level, lv in summary["levels"].items():
        for name, m in sorted(lv.items()):
            fm = m["failures"]
            lines.append(
                f"| {level} | {name} | {m['success']}/{m['n']} "
                f"| {m['wilson95'][0]:.2f}-{m['wilson95'][1]:.2f} "
                f"| {fm['rollover']}/{fm['stuck']}/{fm['off_map']}/{fm['timeout']} | {f(m['time_s'])} "
                f"| {f(m['path_m'], 2)} | {f(m['mean_abs_roll_deg'])}/{f(m['max_abs_roll_deg'])} "
                f"| {f(m['mean_abs_pitch_deg'])}/{f(m['max_abs_pitch_deg'])} "
                f"| {m['plan_p50_ms']:.0f}/{m['plan_p95_ms']:.0f} | {f(m.get('cpu_s_mean'))} |"
            )
    lines += ["", "Paired comparisons (same task and seed; exact McNemar p on discordant successes):", ""]
    lines += ["| level | A vs B | n | A only | B only | p |", "|---|---|---|---|---|---|"]
    for level, pairs in summary["paired"].items():
        for name, p in pairs.items():
            lines.append(
                f"| {level} | {name} | {p['n']} | {p['a_only']} | {p['b_only']} | {p['p_mcnemar']:.3f} |"
            )
    lines += ["", "Pooled over all levels (pairs with p < 0.2 only):", ""]
    lines += ["| A vs B | n | A only | B only | p |", "|---|---|---|---|---|"]
    for name, p in sorted(summary.get("paired_pooled", {}).items(), key=lambda kv: kv[1]["p_mcnemar"]):
        if p["p_mcnemar"] < 0.2:
            lines.append(f"| {name} | {p['n']} | {p['a_only']} | {p['b_only']} | {p['p_mcnemar']:.4f} |")
    lines += ["", "Winner per level (best success rate AND p < 0.05 against every other row):", ""]
    for level, w in summary.get("winner", {}).items():
        lines.append(f"- {level}: {w}")
    most = summary.get("winner_most_tasks", {})
    if most:
        lines += ["", "Winner per level among the rows that ran the most tasks of it (same test):", ""]
        for level, w in most.items():
            lines.append(f"- {level} ({w['n']} tasks; {len(w['rows'])} rows): {w['winner']}")
    return "\n".join(lines) + "\n"
