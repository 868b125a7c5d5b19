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
A pose is **hard** (untraversable) when the rollover term declares it infeasible, its centre is off
the map (within ``margin``), or the terrain part of its cost reaches ``hard_cost``. Unknown cells are
never hard, only expensive (``unknown_cost``), so a map with holes can still be crossed.

``hard_cost`` is the one number the simulator calibrates (``benchmarks/traversability.py`` places
the MuJoCo robot at sampled cells and headings, drives a short primitive, and scores the hard /
passable prediction); :data:`DEFAULT_HARD_COST` is the value it picked (README, "Global planning").

The grid is cached per map object (weakly, like :class:`vertiplan.terrain.MapGrid`) and settings.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from scipy import ndimage

from vertiplan.costs import (
    CostContext,
    HighCentreCost,
    RolloverCost,
    SteepFaceCost,
    TrajectoryBatch,
    _body_points,
)
from vertiplan.terrain import MapGrid, known_at, rest_height_of, terrain_attitude
from vertiplan.terrain.grid import Workspace
from vertiplan.types import ElevationMap, Goal, RobotSpec, State

__all__ = [
    "DEFAULT_HARD_COST",
    "TraversabilityMap",
    "traversability_map",
    "segment_cost",
    "cost_to_go",
]

DEFAULT_HARD_COST = 1.0
"""Terrain cost (rollover + high_centre + steep_face, MPPI weights) at or above which a pose is hard.
Picked by ``benchmarks/traversability.py`` (the README's "Global planning" section gives the
precision / recall it measured)."""

TERMS = ("rollover", "high_centre", "steep_face", "map")


