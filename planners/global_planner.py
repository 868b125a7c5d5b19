"""OMPL global planner over a heading-dependent traversability map.

``GlobalPlanner(map, algorithm="prm-roadmap", seed=0).solve(pose, goal) -> GlobalPath``.

Default, ``"prm-roadmap"`` (fast, deterministic): OMPL's PRM* grows a roadmap in C++ only
(``growRoadmapPtc`` to a fixed number of milestones, with the all-valid checker so no Python runs
per edge); its milestones come from a numpy generator seeded with ``seed`` (a Python
``ValidStateSampler``, rejection-sampled on the passable cells), so the roadmap -- and the path --
depend only on the map, the settings and the seed (OMPL's own RNG seeds once per process). The
roadmap is exported with ``PlannerData``; its directed edges are costed in vectorised numpy calls
against the traversability map (:func:`vertiplan.traversability.segment_cost`, heading = the edge's
direction), lazily: only the edges inside the informed ellipse of the current cost bound (an edge
costs at least its length), the bound growing until the best path found lies within it, so the
result is the optimum over the whole roadmap while a first solve costs only the edges it can use;
edges through hard cells are dropped. Start and goal join their nearest milestones; scipy's
Dijkstra finds the cheapest path, which is then shortcut (a straight segment replaces a run of
edges when it is traversable and no dearer). Roadmaps and costed edges are cached per (map,
settings, seed).

Edge cost = length (m) + ``cost_weight`` x integral of the traversability cost along it (m).

Other algorithms (``"bitstar"``, ``"rrtstar"``, ``"informed-rrtstar"``) run OMPL's own
``solve`` in R2, or in SE2 with ``space="dubins"`` / ``"reeds-shepp"`` (curvature-feasible paths,
``turning_radius``), with a Python ``OptimizationObjective`` (``motionCost`` = the same edge cost,
hard motions priced at ``HARD_EDGE_COST``) and a state validity checker on the hard cells. Each has an
iteration budget (``iterations``: batches for BIT*, iterations for RRT*) and a wall-clock cap
(``time_limit``). ``"fmt"`` (FMT*, R2 only, ``iterations`` = samples, default 1000) runs with OMPL's
C++ ``PathLengthOptimizationObjective`` and a Python motion validator that rejects motions through
hard cells (heading-dependent, :func:`~vertiplan.traversability.segment_cost`): the shortest soft
path, traversability cost not minimised (it is reported in ``cost`` all the same). With the Python
objective OMPL 2.0.1's FMT segfaulted the process on the rock testbed. Time-limited anytime runs
are not reproducible; iteration-limited ones are as reproducible as OMPL's process-wide RNG allows.

The parts: :mod:`~vertiplan.planners.ompl_backend` (roadmap growth, OMPL ``solve``),
:mod:`~vertiplan.planners.roadmap_search` (the informed lazy roadmap search),
:mod:`~vertiplan.planners.edge_scoring` (map and model edge costs, shortcutting),
:mod:`~vertiplan.planners.global_path` (:class:`GlobalPath`, :class:`NoPathError`); this module is
the :class:`GlobalPlanner` facade and re-exports their public names.

Never reported as a success: a path with a hard sample on it (every returned path is re-costed).
Bad input (start or goal off the map or in a hard cell, no path, a boxed-in start) raises
:class:`NoPathError` (a ValueError) saying why.
"""

from __future__ import annotations

import math
import time
import weakref
from typing import Any

import numpy as np

from vertiplan.checks import check_map, resolve_robot
from vertiplan.planners.edge_scoring import HARD_PENALTY, MapEdgeCost, ModelEdgeScorer, shortcut
from vertiplan.planners.global_path import GlobalPath, NoPathError, pose_xy_yaw
from vertiplan.planners.ompl_backend import HARD_EDGE_COST, OmplSettings, OmplSolver, grow_roadmap
from vertiplan.planners.roadmap_search import EdgeArrays, RoadmapSearch, edge_arrays
from vertiplan.traversability import TraversabilityMap, traversability_map
from vertiplan.types import ElevationMap, Goal, RobotSpec

