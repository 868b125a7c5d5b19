"""Suite v1 / v2 as data: tasks (generator, params, seed, start, goal), their maps, loading and saving."""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from vertiplan.files import atomic_write_text
from vertiplan.terrain import add_sensor_artifacts, generate
from vertiplan.types import ElevationMap, Goal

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

    return generate(generator, seed=seed, **params)


def build_task(task: Task) -> tuple[ElevationMap, ElevationMap, tuple[float, float, float], Goal]:
    """(world map for the simulator, map the planner sees, start (x, y, yaw), goal)."""
    world = _world(task.generator, json.dumps(task.params, sort_keys=True), task.seed)
    seen = world
    if task.artifacts:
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


ROCK_START, ROCK_GOAL = (0.3, 0.65, 0.0), (2.8, 0.65)
"""Start (x, y, yaw) and goal (x, y) of every rock-testbed task (m, rad)."""

# Suite v1's levels of fixed tasks, one row a level: (level, generator, params, seed of task 0, start,
# goal, max_time s, sensor artifacts or None). Task i of a level has seed (seed of task 0) + i; its
# artifacts (vertiplan.terrain.add_sensor_artifacts) are seeded with the same number.
V1_ROCK_LEVELS = (
    ("rock_h0.08", "rock_testbed", {"corridor_max_height": 0.08}, 1000, ROCK_START, ROCK_GOAL, 30.0, None),
    ("rock_h0.15", "rock_testbed", {"corridor_max_height": 0.15}, 1000, ROCK_START, ROCK_GOAL, 30.0, None),
    ("rock_h0.20", "rock_testbed", {"corridor_max_height": 0.20}, 1000, ROCK_START, ROCK_GOAL, 30.0, None),
    ("rock_h0.30", "rock_testbed", {"corridor_max_height": 0.30}, 1000, ROCK_START, ROCK_GOAL, 30.0, None),
    ("rock_nocorridor", "rock_testbed", {"corridor_width": 0.0}, 1000, ROCK_START, ROCK_GOAL, 30.0, None),
    (
        "rock_h0.15_noisy",
        "rock_testbed",
        {"corridor_max_height": 0.15},
        2000,
        ROCK_START,
        ROCK_GOAL,
        30.0,
        {"hole_fraction": 0.08, "noise_std": 0.01},
    ),
)
V1_CUL_DE_SAC = (("cul_de_sac", "cul_de_sac", {}, 4000, (0.5, 1.5, 0.0), (3.4, 1.5), 40.0, None),)
V1_BOULDERS = {"density": 0.12, "max_height": 0.5, "clear_radius": 0.0}
"""v1 boulder fields (10 x 10 m; start and goal drawn per task, 8-12 m apart)."""


def _fixed_tasks(table: tuple, n: int) -> Iterator[tuple]:
    """``n`` tasks of each level of ``table`` (rows as in :data:`V1_ROCK_LEVELS`), as _add_task arguments."""
    for level, gen, params, seed, start, goal, max_time, artifacts in table:
        for i in range(n):
            seen = None if artifacts is None else {"seed": seed + i, **artifacts}
            yield level, gen, dict(params), seed + i, start, goal, max_time, seen


def _v1_boulders(n: int) -> Iterator[tuple]:
    """v1's boulder tasks: start and goal drawn in order from one generator (seed 12)."""
    rng = np.random.default_rng(12)
    params = dict(V1_BOULDERS)
    for i in range(n):
        m = _world("boulder_field", json.dumps(params, sort_keys=True), 3000 + i)
        start, goal = _boulder_start_goal(m, rng, 17, [0.8, 1.0, 1.2], [9.2, 9.0, 8.8], i)
        yield "boulders", "boulder_field", params, 3000 + i, start, goal, 60.0, None


def _v1_slopes(n: int) -> Iterator[tuple]:
    """v1's slopes, steepening with the task index: even tasks climb a ramp near the robot's limit
    (traction ~30-35 deg at friction 1), odd ones traverse a side slope (tips at ~46 deg) along +x."""
    for i in range(n):
        frac = i / max(1, n - 1)
        if i % 2 == 0:
            params = {"slope_deg": round(float(22.0 + 12.0 * frac), 2), "ramp_length": 1.2, "length": 4.0}
            yield "slopes", "ramp", params, i, (0.5, 1.0, 0.0), (3.6, 1.0), 30.0, None
        else:
            params = {"max_deg": round(float(30.0 + 20.0 * frac), 2), "length": 5.0, "width": 3.0}
            yield "slopes", "side_slope", params, i, (0.5, 1.5, 0.0), (4.5, 1.5), 30.0, None


def make_suite_v1(tasks_per_level: int = 30) -> Suite:
    """The graded suite ``closed-loop-v1`` (deterministic: the same file every time)."""
    n = tasks_per_level
    tasks: list[Task] = []
    for args in (
        *_fixed_tasks(V1_ROCK_LEVELS, n),
        *_v1_boulders(n),
        *_v1_slopes(n),
        *_fixed_tasks(V1_CUL_DE_SAC, n),
    ):
        _add_task(tasks, *args)
    levels = list(dict.fromkeys(t.level for t in tasks))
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
