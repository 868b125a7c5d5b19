"""Procedural terrains (deterministic by seed) and sensor-like artifacts.

Every generator returns an :class:`~vertiplan.types.ElevationMap` with origin (0, 0), cell centres at
``(i + 0.5) * resolution``, heights >= 0 and the floor at z = 0::

    m = generate("rock_testbed", seed=3)                 # 3.1 m x 1.3 m at 0.01 m
    m = generate("ramp", slope_deg=20.0)
    noisy = add_sensor_artifacts(m, seed=0, hole_fraction=0.05, noise_std=0.005)

``GENERATORS`` maps each name to its function; ``generate`` checks the parameter names and values
and raises ValueError naming the problem.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable
from typing import Any

import numpy as np
from scipy import ndimage

from vertiplan.checks import check_map, check_nonneg, check_positive
from vertiplan.types import ElevationMap

__all__ = ["GENERATORS", "generate", "add_sensor_artifacts", "describe_generators"]

MAX_CELLS = 25_000_000
"""Largest grid a generator builds (about 100 MB of float32); bigger requests are refused."""


# --------------------------------------------------------------------------------------------------
# helpers


def _grid(length: float, width: float, resolution: float) -> tuple[np.ndarray, np.ndarray]:
    """Cell-centre coordinates: x (nx,), y (ny,) for a map of ``length`` (x) by ``width`` (y)."""
    length = check_positive("length", length)
    width = check_positive("width", width)
    resolution = check_positive("resolution", resolution)
    nx, ny = int(round(length / resolution)), int(round(width / resolution))
    if nx < 2 or ny < 2:
        raise ValueError(
            f"map of {length} m x {width} m at resolution {resolution} m has {nx} x {ny} cells; need >= 2 x 2"
        )
    if nx * ny > MAX_CELLS:
        raise ValueError(
            f"map of {nx} x {ny} cells exceeds the {MAX_CELLS} cell limit; use a coarser resolution"
        )
    return (np.arange(nx) + 0.5) * resolution, (np.arange(ny) + 0.5) * resolution


def _make(h: np.ndarray, resolution: float) -> ElevationMap:
    # the floor is z = 0 by contract; clip rounding noise below it
    return ElevationMap(
        np.maximum(h, 0.0).astype(np.float32), resolution=float(resolution), origin=(0.0, 0.0)
    )


def _dome(
    h: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    res: float,
    cx: float,
    cy: float,
    a: float,
    b: float,
    angle: float,
    height: float,
    sharp: float,
) -> None:
    """Add (by max) a rounded rock: ``height * (1 - d^2)^sharp`` with d the rotated elliptical distance
    (semi-axes a, b). ``sharp >= 1`` keeps the flank slope finite at the foot, so small rocks stay
    climbable; larger ``sharp`` gives a smoother foot and a pointier top."""
    r = max(a, b)
    i0, i1 = np.searchsorted(x, [cx - r - res, cx + r + res])
    j0, j1 = np.searchsorted(y, [cy - r - res, cy + r + res])
    if i0 >= i1 or j0 >= j1:
        return
    dx = x[i0:i1, None] - cx
    dy = y[None, j0:j1] - cy
    c, s = math.cos(angle), math.sin(angle)
    u = (c * dx + s * dy) / a
    v = (-s * dx + c * dy) / b
    d2 = u * u + v * v
    dome = height * np.clip(1.0 - d2, 0.0, None) ** sharp
    np.maximum(h[i0:i1, j0:j1], dome, out=h[i0:i1, j0:j1])


# --------------------------------------------------------------------------------------------------
# generators


def flat(length: float = 4.0, width: float = 2.0, resolution: float = 0.02, seed: int = 0) -> ElevationMap:
    """Flat ground at z = 0, ``length`` (x) by ``width`` (y) metres. ``seed`` is unused."""
    x, y = _grid(length, width, resolution)
    return _make(np.zeros((x.size, y.size)), resolution)


def ramp(
    slope_deg: float = 15.0,
    run_in: float = 1.0,
    ramp_length: float | None = None,
    length: float = 5.0,
    width: float = 2.0,
    resolution: float = 0.02,
    seed: int = 0,
) -> ElevationMap:
    """Flat run-in of ``run_in`` m, then a slope of ``slope_deg`` degrees rising along +x (a negative
    slope descends: the map is then lifted so its lowest point is z = 0). The slope lasts
    ``ramp_length`` m (None = to the map's end) and is followed by a flat top."""
    x, y = _grid(length, width, resolution)
    slope_deg = float(slope_deg)
    if not math.isfinite(slope_deg) or abs(slope_deg) >= 80.0:
        raise ValueError(f"slope_deg must be finite and within (-80, 80) degrees, got {slope_deg!r}")
    run_in = check_nonneg("run_in", run_in)
    span = np.clip(x - run_in, 0.0, None)
    if ramp_length is not None:
        span = np.minimum(span, check_positive("ramp_length", ramp_length))
    hx = math.tan(math.radians(slope_deg)) * span
    hx -= hx.min()
    return _make(np.repeat(hx[:, None], y.size, axis=1), resolution)


def step(
    height: float = 0.1,
    step_x: float = 2.0,
    length: float = 4.0,
    width: float = 2.0,
    resolution: float = 0.02,
    seed: int = 0,
) -> ElevationMap:
    """Flat ground with an up-step of ``height`` m (>= 0) at x = ``step_x`` (the edge lies between the
    cells whose centres straddle it)."""
    x, y = _grid(length, width, resolution)
    height = check_nonneg("height", height)
    step_x = float(step_x)
    if not 0.0 < step_x < x[-1] + resolution / 2:
        raise ValueError(f"step_x must lie inside the map (0, {length}), got {step_x!r}")
    hx = np.where(x >= step_x, height, 0.0)
    return _make(np.repeat(hx[:, None], y.size, axis=1), resolution)


def side_slope(
    max_deg: float = 40.0,
    run_in: float = 1.0,
    length: float = 6.0,
    width: float = 2.0,
    resolution: float = 0.02,
    seed: int = 0,
) -> ElevationMap:
    """A cross slope along +y whose angle grows linearly with x, from 0 at x = ``run_in`` to ``max_deg``
    degrees at the map's far end: ``h = tan(angle(x)) * y`` (so the y = 0 edge is the floor). Driving
    along +x tilts the robot more and more in roll."""
    x, y = _grid(length, width, resolution)
    max_deg = float(max_deg)
    if not math.isfinite(max_deg) or not 0.0 <= max_deg < 80.0:
        raise ValueError(f"max_deg must be within [0, 80) degrees, got {max_deg!r}")
    run_in = check_nonneg("run_in", run_in)
    if run_in >= float(length):
        raise ValueError(f"run_in ({run_in}) must be shorter than length ({length})")
    angle = np.radians(max_deg) * np.clip((x - run_in) / (float(length) - run_in), 0.0, 1.0)
    return _make(np.tan(angle)[:, None] * y[None, :], resolution)


def slope_course(
    max_deg: float = 50.0,
    length: float = 4.0,
    width: float = 3.0,
    resolution: float = 0.02,
    seed: int = 0,
) -> ElevationMap:
    """A seeded training slope (for collecting data on slopes): with equal odds a :func:`ramp` (10 deg
    to ``max_deg``, rising along +x three times in four, else descending; 0.8-2 m long with a flat top)
    or a :func:`side_slope` steepening to 20 deg .. ``max_deg``; run-in 0.5-1.5 m. The suite's slope
    tasks are fixed ramps and side slopes; these draw their angles and lengths from ``seed``."""
    max_deg = float(max_deg)
    if not math.isfinite(max_deg) or not 20.0 <= max_deg < 80.0:
        raise ValueError(f"max_deg must be within [20, 80) degrees, got {max_deg!r}")
    rng = np.random.default_rng(seed)
    run_in = float(rng.uniform(0.5, 1.5))
    if rng.random() < 0.5:
        deg = float(rng.uniform(10.0, max_deg)) * (1.0 if rng.random() < 0.75 else -1.0)
        ramp_length = float(rng.uniform(0.8, 2.0))
        return ramp(deg, run_in, ramp_length, length, width, resolution)
    return side_slope(float(rng.uniform(20.0, max_deg)), run_in, length, width, resolution)


def boulder_field(
    density: float = 0.3,
    max_height: float = 0.5,
    min_height: float = 0.05,
    max_radius: float = 0.6,
    clear_radius: float = 0.5,
    length: float = 10.0,
    width: float = 10.0,
    resolution: float = 0.02,
    seed: int = 0,
) -> ElevationMap:
    """Flat ground with rounded boulders scattered uniformly: about ``density`` boulders per m^2,
    heights in [min_height, max_height] m (small ones more common), footprint semi-axes up to
    ``max_radius`` m. A disc of ``clear_radius`` m around the map centre stays flat (a start spot)."""
    x, y = _grid(length, width, resolution)
    density = check_nonneg("density", density)
    max_height = check_positive("max_height", max_height)
    min_height = check_positive("min_height", min_height)
    max_radius = check_positive("max_radius", max_radius)
    clear_radius = check_nonneg("clear_radius", clear_radius)
    if min_height > max_height:
        raise ValueError(f"min_height ({min_height}) must not exceed max_height ({max_height})")
    rng = np.random.default_rng(seed)
    h = np.zeros((x.size, y.size))
    lx, ly = x.size * resolution, y.size * resolution
    n = int(rng.poisson(density * lx * ly))
    cxy = rng.uniform([0.0, 0.0], [lx, ly], size=(n, 2))
    heights = min_height + (max_height - min_height) * rng.uniform(size=n) ** 2
    for k in range(n):
        a = min(max_radius, heights[k] * rng.uniform(0.8, 1.8) + 0.05)
        b = a * rng.uniform(0.6, 1.0)
        ang, sharp = rng.uniform(0, math.pi), rng.uniform(1.0, 1.8)
        cx, cy = cxy[k]
        if math.hypot(cx - lx / 2, cy - ly / 2) < clear_radius + a:
            continue
        _dome(h, x, y, resolution, cx, cy, a, b, ang, heights[k], sharp)
    return _make(h, resolution)


def rock_testbed(
    density: float = 35.0,
    max_height: float = 0.6,
    min_height: float = 0.04,
    start_zone: float = 0.45,
    goal_zone: float = 0.45,
    corridor_width: float = 0.38,
    corridor_max_height: float = 0.08,
    blockers: int = 3,
    smooth: float = 1.5,
    length: float = 3.1,
    width: float = 1.3,
    resolution: float = 0.01,
    seed: int = 0,
) -> ElevationMap:
    """A modular rock testbed like the VertiCoder paper's: 3.1 m x 1.3 m at 1 cm, rounded rocks of
    varied size up to ``max_height`` (0.6 m) between a flat start zone (x < ``start_zone``) and a flat
    goal zone (x > length - ``goal_zone``).

    Rocks (rotated elliptical domes, small ones more common, combined by max so they pile up) are
    drawn at about ``density`` per m^2 of the rock area. A winding lane of ``corridor_width`` m, whose
    centre leaves y = width/2 by 0.36-0.42 m mid-bed, holds only rocks up to
    ``corridor_max_height`` m, so a careful path exists; up to ``blockers`` (0-3) rocks of 0.18-0.3 m
    sit across y = width/2 mid-bed, so the straight drive along the centre line meets rocks.
    ``smooth`` (cells) is the Gaussian blur that rounds the creases where rocks meet.
    """
    x, y = _grid(length, width, resolution)
    density = check_nonneg("density", density)
    max_height = check_positive("max_height", max_height)
    min_height = check_positive("min_height", min_height)
    start_zone = check_nonneg("start_zone", start_zone)
    goal_zone = check_nonneg("goal_zone", goal_zone)
    corridor_width = check_nonneg("corridor_width", corridor_width)
    corridor_max_height = check_nonneg("corridor_max_height", corridor_max_height)
    smooth = check_nonneg("smooth", smooth)
    if min_height > max_height:
        raise ValueError(f"min_height ({min_height}) must not exceed max_height ({max_height})")
    if isinstance(blockers, bool) or not isinstance(blockers, (int, np.integer)) or not 0 <= blockers <= 3:
        raise ValueError(f"blockers must be an integer in [0, 3], got {blockers!r}")
    lx, ly = x.size * resolution, y.size * resolution
    x_lo, x_hi = start_zone, lx - goal_zone
    if x_hi - x_lo < 0.4:
        raise ValueError(
            f"start_zone + goal_zone ({start_zone} + {goal_zone}) leave less than 0.4 m of rock bed "
            f"in a {lx} m long testbed"
        )
    rng = np.random.default_rng(seed)
    bed = _RockBed(x, y, resolution, x_lo, x_hi, corridor_width / 2, corridor_max_height, smooth, rng)
    placed = bed.place_blockers(int(blockers), min_height, max_height)
    target = int(round(density * (x_hi - x_lo) * ly))
    attempts = 0
    while placed < target and attempts < 30 * max(target, 1):
        attempts += 1
        height = min_height + (max_height - min_height) * rng.uniform() ** 2.2
        a = height * rng.uniform(0.7, 1.2) + rng.uniform(0.04, 0.08)
        b = a * rng.uniform(0.55, 1.0)
        cx, cy = rng.uniform(x_lo, x_hi), rng.uniform(0.0, ly)
        if bed.try_rock(cx, cy, height, rng.uniform(1.0, 1.8), a, b, rng.uniform(0, math.pi)):
            placed += 1
    h = bed.h
    if smooth > 0:
        h = ndimage.gaussian_filter(h, sigma=smooth, mode="nearest")
    h[x < x_lo, :] = 0.0
    h[x > x_hi, :] = 0.0
    return _make(np.minimum(h, max_height), resolution)


class _RockBed:
    """The rock bed of :func:`rock_testbed` being built: heights ``h``, the winding lane, rock placing."""

    def __init__(
        self,
        x: np.ndarray,
        y: np.ndarray,
        resolution: float,
        x_lo: float,
        x_hi: float,
        hw: float,
        corridor_max_height: float,
        smooth: float,
        rng: np.random.Generator,
    ) -> None:
        self.x, self.y, self.resolution, self.rng = x, y, resolution, rng
        self.x_lo, self.x_hi, self.hw, self.corridor_max_height = x_lo, x_hi, hw, corridor_max_height
        ly = y.size * resolution
        self.yc = ly / 2
        # lane centre: enters and leaves on the centre line (where the robot starts and ends), shifts to
        # one side with smooth S-bends of ~0.6 m (drivable at well under full steering lock) and stays
        # there mid-bed, so the centre line is free of the lane for most of the bed
        amp = rng.choice([-1.0, 1.0]) * min(rng.uniform(0.36, 0.42), max(0.0, ly / 2 - hw - 0.04))
        wobble = rng.uniform(-0.04, 0.04)
        self.xs = np.linspace(x_lo, x_hi, 300)
        ts = (self.xs - x_lo) / (x_hi - x_lo)
        bend = min(0.45, 0.6 / (x_hi - x_lo))
        ramp_in = np.clip(np.minimum(ts, 1.0 - ts) / bend, 0.0, 1.0)
        shift = ramp_in * ramp_in * (3.0 - 2.0 * ramp_in)  # smoothstep
        self.lane_y = self.yc + shift * (amp + wobble * np.sin(2 * np.pi * ts))
        self.h = np.zeros((x.size, y.size))
        self.margin = 3 * smooth * resolution  # the blur spreads a rock this far

    def hits_lane(self, cx: float, cy: float, a: float, b: float, ang: float) -> bool:
        # the rock footprint grown by the lane half-width lies inside the ellipse of semi-axes
        # (a + hw, b + hw): a rock is clear of the lane when no lane-centre point is inside that
        c, s = math.cos(ang), math.sin(ang)
        u = (c * (self.xs - cx) + s * (self.lane_y - cy)) / (a + self.hw)
        v = (-s * (self.xs - cx) + c * (self.lane_y - cy)) / (b + self.hw)
        return bool(np.min(u * u + v * v) < 1.0)

    def try_rock(
        self, cx: float, cy: float, height: float, sharp: float, a: float, b: float, ang: float
    ) -> bool:
        """Add the rock unless it reaches into a flat zone or (if taller than allowed) the lane."""
        r = max(a, b)
        # keep the footprint (plus the blur) out of the flat zones
        if cx - r - self.margin < self.x_lo or cx + r + self.margin > self.x_hi:
            return False
        if height > self.corridor_max_height and self.hits_lane(cx, cy, a, b, ang):
            return False
        _dome(self.h, self.x, self.y, self.resolution, cx, cy, a, b, ang, height, sharp)
        return True

    def place_blockers(self, blockers: int, min_height: float, max_height: float) -> int:
        """Blockers across the centre line mid-bed, where the lane is away from it: x-aligned rocks as
        wide (across y) as the gap to the lane allows, so the straight drive along y = width/2 meets
        them. Returns how many were placed."""
        rng, placed = self.rng, 0
        for frac in (0.3, 0.5, 0.7)[:blockers]:
            bx = self.x_lo + (self.x_hi - self.x_lo) * (frac + rng.uniform(-0.05, 0.05))
            by = self.yc + rng.uniform(-0.02, 0.02)
            gap = float(np.min(np.hypot(self.xs - bx, self.lane_y - by))) - self.hw - 0.01
            ba = rng.uniform(0.12, 0.2)
            bb = min(ba, gap)
            if bb < 0.04:
                continue
            hb = min(max_height, max(min_height, rng.uniform(0.18, 0.3)))
            for _ in range(20):
                if self.try_rock(bx, by, hb, rng.uniform(1.0, 1.4), ba, bb, 0.0):
                    placed += 1
                    break
                ba *= 0.9
                bb = min(bb, ba)
        return placed


def cul_de_sac(
    rock_height: float = 0.45,
    rock_radius: float = 0.16,
    opening: float = 1.4,
    depth: float = 1.2,
    bottom_x: float = 3.4,
    length: float = 6.0,
    width: float = 3.0,
    resolution: float = 0.02,
    seed: int = 0,
    centre_y: float | None = None,
) -> ElevationMap:
    """A U-shaped wall of rounded rocks (``rock_height`` m, footprint radius ``rock_radius`` m, placed
    every 1.2 radii so they touch) on flat ground, opening towards -x: the bottom of the U runs across y
    at x = ``bottom_x``, its two arms ``opening`` m apart reach ``depth`` m back towards the start.
    A robot starting at (0.5, width / 2) with the goal at (length - 0.5, width / 2) drives straight into
    the U: a local minimum for any planner that looks only ~2 m ahead. ``seed`` jitters the rock
    heights by +-5 %. ``centre_y``: the y (m) of the U's axis (None = ``width / 2``; the closed-loop
    suite varies it per task so the start sits off-centre in the mouth)."""
    x, y = _grid(length, width, resolution)
    for name, v in (
        ("rock_height", rock_height),
        ("rock_radius", rock_radius),
        ("opening", opening),
        ("depth", depth),
        ("bottom_x", bottom_x),
    ):
        check_positive(name, v)
    rng = np.random.default_rng(seed)
    h = np.zeros((x.size, y.size))
    lx, ly = x.size * resolution, y.size * resolution
    yc = ly / 2 if centre_y is None else float(centre_y)
    if not math.isfinite(yc):
        raise ValueError(f"cul_de_sac: centre_y must be finite, got {centre_y!r}")
    if not (depth < bottom_x < lx and rock_radius < yc - opening / 2 and yc + opening / 2 < ly - rock_radius):
        raise ValueError("cul_de_sac: the U (bottom_x, depth, opening, centre_y) must fit on the map")
    step = 1.2 * rock_radius
    y_lo, y_hi = yc - opening / 2, yc + opening / 2
    centres = [(bottom_x, yy) for yy in np.arange(y_lo, y_hi + 1e-9, step)]
    for xx in np.arange(bottom_x - depth, bottom_x + 1e-9, step):
        centres += [(xx, y_lo), (xx, y_hi)]
    for cx, cy in centres:
        hh = rock_height * rng.uniform(0.95, 1.05)
        _dome(h, x, y, resolution, float(cx), float(cy), rock_radius, rock_radius, 0.0, hh, 1.0)
    return _make(h, resolution)


GENERATORS: dict[str, Callable[..., ElevationMap]] = {
    "rock_testbed": rock_testbed,
    "flat": flat,
    "ramp": ramp,
    "step": step,
    "side_slope": side_slope,
    "slope_course": slope_course,
    "boulder_field": boulder_field,
    "cul_de_sac": cul_de_sac,
}
"""Generator name -> function(**params, seed) -> ElevationMap."""


def _params_of(fn: Callable[..., ElevationMap]) -> dict[str, Any]:
    return {k: p.default for k, p in inspect.signature(fn).parameters.items() if k != "seed"}


def generate(name: str, seed: int = 0, **params: Any) -> ElevationMap:
    """Build the terrain ``name`` (one of ``GENERATORS``) with ``seed`` and generator ``params``.

    Same name, seed and params -> identical map. Raises ValueError for an unknown name (listing the
    valid ones), an unknown parameter (listing the generator's), or a bad value (naming it).
    """
    if name not in GENERATORS:
        raise ValueError(f"unknown terrain generator {name!r}; valid names: {sorted(GENERATORS)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    fn = GENERATORS[name]
    valid = _params_of(fn)
    unknown = sorted(set(params) - set(valid))
    if unknown:
        raise ValueError(f"unknown parameter(s) {unknown} for generator {name!r}; valid: {sorted(valid)}")
    return fn(seed=int(seed), **params)


def describe_generators() -> str:
    """One line per generator: name and parameters with defaults."""
    lines = []
    for name, fn in GENERATORS.items():
        ps = ", ".join(f"{k}={v!r}" for k, v in _params_of(fn).items())
        doc = " ".join((fn.__doc__ or "").split())
        first = doc.split(". ")[0].rstrip(".")  # first sentence ("3.1 m" does not end one)
        lines.append(f"{name}: {first}.\n    params: {ps}")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------
# sensor artifacts


def _min_visible_height(
    h: np.ndarray, res: float, sensor_xy: tuple[float, float], n_steps: int = 48
) -> np.ndarray:
    """For each cell, the lowest sensor height (z, map frame) from which a point sensor at ``sensor_xy``
    sees it: the terrain along the straight ray must stay below the line of sight. With the ray point
    p_s = sensor + s (cell - sensor), the cell is seen from height Z iff for every s in (0, 1)
    ``h(p_s) <= Z + s (h_cell - Z)``, i.e. ``Z >= (h(p_s) - s h_cell) / (1 - s)``. Computed once, so
    any sensor height is then a single comparison. NaN cells neither occlude nor count."""
    nx, ny = h.shape
    # -inf border: ray samples off the map land there and never occlude
    hp = np.full((nx + 2, ny + 2), -np.inf, dtype=np.float32)
    hp[1:-1, 1:-1] = np.where(np.isnan(h), -np.inf, h)
    tz = np.where(np.isnan(h), 0.0, h).astype(np.float32)
    tx, ty = np.meshgrid((np.arange(nx) + 0.5) * res, (np.arange(ny) + 0.5) * res, indexing="ij")
    sx, sy = sensor_xy
    dx, dy = (tx - sx).astype(np.float32), (ty - sy).astype(np.float32)
    dist = np.hypot(dx, dy)
    zmin = np.full((nx, ny), -np.inf, dtype=np.float32)
    for s in np.linspace(0.0, 1.0, n_steps + 2)[1:-1]:
        ix = np.clip(np.floor((sx + s * dx) / res), -1, nx).astype(np.int64) + 1
        iy = np.clip(np.floor((sy + s * dy) / res), -1, ny).astype(np.int64) + 1
        ground = hp[ix, iy]
        # samples within 1.5 cells of the target cell are the cell's own slope, not an occluder
        ground[(1.0 - s) * dist <= 1.5 * res] = -np.inf
        np.maximum(zmin, (ground - np.float32(1e-3) - np.float32(s) * tz) / np.float32(1.0 - s), out=zmin)
    return zmin


def add_sensor_artifacts(
    m: ElevationMap,
    seed: int = 0,
    hole_fraction: float = 0.05,
    noise_std: float = 0.005,
    shadow_share: float = 0.5,
    sensor_height: float = 0.6,
    blob_radius: tuple[float, float] = (1.5, 6.0),
) -> ElevationMap:
    """Make a clean map look like one built from a depth sensor: NaN holes and Gaussian height noise.

    Holes: first the occlusion shadows behind tall terrain, seen from a sensor at the middle of the
    map's low-x edge, ``sensor_height`` m above the highest known cell (raised until the shadows use at
    most ``shadow_share`` of the hole budget); then random round blobs (radius ``blob_radius`` cells)
    until the unknown fraction reaches ``hole_fraction`` (cells already NaN count). Noise:
    N(0, ``noise_std``) m added to every known cell. ``layers`` and geometry are kept. Deterministic by
    ``seed``. ``hole_fraction=0`` adds no holes; ``noise_std=0`` no noise.
    """
    check_map(m, "add_sensor_artifacts: m")
    hole_fraction = float(hole_fraction)
    if not math.isfinite(hole_fraction) or not 0.0 <= hole_fraction < 1.0:
        raise ValueError(f"hole_fraction must be in [0, 1), got {hole_fraction!r}")
    noise_std = check_nonneg("noise_std", noise_std)
    shadow_share = float(shadow_share)
    if not 0.0 <= shadow_share <= 1.0:
        raise ValueError(f"shadow_share must be in [0, 1], got {shadow_share!r}")
    sensor_height = check_positive("sensor_height", sensor_height)
    r_lo, r_hi = (float(r) for r in blob_radius)
    if not 0 < r_lo <= r_hi:
        raise ValueError(f"blob_radius must be (min, max) cells with 0 < min <= max, got {blob_radius!r}")
    rng = np.random.default_rng(seed)
    h = np.array(m.heights, dtype=np.float64)
    nx, ny = h.shape
    res = m.resolution
    unknown = np.isnan(h)
    target = int(round(hole_fraction * h.size))

    count = int(unknown.sum())
    if target > count and shadow_share > 0:
        budget = shadow_share * (target - count)
        # sensor in the middle of the low-x edge, just off the map, looking along +x
        zmin = _min_visible_height(h, res, (-0.1, ny * res / 2))
        top, z = float(np.nanmax(h)), sensor_height
        for _ in range(12):  # raise the sensor until the shadows fit their share of the budget
            shadow = (zmin > top + z) & ~unknown
            n_shadow = int(shadow.sum())
            if n_shadow <= budget:
                unknown |= shadow
                count += n_shadow
                break
            z *= 1.6

    # blobs until the budget is spent; each blob paints a small disc window
    rr = int(math.ceil(r_hi)) + 1
    oy, ox = np.mgrid[-rr : rr + 1, -rr : rr + 1]
    guard = 0
    while count < target and guard < 1_000_000:
        guard += 1
        cx, cy = rng.integers(0, nx), rng.integers(0, ny)
        radius = rng.uniform(r_lo, r_hi)
        disc = (ox**2 + (oy * rng.uniform(0.6, 1.0)) ** 2) <= radius**2
        ix, iy = cx + ox[disc], cy + oy[disc]
        keep = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        ix, iy = ix[keep], iy[keep]
        cells = np.flatnonzero(~unknown[ix, iy])
        cells = cells[: target - count]  # trim the last blob so the fraction lands on the target
        unknown[ix[cells], iy[cells]] = True
        count += cells.size
    if unknown.all():
        raise ValueError("hole_fraction leaves no known cell")
    if noise_std > 0:
        h = h + rng.normal(0.0, noise_std, size=h.shape)
    h[unknown] = np.nan
    return m.replace(heights=h.astype(np.float32))