__all__ = [
    "ALGORITHMS",
    "HARD_EDGE_COST",
    "HARD_PENALTY",
    "MAX_CELLS",
    "SPACES",
    "GlobalPath",
    "GlobalPlanner",
    "ModelEdgeScorer",
    "NoPathError",
]

# Why the default is our own lazy roadmap search (vertiplan.planners.roadmap_search) beside OMPL's
# planners: on the same maps and goals (docs/RESULTS.md "Global planning numbers", measured with
# benchmarks/global_planning.py, 3 seeds, first-solve CPU s, cost) it is the one that is fast,
# reproducible per seed and soft every time. Rock testbed 3.1 x 1.3 m: prm-roadmap 0.023 s (repeated
# solve 0.004 s), 3/3 traversable, cost 2.56; BIT* 1 batch 0.011 s, 3/3, 2.72, 3 batches 0.035 s, 2/3,
# 2.59; RRT* 1500 iterations 0.76 s, 0/3 (paths through hard cells); FMT* 1000 samples 0.13 s, 3/3,
# 2.60 (length only). Boulder field 10 x 10 m: prm-roadmap 0.19 s (repeated 0.007 s), 3/3, 6.14; BIT*
# 0.037 s, 6.35 / 0.11 s, 6.17; RRT* 8.2 s, 6.13; FMT* 0.09 s, 6.23. The roadmap's edge costs are
# cached per map, while OMPL's solve() re-costs every motion in Python on every call, and BIT* / RRT*
# runs are not reproducible (OMPL's RNG is process-wide).
ALGORITHMS = ("prm-roadmap", "bitstar", "rrtstar", "informed-rrtstar", "fmt")
SPACES = ("r2", "dubins", "reeds-shepp")
MAX_CELLS = 4_000_000
"""Largest map (cells, nx x ny) the global planner accepts: 2000 x 2000, e.g. 20 x 20 m at 1 cm or
40 x 40 m at 2 cm. Its traversability grid and roadmap grow with the map: 2000 x 2000 takes ~10 s and
0.8 GB on one core, 5000 x 5000 64 s and 9.7 GB, so a bigger map is refused up front (crop it or use a
coarser resolution) instead of running out of memory."""

# (map object) -> {(settings, seed): (vertices (V, 2), edges (E, 2) int directed)}
_ROADMAPS: weakref.WeakKeyDictionary[ElevationMap, dict[tuple, tuple[np.ndarray, np.ndarray]]] = (
    weakref.WeakKeyDictionary()
)


