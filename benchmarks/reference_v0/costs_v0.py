"""Frozen reference (commit 67187f5) of vertiplan/costs.py.

Trajectory cost terms for sampling planners (Nav2-critic style: one small class per job).

Every term scores whole batches: ``term(poses (K, H, 6), actions (K, H, 2), ctx) -> (K,)`` where
``poses[k, h]`` is the predicted pose AFTER applying ``actions[k, h]`` (the Dynamics convention) and
``ctx`` is a :class:`CostContext` (goal, map, current state, robot, dt). A term's value is
``weight * raw`` plus :data:`INFEASIBLE_COST` for samples the term declares infeasible. Raw values
are dimensionless or in metres (each class says which), non-negative and bounded, so a total is
always finite for finite inputs.

Terms (names as they appear in ``Plan.info["costs"]``):

| name          | job                                                                      |
|---------------|--------------------------------------------------------------------------|
| ``goal``      | distance to the goal along the horizon (mean) and at its end (m)          |
| ``rollover``  | |roll|, |pitch| vs soft limits, barrier to 60 deg; infeasible past it / upside down |
| ``stuck``     | little predicted progress while |throttle| >= 0.2 is commanded          |
| ``high_centre`` | terrain under the chassis higher than the wheel contact plane allows   |
| ``steep_face``| terrain ahead of the leading wheels steeper than the robot climbs        |
| ``map``       | leaving the map or driving over unknown (NaN) cells                     |
| ``control``   | action rate (smoothness), including the step from the previous command    |
| ``path``      | distance from a global path (global+local pipelines only)                 |
| ``cost_to_go``| global cost-to-go at the horizon's end (global+local pipelines only)      |

:class:`CostFunction` sums a list of terms and reports each term, the infeasible mask and why.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from vertiplan.geometry import up_vector
from vertiplan.terrain.grid import MapGrid
from vertiplan.types import DT, ElevationMap, Goal, RobotSpec, State

INFEASIBLE_COST = 1.0e6
"""Added (unweighted) to a sample's total for each term that declares it infeasible. Samples whose
total reaches this are treated as infeasible by the planner. Finite, so weights stay finite."""

_MAX_RAW = 1.0e4
"""Every raw term is clamped to [0, _MAX_RAW]: sums of weighted raws stay far below INFEASIBLE_COST."""


@dataclass
class CostContext:
    """What the cost terms know besides the trajectories.

    ``map`` is a :class:`vertiplan.terrain.MapGrid` (an ElevationMap is converted on construction);
    ``bounds`` (x_min, x_max, y_min, y_max) in metres; ``pose0`` (6,) the current pose and
    ``prev_action`` (2,) the last applied command, as tensors on ``device``.
    """

    goal: Goal
    map: MapGrid | ElevationMap
    state: State
    robot: RobotSpec = field(default_factory=RobotSpec.v4w)
    dt: float = DT
    device: torch.device | str = "cpu"
    bounds: tuple[float, float, float, float] | None = None
    pose0: Tensor = field(init=False)
    prev_action: Tensor = field(init=False)
    goal_xy: Tensor = field(init=False)

    def __post_init__(self) -> None:
        if not isinstance(self.goal, Goal):
            raise ValueError(f"CostContext.goal must be a vertiplan.Goal, got {type(self.goal).__name__}")
        if not isinstance(self.state, State):
            raise ValueError(f"CostContext.state must be a vertiplan.State, got {type(self.state).__name__}")
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"CostContext.dt must be a positive number of seconds, got {self.dt!r}")
        self.device = torch.device(self.device)
        if isinstance(self.map, ElevationMap):
            self.map = MapGrid.from_map(self.map, device=self.device)
        if not isinstance(self.map, MapGrid):
            raise ValueError(
                f"CostContext.map must be a vertiplan.ElevationMap or MapGrid, got {type(self.map).__name__}"
            )
        if self.bounds is None:
            self.bounds = tuple(float(v) for v in self.map.bounds)
        f32 = dict(dtype=torch.float32, device=self.device)
        self.pose0 = torch.as_tensor(self.state.pose, **f32)
        self.prev_action = torch.as_tensor(self.state.actions[-1], **f32)
        self.goal_xy = torch.tensor([self.goal.x, self.goal.y], **f32)


class CostTerm:
    """Base class: ``weight`` (>= 0), ``name``; subclasses implement :meth:`evaluate`.

    ``term(poses, actions, ctx) -> (K,)`` = ``weight * raw + INFEASIBLE_COST * infeasible``.
    """

    name = "term"

    def __init__(self, weight: float = 1.0) -> None:
        weight = float(weight)
        if not math.isfinite(weight) or weight < 0:
            raise ValueError(f"{type(self).__name__}.weight must be finite and >= 0, got {weight!r}")
        self.weight = weight

    def evaluate(self, poses: Tensor, actions: Tensor, ctx: CostContext) -> tuple[Tensor, Tensor | None]:
        """-> (raw (K,) >= 0, infeasible (K,) bool or None)."""
        raise NotImplementedError

    def __call__(self, poses: Tensor, actions: Tensor, ctx: CostContext) -> Tensor:
        raw, infeasible = self.evaluate(poses, actions, ctx)
        return self._combine(raw, infeasible)

    def _combine(self, raw: Tensor, infeasible: Tensor | None) -> Tensor:
        out = self.weight * torch.nan_to_num(raw, nan=_MAX_RAW, posinf=_MAX_RAW).clamp(0.0, _MAX_RAW)
        if infeasible is not None:
            out = out + INFEASIBLE_COST * infeasible.to(out.dtype)
        return out

    def __repr__(self) -> str:
        return f"{type(self).__name__}(weight={self.weight:g})"


def _body_points(poses: Tensor, offsets: Tensor) -> Tensor:
    """World xy (K, H, P, 2) of body-frame points ``offsets`` (P, 2) or (K, H, P, 2) under poses (K, H, 6).

    Rotated by yaw only: the planar footprint is what the map is queried at (roll/pitch tilt moves a
    wheel's ground contact by millimetres at the angles a feasible trajectory has)."""
    c, s = torch.cos(poses[..., 5:6]), torch.sin(poses[..., 5:6])
    ox, oy = offsets[..., 0], offsets[..., 1]  # (P,) or per pose (K, H, P)
    x = poses[..., 0:1] + c * ox - s * oy
    y = poses[..., 1:2] + s * ox + c * oy
    return torch.stack([x, y], -1)


def _height(ctx: CostContext, xy: Tensor) -> Tensor:
    from benchmarks.reference_v0.grid_v0 import height_at

    h = torch.as_tensor(height_at(ctx.map, xy), device=xy.device, dtype=torch.float32)
    return torch.nan_to_num(h, nan=0.0)


class GoalCost(CostTerm):
    """Distance (m) from the predicted xy to the goal: mean over the horizon + ``terminal`` x the last.

    Zero inside ``goal.tolerance`` / 2 so the planner settles instead of dithering at the goal."""

    name = "goal"

    def __init__(self, weight: float = 1.0, terminal: float = 1.0) -> None:
        super().__init__(weight)
        self.terminal = float(terminal)

    def evaluate(self, poses, actions, ctx):
        d = torch.linalg.vector_norm(poses[..., :2] - ctx.goal_xy, dim=-1)
        d = (d - 0.5 * ctx.goal.tolerance).clamp_min(0.0)
        return d.mean(-1) + self.terminal * d[:, -1], None


class RolloverCost(CostTerm):
    """|roll| and |pitch| against soft limits, rising steeply towards ``limit`` (default 60 deg).

    Per step and angle: x = max(|a| - soft, 0) / (limit - soft); cost = x^2 / (1 - x) (a barrier,
    x capped just below 1 so it stays finite); mean over the horizon, summed over roll and pitch.
    A sample with any pose past ``limit`` or with the body's up axis below horizontal is infeasible.
    Dimensionless."""

    name = "rollover"

    def __init__(
        self,
        weight: float = 2.0,
        soft_roll_deg: float = 10.0,
        soft_pitch_deg: float = 15.0,
        limit_deg: float = 60.0,
    ) -> None:
        super().__init__(weight)
        if not 0 <= soft_roll_deg < limit_deg or not 0 <= soft_pitch_deg < limit_deg or limit_deg > 90:
            raise ValueError("RolloverCost needs 0 <= soft limits < limit_deg <= 90")
        self.soft_roll = math.radians(soft_roll_deg)
        self.soft_pitch = math.radians(soft_pitch_deg)
        self.limit = math.radians(limit_deg)

    def _barrier(self, angle: Tensor, soft: float) -> Tensor:
        x = ((angle.abs() - soft) / (self.limit - soft)).clamp(0.0, 1.0 - 1e-3)
        return x * x / (1.0 - x)

    def evaluate(self, poses, actions, ctx):
        roll, pitch = poses[..., 3], poses[..., 4]
        raw = (self._barrier(roll, self.soft_roll) + self._barrier(pitch, self.soft_pitch)).mean(-1)
        past = (
            (roll.abs() > self.limit) | (pitch.abs() > self.limit) | (up_vector(poses[..., 3:])[..., 2] < 0)
        )
        return raw, past.any(-1)


class StuckCost(CostTerm):
    """Little predicted progress under a commanded |throttle| >= ``min_throttle``.

    expected = sum over commanded steps of ``fraction`` * |throttle| * max_speed * dt (m);
    travelled = predicted path length over those steps (m);
    raw = (share of the horizon under command) * max(0, 1 - travelled / expected), in [0, 1].
    A trajectory standing still under full throttle scores 1; one moving at >= ``fraction`` of the
    commanded speed scores 0. Summing over the horizon tolerates the model's acceleration lag."""

    name = "stuck"

    def __init__(self, weight: float = 3.0, min_throttle: float = 0.2, fraction: float = 0.3) -> None:
        super().__init__(weight)
        self.min_throttle = float(min_throttle)
        self.fraction = float(fraction)

    def evaluate(self, poses, actions, ctx):
        prev = torch.cat([ctx.pose0[:2].expand(poses.shape[0], 1, 2), poses[:, :-1, :2]], 1)
        step = torch.linalg.vector_norm(poses[..., :2] - prev, dim=-1)
        thr = actions[..., 0].abs()
        cmd = (thr >= self.min_throttle).to(poses.dtype)
        expected = (cmd * thr).sum(-1) * (self.fraction * ctx.robot.max_speed * ctx.dt)
        travelled = (cmd * step).sum(-1)
        short = (1.0 - travelled / expected.clamp_min(1e-6)).clamp_min(0.0)
        return cmd.mean(-1) * short, None


class HighCentreCost(CostTerm):
    """Terrain under the chassis too high relative to the wheel contact points (from the map).

    For each pose, the wheel contacts (+-wheelbase/2, +-track/2) span a bilinear ground surface; the
    gap = terrain height - that surface is probed at 5 points under the chassis (3 on the centre line
    between the axles, 2 across the middle inside the tyres).
    x = max(0, gap - soft * clearance) / ((1 - soft) * clearance), clearance = robot.ground_clearance;
    raw = mean over the horizon of x^2 (capped); 1 when the chassis touches the terrain. Dimensionless."""

    name = "high_centre"

    def __init__(self, weight: float = 3.0, soft: float = 0.5) -> None:
        super().__init__(weight)
        if not 0 <= soft < 1:
            raise ValueError(f"HighCentreCost.soft must be in [0, 1), got {soft!r}")
        self.soft = float(soft)

    def evaluate(self, poses, actions, ctx):
        r = ctx.robot
        hx, hy = r.wheelbase / 2, r.track / 2
        px = hx - r.wheel_radius  # stay clear of the tyres themselves
        py = hy - r.wheel_width
        f32 = dict(dtype=poses.dtype, device=poses.device)
        wheels = torch.tensor([[hx, hy], [hx, -hy], [-hx, hy], [-hx, -hy]], **f32)
        # the centre line (a narrow rock between the tyre tracks) and across the middle
        probes = torch.tensor([[-px, 0.0], [0.0, 0.0], [px, 0.0], [0.0, py], [0.0, -py]], **f32)
        h = _height(ctx, _body_points(poses, torch.cat([wheels, probes], 0)))
        hfl, hfr, hrl, hrr = h[..., 0:1], h[..., 1:2], h[..., 2:3], h[..., 3:4]
        u = (probes[:, 0] + hx) / (2 * hx)  # 0 at the rear axle, 1 at the front
        v = (probes[:, 1] + hy) / (2 * hy)  # 0 on the right, 1 on the left
        ground = (1 - u) * ((1 - v) * hrr + v * hrl) + u * ((1 - v) * hfr + v * hfl)
        gap = (h[..., 4:] - ground).amax(-1)
        clear = r.ground_clearance
        x = ((gap - self.soft * clear) / ((1 - self.soft) * clear)).clamp(0.0, 30.0)
        return (x * x).mean(-1), None


class SteepFaceCost(CostTerm):
    """Climbing faces too steep: terrain rising ahead of the leading wheels faster than the robot climbs.

    For each pose the leading wheels (front when throttle >= 0, rear when reversing) probe the terrain
    at 1 and 2 wheel radii ahead along the heading; slope = max rise / distance. x =
    max(0, slope - tan(soft)) / (tan(hard) - tan(soft)); raw = mean over moving steps of x^2 (capped),
    so a face at ``hard_deg`` scores 1 per step. Dimensionless."""

    name = "steep_face"

    def __init__(self, weight: float = 2.0, soft_deg: float = 30.0, hard_deg: float = 55.0) -> None:
        super().__init__(weight)
        if not 0 <= soft_deg < hard_deg < 90:
            raise ValueError("SteepFaceCost needs 0 <= soft_deg < hard_deg < 90")
        self.t_soft = math.tan(math.radians(soft_deg))
        self.t_hard = math.tan(math.radians(hard_deg))

    def evaluate(self, poses, actions, ctx):
        r = ctx.robot
        hx, hy = r.wheelbase / 2, r.track / 2
        dists = (r.wheel_radius, 2 * r.wheel_radius)
        # only the leading pair is probed: front wheels when driving forward, rear when reversing
        lead = torch.where(actions[..., 0] >= 0, 1.0, -1.0).to(poses.dtype)[..., None]  # (K, H, 1)
        f32 = dict(dtype=poses.dtype, device=poses.device)
        ax = torch.tensor([hx, hx + dists[0], hx + dists[1]] * 2, **f32)  # contact, probe, probe per side
        ay = torch.tensor([hy] * 3 + [-hy] * 3, **f32)
        offsets = torch.stack([lead * ax, ay.expand_as(lead * ax)], -1)  # (K, H, 6, 2)
        h = _height(ctx, _body_points(poses, offsets)).unflatten(-1, (2, 3))  # (K, H, side, point)
        rise = h[..., 1:] - h[..., :1]
        slope = (rise / torch.tensor(dists, **f32)).amax(-1).amax(-1)  # (K, H)
        moving = (actions[..., 0].abs() > 0.05).to(poses.dtype)
        x = ((slope - self.t_soft) / (self.t_hard - self.t_soft)).clamp(0.0, 30.0)
        return (moving * x * x).mean(-1), None


class MapCost(CostTerm):
    """Leaving the map or driving over unknown cells.

    Probed at the centre and the 4 wheel contacts of every pose. raw = mean over the horizon of
    (share of probes off the map within ``margin`` + ``unknown_weight`` x share on unknown cells +
    distance (m) of the centre beyond the margin / 0.1 m). The distance term gives samples that left
    the map a gradient back in. Dimensionless."""

    name = "map"

    def __init__(self, weight: float = 20.0, margin: float = 0.05, unknown_weight: float = 0.5) -> None:
        super().__init__(weight)
        self.margin = float(margin)
        self.unknown_weight = float(unknown_weight)

    def evaluate(self, poses, actions, ctx):
        from benchmarks.reference_v0.grid_v0 import inside, known_at

        r = ctx.robot
        hx, hy = r.wheelbase / 2, r.track / 2
        f32 = dict(dtype=poses.dtype, device=poses.device)
        pts = torch.tensor([[0.0, 0.0], [hx, hy], [hx, -hy], [-hx, hy], [-hx, -hy]], **f32)
        xy = _body_points(poses, pts)
        ins = torch.as_tensor(inside(ctx.map, xy, margin=self.margin), device=poses.device)
        known = torch.as_tensor(known_at(ctx.map, xy), device=poses.device)
        off = (~ins).to(poses.dtype).mean(-1)
        unknown = (ins & ~known).to(poses.dtype).mean(-1)
        x0, x1, y0, y1 = ctx.bounds
        m = self.margin
        cx, cy = poses[..., 0], poses[..., 1]
        beyond = (
            (x0 + m - cx).clamp_min(0)
            + (cx - x1 + m).clamp_min(0)
            + (y0 + m - cy).clamp_min(0)
            + (cy - y1 + m).clamp_min(0)
        )
        return (off + self.unknown_weight * unknown + beyond / 0.1).mean(-1), None


class ControlCost(CostTerm):
    """Action smoothness: mean over the horizon of sum_d w_d (a_h,d - a_h-1,d)^2, the first step
    measured from the previous command (``state.actions[-1]``). Units: (action units per step)^2."""

    name = "control"

    def __init__(self, weight: float = 0.5, throttle: float = 1.0, steering: float = 1.0) -> None:
        super().__init__(weight)
        self.w = (float(throttle), float(steering))

    def evaluate(self, poses, actions, ctx):
        prev = torch.cat([ctx.prev_action.expand(actions.shape[0], 1, 2), actions[:, :-1]], 1)
        d2 = (actions - prev) ** 2
        return (self.w[0] * d2[..., 0] + self.w[1] * d2[..., 1]).mean(-1), None


class PathCost(CostTerm):
    """Following a global path: mean over the horizon of the distance (m) from each predicted xy to
    the nearest point of ``path`` (a (P, 2) polyline sampled densely, e.g. every 5 cm; set with
    :meth:`set_path`). Zero within ``deadband`` m. No path set: 0."""

    name = "path"

    def __init__(self, weight: float = 1.0, deadband: float = 0.05) -> None:
        super().__init__(weight)
        self.deadband = float(deadband)
        self.path: Tensor | None = None

    def set_path(self, xy: Any) -> None:
        """``xy`` (P, 2) metres, or None to switch the term off."""
        self.path = None if xy is None else torch.as_tensor(xy, dtype=torch.float32).reshape(-1, 2)

    def evaluate(self, poses, actions, ctx):
        if self.path is None or self.path.shape[0] == 0:
            return torch.zeros(poses.shape[0], device=poses.device), None
        p = self.path.to(poses.device)
        xy = poses[..., :2].reshape(-1, 2)
        d = torch.cdist(xy, p).amin(-1).reshape(poses.shape[:2])
        return (d - self.deadband).clamp_min(0.0).mean(-1), None


class CostToGoCost(CostTerm):
    """Terminal cost: the global cost-to-go (m-equivalent, from
    :func:`vertiplan.traversability.cost_to_go`) at the last predicted pose, nearest cell of a grid
    set with :meth:`set_field` (``values`` (nx, ny), ``origin``, ``resolution``); off the grid: the
    grid's largest value. No field set: 0."""

    name = "cost_to_go"

    def __init__(self, weight: float = 0.5) -> None:
        super().__init__(weight)
        self.values: Tensor | None = None
        self.origin = (0.0, 0.0)
        self.resolution = 1.0

    def set_field(self, values: Any, origin: Sequence[float], resolution: float) -> None:
        self.values = None if values is None else torch.as_tensor(values, dtype=torch.float32)
        self.origin = (float(origin[0]), float(origin[1]))
        self.resolution = float(resolution)

    def evaluate(self, poses, actions, ctx):
        if self.values is None:
            return torch.zeros(poses.shape[0], device=poses.device), None
        v = self.values.to(poses.device)
        nx, ny = v.shape
        u = torch.floor((poses[:, -1, 0] - self.origin[0]) / self.resolution).long()
        w = torch.floor((poses[:, -1, 1] - self.origin[1]) / self.resolution).long()
        on = (u >= 0) & (u < nx) & (w >= 0) & (w < ny)
        val = v[u.clamp(0, nx - 1), w.clamp(0, ny - 1)]
        return torch.where(on, val, v.max()), None


def default_costs(**weights: float) -> list[CostTerm]:
    """The shared cost set of every MPPI pipeline; ``weights`` override by term name, e.g. goal=2.0."""
    terms: list[CostTerm] = [
        GoalCost(),
        RolloverCost(),
        StuckCost(),
        HighCentreCost(),
        SteepFaceCost(),
        MapCost(),
        ControlCost(),
    ]
    names = {t.name for t in terms}
    unknown = set(weights) - names
    if unknown:
        raise ValueError(f"unknown cost term(s) {sorted(unknown)}; terms are {sorted(names)}")
    for t in terms:
        if t.name in weights:
            CostTerm.__init__(t, weights[t.name])  # re-validates the weight
    return terms


@dataclass
class CostResult:
    """``total`` (K,), ``terms`` name -> weighted (K,), ``infeasible`` (K,) bool, ``reasons`` name ->
    (K,) bool for each term (or "non_finite") that declared samples infeasible."""

    total: Tensor
    terms: dict[str, Tensor]
    infeasible: Tensor
    reasons: dict[str, Tensor]


class CostFunction:
    """Sum of cost terms. ``costs(poses, actions, ctx) -> CostResult``.

    Samples whose poses are not finite (a broken model) are scored on the current pose instead and
    marked infeasible with reason "non_finite", so NaN never reaches the MPPI weights."""

    def __init__(self, terms: Iterable[CostTerm] | None = None) -> None:
        self.terms: list[CostTerm] = list(default_costs() if terms is None else terms)
        if not self.terms:
            raise ValueError("CostFunction needs at least one cost term")
        names = [t.name for t in self.terms]
        if len(set(names)) != len(names):
            raise ValueError(f"cost term names must be unique, got {names}")
        for t in self.terms:
            if not isinstance(t, CostTerm):
                raise ValueError(f"{t!r} is not a vertiplan.costs.CostTerm")

    @property
    def names(self) -> list[str]:
        return [t.name for t in self.terms]

    def __call__(self, poses: Tensor, actions: Tensor, ctx: CostContext) -> CostResult:
        if poses.ndim != 3 or poses.shape[-1] != 6:
            raise ValueError(f"poses must have shape (K, H, 6), got {tuple(poses.shape)}")
        if actions.shape[:2] != poses.shape[:2] or actions.shape[-1] != 2:
            raise ValueError(
                f"actions {tuple(actions.shape)} must be (K, H, 2) matching poses {tuple(poses.shape)}"
            )
        poses = poses.to(torch.float32)
        actions = actions.to(torch.float32)
        finite = torch.isfinite(poses).flatten(1).all(-1)
        reasons: dict[str, Tensor] = {}
        if not bool(finite.all()):
            poses = torch.where(finite[:, None, None], poses, ctx.pose0.expand_as(poses))
            reasons["non_finite"] = ~finite
        total = torch.zeros(poses.shape[0], dtype=torch.float32, device=poses.device)
        terms: dict[str, Tensor] = {}
        for t in self.terms:
            raw, bad = t.evaluate(poses, actions, ctx)
            c = t._combine(raw, bad)
            terms[t.name] = c
            total = total + c
            if bad is not None and bool(bad.any()):
                reasons[t.name] = bad
        infeasible = torch.zeros_like(finite)
        for bad in reasons.values():
            infeasible = infeasible | bad
        total = total + INFEASIBLE_COST * (~finite).to(total.dtype)
        return CostResult(total=total, terms=terms, infeasible=infeasible, reasons=reasons)


def summarize(result: CostResult, index: int | Sequence[int] | None = None) -> dict[str, float]:
    """Per-term value of one sample (``index``) or the sample mean (``index=None``), as floats."""
    out = {}
    for name, c in result.terms.items():
        out[name] = float(c.mean() if index is None else c[index].mean())
    return out