@dataclass(frozen=True, eq=False)
class TraversabilityMap:
    """A heading-dependent cost grid.

    Attributes:
        cost: (n_yaw, nx, ny) float32, finite, >= 0; dimensionless (module docstring).
        hard: (n_yaw, nx, ny) bool, True where the pose is untraversable.
        terms: name -> (n_yaw, nx, ny) float32 weighted value of each cost term.
        resolution: cell size (m). origin: (x, y) of the grid's lower outer corner (m).
        yaws: (n_yaw,) headings (rad) of the slices: k * 2 pi / n_yaw.
        hard_cost, unknown_cost, margin: the settings it was built with.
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
    _blur: dict[float, np.ndarray] = field(default_factory=dict, repr=False)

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

    def min_cost(self) -> np.ndarray:
        """(nx, ny) cost of the cheapest heading."""
        return self.cost.min(0)

    def hard_all(self) -> np.ndarray:
        """(nx, ny) True where every heading is hard (a position no heading can hold)."""
        return self.hard.all(0)

    def hard_any(self) -> np.ndarray:
        """(nx, ny) True where some heading is hard."""
        return self.hard.any(0)

    def smooth_cost(self, sigma: float = 0.06, hard_value: float | None = None) -> np.ndarray:
        """(nx, ny) finite, Gaussian-blurred (``sigma`` m) cost of the cheapest heading, hard cells set
        to ``hard_value`` (default 2 x ``hard_cost``) first: what a gradient-based solver (the NMPC
        tracker) can see. Cached per (sigma, hard_value)."""
        hv = 2.0 * self.hard_cost if hard_value is None else float(hard_value)
        key = (round(float(sigma), 6), hv)
        out = self._blur.get(key)
        if out is None:
            c = np.where(self.hard_all() | self.hard_any(), hv, self.min_cost()).astype(np.float64)
            out = ndimage.gaussian_filter(c, sigma / self.resolution, mode="nearest").astype(np.float32)
            self._blur[key] = out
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

    Each segment is sampled every ``step`` m (default half a cell); returns ``length`` (E,) m,
    ``integral`` (E,) = sum of (sample cost x sample spacing), i.e. the mean cost times the length,
    and ``hard`` (E,) True when any sample is hard. Vectorised over all segments at once."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 2)
    d = b - a
    length = np.hypot(d[:, 0], d[:, 1])
    step = 0.5 * tm.resolution if step is None else float(step)
    n = np.maximum(1, np.ceil(length / step).astype(np.int64))
    yaw = np.arctan2(d[:, 1], d[:, 0])
    seg = np.repeat(np.arange(a.shape[0]), n)
    start = np.cumsum(n) - n
    t = (np.arange(int(n.sum())) - np.repeat(start, n) + 0.5) / np.repeat(n, n)
    pts = a[seg] + t[:, None] * d[seg]
    c, h = tm.query(pts, yaw[seg])
    ds = (length / n)[seg]
    integral = np.bincount(seg, weights=c * ds, minlength=a.shape[0])
    hard = np.bincount(seg, weights=h.astype(np.float64), minlength=a.shape[0]) > 0
    return length, integral, hard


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
    inflate: float = 0.06,
    device: str | torch.device = "cpu",
    chunk: int = 200_000,
) -> TraversabilityMap:
    """Build (or fetch from the per-map cache) the traversability map of ``m``.

    Args:
        m: the elevation map. robot: footprint geometry (default V4W).
        n_yaw: heading slices (>= 1). resolution: grid cell (m), default max(map cell, 0.04 m):
            the cost terms still probe the full-resolution map, only the pose grid is coarser.
        hard_cost: terrain cost at or above which a pose is hard (calibrated, module docstring).
        unknown_cost: finite penalty for a footprint fully on unknown cells.
        margin: a pose whose centre is within ``margin`` of the map edge (or beyond) is hard.
        inflate: hard poses grow by this radius (m) within each heading slice: the probes of the cost
            terms (wheel contacts, chassis centre line, the leading wheels' face probes) do not see
            a rock corner that touches a tyre's side between the axles; a few cm of clearance do.
        device: torch device the batched cost evaluation runs on; chunk: poses per batch.
    Returns:
        a :class:`TraversabilityMap` (numpy arrays on the CPU).
    """
    if not isinstance(m, ElevationMap):
        raise ValueError(f"map must be a vertiplan.ElevationMap, got {type(m).__name__}")
    robot = RobotSpec.v4w() if robot is None else robot
    if not isinstance(robot, RobotSpec):
        raise ValueError(f"robot must be a RobotSpec, got {type(robot).__name__}")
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
    dev = torch.device(device)
    key = (
        robot,
        n_yaw,
        round(res, 9),
        float(hard_cost),
        float(unknown_cost),
        float(margin),
        float(inflate),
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
        dev,
        int(chunk),
    )
    per_map[key] = tm
    return tm


def _build(
    m: ElevationMap,
    robot: RobotSpec,
    n_yaw: int,
    res: float,
    hard_cost: float,
    unknown_cost: float,
    margin: float,
    inflate: float,
    dev: torch.device,
    chunk: int,
) -> TraversabilityMap:
    x0, x1, y0, y1 = m.bounds
    nx = max(1, int(math.ceil((x1 - x0) / res - 1e-9)))
    ny = max(1, int(math.ceil((y1 - y0) / res - 1e-9)))
    xs = x0 + (torch.arange(nx, dtype=torch.float32, device=dev) + 0.5) * res
    ys = y0 + (torch.arange(ny, dtype=torch.float32, device=dev) + 0.5) * res
    yaws = torch.arange(n_yaw, dtype=torch.float32, device=dev) * (2 * math.pi / n_yaw)
    grid = MapGrid.from_map(m, device=dev)
    # the same terms (and default parameters) as the MPPI pipelines; MapCost's unknown share is
    # rescaled below into the separate, finite unknown penalty
    rollover, high, steep = RolloverCost(), HighCentreCost(), SteepFaceCost()
    ctx = CostContext(
        goal=Goal(0.5 * (x0 + x1), 0.5 * (y0 + y1)),
        map=grid,
        state=State.at_rest(np.zeros(6)),
        robot=robot,
        device=dev,
        bounds=m.bounds,
    )
    YAW, X, Y = torch.meshgrid(yaws, xs, ys, indexing="ij")
    flat_x, flat_y, flat_yaw = X.reshape(-1), Y.reshape(-1), YAW.reshape(-1)
    n = flat_x.numel()
    out = {t: torch.empty(n, dtype=torch.float32, device=dev) for t in TERMS}
    bad = torch.empty(n, dtype=torch.bool, device=dev)
    rest = rest_height_of(robot)
    work = Workspace()  # the chunks' query buffers, reused
    with torch.inference_mode():
        for s in range(0, n, chunk):
            e = min(n, s + chunk)
            xy = torch.stack([flat_x[s:e], flat_y[s:e]], -1)
            yaw = flat_yaw[s:e]
            z, roll, pitch = terrain_attitude(grid, xy, yaw, robot, rest)
            poses = torch.stack([xy[:, 0], xy[:, 1], z, roll, pitch, yaw], -1)[:, None]  # (B, 1, 6)
            actions = torch.zeros(e - s, 1, 2, device=dev)
            actions[..., 0] = 0.5  # driving forward: the steep-face probes look ahead
            # one batch and one map query for the two terrain terms (shared wheel points once)
            batch = TrajectoryBatch(poses, actions, ctx, (high, steep), work)
            r_raw, r_bad = rollover.score(batch, ctx)
            out["rollover"][s:e] = rollover._combine(r_raw, None)
            out["high_centre"][s:e] = high._combine(high.score(batch, ctx)[0], None)
            out["steep_face"][s:e] = steep._combine(steep.score(batch, ctx)[0], None)
            out["map"][s:e] = _unknown_share(poses, ctx)
            bad[s:e] = r_bad
    shape = (n_yaw, nx, ny)
    terms = {t: v.reshape(shape).cpu().numpy() for t, v in out.items()}
    terrain = terms["rollover"] + terms["high_centre"] + terms["steep_face"]
    cx = (np.arange(nx) + 0.5) * res + x0
    cy = (np.arange(ny) + 0.5) * res + y0
    off = (
        (cx[:, None] < x0 + margin)
        | (cx[:, None] > x1 - margin)
        | (cy[None] < y0 + margin)
        | (cy[None] > y1 - margin)
    )
    hard = (terrain >= hard_cost) | bad.reshape(shape).cpu().numpy()
    r = int(round(inflate / res))
    if r > 0:
        ii, jj = np.mgrid[-r : r + 1, -r : r + 1]
        disk = (ii * ii + jj * jj) <= (inflate / res) ** 2 + 1e-9
        hard = ndimage.binary_dilation(hard, structure=disk[None])
    hard = hard | off[None]
    terms["map"] = unknown_cost * terms["map"]
    cost = np.minimum(terrain, hard_cost) + terms["map"]
    return TraversabilityMap(
        cost=cost.astype(np.float32),
        hard=hard,
        terms=terms,
        resolution=res,
        origin=(x0, y0),
        yaws=yaws.cpu().numpy().astype(np.float64),
        hard_cost=hard_cost,
        unknown_cost=unknown_cost,
        margin=margin,
        bounds=m.bounds,
    )


def _unknown_share(poses: torch.Tensor, ctx: CostContext) -> torch.Tensor:
    """Share (0..1) of the centre + wheel probes (MapCost's) on unknown cells; off-map probes count as
    unknown here (being off the map itself is handled by the hard margin)."""

    r = ctx.robot
    hx, hy = r.wheelbase / 2, r.track / 2
    pts = torch.tensor([[0.0, 0.0], [hx, hy], [hx, -hy], [-hx, hy], [-hx, -hy]], device=poses.device)
    xy = _body_points(poses, pts)
    known = torch.as_tensor(known_at(ctx.map, xy), device=poses.device)
    return (~known).to(torch.float32).mean(-1)[:, 0]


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
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra

    nx, ny = tm.shape
    gi, gj, on = tm.cell(np.asarray(goal_xy, dtype=np.float64)[:2])
    if not bool(on):
        raise ValueError(f"goal {tuple(np.asarray(goal_xy)[:2])} is off the traversability grid")
    idx = np.arange(nx * ny).reshape(nx, ny)
    rows, cols, vals = [], [], []
    for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)):
        k = int(tm.yaw_index(math.atan2(dj, di)))
        i0, i1 = max(0, -di), nx - max(0, di)
        j0, j1 = max(0, -dj), ny - max(0, dj)
        a = (slice(i0, i1), slice(j0, j1))
        b = (slice(i0 + di, i1 + di), slice(j0 + dj, j1 + dj))
        ok = ~(tm.hard[k][a] | tm.hard[k][b])
        step = tm.resolution * math.hypot(di, dj)
        c = step * (1.0 + cost_weight * 0.5 * (tm.cost[k][a] + tm.cost[k][b]))
        rows.append(idx[a][ok])
        cols.append(idx[b][ok])
        vals.append(c[ok])
    g = csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(nx * ny, nx * ny)
    )
    # distances TO the goal: search from the goal over the reversed moves
    d = dijkstra(g.T.tocsr(), indices=int(idx[gi, gj]))
    fin = np.isfinite(d)
    top = float(d[fin].max()) if fin.any() else 0.0
    return np.where(fin, d, top + 1.0).reshape(nx, ny).astype(np.float32)
