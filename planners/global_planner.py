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

Never reported as a success: a path with a hard sample on it (every returned path is re-costed).
Bad input (start or goal off the map or in a hard cell, no path, a boxed-in start) raises
:class:`NoPathError` (a ValueError) saying why.
"""

from __future__ import annotations

import math
import time
import weakref
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vertiplan.checks import check_map, resolve_robot
from vertiplan.traversability import TraversabilityMap, segment_cost, traversability_map
from vertiplan.types import ElevationMap, Goal, RobotSpec, State

__all__ = [
    "ALGORITHMS",
    "MAX_CELLS",
    "SPACES",
    "GlobalPath",
    "GlobalPlanner",
    "ModelEdgeScorer",
    "NoPathError",
]

ALGORITHMS = ("prm-roadmap", "bitstar", "rrtstar", "informed-rrtstar", "fmt")
SPACES = ("r2", "dubins", "reeds-shepp")
MAX_CELLS = 4_000_000
"""Largest map (cells, nx x ny) the global planner accepts: 2000 x 2000, e.g. 20 x 20 m at 1 cm or
40 x 40 m at 2 cm. Its traversability grid and roadmap grow with the map: 2000 x 2000 takes ~10 s and
0.8 GB on one core, 5000 x 5000 64 s and 9.7 GB, so a bigger map is refused up front (crop it or use a
coarser resolution) instead of running out of memory."""
HARD_PENALTY = 20.0
"""allow_hard mode: m-equivalent added per metre of a hard edge (a hard metre counts like 20 m)."""
HARD_EDGE_COST = 1.0e6
"""Cost the OMPL objective gives a motion through a hard cell (finite: the planners compare costs)."""


class NoPathError(ValueError):
    """No traversable path: ``reason`` says why ("start_off_map", "goal_in_hard_cell", "no_path", ...)."""

    def __init__(self, message: str, reason: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass
class GlobalPath:
    """A global path. ``waypoints`` (N, 3) x, y (m), yaw (rad: the direction of travel); ``cost``
    (edge-cost units, see module docstring); ``length`` (m); ``algorithm``; ``timings`` (s) by phase;
    ``info`` (milestones, edges, shortcut count, ...)."""

    waypoints: np.ndarray
    cost: float
    length: float
    algorithm: str
    timings: dict[str, float] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.waypoints = np.asarray(self.waypoints, dtype=np.float64).reshape(-1, 3)

    @property
    def xy(self) -> np.ndarray:
        return self.waypoints[:, :2]

    def cumulative(self) -> np.ndarray:
        """(N,) arc length (m) at each waypoint."""
        d = np.hypot(*np.diff(self.xy, axis=0).T) if len(self.xy) > 1 else np.zeros(0)
        return np.concatenate([[0.0], np.cumsum(d)])

    def resample(self, spacing: float = 0.05) -> np.ndarray:
        """(M, 3) points every ``spacing`` m along the polyline (yaw of the segment each lies on)."""
        s = self.cumulative()
        if s[-1] <= 0:
            return self.waypoints[:1].copy()
        q = np.append(np.arange(0.0, s[-1], spacing), s[-1])
        return self.point_at(q)

    def point_at(self, s: np.ndarray | float) -> np.ndarray:
        """(..., 3) points at arc length(s) ``s`` (m), clamped to the path."""
        cum = self.cumulative()
        q = np.clip(np.asarray(s, dtype=np.float64), 0.0, cum[-1])
        if len(cum) == 1:
            return np.broadcast_to(self.waypoints[0], (*q.shape, 3)).copy()
        i = np.clip(np.searchsorted(cum, q, side="right") - 1, 0, len(cum) - 2)
        seg = np.maximum(cum[i + 1] - cum[i], 1e-12)
        t = ((q - cum[i]) / seg)[..., None]
        xy = self.xy[i] * (1 - t) + self.xy[i + 1] * t
        d = self.xy[i + 1] - self.xy[i]
        yaw = np.arctan2(d[..., 1], d[..., 0])
        return np.concatenate([xy, yaw[..., None]], -1)

    def project(self, xy: np.ndarray) -> tuple[float, float]:
        """(arc length s (m) of the closest point on the path, distance (m) from ``xy`` to it)."""
        p = np.asarray(xy, dtype=np.float64)[:2]
        if len(self.xy) == 1:
            return 0.0, float(np.hypot(*(p - self.xy[0])))
        a, b = self.xy[:-1], self.xy[1:]
        d = b - a
        L2 = np.maximum((d * d).sum(-1), 1e-12)
        t = np.clip(((p - a) * d).sum(-1) / L2, 0.0, 1.0)
        c = a + t[:, None] * d
        dist = np.hypot(*(c - p).T)
        i = int(np.argmin(dist))
        return float(self.cumulative()[i] + t[i] * math.sqrt(L2[i])), float(dist[i])


# (map object) -> {(settings, seed): (vertices (V, 2), edges (E, 2) int directed)}
_ROADMAPS: weakref.WeakKeyDictionary[ElevationMap, dict[tuple, tuple[np.ndarray, np.ndarray]]] = (
    weakref.WeakKeyDictionary()
)


def _ompl():
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    if not getattr(_ompl, "_quiet", False):
        ou.setLogLevel(ou.LOG_WARN)  # OMPL logs every solve at INFO
        _ompl._quiet = True  # type: ignore[attr-defined]
    return ob, og


_OMPL_SEED: list[int] = []


def _seed_ompl_once(seed: int) -> None:
    """OMPL's RNG can be seeded once per process, before any planner: the first seed wins."""
    if not _OMPL_SEED:
        from ompl import util as ou

        ou.RNG.setSeed(int(seed) + 1)  # OMPL reads 0 as "choose a random seed"
        _OMPL_SEED.append(int(seed))


