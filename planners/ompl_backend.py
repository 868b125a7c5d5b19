"""The global planner's OMPL side: the seeded PRM* roadmap (:func:`grow_roadmap`) and OMPL's own
``solve`` algorithms (:class:`OmplSolver`) over a traversability map.

Roadmap: OMPL's PRM* grows it in C++ only (``growRoadmapPtc`` to a fixed number of milestones, with
the all-valid checker so no Python runs per edge); its milestones come from a numpy generator seeded
with ``seed`` (a Python ``ValidStateSampler``, rejection-sampled on the passable cells), so the
roadmap depends only on the map, the settings and the seed (OMPL's own RNG seeds once per process).
It is exported with ``PlannerData`` as vertices and directed edges; costing and search are numpy /
scipy (:mod:`vertiplan.planners.roadmap_search`).

``solve`` algorithms (``"bitstar"``, ``"rrtstar"``, ``"informed-rrtstar"``) run in R2, or in SE2 with
``space="dubins"`` / ``"reeds-shepp"`` (curvature-feasible paths, ``turning_radius``), with a Python
``OptimizationObjective`` (``motionCost`` = the map edge cost, hard motions priced at
``HARD_EDGE_COST``) and a state validity checker on the hard cells. ``"fmt"`` (FMT*, R2 only) runs
with OMPL's C++ ``PathLengthOptimizationObjective`` and a Python motion validator that rejects motions
through hard cells: with the Python objective OMPL 2.0.1's FMT segfaulted the process on the rock
testbed.

ompl is imported inside the functions (an optional heavy dependency: importing
:mod:`vertiplan.planners` does not need it).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from vertiplan.planners.global_path import NoPathError
from vertiplan.traversability import TraversabilityMap, segment_cost

__all__ = ["HARD_EDGE_COST", "OmplSettings", "OmplSolver", "grow_roadmap", "ompl_modules", "seed_ompl_once"]

HARD_EDGE_COST = 1.0e6
"""Cost the OMPL objective gives a motion through a hard cell (finite: the planners compare costs)."""

Bounds = tuple[float, float, float, float]


def ompl_modules() -> tuple[Any, Any]:
    """(ompl.base, ompl.geometric), OMPL's logging lowered to warnings on the first call."""
    from ompl import base as ob  # optional heavy dependency: imported on first use
    from ompl import geometric as og
    from ompl import util as ou

    if not getattr(ompl_modules, "_quiet", False):
        ou.setLogLevel(ou.LOG_WARN)  # OMPL logs every solve at INFO
        ompl_modules._quiet = True  # type: ignore[attr-defined]
    return ob, og


_OMPL_SEED: list[int] = []


def seed_ompl_once(seed: int) -> None:
    """OMPL's RNG can be seeded once per process, before any planner: the first seed wins."""
    if not _OMPL_SEED:
        from ompl import util as ou  # optional heavy dependency

        ou.RNG.setSeed(int(seed) + 1)  # OMPL reads 0 as "choose a random seed"
        _OMPL_SEED.append(int(seed))


def ompl_space(ob: Any, bounds: Bounds, kind: str, turning_radius: float) -> Any:
    """The R2 / Dubins / Reeds-Shepp (``kind``) state space over ``bounds`` (x0, x1, y0, y1), m."""
    x0, x1, y0, y1 = bounds
    if kind == "dubins":
        space = ob.DubinsStateSpace(turning_radius)
    elif kind == "reeds-shepp":
        space = ob.ReedsSheppStateSpace(turning_radius)
    else:
        space = ob.RealVectorStateSpace(2)
    rb = ob.RealVectorBounds(2)
    rb.setLow(0, x0)
    rb.setHigh(0, x1)
    rb.setLow(1, y0)
    rb.setHigh(1, y1)
    space.setBounds(rb)
    return space


