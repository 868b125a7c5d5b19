"""Navigation function: the route-aware cost-to-go every MPPI pipeline measures progress along.

Straight-line distance to the goal says nothing about the rock in the way, and a parked robot pays
the same straight-line cost every step, so a planner that prices hazards truthfully learns to wait.
A navigation function prices the route instead: ``values[i, j]`` is the least route cost (m-equivalent,
``length + cost_weight * integral of the traversability cost``, the global planner's edge cost) from
cell (i, j) to the goal over the calibrated traversability grid (:mod:`vertiplan.traversability`),
one Dijkstra per map and goal (:func:`vertiplan.traversability.route_distances`, ~0.15 s for a
3.1 m x 1.3 m testbed at 4 cm, plus ~0.3 s for the grid itself, cached per map object). The
``progress`` cost term (:class:`vertiplan.costs.ProgressCost`) divides it by a reference speed, so
waiting costs time and a way around a rock is cheaper than one through it.

Cells within :data:`EDGE_MARGIN` of the map's edge cost more (no terrain beyond it). The goal
region is every cell within half the goal tolerance that some heading can hold (a goal
beside a rock is still reachable). Cells that cannot reach the goal region over traversable moves
(inside a hard zone, behind a wall) get the value of the nearest reachable cell plus
:data:`DETOUR` x the distance to it, so the field stays finite with a slope out of the hard zone.

Fallbacks (flagged, never silent; the planner copies them into ``PlanInfo.fallback`` / ``reason``):

- ``straight_line``: the goal is off the map, or every cell of the goal region is hard; the field
  is then the straight-line distance to the goal.
- ``no_route`` (decided per plan): the robot is more than :data:`NO_ROUTE_RADIUS` from every cell that
  reaches the goal (a walled-off goal); progress is then priced through the hard cells.

Blocked discs (``blocked=((x, y, r), ...)``, m): cells the robot found it cannot pass although the
map calls them traversable (a planner that stalled there, :mod:`vertiplan.planners.mppi`) cost
:data:`BLOCKED_COST` more, so the route goes round them where there is a way round.

A map with no measured cell cannot be built (:class:`vertiplan.ElevationMap` refuses it); unknown
cells are traversable at the traversability map's ``unknown_cost``, so a map with holes gives a route
through them at a price.

    nav = navigation_field(m, goal)               # cached per (map object, goal, robot, blocked)
    ctx = cost_context(m, goal, state)            # a CostContext carrying it
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy import ndimage
from torch import Tensor

from vertiplan.checks import check_goal, check_map, resolve_robot
from vertiplan.costs import CostContext
from vertiplan.traversability import route_distances, traversability_map
from vertiplan.types import DT, ElevationMap, Goal, RobotSpec, State

__all__ = [
    "BLOCKED_COST",
    "DETOUR",
    "NO_ROUTE_RADIUS",
    "NavigationField",
    "navigation_field",
    "cost_context",
]

NAV_COST_WEIGHT = 2.0
"""Weight of the traversability cost in the route cost (the global planner's ``cost_weight``)."""
DETOUR = 4.0
"""Route cost per metre (m-equivalent / m) of the straight way out of a cell that cannot reach the
goal to the nearest one that can: 4x the price of open ground, so leaving a hard zone the short way
is preferred, and driving through one is priced, not forbidden."""
EDGE_MARGIN = 0.3
"""m; cells closer than this to the map's edge cost up to :data:`EDGE_COST` more (quadratic ramp):
past the edge there is no terrain (the simulator's off_map), and a route hugging it leaves a
model that drifts a few centimetres sideways no room. About the robot's half length plus 6 cm."""
EDGE_COST = 2.0
"""Traversability-cost units added at the very edge (the ramp's top; a hard pose scores 1)."""
NO_ROUTE_RADIUS = 0.25
"""m; a robot farther than this from every cell that reaches the goal has no route (``no_route``).
Closer is the normal case of a robot inside the inflated margin of a rock it is passing."""
BLOCKED_COST = 10.0
"""Traversability-cost units added inside a blocked disc: with ``cost_weight`` 2 a metre through one
costs 21 m of open ground, so any real way round is cheaper, and a route with none still exists."""


@dataclass(frozen=True, eq=False)
class NavigationField:
    """Cost-to-go to one goal on a grid (module docstring).

    Attributes:
        values: (nx, ny) float32, finite, >= 0; m-equivalent route cost from each cell centre.
        reachable: (nx, ny) bool; the cell reaches the goal region over traversable moves.
        origin: (x, y) of the grid's lower outer corner (m). resolution: cell size (m).
        goal: (x, y) m. fallback: None, or "straight_line" (values are plain distances). reason: why.
    """

    values: np.ndarray
    reachable: np.ndarray
    origin: tuple[float, float]
    resolution: float
    goal: tuple[float, float]
    fallback: str | None = None
    reason: str = ""
    _tensors: dict = field(default_factory=dict, repr=False)
    _near: list = field(default_factory=list, repr=False)

    def _on(self, device: torch.device) -> Tensor:
        t = self._tensors.get(device)
        if t is None:
            t = self._tensors[device] = torch.as_tensor(self.values, dtype=torch.float64, device=device)
        return t

    def query(self, xy: Tensor) -> Tensor:
        """Cost-to-go (m-equivalent) at world points ``xy`` (..., 2), bilinear between cell centres;
        beyond the grid, the edge value plus the straight distance to the grid (finite everywhere)."""
        v = self._on(xy.device)
        nx, ny = v.shape
        # float64 from here: the grid index of a point tens of metres from 0 keeps its digits (a plan
        # must not depend on where the map sits, vertiplan.frames)
        xy = xy.double()
        u = (xy[..., 0] - self.origin[0]) / self.resolution - 0.5
        w = (xy[..., 1] - self.origin[1]) / self.resolution - 0.5
        uc, wc = u.clamp(0.0, nx - 1.0), w.clamp(0.0, ny - 1.0)
        i0 = uc.floor().clamp(max=nx - 2 if nx > 1 else 0).long()
        j0 = wc.floor().clamp(max=ny - 2 if ny > 1 else 0).long()
        i1, j1 = (i0 + 1).clamp(max=nx - 1), (j0 + 1).clamp(max=ny - 1)
        fu, fw = uc - i0, wc - j0
        val = (
            v[i0, j0] * (1 - fu) * (1 - fw)
            + v[i1, j0] * fu * (1 - fw)
            + v[i0, j1] * (1 - fu) * fw
            + v[i1, j1] * fu * fw
        )
        outside = torch.hypot(u - uc, w - wc) * self.resolution
        return (val + outside).float()

    def route_gap(self, xy: np.ndarray) -> float:
        """Distance (m) from world point ``xy`` (2,) to the nearest cell that reaches the goal."""
        if not self._near:
            self._near.append(ndimage.distance_transform_edt(~self.reachable) * self.resolution)
        nx, ny = self.values.shape
        i = int(np.clip((xy[0] - self.origin[0]) // self.resolution, 0, nx - 1))
        j = int(np.clip((xy[1] - self.origin[1]) // self.resolution, 0, ny - 1))
        return float(self._near[0][i, j])


_CACHE: weakref.WeakKeyDictionary[ElevationMap, dict[tuple, NavigationField]] = weakref.WeakKeyDictionary()


def navigation_field(
    m: ElevationMap,
    goal: Goal,
    robot: RobotSpec | None = None,
    *,
    cost_weight: float = NAV_COST_WEIGHT,
    blocked: tuple[tuple[float, float, float], ...] = (),
) -> NavigationField:
    """The navigation function of ``m`` towards ``goal`` (cached per map object, goal, robot and
    ``blocked`` discs (x, y, radius) m, each priced :data:`BLOCKED_COST` more; a new map object, e.g.
    from ``planner.set_map``, builds a new one)."""
    check_map(m)
    check_goal(goal)
    robot = resolve_robot(robot)
    blocked = tuple((float(x), float(y), float(r)) for x, y, r in blocked)
    if not all(math.isfinite(v) for disc in blocked for v in disc) or any(r <= 0 for _, _, r in blocked):
        raise ValueError(f"blocked discs must be finite (x, y, radius > 0) in m, got {blocked}")
    key = (round(goal.x, 6), round(goal.y, 6), round(goal.tolerance, 6), robot, float(cost_weight), blocked)
    per_map = _CACHE.setdefault(m, {})
    nav = per_map.get(key)
    if nav is None:
        nav = per_map[key] = _build(m, goal, robot, float(cost_weight), blocked)
    return nav


def _build(
    m: ElevationMap,
    goal: Goal,
    robot: RobotSpec,
    cost_weight: float,
    blocked: tuple[tuple[float, float, float], ...] = (),
) -> NavigationField:
    tm = traversability_map(m, robot)
    xs, ys = tm.centres()
    cx, cy = np.meshgrid(xs, ys, indexing="ij")
    dist = np.hypot(cx - goal.x, cy - goal.y)
    gxy = (float(goal.x), float(goal.y))

    def straight(reason: str) -> NavigationField:
        none = np.zeros(dist.shape, dtype=bool)
        return NavigationField(
            dist.astype(np.float32), none, tm.origin, tm.resolution, gxy, "straight_line", reason
        )

    if not bool(tm.cell(np.array(gxy))[2]):
        return straight(
            f"goal ({goal.x:.2f}, {goal.y:.2f}) is off the map: progress by straight-line distance"
        )
    # the goal region: cells within half the tolerance (at least the goal's own cell) that some
    # heading can hold, each starting at its distance to the goal
    region = (dist <= 0.5 * goal.tolerance) & ~tm.hard_all()
    gi, gj, _ = tm.cell(np.array(gxy))
    if not region.any() and not tm.hard_all()[gi, gj]:
        region[gi, gj] = True
    if not region.any():
        return straight(
            f"every cell within {0.5 * goal.tolerance:.2f} m of the goal ({goal.x:.2f}, {goal.y:.2f}) is "
            "untraversable: progress by straight-line distance"
        )
    src = np.argwhere(region)
    x0, x1, y0, y1 = m.bounds
    edge = np.minimum(np.minimum(cx - x0, x1 - cx), np.minimum(cy - y0, y1 - cy))
    extra = EDGE_COST * np.clip(1.0 - edge / EDGE_MARGIN, 0.0, 1.0) ** 2
    for bx, by, br in blocked:
        extra = extra + BLOCKED_COST * (np.hypot(cx - bx, cy - by) <= br)
    d = route_distances(
        tm, [tuple(ij) for ij in src], offsets=dist[region], cost_weight=cost_weight, extra_cost=extra
    )
    reachable = np.isfinite(d)
    if not reachable.all():
        # unreachable cells: the nearest reachable cell's value + DETOUR x the way there
        gap, (ii, jj) = ndimage.distance_transform_edt(~reachable, return_indices=True)
        d = np.where(reachable, d, d[ii, jj] + DETOUR * gap * tm.resolution)
    return NavigationField(d.astype(np.float32), reachable, tm.origin, tm.resolution, gxy)


def cost_context(
    m: ElevationMap,
    goal: Goal,
    state: State,
    robot: RobotSpec | None = None,
    *,
    device: str | torch.device = "cpu",
    dt: float = DT,
) -> CostContext:
    """A :class:`vertiplan.costs.CostContext` for scoring trajectories on ``m`` towards ``goal`` from
    ``state``, carrying the map's navigation field (what the ``progress`` term measures along)."""
    robot = resolve_robot(robot)
    return CostContext(
        goal=goal, map=m, state=state, robot=robot, dt=dt, device=device, nav=navigation_field(m, goal, robot)
    )


def no_route(nav: NavigationField, xy: np.ndarray) -> bool:
    """True when the robot at ``xy`` (2,) has no route to the goal (farther than
    :data:`NO_ROUTE_RADIUS` from every cell that reaches it); never for a straight-line field."""
    return nav.fallback is None and not math.isnan(xy[0]) and nav.route_gap(xy) > NO_ROUTE_RADIUS