def _pose_xy_yaw(state_or_pose: Any) -> tuple[float, float, float]:
    if isinstance(state_or_pose, State):
        p = state_or_pose.pose
        return float(p[0]), float(p[1]), float(p[5])
    p = np.asarray(state_or_pose, dtype=np.float64).reshape(-1)
    if p.shape[0] == 6:
        return float(p[0]), float(p[1]), float(p[5])
    if p.shape[0] in (2, 3):
        return float(p[0]), float(p[1]), float(p[2]) if p.shape[0] == 3 else 0.0
    raise ValueError(f"start must be a State, (x, y), (x, y, yaw) or a 6-pose, got shape {p.shape}")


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
        sx, sy, syaw = _pose_xy_yaw(state_or_pose)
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

    def _edge_cost(
        self, a: np.ndarray, b: np.ndarray, exempt: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Directed edge costs (E,) and hard flags (E,) of segments a -> b."""
        length, integral, hard = segment_cost(self.trav, a, b)
        return length + self.cost_weight * integral, hard

    def roadmap(self) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
        """(vertices (V, 2), directed edges (E, 2), timings) of the cached PRM* roadmap."""
        key = (self.milestones, self.seed, id(self.trav))
        per_map = _ROADMAPS.setdefault(self.map, {})
        if key in per_map:
            v, e = per_map[key]
            return v, e, {"roadmap": 0.0}
        t0 = time.perf_counter()
        v, e = self._grow_roadmap()
        per_map[key] = (v, e)
        return v, e, {"roadmap": time.perf_counter() - t0}

    def _grow_roadmap(self) -> tuple[np.ndarray, np.ndarray]:
        ob, og = _ompl()
        _seed_ompl_once(self.seed)  # before any planner exists (the roadmap itself uses our sampler)
        space = self._ompl_space(ob, "r2")  # the roadmap lives in R2 whatever the solve space
        si = ob.SpaceInformation(space)
        si.setStateValidityChecker(ob.AllValidStateValidityChecker(si))  # C++: no Python per edge
        rng = np.random.default_rng(self.seed)
        passable = ~self.trav.hard_all()
        xs, ys = self.trav.centres()
        free = np.argwhere(passable)
        if free.shape[0] == 0:
            raise NoPathError("the whole map is hard: nothing to plan over", "map_all_hard")
        res = self.trav.resolution
        # pre-drawn milestones (uniform inside passable cells), so the sampler is a plain lookup
        n = self.milestones
        pick = free[rng.integers(0, free.shape[0], n)]
        pts = np.stack([xs[pick[:, 0]], ys[pick[:, 1]]], -1) + rng.uniform(-0.5, 0.5, (n, 2)) * res
        x0, x1, y0, y1 = self.map.bounds
        pts = np.clip(pts, [x0, y0], [x1, y1])
        it = iter(pts.tolist())

        class _Sampler(ob.ValidStateSampler):
            def sample(self, st) -> bool:  # noqa: ANN001 - OMPL state
                x, y = next(it, pts[0].tolist())
                st[0], st[1] = x, y
                return True

            def sampleNear(self, st, near, d) -> bool:  # noqa: ANN001, N802 - OMPL API
                return self.sample(st)

        si.setValidStateSamplerAllocator(lambda si_: _Sampler(si_))
        si.setup()
        pdef = ob.ProblemDefinition(si)
        a, b = space.allocState(), space.allocState()
        a[0], a[1] = pts[0]
        b[0], b[1] = pts[-1]
        pdef.setStartAndGoalStates(a, b)
        planner = og.PRMstar(si)
        planner.setProblemDefinition(pdef)
        planner.setup()
        t_end = time.perf_counter() + self.time_limit
        planner.growRoadmapPtc(
            ob.PlannerTerminationCondition(
                lambda: planner.milestoneCount() >= n or time.perf_counter() > t_end
            )
        )
        pd = ob.PlannerData(si)
        planner.getPlannerData(pd)
        nv = pd.numVertices()
        verts = np.empty((nv, 2))
        src, dst = [], []
        for i in range(nv):
            s = pd.getVertex(i).getState()
            verts[i] = s[0], s[1]
            out = pd.getEdges(i)
            src.extend([i] * len(out))
            dst.extend(out)
        edges = np.stack([np.asarray(src, dtype=np.int64), np.asarray(dst, dtype=np.int64)], -1)
        return verts, edges

    def _soften(self, cost: np.ndarray, hard: np.ndarray, a: np.ndarray, b: np.ndarray):
        """allow_hard mode: hard edges priced at HARD_PENALTY per metre instead of removed."""
        L = np.hypot(*(np.asarray(b) - np.asarray(a)).reshape(-1, 2).T)
        return cost + HARD_PENALTY * L * hard, np.zeros_like(hard)

    def _solve_roadmap(self, start: np.ndarray, goal: np.ndarray, soft: bool = False) -> GlobalPath:
        from scipy.spatial import cKDTree

        verts, edges, timings = self.roadmap()
        t0 = time.perf_counter()
        V, E = verts.shape[0], edges.shape[0]
        # Informed edge set: an edge costs at least its length, so every vertex p of a path of cost
        # <= C lies in the ellipse |s - p| + |p - g| <= C. Only the roadmap edges with both ends in
        # the ellipse of the current bound are costed and searched; when the best path found costs
        # more than the bound, the bound grows to that cost and the search repeats -- the result is
        # the optimum over the whole roadmap, but a first solve costs only the edges near the
        # straight line (roadmap edge costs are cached per map and roadmap as they are computed).
        dv = np.hypot(*(verts - start).T) + np.hypot(*(verts - goal).T)
        de = np.maximum(dv[edges[:, 0]], dv[edges[:, 1]])
        direct = float(np.hypot(*(goal - start)))
        ec = self._map_edge_cache(E)
        timings["edge_costs"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        tree = cKDTree(verts)
        k = min(self.connect_k, V)
        _, near_s = tree.query(start, k)
        _, near_g = tree.query(goal, k)
        near_s, near_g = np.atleast_1d(near_s), np.atleast_1d(near_g)
        # the start is exempt from hard cells within a robot half-length (it is where the robot is)
        cs, hs = self._start_edges(start, verts[near_s])
        cg, hg = self._edge_cost(verts[near_g], np.repeat(goal[None], len(near_g), 0))
        # direct start -> goal segment too (short problems)
        cd, hd = self._start_edges(start, goal[None])
        if soft:
            cs, hs = self._soften(cs, hs, start[None], verts[near_s])
            cg, hg = self._soften(cg, hg, verts[near_g], goal[None])
            cd, hd = self._soften(cd, hd, start[None], goal[None])
        if (~hs).sum() == 0 and hd[0]:
            raise NoPathError(
                f"start ({start[0]:.3f}, {start[1]:.3f}) is boxed in: "
                "every edge leaving it crosses a hard cell",
                "start_boxed_in",
            )
        if (~hg).sum() == 0 and hd[0]:
            raise NoPathError(
                f"goal ({goal[0]:.3f}, {goal[1]:.3f}) is boxed in: "
                "every edge reaching it crosses a hard cell",
                "goal_boxed_in",
            )
        S, G = V, V + 1
        allv = np.concatenate([verts, start[None], goal[None]], 0)
        mc = self._model_cache(E) if self.scorer is not None else None
        lazy = {"iterations": 0, "edges_scored": 0, "edges_rejected": 0, "converged": self.scorer is None}
        t_model = t_cost = 0.0
        bound = 1.02 * direct + 0.2  # m; a first guess (a near-straight path), grown as needed
        rounds = 0
        while True:
            rounds += 1
            everything = bound >= float(de.max(initial=0.0))
            sel = np.flatnonzero(de <= bound) if not everything else np.arange(E)
            todo = sel[~ec["done"][sel]]
            if todo.size:
                tc = time.perf_counter()
                c_new, h_new = self._edge_cost(verts[edges[todo, 0]], verts[edges[todo, 1]])
                ec["cost"][todo], ec["hard"][todo], ec["done"][todo] = c_new, h_new, True
                t_cost += time.perf_counter() - tc
            cost, hard = ec["cost"][sel], ec["hard"][sel]
            if soft:
                cost, hard = self._soften(cost, hard, verts[edges[sel, 0]], verts[edges[sel, 1]])
            rm = sel[~hard]  # combined index i < len(rm) is roadmap edge rm[i]
            n_rm = len(rm)
            rows = np.concatenate(
                [edges[rm, 0], np.full(int((~hs).sum()), S), near_g[~hg], [S] if not hd[0] else []]
            ).astype(np.int64)
            cols = np.concatenate(
                [edges[rm, 1], near_s[~hs], np.full(int((~hg).sum()), G), [G] if not hd[0] else []]
            ).astype(np.int64)
            vals = np.concatenate([cost[~hard], cs[~hs], cg[~hg], cd[~hd]])
            alive = np.ones(len(vals), dtype=bool)
            verified = np.zeros(len(vals), dtype=bool)
            if mc is not None:
                # model scores of roadmap edges persist across solves on this map (replans are cheap)
                done = mc["done"][rm]
                vals[:n_rm] = np.where(done, mc["cost"][rm], vals[:n_rm])
                alive[:n_rm] = ~(done & mc["hard"][rm])
                verified[:n_rm] = done
            found, tm_used = self._lazy_search(
                rows, cols, vals, alive, verified, allv, S, G, rm, n_rm, mc, lazy
            )
            t_model += tm_used
            if found is not None:
                dist_g, order = found
                if everything or dist_g <= bound + 1e-9:
                    break
                bound = dist_g  # a cheaper path, if any, lies inside the ellipse of this cost
            elif everything:
                raise NoPathError(
                    f"no traversable path from ({start[0]:.3f}, {start[1]:.3f}) to ({goal[0]:.3f}, "
                    f"{goal[1]:.3f}) on the roadmap ({V} milestones, {int(ec['hard'].sum())} of "
                    f"{E} edges hard, {lazy['edges_rejected']} rejected by the model)",
                    "no_path",
                )
            else:
                bound = direct + 2.0 * (bound - direct)  # nothing inside: widen the ellipse
        timings["edge_costs"] += t_cost
        timings["search"] = time.perf_counter() - t1 - t_model - t_cost
        info: dict[str, Any] = {
            "milestones": int(V),
            "edges": int(E),
            "edges_costed": int(ec["done"].sum()),
            "hard_edges": int(ec["hard"].sum()),
            "informed_rounds": rounds,
            "seed": self.seed,
            "graph_cost": float(dist_g),
        }
        if self.scorer is not None:
            timings["model"] = t_model
            info["lazy"] = lazy
        xy = allv[order]
        t2 = time.perf_counter()
        n_before = len(xy)
        if self.shortcut and self.scorer is None and not soft and len(xy) > 2:
            xy = self._shortcut(xy)
        timings["shortcut"] = time.perf_counter() - t2
        info["shortcut_removed"] = n_before - len(xy)
        if soft:
            return self._finish(xy, "prm-roadmap-through-hard", timings, info, allow_hard=True)
        return self._finish(xy, "prm-roadmap", timings, info)

    def _lazy_search(
        self,
        rows: np.ndarray,
        cols: np.ndarray,
        vals: np.ndarray,
        alive: np.ndarray,
        verified: np.ndarray,
        allv: np.ndarray,
        S: int,
        G: int,
        rm: np.ndarray,
        n_rm: int,
        mc: dict[str, np.ndarray] | None,
        lazy: dict[str, Any],
    ) -> tuple[tuple[float, list[int]] | None, float]:
        """Dijkstra S -> G over the given edges; with a scorer, LazySP: roll out the best path's
        unverified edges, update, search again, until its edges are all verified (or the budget is
        spent). -> ((cost, vertex order) or None when G is unreachable, seconds in the model)."""
        from scipy.sparse import csr_matrix
        from scipy.sparse.csgraph import dijkstra

        n_nodes = allv.shape[0]
        t_model = 0.0
        while True:
            graph = csr_matrix((vals[alive], (rows[alive], cols[alive])), shape=(n_nodes, n_nodes))
            dist, pred = dijkstra(graph, indices=S, return_predecessors=True)
            if not math.isfinite(dist[G]):
                return None, t_model
            order = [G]
            while order[-1] != S:
                order.append(int(pred[order[-1]]))
            order.reverse()
            if mc is None or lazy["iterations"] >= self.lazy_iterations:
                return (float(dist[G]), order), t_model
            # the path's edges (first matching alive edge index for each consecutive pair)
            key = rows * n_nodes + cols
            want = np.array(order[:-1], dtype=np.int64) * n_nodes + np.array(order[1:], dtype=np.int64)
            idx = np.flatnonzero(np.isin(key, want) & alive)
            todo = idx[~verified[idx]]
            if todo.size == 0:
                lazy["converged"] = True
                return (float(dist[G]), order), t_model
            tm0 = time.perf_counter()
            c_m, h_m = self.scorer.score(self.map, allv[rows[todo]], allv[cols[todo]])
            t_model += time.perf_counter() - tm0
            vals[todo] = c_m
            alive[todo] = ~h_m
            verified[todo] = True
            in_rm = todo < n_rm
            mc["cost"][rm[todo[in_rm]]] = c_m[in_rm]
            mc["hard"][rm[todo[in_rm]]] = h_m[in_rm]
            mc["done"][rm[todo[in_rm]]] = True
            lazy["iterations"] += 1
            lazy["edges_scored"] += int(todo.size)
            lazy["edges_rejected"] += int(h_m.sum())

    def _map_edge_cache(self, n_edges: int) -> dict[str, np.ndarray]:
        """Per (map, roadmap, weight) map-scored roadmap edges, filled as solves need them: cost,
        hard, done."""
        key = (self.milestones, self.seed, id(self.trav), self.cost_weight, n_edges)
        cached = getattr(self, "_edge_cache", None)
        if cached is None or cached[0] != key:
            arrays = {
                "cost": np.zeros(n_edges),
                "hard": np.zeros(n_edges, dtype=bool),
                "done": np.zeros(n_edges, dtype=bool),
            }
            self._edge_cache = (key, arrays)
        return self._edge_cache[1]

    def _model_cache(self, n_edges: int) -> dict[str, np.ndarray]:
        """Per (map, roadmap, scorer) arrays of model-scored roadmap edges: cost, hard, done."""
        key = (id(self.map), self.milestones, self.seed, id(self.trav), id(self.scorer))
        cache = getattr(self, "_mcache", None)
        if cache is None or cache[0] != key:
            arrays = {
                "cost": np.zeros(n_edges),
                "hard": np.zeros(n_edges, dtype=bool),
                "done": np.zeros(n_edges, dtype=bool),
            }
            self._mcache = (key, arrays)
        return self._mcache[1]

    def _start_edges(self, start: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Edges start -> targets, hard cells within half a wheelbase of the start not counted."""
        a = np.repeat(start[None], len(targets), 0)
        d = targets - a
        L = np.hypot(d[:, 0], d[:, 1])
        r = 0.5 * self.robot.wheelbase
        frac = np.clip(r / np.maximum(L, 1e-9), 0.0, 1.0)[:, None]
        mid = a + frac * d
        c1, _ = self._edge_cost(a, np.where(L[:, None] > 1e-9, mid, a + 1e-6))
        c2, h2 = self._edge_cost(mid, targets)
        h2 = np.where(L > r, h2, False)
        return c1 + c2, h2

    def _shortcut(self, xy: np.ndarray) -> np.ndarray:
        """Greedy shortcutting: from each kept point jump to the farthest later point whose straight
        segment is traversable and no dearer than the path between them."""
        seg_c, _ = self._edge_cost(xy[:-1], xy[1:])
        cum = np.concatenate([[0.0], np.cumsum(seg_c)])
        out = [0]
        i = 0
        n = len(xy)
        while i < n - 1:
            js = np.arange(i + 1, n)
            if i == 0:
                c, h = self._start_edges(xy[0], xy[js])
            else:
                c, h = self._edge_cost(np.repeat(xy[i][None], len(js), 0), xy[js])
            ok = (~h) & (c <= cum[js] - cum[i] + 1e-9)
            ok[0] = True  # the next point is always reachable (it is on the found path)
            i = int(js[np.nonzero(ok)[0].max()])
            out.append(i)
        return xy[out]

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

    # --- OMPL solve() algorithms ---------------------------------------------------------------
    def _ompl_space(self, ob: Any, kind: str | None = None) -> Any:
        """The R2 / Dubins / Reeds-Shepp state space (``kind``, default this planner's) over the
        map's bounds."""
        kind = self.space if kind is None else kind
        x0, x1, y0, y1 = self.map.bounds
        if kind == "dubins":
            space = ob.DubinsStateSpace(self.turning_radius)
        elif kind == "reeds-shepp":
            space = ob.ReedsSheppStateSpace(self.turning_radius)
        else:
            space = ob.RealVectorStateSpace(2)
        bounds = ob.RealVectorBounds(2)
        bounds.setLow(0, x0)
        bounds.setHigh(0, x1)
        bounds.setLow(1, y0)
        bounds.setHigh(1, y1)
        space.setBounds(bounds)
        return space

    def _python_cost(self, ob: Any, space: Any, se2: bool) -> tuple[Any, Any, Any]:
        """(getter of (x, y, yaw) from a state, validity callable, OptimizationObjective class) over
        the traversability map; motion cost = the edge cost, HARD_EDGE_COST through a hard cell."""
        tm = self.trav
        hard_pos, hard_k, cost_k = tm.hard_all(), tm.hard, tm.cost
        res, ox, oy = tm.resolution, tm.origin[0], tm.origin[1]
        nx, ny = tm.shape
        nyaw, w = tm.n_yaw, self.cost_weight
        step = res  # Python per sample: one sample per cell keeps motionCost ~10-50 us
        two_pi = 2 * math.pi
        tmp = space.allocState()

        def get(s) -> tuple[float, float, float]:  # noqa: ANN001 - OMPL state
            if se2:
                return s.getX(), s.getY(), s.getYaw()
            return s[0], s[1], 0.0

        def valid(s) -> bool:  # noqa: ANN001
            x, y, _ = get(s)
            i, j = int((x - ox) / res), int((y - oy) / res)
            return 0 <= i < nx and 0 <= j < ny and not hard_pos[i, j]

        def seg_cost(ax: float, ay: float, bx: float, by: float) -> float:
            L = math.hypot(bx - ax, by - ay)
            n = max(1, int(L / step) + 1)
            k = int(round(math.atan2(by - ay, bx - ax) / two_pi * nyaw)) % nyaw
            acc = 0.0
            for q in range(n):
                t = (q + 0.5) / n
                i, j = int((ax + t * (bx - ax) - ox) / res), int((ay + t * (by - ay) - oy) / res)
                if i < 0 or j < 0 or i >= nx or j >= ny or hard_k[k, i, j]:
                    return HARD_EDGE_COST
                acc += cost_k[k, i, j]
            return L + w * acc * L / n

        class _Objective(ob.OptimizationObjective):
            def motionCost(self, s1, s2):  # noqa: ANN001, N802 - OMPL API
                ax, ay, _ = get(s1)
                bx, by, _ = get(s2)
                if not se2:
                    return ob.Cost(seg_cost(ax, ay, bx, by))
                # follow the curve: cost of the chords between interpolated states
                n = max(1, int(space.distance(s1, s2) / 0.1))
                total, px, py = 0.0, ax, ay
                for q in range(1, n + 1):
                    space.interpolate(s1, s2, q / n, tmp)
                    qx, qy = tmp.getX(), tmp.getY()
                    total += seg_cost(px, py, qx, qy)
                    px, py = qx, qy
                return ob.Cost(total)

            def stateCost(self, s):  # noqa: ANN001, N802
                return ob.Cost(0.0)

        return get, valid, _Objective

    def _ompl_planner(self, og: Any, si: Any) -> tuple[Any, int, Any]:
        """(planner, budget, done callable) for ``self.algorithm`` with its iteration budget."""
        name = self.algorithm
        if name == "bitstar":
            planner = og.BITstar(si)
            budget = 3 if self.iterations is None else self.iterations
            return planner, budget, lambda: planner.numBatches() > budget  # the first batch is 1
        if name in ("rrtstar", "informed-rrtstar"):
            planner = og.RRTstar(si) if name == "rrtstar" else og.InformedRRTstar(si)
            budget = 1500 if self.iterations is None else self.iterations
            return planner, budget, lambda: planner.numIterations() >= budget
        if name == "fmt":
            planner = og.FMT(si)
            budget = 1000 if self.iterations is None else self.iterations
            planner.setNumSamples(budget)
            return planner, budget, lambda: False  # FMT* stops by itself after its samples
        raise ValueError(f"unknown algorithm {name!r}")  # __init__ checked it; kept for safety

    def _soft_motion_validator(self, ob: Any, si: Any) -> Any:
        """An OMPL MotionValidator (R2) rejecting straight motions with a hard sample on them."""
        tm = self.trav

        class _Soft(ob.MotionValidator):
            def checkMotion(self, s1, s2, *rest) -> bool:  # noqa: ANN001, N802 - OMPL API
                _, _, hard = segment_cost(tm, np.array([[s1[0], s1[1]]]), np.array([[s2[0], s2[1]]]))
                return not bool(hard[0])

        self._validator = _Soft(si)  # OMPL keeps a raw pointer: the planner holds the Python object
        return self._validator

    def _solve_ompl(self, start: np.ndarray, goal: np.ndarray) -> GlobalPath:
        ob, og = _ompl()
        _seed_ompl_once(self.seed)
        x0, x1, y0, y1 = self.map.bounds
        se2 = self.space != "r2"
        space = self._ompl_space(ob)
        si = ob.SpaceInformation(space)
        get, valid, objective = self._python_cost(ob, space, se2)
        si.setStateValidityChecker(valid)
        fmt = self.algorithm == "fmt"
        if fmt:
            # FMT* segfaults with a Python objective: C++ path length, hard motions rejected here
            si.setMotionValidator(self._soft_motion_validator(ob, si))
        # the default (discrete) motion validator follows space.interpolate, i.e. the exact Dubins /
        # Reeds-Shepp curve; the bound ReedsSheppMotionValidator crashed the process here
        si.setStateValidityCheckingResolution(max(1e-3, 2 * self.trav.resolution / max(x1 - x0, y1 - y0)))
        si.setup()
        pdef = ob.ProblemDefinition(si)
        a, b = space.allocState(), space.allocState()
        if se2:
            a.setX(start[0])
            a.setY(start[1])
            a.setYaw(start[2])
            b.setX(goal[0])
            b.setY(goal[1])
            b.setYaw(math.atan2(goal[1] - start[1], goal[0] - start[0]))
        else:
            a[0], a[1] = start[0], start[1]
            b[0], b[1] = goal[0], goal[1]
        pdef.setStartAndGoalStates(a, b, 0.05)
        obj = ob.PathLengthOptimizationObjective(si) if fmt else objective(si)
        pdef.setOptimizationObjective(obj)
        t0 = time.perf_counter()
        t_end = t0 + self.time_limit
        planner, budget, done = self._ompl_planner(og, si)
        planner.setProblemDefinition(pdef)
        planner.setup()
        status = planner.solve(ob.PlannerTerminationCondition(lambda: done() or time.perf_counter() > t_end))
        timings = {"search": time.perf_counter() - t0}
        info: dict[str, Any] = {
            "status": str(status),
            "budget": budget,
            "space": self.space,
            "seed": self.seed,
        }
        name = self.algorithm
        if not pdef.hasExactSolution():
            raise NoPathError(
                f"{name} found no exact solution within its budget "
                f"({budget}, {self.time_limit:g} s): {status}",
                "no_path",
            )
        path = pdef.getSolutionPath()
        if se2:
            path.interpolate(max(2, int(path.length() / 0.05)))
        xy = np.array([[s.getX(), s.getY()] if se2 else [s[0], s[1]] for s in path.getStates()])
        info["ompl_cost"] = float(path.cost(obj).value())
        if info["ompl_cost"] >= HARD_EDGE_COST:
            raise NoPathError(
                f"{name} returned a path through hard cells (OMPL cost {info['ompl_cost']:.3g})",
                "path_through_hard_cells",
            )
        return self._finish(xy, f"{name}-{self.space}" if se2 else name, timings, info)


class ModelEdgeScorer:
    """Model-scored edges: each straight edge becomes a short action sequence (throttle
    ``speed`` / max_speed, steering 0, enough steps to cover it plus the acceleration lag) rolled out
    with a pipeline's own ``Dynamics`` from the robot at rest at the edge's start (set on the
    terrain), and scored with the MPPI cost terms: rollover, stuck, high_centre, steep_face, map.
    An edge is hard when a term declares it infeasible (rollover past 60 deg) or the stuck term
    exceeds ``stuck_hard`` (the model predicts a stall); otherwise its cost is
    length x (1 + ``cost_weight`` x the summed weighted terms).

    Used lazily by :class:`GlobalPlanner` (LazySP): search on the cheap map cost, roll out only the
    edges of the current best path, update, search again, until the best path's edges are all
    model-verified (or the budget runs out: ``info["lazy"]`` says which)."""

    def __init__(
        self,
        dynamics: Any,
        robot: RobotSpec | None = None,
        speed: float = 0.5,
        stuck_hard: float = 0.5,
        cost_weight: float = 2.0,
        batch: int = 256,
    ) -> None:
        if not callable(getattr(dynamics, "rollout", None)):
            raise ValueError(
                f"dynamics must have rollout(state, actions, map), got {type(dynamics).__name__}"
            )
        from vertiplan.costs import (
            CostFunction,
            HighCentreCost,
            MapCost,
            RolloverCost,
            SteepFaceCost,
            StuckCost,
        )

        self.dynamics = dynamics
        self.robot = resolve_robot(robot or getattr(dynamics, "robot", None))
        self.speed = float(speed)
        self.stuck_hard = float(stuck_hard)
        self.cost_weight = float(cost_weight)
        self.costs = CostFunction([RolloverCost(), StuckCost(), HighCentreCost(), SteepFaceCost(), MapCost()])
        if int(batch) < 1:
            raise ValueError(f"batch must be >= 1 edges per rollout call, got {batch!r}")
        self.batch = int(batch)
        self.calls = 0  # Dynamics.rollout calls
        self.edges = 0  # edges rolled out
        self.seconds = 0.0

    def score(self, m: ElevationMap, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Edges a -> b ((E, 2) each) -> (cost (E,), hard (E,)).

        All E edges are rolled out in one ``Dynamics.rollout`` call per ``batch`` edges, each sample
        from its own start state (the Dynamics protocol's list-of-States form), padded to the
        longest edge's step count: models are causal, so an edge's first n steps are what n steps
        alone would give; each edge is then scored on its own n steps."""
        import torch

        from vertiplan.costs import CostContext
        from vertiplan.terrain import MapGrid, rest_height_of, terrain_attitude

        t0 = time.perf_counter()
        a = np.asarray(a, dtype=np.float64).reshape(-1, 2)
        b = np.asarray(b, dtype=np.float64).reshape(-1, 2)
        E = len(a)
        cost = np.zeros(E)
        hard = np.zeros(E, dtype=bool)
        if E == 0:
            return cost, hard
        dev = torch.device(getattr(self.dynamics, "device", "cpu"))
        grid = MapGrid.from_map(m, device=dev)
        thr = min(1.0, self.speed / self.robot.max_speed)
        d = b - a
        L = np.hypot(d[:, 0], d[:, 1])
        yaw = np.arctan2(d[:, 1], d[:, 0])
        n = np.maximum(2, np.ceil(L / (self.speed * 0.1)).astype(np.int64)) + 3  # + the acceleration lag
        z, roll, pitch = terrain_attitude(
            grid,
            torch.tensor(a, dtype=torch.float32, device=dev),
            torch.tensor(yaw, dtype=torch.float32, device=dev),
            self.robot,
            rest_height_of(self.robot),
        )
        starts = np.stack(
            [a[:, 0], a[:, 1], z.cpu().numpy(), roll.cpu().numpy(), pitch.cpu().numpy(), yaw], -1
        )
        states = [State.at_rest(p) for p in starts]
        stuck_w = max(self.costs.terms[1].weight, 1e-9)
        for s0 in range(0, E, self.batch):
            idx = np.arange(s0, min(E, s0 + self.batch))
            acts = torch.zeros(len(idx), int(n[idx].max()), 2, device=dev)
            acts[..., 0] = thr
            with torch.inference_mode():
                poses = self.dynamics.rollout([states[e] for e in idx], acts, m).to(dev, torch.float32)
                self.calls += 1
                for r, e in enumerate(idx):
                    ctx = CostContext(
                        goal=Goal(float(b[e][0]), float(b[e][1])),
                        map=grid,
                        state=states[e],
                        robot=self.robot,
                        device=dev,
                        bounds=m.bounds,
                    )
                    res = self.costs(poses[r : r + 1, : n[e]], acts[r : r + 1, : n[e]], ctx)
                    stuck = float(res.terms["stuck"][0]) / stuck_w
                    hard[e] = bool(res.infeasible[0]) or stuck > self.stuck_hard
                    cost[e] = L[e] * (1.0 + self.cost_weight * float(res.total[0]))
        self.edges += E
        self.seconds += time.perf_counter() - t0
        return cost, hard