def _milestone_points(trav: TraversabilityMap, bounds: Bounds, n: int, seed: int) -> np.ndarray:
    """(n, 2) roadmap milestones, m: uniform inside passable cells, from a numpy generator seeded with
    ``seed``. NoPathError when no cell is passable."""
    rng = np.random.default_rng(seed)
    passable = ~trav.hard_all()
    xs, ys = trav.centres()
    free = np.argwhere(passable)
    if free.shape[0] == 0:
        raise NoPathError("the whole map is hard: nothing to plan over", "map_all_hard")
    res = trav.resolution
    pick = free[rng.integers(0, free.shape[0], n)]
    pts = np.stack([xs[pick[:, 0]], ys[pick[:, 1]]], -1) + rng.uniform(-0.5, 0.5, (n, 2)) * res
    x0, x1, y0, y1 = bounds
    return np.clip(pts, [x0, y0], [x1, y1])


def _export(ob: Any, si: Any, planner: Any) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 2), directed edges (E, 2) int64) of ``planner``'s roadmap via PlannerData."""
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


def grow_roadmap(
    trav: TraversabilityMap, bounds: Bounds, milestones: int, seed: int, time_limit: float
) -> tuple[np.ndarray, np.ndarray]:
    """Grow a PRM* roadmap of ``milestones`` seeded milestones (at most ``time_limit`` s) over the
    passable cells of ``trav``: (vertices (V, 2) m, directed edges (E, 2) int64)."""
    ob, og = ompl_modules()
    seed_ompl_once(seed)  # before any planner exists (the roadmap itself uses our sampler)
    space = ompl_space(ob, bounds, "r2", 0.0)  # the roadmap lives in R2 whatever the solve space
    si = ob.SpaceInformation(space)
    si.setStateValidityChecker(ob.AllValidStateValidityChecker(si))  # C++: no Python per edge
    # pre-drawn milestones (uniform inside passable cells), so the sampler is a plain lookup
    n = milestones
    pts = _milestone_points(trav, bounds, n, seed)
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
    t_end = time.perf_counter() + time_limit
    planner.growRoadmapPtc(
        ob.PlannerTerminationCondition(lambda: planner.milestoneCount() >= n or time.perf_counter() > t_end)
    )
    return _export(ob, si, planner)


def python_cost(
    ob: Any, space: Any, se2: bool, trav: TraversabilityMap, cost_weight: float
) -> tuple[Any, Any, Any]:
    """(getter of (x, y, yaw) from a state, validity callable, OptimizationObjective class) over
    ``trav``; motion cost = the map edge cost, HARD_EDGE_COST through a hard cell."""
    tm = trav
    hard_pos, hard_k, cost_k = tm.hard_all(), tm.hard, tm.cost
    res, ox, oy = tm.resolution, tm.origin[0], tm.origin[1]
    nx, ny = tm.shape
    nyaw, w = tm.n_yaw, cost_weight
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


@dataclass(frozen=True)
class OmplSettings:
    """One ``solve`` call's settings (the GlobalPlanner's): ``algorithm`` and ``space`` by name,
    ``seed`` of OMPL's process-wide RNG (the first seed wins), ``iterations`` budget (None: the
    algorithm's default), ``time_limit`` s, ``turning_radius`` m (SE2 spaces), ``cost_weight``."""

    algorithm: str
    space: str
    seed: int
    iterations: int | None
    time_limit: float
    turning_radius: float
    cost_weight: float


def ompl_planner(og: Any, si: Any, name: str, iterations: int | None) -> tuple[Any, int, Any]:
    """(planner, budget, done callable) for the algorithm ``name`` with its iteration budget."""
    if name == "bitstar":
        planner = og.BITstar(si)
        budget = 3 if iterations is None else iterations
        return planner, budget, lambda: planner.numBatches() > budget  # the first batch is 1
    if name in ("rrtstar", "informed-rrtstar"):
        planner = og.RRTstar(si) if name == "rrtstar" else og.InformedRRTstar(si)
        budget = 1500 if iterations is None else iterations
        return planner, budget, lambda: planner.numIterations() >= budget
    if name == "fmt":
        planner = og.FMT(si)
        budget = 1000 if iterations is None else iterations
        planner.setNumSamples(budget)
        return planner, budget, lambda: False  # FMT* stops by itself after its samples
    raise ValueError(f"unknown algorithm {name!r}")  # GlobalPlanner checked it; kept for safety


