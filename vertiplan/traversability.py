"""Heading-dependent traversability map: the MPPI cost terms evaluated on a grid of poses.

For every cell centre of a (possibly coarser) grid over the map and every one of ``n_yaw`` headings,
the robot is set on the terrain the way the kinematic model does it (:func:`vertiplan.terrain.
terrain_attitude`: the plane through the heights under the four wheel contacts gives z, roll and
pitch) and scored by the SAME cost terms MPPI uses (:mod:`vertiplan.costs`), each on a one-step
"trajectory" driving forward:

| term          | what it sees at one pose                                           |
|---------------|--------------------------------------------------------------------|
| ``rollover``  | roll / pitch the terrain imposes on the footprint (barrier to 60 deg) |
| ``high_centre`` | terrain under the chassis above the wheel-contact plane           |
| ``steep_face``| terrain rising ahead of the front wheels                           |
| ``map``       | wheels off the map / on unknown cells                              |

``cost[k, i, j]`` (dimensionless, finite, >= 0) = rollover + high_centre + steep_face (weighted as
in MPPI, capped at ``hard_cost``) + ``unknown_cost`` x share of the footprint on unknown cells.
A pose is **hard** (untraversable) when the rollover term declares it infeasible, its centre or a
wheel contact is off the map (within ``margin``: the simulator's off_map), or its hardness score
``hard_weights . (rollover, high_centre, steep_face)`` reaches ``hard_cost``; hard poses are then
inflated by ``inflate``. Unknown cells are
never hard, only expensive (``unknown_cost``), so a map with holes can still be crossed.

``hard_cost``, ``hard_weights`` and ``inflate`` are calibrated against the simulator
(``benchmarks/traversability.py``: MuJoCo placements driving a short primitive give precision /
recall of "hard"; the certified runs of the suite's rock testbeds give poses known passable);
:data:`DEFAULT_HARD_COST`, :data:`DEFAULT_HARD_WEIGHTS` and :data:`DEFAULT_INFLATE` are its picks
(README, "Global planning").

The grid is cached per map object (weakly, like :class:`vertiplan.terrain.MapGrid`) and settings.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from vertiplan.checks import check_map, resolve_robot
from vertiplan.pose_lattice import TERMS, score_lattice
from vertiplan.types import ElevationMap, RobotSpec

__all__ = [
    "DEFAULT_HARD_COST",
    "DEFAULT_HARD_WEIGHTS",
    "DEFAULT_INFLATE",
    "TraversabilityMap",
    "traversability_map",
    "segment_cost",
    "cost_to_go",
    "route_distances",
    "TERMS",
]

DEFAULT_HARD_COST = 1.0
"""Hardness score (below) at or above which a pose is hard. Picked by ``benchmarks/traversability.py``
(the README's "Global planning" section gives the precision / recall it measured)."""

DEFAULT_HARD_WEIGHTS = (1.0, 0.1, 1.0)
"""Weights of the (rollover, high_centre, steep_face) terms (each already at its MPPI weight) in the
hardness score: hard when ``w . terms >= hard_cost``. Calibrated with the simulator's own evidence
(``benchmarks/traversability.py``): on the certified runs of the hard rock testbeds (MuJoCo drove
them to the goal) the map's high-centre term flagged most of the poses the robot actually held --
the tyres climb the rocks and lift the chassis above the rest-pose plane the term assumes -- so it
counts at 0.1 for hardness (it still counts fully in the cost)."""

DEFAULT_INFLATE = 0.06
"""m; hard poses grow by this radius within each heading slice (side clearance the probes lack: a
rock corner touching a tyre's side). 4 cm gave soft paths on 10 of the 11 certified hard testbeds
(6 cm: 7), but the IKD tracker then stalled on a wall corner it passed with 6 cm (tests/test_trackers.py)."""


@dataclass(frozen=True, eq=False)
class TraversabilityMap:
    """A heading-dependent cost grid.

    Attributes:
        cost: (n_yaw, nx, ny) float32, finite, >= 0; dimensionless (module docstring).
        hard: (n_yaw, nx, ny) bool, True where the pose is untraversable.
        terms: name -> (n_yaw, nx, ny) float32 weighted value of each cost term.
        resolution: cell size (m). origin: (x, y) of the grid's lower outer corner (m).
        yaws: (n_yaw,) headings (rad) of the slices: k * 2 pi / n_yaw.
        hard_cost, unknown_cost, margin, hard_weights, inflate: the settings it was built with.
        bounds: (x_min, x_max, y_min, y_max) of the source map, m.
    """

    cost: np.ndarray
    hard: np.ndarray
    terms: dict[str, np.ndarray]
    resolution: float
    origin: tuple[float, float]
    yaws: np.ndarray
    hard_cost: float
    unknown_cost: float
    margin: float
    bounds: tuple[float, float, float, float]
    hard_weights: tuple[float, float, float] = DEFAULT_HARD_WEIGHTS
    inflate: float = DEFAULT_INFLATE
    _memo: dict[Any, np.ndarray] = field(default_factory=dict, repr=False)  # derived arrays, by key

    @property
    def n_yaw(self) -> int:
        return int(self.cost.shape[0])

    @property
    def shape(self) -> tuple[int, int]:
        """(nx, ny) cells."""
        return int(self.cost.shape[1]), int(self.cost.shape[2])

    def cell(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest cell (ix, iy) of world points ``xy`` (..., 2) and whether each lies on the grid."""
        xy = np.asarray(xy, dtype=np.float64)
        u = (xy[..., 0] - self.origin[0]) / self.resolution
        v = (xy[..., 1] - self.origin[1]) / self.resolution
        nx, ny = self.shape
        on = (u >= 0) & (u < nx) & (v >= 0) & (v < ny)
        ix = np.clip(np.floor(u).astype(np.int64), 0, nx - 1)
        iy = np.clip(np.floor(v).astype(np.int64), 0, ny - 1)
        return ix, iy, on

    def yaw_index(self, yaw: np.ndarray) -> np.ndarray:
        """Nearest heading slice of ``yaw`` (...) (rad)."""
        k = np.round(np.asarray(yaw, dtype=np.float64) / (2 * math.pi / self.n_yaw))
        return np.mod(k.astype(np.int64), self.n_yaw)

    def query(self, xy: np.ndarray, yaw: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(cost, hard) at world points ``xy`` (..., 2) heading ``yaw`` (...); ``yaw=None`` takes the
        cheapest heading (and hard only where every heading is hard). Off the grid: hard."""
        ix, iy, on = self.cell(xy)
        if yaw is None:
            c = self.min_cost()[ix, iy]
            h = self.hard_all()[ix, iy]
        else:
            k = self.yaw_index(np.broadcast_to(yaw, ix.shape))
            c = self.cost[k, ix, iy]
            h = self.hard[k, ix, iy]
        return np.where(on, c, self.hard_cost).astype(np.float32), h | ~on

    def _derived(self, key: str, fn: Any) -> np.ndarray:
        """``fn()`` computed once per map (the arrays are read-only by convention)."""
        out = self._memo.get(key)
        if out is None:
            out = self._memo[key] = fn()
        return out

    def min_cost(self) -> np.ndarray:
        """(nx, ny) cost of the cheapest heading."""
        return self._derived("min_cost", lambda: self.cost.min(0))

    def hard_all(self) -> np.ndarray:
        """(nx, ny) True where every heading is hard (a position no heading can hold)."""
        return self._derived("hard_all", lambda: self.hard.all(0))

    def hard_any(self) -> np.ndarray:
        """(nx, ny) True where some heading is hard."""
        return self._derived("hard_any", lambda: self.hard.any(0))

    def smooth_cost(self, sigma: float = 0.06, hard_value: float | None = None) -> np.ndarray:
        """(nx, ny) finite, Gaussian-blurred (``sigma`` m) cost of the cheapest heading, hard cells set
        to ``hard_value`` (default 2 x ``hard_cost``) first: what a gradient-based solver (the NMPC
        tracker) can see. Cached per (sigma, hard_value)."""
        hv = 2.0 * self.hard_cost if hard_value is None else float(hard_value)
        key = (round(float(sigma), 6), hv)
        out = self._memo.get(key)
        if out is None:
            c = np.where(self.hard_all() | self.hard_any(), hv, self.min_cost()).astype(np.float64)
            out = ndimage.gaussian_filter(c, sigma / self.resolution, mode="nearest").astype(np.float32)
            self._memo[key] = out
        return out

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Cell-centre coordinates: xs (nx,), ys (ny,), metres."""
        nx, ny = self.shape
        return (
            self.origin[0] + (np.arange(nx) + 0.5) * self.resolution,
            self.origin[1] + (np.arange(ny) + 0.5) * self.resolution,
        )


def segment_cost(
    tm: TraversabilityMap, a: np.ndarray, b: np.ndarray, step: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cost of straight segments a -> b ((E, 2) each, driven forward along their direction).

    Each segment is sampled every ``step`` m (default half a cell), at the midpoints of n equal
    pieces; each sample reads the heading slice nearest the segment's direction at its nearest cell.
    Returns ``length`` (E,) m, ``integral`` (E,) = sum of (sample cost x sample spacing), i.e. the
    mean cost times the length, and ``hard`` (E,) True when any sample is hard or off the grid.
    Vectorised: segments with the same sample count are done as one (E_n, n) array."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 2)
    d = b - a
    length = np.hypot(d[:, 0], d[:, 1])
    step = 0.5 * tm.resolution if step is None else float(step)
    n = np.maximum(1, np.ceil(length / step).astype(np.int64))
    k = tm.yaw_index(np.arctan2(d[:, 1], d[:, 0]))
    nx, ny = tm.shape
    res = tm.resolution
    # grid coordinates (cells) of the ends; a segment whose ends both lie on the grid has every
    # sample on it (convexity), so only the rare others need the per-sample on-grid test
    ua, va = (a[:, 0] - tm.origin[0]) / res, (a[:, 1] - tm.origin[1]) / res
    ub, vb = (b[:, 0] - tm.origin[0]) / res, (b[:, 1] - tm.origin[1]) / res
    inside = (
        (np.minimum(ua, ub) >= 0)
        & (np.maximum(ua, ub) < nx)
        & (np.minimum(va, vb) >= 0)
        & (np.maximum(va, vb) < ny)
    )
    integral = np.zeros(a.shape[0])
    hard = np.zeros(a.shape[0], dtype=bool)
    out = np.flatnonzero(~inside)
    if out.size:
        integral[out], hard[out] = _segment_cost_slow(tm, a[out], d[out], n[out], length[out])
    # one table: cost + HARD_MARK per hard pose, so one gather gives both (costs are small and finite)
    table = _mark_table(tm)
    base = k * (nx * ny)
    ins = np.flatnonzero(inside)
    for q in np.unique(n[ins]):
        e = ins[n[ins] == q]
        t = (np.arange(q) + 0.5) / q
        u = ua[e, None] + t * (ub[e] - ua[e])[:, None]
        v = va[e, None] + t * (vb[e] - va[e])[:, None]
        idx = base[e, None] + u.astype(np.int64) * ny + v.astype(np.int64)
        tot = table[idx].sum(1)
        marks = np.floor(tot / _HARD_MARK + 0.5)
        hard[e] = marks > 0
        integral[e] = (tot - marks * _HARD_MARK) * (length[e] / q)
    return length, integral, hard


_HARD_MARK = 1.0e6


def _mark_table(tm: TraversabilityMap) -> np.ndarray:
    """Flat float64 (n_yaw * nx * ny,) cost + _HARD_MARK x hard, built once per map."""
    return tm._derived("mark", lambda: (tm.cost.astype(np.float64) + _HARD_MARK * tm.hard).reshape(-1))


def _segment_cost_slow(
    tm: TraversabilityMap, a: np.ndarray, d: np.ndarray, n: np.ndarray, length: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """segment_cost's per-sample path for segments that leave the grid (off the grid = hard)."""
    yaw = np.arctan2(d[:, 1], d[:, 0])
    seg = np.repeat(np.arange(a.shape[0]), n)
    start = np.cumsum(n) - n
    t = (np.arange(int(n.sum())) - np.repeat(start, n) + 0.5) / np.repeat(n, n)
    pts = a[seg] + t[:, None] * d[seg]
    c, h = tm.query(pts, yaw[seg])
    ds = (length / n)[seg]
    integral = np.bincount(seg, weights=c * ds, minlength=a.shape[0])
    hard = np.bincount(seg, weights=h.astype(np.float64), minlength=a.shape[0]) > 0
    return integral, hard


# per map object: settings key -> TraversabilityMap
_CACHE: weakref.WeakKeyDictionary[ElevationMap, dict[tuple, TraversabilityMap]] = weakref.WeakKeyDictionary()


def traversability_map(
    m: ElevationMap,
    robot: RobotSpec | None = None,
    *,
    n_yaw: int = 16,
    resolution: float | None = None,
    hard_cost: float = DEFAULT_HARD_COST,
    unknown_cost: float = 1.0,
    margin: float = 0.05,
    inflate: float = DEFAULT_INFLATE,
    hard_weights: tuple[float, float, float] = DEFAULT_HARD_WEIGHTS,
    device: str | torch.device = "cpu",
) -> TraversabilityMap:
    """Build (or fetch from the per-map cache) the traversability map of ``m``.

    Args:
        m: the elevation map. robot: footprint geometry (default V4W).
        n_yaw: heading slices (>= 1). resolution: grid cell (m), default max(map cell, 0.04 m):
            the cost terms still probe the full-resolution map, only the pose grid is coarser.
        hard_cost: hardness score at or above which a pose is hard (calibrated, module docstring).
        hard_weights: weights of (rollover, high_centre, steep_face) in the hardness score.
        unknown_cost: finite penalty for a footprint fully on unknown cells.
        margin: a pose whose centre or a wheel contact is within ``margin`` of the map edge (or
            beyond) is hard.
        inflate: hard poses grow by this radius (m) within each heading slice: the probes of the cost
            terms (wheel contacts, chassis centre line, the leading wheels' face probes) do not see
            a rock corner that touches a tyre's side between the axles; a few cm of clearance do.
        device: torch device the batched cost evaluation runs on (one heading slice at a time:
            ~15 x nx x ny floats of probe heights).
    Returns:
        a :class:`TraversabilityMap` (numpy arrays on the CPU).
    """
    check_map(m)
    robot = resolve_robot(robot)
    n_yaw, res, hw = _checked_settings(
        m, n_yaw, resolution, hard_cost, unknown_cost, margin, inflate, hard_weights
    )
    dev = torch.device(device)
    key = (
        robot,
        n_yaw,
        round(res, 9),
        float(hard_cost),
        float(unknown_cost),
        float(margin),
        float(inflate),
        hw,
        str(dev),
    )
    per_map = _CACHE.setdefault(m, {})
    if key in per_map:
        return per_map[key]
    tm = _build(
        m,
        robot,
        n_yaw,
        res,
        float(hard_cost),
        float(unknown_cost),
        float(margin),
        float(inflate),
        hw,
        dev,
    )
    per_map[key] = tm
    return tm


def _checked_settings(
    m: ElevationMap,
    n_yaw: int,
    resolution: float | None,
    hard_cost: float,
    unknown_cost: float,
    margin: float,
    inflate: float,
    hard_weights: tuple[float, float, float],
) -> tuple[int, float, tuple[float, ...]]:
    """:func:`traversability_map`'s settings checked (ValueError naming a bad one) -> (n_yaw, grid
    resolution m, hard_weights as floats)."""
    n_yaw = int(n_yaw)
    if n_yaw < 1:
        raise ValueError(f"n_yaw must be >= 1, got {n_yaw}")
    res = max(float(m.resolution), 0.04) if resolution is None else float(resolution)
    if not (math.isfinite(res) and res > 0):
        raise ValueError(f"resolution must be a positive number of metres, got {resolution!r}")
    for name, v in (
        ("hard_cost", hard_cost),
        ("unknown_cost", unknown_cost),
        ("margin", margin),
        ("inflate", inflate),
    ):
        if not (math.isfinite(float(v)) and float(v) >= 0):
            raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
    if float(hard_cost) <= 0:
        raise ValueError(f"hard_cost must be > 0, got {hard_cost!r}")
    hw = tuple(float(w) for w in hard_weights)
    if len(hw) != 3 or not all(math.isfinite(w) and w >= 0 for w in hw):
        raise ValueError(
            "hard_weights must be 3 finite weights >= 0 (rollover, high_centre, steep_face), "
            f"got {hard_weights!r}"
        )
    return n_yaw, res, hw


def _build(
    m: ElevationMap,
    robot: RobotSpec,
    n_yaw: int,
    res: float,
    hard_cost: float,
    unknown_cost: float,
    margin: float,
    inflate: float,
    hard_weights: tuple[float, float, float],
    dev: torch.device,
) -> TraversabilityMap:
    """The grid of ``m`` with checked settings: the cost terms on the pose lattice
    (:func:`vertiplan.pose_lattice.score_lattice`), the hard poses (:func:`_hard`) and the cost
    (terrain terms capped at ``hard_cost``, plus the unknown penalty)."""
    lat = score_lattice(m, robot, n_yaw, res, dev)
    terms = lat.terms
    terrain = terms["rollover"] + terms["high_centre"] + terms["steep_face"]
    hard = _hard(m, robot, res, terms, lat.infeasible, hard_cost, margin, inflate, hard_weights)
    terms["map"] = unknown_cost * terms["map"]
    cost = np.minimum(terrain, hard_cost) + terms["map"]
    return TraversabilityMap(
        cost=cost.astype(np.float32),
        hard=hard,
        terms=terms,
        resolution=res,
        origin=(m.bounds[0], m.bounds[2]),
        yaws=lat.yaws,
        hard_cost=hard_cost,
        unknown_cost=unknown_cost,
        margin=margin,
        bounds=m.bounds,
        hard_weights=hard_weights,
        inflate=inflate,
    )


def _hard(
    m: ElevationMap,
    robot: RobotSpec,
    res: float,
    terms: dict[str, np.ndarray],
    infeasible: np.ndarray,
    hard_cost: float,
    margin: float,
    inflate: float,
    hard_weights: tuple[float, float, float],
) -> np.ndarray:
    """(n_yaw, nx, ny) hard poses (module docstring): the rollover term's infeasible ones and those
    whose hardness score reaches ``hard_cost``, inflated by ``inflate``, then those with the centre
    or a wheel contact within ``margin`` of the map edge."""
    x0, x1, y0, y1 = m.bounds
    n_yaw, nx, ny = infeasible.shape
    cx = (np.arange(nx) + 0.5) * res + x0
    cy = (np.arange(ny) + 0.5) * res + y0
    off = (
        (cx[:, None] < x0 + margin)
        | (cx[:, None] > x1 - margin)
        | (cy[None] < y0 + margin)
        | (cy[None] > y1 - margin)
    )
    wr, wh, ws = hard_weights
    score = wr * terms["rollover"] + wh * terms["high_centre"] + ws * terms["steep_face"]
    hard = (score >= hard_cost) | infeasible
    r = int(round(inflate / res))
    if r > 0:
        ii, jj = np.mgrid[-r : r + 1, -r : r + 1]
        disk = (ii * ii + jj * jj) <= (inflate / res) ** 2 + 1e-9
        hard = ndimage.binary_dilation(hard, structure=disk[None])
    return hard | off[None] | _wheels_off(robot, n_yaw, cx, cy, m.bounds, margin)


def _wheels_off(
    robot: RobotSpec,
    n_yaw: int,
    cx: np.ndarray,
    cy: np.ndarray,
    bounds: tuple[float, float, float, float],
    margin: float,
) -> np.ndarray:
    """(n_yaw, nx, ny) True where a wheel contact (+-wheelbase/2, +-track/2) lies within ``margin`` of
    the map edge or beyond: the simulator ends a run as off_map when any wheel centre leaves the map,
    and a path along the edge with the wheels outside is not one the robot can drive."""
    x0, x1, y0, y1 = bounds
    hx, hy = robot.wheelbase / 2, robot.track / 2
    out = np.zeros((n_yaw, cx.size, cy.size), dtype=bool)
    for k in range(n_yaw):
        c, s = math.cos(2 * math.pi * k / n_yaw), math.sin(2 * math.pi * k / n_yaw)
        for bx, by in ((hx, hy), (hx, -hy), (-hx, hy), (-hx, -hy)):
            wx, wy = cx + (c * bx - s * by), cy + (s * bx + c * by)
            out[k] |= ((wx < x0 + margin) | (wx > x1 - margin))[:, None]
            out[k] |= ((wy < y0 + margin) | (wy > y1 - margin))[None, :]
    return out


def describe(tm: TraversabilityMap) -> dict[str, Any]:
    """Summary numbers of a traversability map (for logs and benchmarks)."""
    return {
        "shape": [tm.n_yaw, *tm.shape],
        "resolution": tm.resolution,
        "hard_share": float(tm.hard.mean()),
        "hard_all_share": float(tm.hard_all().mean()),
        "mean_cost": float(tm.cost.mean()),
        "hard_cost": tm.hard_cost,
    }


def cost_to_go(tm: TraversabilityMap, goal_xy: Any, cost_weight: float = 2.0) -> np.ndarray:
    """(nx, ny) cost-to-go (m-equivalent: length + ``cost_weight`` x integral of the cost, the global
    planner's edge cost) from every cell to ``goal_xy`` over the 8-connected grid, each move costed
    with the heading slice nearest its direction; moves touching a hard pose are not allowed. Cells
    that cannot reach the goal get the largest finite value + 1 m (finite: it is a terminal cost)."""
    gi, gj, on = tm.cell(np.asarray(goal_xy, dtype=np.float64)[:2])
    if not bool(on):
        raise ValueError(f"goal {tuple(np.asarray(goal_xy)[:2])} is off the traversability grid")
    d = route_distances(tm, [(int(gi), int(gj))], cost_weight=cost_weight)
    fin = np.isfinite(d)
    top = float(d[fin].max()) if fin.any() else 0.0
    return np.where(fin, d, top + 1.0).astype(np.float32)


def route_distances(
    tm: TraversabilityMap,
    sources: Sequence[tuple[int, int]],
    offsets: Sequence[float] | None = None,
    cost_weight: float = 2.0,
    extra_cost: np.ndarray | None = None,
) -> np.ndarray:
    """(nx, ny) float64 least route cost (m-equivalent, as :func:`cost_to_go`) from every cell to the
    nearest of the ``sources`` cells (ix, iy), each source starting at its ``offsets`` value (m;
    default 0); inf where no source can be reached. ``extra_cost`` (nx, ny), dimensionless like
    ``tm.cost``, is added to every heading's cost. One Dijkstra over the 8-connected grid (scipy),
    searched from the sources over the reversed moves."""
    if len(sources) == 0:
        raise ValueError("route_distances needs at least one source cell")
    nx, ny = tm.shape
    n = nx * ny
    idx = np.arange(n).reshape(nx, ny)
    rows, cols, vals = [], [], []
    for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)):
        k = int(tm.yaw_index(math.atan2(dj, di)))
        i0, i1 = max(0, -di), nx - max(0, di)
        j0, j1 = max(0, -dj), ny - max(0, dj)
        a = (slice(i0, i1), slice(j0, j1))
        b = (slice(i0 + di, i1 + di), slice(j0 + dj, j1 + dj))
        ok = ~(tm.hard[k][a] | tm.hard[k][b])
        step = tm.resolution * math.hypot(di, dj)
        cost = tm.cost[k] if extra_cost is None else tm.cost[k] + extra_cost
        c = step * (1.0 + cost_weight * 0.5 * (cost[a] + cost[b]))
        # reversed moves (b -> a) so that one search from the sources gives distances TO them
        rows.append(idx[b][ok])
        cols.append(idx[a][ok])
        vals.append(c[ok])
    src = np.array([idx[i, j] for i, j in sources], dtype=np.int64)
    if len(src) == 1 and offsets is None:
        g = csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
        return dijkstra(g, indices=int(src[0])).reshape(nx, ny)
    # several sources: a virtual node n with an edge to each (csgraph drops explicit zeros, hence the
    # tiny floor on the offsets)
    off = np.zeros(len(src)) if offsets is None else np.asarray(offsets, dtype=np.float64)
    rows.append(np.full(len(src), n))
    cols.append(src)
    vals.append(np.maximum(off, 1e-9))
    g = csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n + 1, n + 1))
    return dijkstra(g, indices=n)[:n].reshape(nx, ny)