class GlobalPlanner:
    """Global path planner over the traversability map of ``map`` (module docstring).

    Args:
        map: the ElevationMap. robot: footprint (default V4W).
        algorithm: one of :data:`ALGORITHMS`. space: "r2" (default), "dubins" or "reeds-shepp"
            (the last two only for the OMPL ``solve`` algorithms).
        seed: roadmap sampling seed (the default algorithm is deterministic per seed).
        milestones: roadmap size (default: ~40 per m^2 of map, 400 to 3000).
        cost_weight: weight of the traversability integral against length in the edge cost.
        iterations: budget of the OMPL ``solve`` algorithms (None: 3 BIT* batches, 1500 RRT*
            iterations). time_limit: wall-clock cap of any OMPL call, s.
        turning_radius: for Dubins / Reeds-Shepp, m (default: the robot's minimum turning radius).
        traversability: a prebuilt TraversabilityMap, or a dict of :func:`traversability_map` kwargs.
        connect_k: milestones the start and goal try to join.
        shortcut: shortcut the found roadmap path (map-scored mode only).
        scorer: a :class:`ModelEdgeScorer` for the model-scored mode (prm-roadmap only): the edges of
            the best path are rolled out with its Dynamics, lazily, up to ``lazy_iterations`` searches.
    """

    def __init__(
        self,
        map: ElevationMap,  # noqa: A002 - public name from the design
        robot: RobotSpec | None = None,
        algorithm: str = "prm-roadmap",
        seed: int = 0,
        *,
        space: str = "r2",
        milestones: int | None = None,
        cost_weight: float = 2.0,
        iterations: int | None = None,
        time_limit: float = 10.0,
        turning_radius: float | None = None,
        traversability: TraversabilityMap | dict[str, Any] | None = None,
        connect_k: int = 20,
        shortcut: bool = True,
        scorer: ModelEdgeScorer | None = None,
        lazy_iterations: int = 40,
    ) -> None:
        if algorithm not in ALGORITHMS:
            raise ValueError(f"unknown algorithm {algorithm!r}; choose one of {', '.join(ALGORITHMS)}")
        if space not in SPACES:
            raise ValueError(f"unknown space {space!r}; choose one of {', '.join(SPACES)}")
        if algorithm in ("prm-roadmap", "fmt") and space != "r2":
            raise ValueError(f"{algorithm} plans in r2; use bitstar or rrtstar for dubins or reeds-shepp")
        if not (math.isfinite(cost_weight) and cost_weight >= 0):
            raise ValueError(f"cost_weight must be finite and >= 0, got {cost_weight!r}")
        if not (math.isfinite(time_limit) and time_limit > 0):
            raise ValueError(f"time_limit must be a positive number of seconds, got {time_limit!r}")
        self.robot = resolve_robot(robot)
        self.algorithm = algorithm
        self.space = space
        self.seed = int(seed)
        self._milestones = None if milestones is None else int(milestones)
        if self._milestones is not None and self._milestones < 10:
            raise ValueError(f"milestones must be >= 10, got {milestones}")
        self.cost_weight = float(cost_weight)
        self.iterations = None if iterations is None else int(iterations)
        self.time_limit = float(time_limit)
        self.turning_radius = (
            self.robot.wheelbase / math.tan(self.robot.max_steer)
            if turning_radius is None
            else float(turning_radius)
        )
        self.connect_k = int(connect_k)
        self.shortcut = bool(shortcut)
        self.scorer = scorer
        self.lazy_iterations = int(lazy_iterations)
        self._trav_arg = traversability
        self._ompl = OmplSolver()
        self.map: ElevationMap | None = None
        self.set_map(map)

    # --- map -------------------------------------------------------------------------------
    def set_map(self, m: ElevationMap) -> None:
        """Plan on ``m`` from now on (builds / fetches its traversability map). ValueError for a map
        of more than :data:`MAX_CELLS` cells."""
        check_map(m)
        nx, ny = m.heights.shape
        if nx * ny > MAX_CELLS:
            raise ValueError(
                f"map of {nx} x {ny} = {nx * ny:,} cells is too large for the global planner (at most "
                f"{MAX_CELLS:,}, vertiplan.planners.global_planner.MAX_CELLS); crop it or use a coarser "
                "resolution"
            )
        t0 = time.perf_counter()
        if isinstance(self._trav_arg, TraversabilityMap):
            if self.map is not None and m is not self.map:
                self._trav_arg = None  # a new map needs its own grid
            tm = self._trav_arg
        else:
            tm = None
        if tm is None:
            kw = dict(self._trav_arg) if isinstance(self._trav_arg, dict) else {}
            tm = traversability_map(m, self.robot, **kw)
        self.map = m
        self.trav = tm
        self._edge_cache = None
        self.trav_seconds = time.perf_counter() - t0

    @property
    def milestones(self) -> int:
        if self._milestones is not None:
            return self._milestones
        lx, ly = self.map.size
        # capped at 3000: on 10 x 10 m boulder fields 3000 and 4000 milestones give the same path
        # costs after shortcutting (within 0.01 %) and the roadmap takes 0.15 s instead of 0.25 s
        return int(np.clip(round(40 * lx * ly), 400, 3000))

    # --- solve -----------------------------------------------------------------------------
    def solve(self, state_or_pose: Any, goal: Goal | Any, *, allow_hard: bool = False) -> GlobalPath:
        """Path from ``state_or_pose`` (State, (x, y), (x, y, yaw) or a 6-pose) to ``goal`` (Goal or
        (x, y)). Raises :class:`NoPathError` when there is none (the message says why).

        ``allow_hard=True`` (prm-roadmap only) is the least-bad fallback for a tracker with no
        traversable path: hard edges stay in the graph at ``HARD_PENALTY`` m-equivalent per metre, and
        the result says so (``info["hard"]`` True, algorithm ``"prm-roadmap-through-hard"``); it is
        never a traversable path."""
        sx, sy, syaw = pose_xy_yaw(state_or_pose)
        g = goal if isinstance(goal, Goal) else Goal(*np.asarray(goal, dtype=np.float64).reshape(-1)[:2])
        if allow_hard and self.algorithm != "prm-roadmap":
            raise ValueError("allow_hard is a prm-roadmap option")
        self._check_endpoint("start", sx, sy, allow_hard)
        self._check_endpoint("goal", g.x, g.y, allow_hard)
        t0 = time.perf_counter()
        if self.algorithm == "prm-roadmap":
            path = self._solve_roadmap(np.array([sx, sy]), np.array([g.x, g.y]), soft=allow_hard)
        else:
            path = self._solve_ompl(np.array([sx, sy, syaw]), np.array([g.x, g.y]))
        path.timings["total"] = time.perf_counter() - t0
        path.timings.setdefault("traversability", 0.0)
        path.info["start_yaw"] = syaw
        return path

    def _check_endpoint(self, which: str, x: float, y: float, allow_hard: bool = False) -> None:
        x0, x1, y0, y1 = self.map.bounds
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            raise NoPathError(
                f"{which} ({x:.3f}, {y:.3f}) is off the map "
                f"(x in [{x0:.2f}, {x1:.2f}], y in [{y0:.2f}, {y1:.2f}])",
                f"{which}_off_map",
            )
        _, hard = self.trav.query(np.array([x, y]))
        if bool(hard) and not allow_hard:
            raise NoPathError(
                f"{which} ({x:.3f}, {y:.3f}) is in a hard cell: no heading is traversable there",
                f"{which}_in_hard_cell",
            )

    # --- edges ---------------------------------------------------------------------------
    @property
    def edge_cost(self) -> MapEdgeCost:
        """The map edge cost on the current traversability map (start exemption: half a wheelbase)."""
        return MapEdgeCost(self.trav, self.cost_weight, 0.5 * self.robot.wheelbase)

    def _edge_cost(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Directed edge costs (E,) and hard flags (E,) of segments a -> b."""
        return self.edge_cost(a, b)

    def _start_edges(self, start: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Edges start -> targets, hard cells within half a wheelbase of the start not counted."""
        return self.edge_cost.from_start(start, targets)

    # --- prm-roadmap -----------------------------------------------------------------------
    def roadmap(self) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
        """(vertices (V, 2), directed edges (E, 2), timings) of the cached PRM* roadmap."""
        key = (self.milestones, self.seed, id(self.trav))
        per_map = _ROADMAPS.setdefault(self.map, {})
        if key in per_map:
            v, e = per_map[key]
            return v, e, {"roadmap": 0.0}
        t0 = time.perf_counter()
        v, e = grow_roadmap(self.trav, self.map.bounds, self.milestones, self.seed, self.time_limit)
        per_map[key] = (v, e)
        return v, e, {"roadmap": time.perf_counter() - t0}

    def _map_edge_cache(self, n_edges: int) -> EdgeArrays:
        """Per (map, roadmap, weight) map-scored roadmap edges, filled as solves need them: cost,
        hard, done."""
        key = (self.milestones, self.seed, id(self.trav), self.cost_weight, n_edges)
        cached = getattr(self, "_edge_cache", None)
        if cached is None or cached[0] != key:
            self._edge_cache = (key, edge_arrays(n_edges))
        return self._edge_cache[1]

    def _model_cache(self, n_edges: int) -> EdgeArrays:
        """Per (map, roadmap, scorer) arrays of model-scored roadmap edges: cost, hard, done."""
        key = (id(self.map), self.milestones, self.seed, id(self.trav), id(self.scorer))
        cache = getattr(self, "_mcache", None)
        if cache is None or cache[0] != key:
            self._mcache = (key, edge_arrays(n_edges))
        return self._mcache[1]

    def _solve_roadmap(self, start: np.ndarray, goal: np.ndarray, soft: bool = False) -> GlobalPath:
        """prm-roadmap: the informed lazy search of the cached roadmap, then shortcutting (map-scored
        mode, not ``soft``)."""
        verts, edges, timings = self.roadmap()
        t0 = time.perf_counter()
        E = edges.shape[0]
        ec = self._map_edge_cache(E)
        mc = self._model_cache(E) if self.scorer is not None else None
        search = RoadmapSearch(
            verts, edges, self.edge_cost, ec, self.scorer, self.map, mc, self.lazy_iterations
        )
        timings["edge_costs"] = time.perf_counter() - t0
        found = search.solve(start, goal, self.connect_k, soft)
        timings["edge_costs"] += found.t_cost
        timings["search"] = found.t_search
        info: dict[str, Any] = {
            "milestones": int(verts.shape[0]),
            "edges": int(E),
            "edges_costed": int(ec["done"].sum()),
            "hard_edges": int(ec["hard"].sum()),
            "informed_rounds": found.rounds,
            "seed": self.seed,
            "graph_cost": found.graph_cost,
        }
        if self.scorer is not None:
            timings["model"] = found.t_model
            info["lazy"] = found.lazy
        xy = found.xy
        t2 = time.perf_counter()
        n_before = len(xy)
        if self.shortcut and self.scorer is None and not soft and len(xy) > 2:
            xy = shortcut(xy, self.edge_cost)
        timings["shortcut"] = time.perf_counter() - t2
        info["shortcut_removed"] = n_before - len(xy)
        if soft:
            return self._finish(xy, "prm-roadmap-through-hard", timings, info, allow_hard=True)
        return self._finish(xy, "prm-roadmap", timings, info)

    # --- OMPL solve() algorithms ---------------------------------------------------------------
    def _solve_ompl(self, start: np.ndarray, goal: np.ndarray) -> GlobalPath:
        cfg = OmplSettings(
            algorithm=self.algorithm,
            space=self.space,
            seed=self.seed,
            iterations=self.iterations,
            time_limit=self.time_limit,
            turning_radius=self.turning_radius,
            cost_weight=self.cost_weight,
        )
        xy, name, timings, info = self._ompl.solve(cfg, self.trav, self.map.bounds, start, goal)
        return self._finish(xy, name, timings, info)

    def _finish(
        self,
        xy: np.ndarray,
        algorithm: str,
        timings: dict[str, float],
        info: dict[str, Any],
        allow_hard: bool = False,
    ) -> GlobalPath:
        if len(xy) == 1:
            xy = np.concatenate([xy, xy], 0)
        d = np.diff(xy, axis=0)
        yaw = np.arctan2(d[:, 1], d[:, 0])
        yaw = np.append(yaw, yaw[-1])
        cost_s, hard_s = self._start_edges(xy[0], xy[1:2])
        cost_r, hard_r = (
            self._edge_cost(xy[1:-1], xy[2:]) if len(xy) > 2 else (np.zeros(0), np.zeros(0, bool))
        )
        hard = bool(hard_s.any() or hard_r.any())
        cost = float(cost_s.sum() + cost_r.sum())
        length = float(np.hypot(d[:, 0], d[:, 1]).sum())
        info.update(hard=hard, n_waypoints=len(xy))
        if hard and not allow_hard:
            raise NoPathError(
                f"{algorithm} returned a path through hard cells (cost {cost:.2f}): not a traversable path",
                "path_through_hard_cells",
            )
        return GlobalPath(
            waypoints=np.concatenate([xy, yaw[:, None]], -1),
            cost=cost,
            length=length,
            algorithm=algorithm,
            timings=timings,
            info=info,
        )