class OmplSolver:
    """OMPL's own ``solve`` on a traversability map (module docstring). One per GlobalPlanner: it
    holds the Python motion validator of the last FMT* solve, to which OMPL keeps a raw pointer."""

    def __init__(self) -> None:
        self._validator: Any = None

    def _soft_motion_validator(self, ob: Any, si: Any, trav: TraversabilityMap) -> Any:
        """An OMPL MotionValidator (R2) rejecting straight motions with a hard sample on them."""
        tm = trav

        class _Soft(ob.MotionValidator):
            def checkMotion(self, s1, s2, *rest) -> bool:  # noqa: ANN001, N802 - OMPL API
                _, _, hard = segment_cost(tm, np.array([[s1[0], s1[1]]]), np.array([[s2[0], s2[1]]]))
                return not bool(hard[0])

        self._validator = _Soft(si)  # OMPL keeps a raw pointer: the solver holds the Python object
        return self._validator

    def solve(
        self, cfg: OmplSettings, trav: TraversabilityMap, bounds: Bounds, start: np.ndarray, goal: np.ndarray
    ) -> tuple[np.ndarray, str, dict[str, float], dict[str, Any]]:
        """Run ``cfg.algorithm`` from ``start`` (x, y, yaw) to ``goal`` (x, y) -> (path xy (N, 2) m,
        algorithm name as reported, timings s, info). NoPathError when OMPL finds no exact solution
        in its budget or the path it returns crosses a hard cell."""
        ob, og = ompl_modules()
        seed_ompl_once(cfg.seed)
        x0, x1, y0, y1 = bounds
        se2 = cfg.space != "r2"
        space = ompl_space(ob, bounds, cfg.space, cfg.turning_radius)
        si = ob.SpaceInformation(space)
        get, valid, objective = python_cost(ob, space, se2, trav, cfg.cost_weight)
        si.setStateValidityChecker(valid)
        fmt = cfg.algorithm == "fmt"
        if fmt:
            # FMT* segfaults with a Python objective: C++ path length, hard motions rejected here
            si.setMotionValidator(self._soft_motion_validator(ob, si, trav))
        # the default (discrete) motion validator follows space.interpolate, i.e. the exact Dubins /
        # Reeds-Shepp curve; the bound ReedsSheppMotionValidator crashed the process here
        si.setStateValidityCheckingResolution(max(1e-3, 2 * trav.resolution / max(x1 - x0, y1 - y0)))
        si.setup()
        pdef = ob.ProblemDefinition(si)
        _set_start_and_goal(pdef, space, se2, start, goal)
        obj = ob.PathLengthOptimizationObjective(si) if fmt else objective(si)
        pdef.setOptimizationObjective(obj)
        t0 = time.perf_counter()
        t_end = t0 + cfg.time_limit
        planner, budget, done = ompl_planner(og, si, cfg.algorithm, cfg.iterations)
        planner.setProblemDefinition(pdef)
        planner.setup()
        status = planner.solve(ob.PlannerTerminationCondition(lambda: done() or time.perf_counter() > t_end))
        timings = {"search": time.perf_counter() - t0}
        info: dict[str, Any] = {"status": str(status), "budget": budget, "space": cfg.space, "seed": cfg.seed}
        name = cfg.algorithm
        if not pdef.hasExactSolution():
            raise NoPathError(
                f"{name} found no exact solution within its budget "
                f"({budget}, {cfg.time_limit:g} s): {status}",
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
        return xy, f"{name}-{cfg.space}" if se2 else name, timings, info


def _set_start_and_goal(pdef: Any, space: Any, se2: bool, start: np.ndarray, goal: np.ndarray) -> None:
    """Start (x, y, yaw) and goal (x, y) states of ``pdef``; in SE2 the goal heading is the
    start -> goal direction."""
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
