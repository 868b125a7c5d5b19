"""The guidance terms, where a sample should go and how (not the hazards it must avoid): towards the
goal (``goal`` :class:`GoalCost`, ``progress`` :class:`ProgressCost`), on the measured map (``map``
:class:`MapCost`), with smooth commands (``control`` :class:`ControlCost`) and along a global plan
(``path`` :class:`PathCost`, ``cost_to_go`` :class:`CostToGoCost`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from vertiplan.costs.base import CostTerm
from vertiplan.costs.batch import BatchTerm, ProbedTerm, ProbeSpec
from vertiplan.terrain.grid import MapGrid


class GoalCost(BatchTerm):
    """Distance (m) from the predicted xy to the goal: mean over the horizon + ``terminal`` x the last.

    Zero inside ``goal.tolerance`` / 2 so the planner settles instead of dithering at the goal."""

    name = "goal"

    def __init__(self, weight: float = 1.0, terminal: float = 1.0) -> None:
        super().__init__(weight)
        self.terminal = float(terminal)

    def score(self, batch, ctx):
        # vector_norm over the (x, y) pair, not sqrt(dx^2 + dy^2): the same rounding as before
        d = torch.linalg.vector_norm(batch.poses[..., :2] - ctx.goal_xy, dim=-1)
        d = (d - 0.5 * ctx.goal.tolerance).clamp_min(0.0)
        return d.mean(-1) + self.terminal * d[:, -1], None


class ProgressCost(BatchTerm):
    """Time still to go (s): the route-aware cost-to-go (``ctx.nav``, m-equivalent; the straight-line
    distance when the context has none) at the end of the horizon, plus ``running`` x its mean over
    the horizon, divided by the reference speed ``speed_fraction`` x ``robot.max_speed``.

    This is the price on time: a sample that stands still keeps the whole time-to-go, one that
    drives 0.3 m along the route saves 0.3 / speed seconds, whatever the straight line says. The
    running part prefers making that progress early (a plan that waits, then dashes, ends at the
    same point). Zero inside ``goal.tolerance`` / 2, so the planner settles at the goal."""

    name = "progress"
    needs_nav = True  # the planner builds ctx.nav for a cost function with this term

    def __init__(self, weight: float = 1.0, running: float = 0.5, speed_fraction: float = 0.5) -> None:
        super().__init__(weight)
        if not (math.isfinite(running) and running >= 0):
            raise ValueError(f"ProgressCost.running must be finite and >= 0, got {running!r}")
        if not (math.isfinite(speed_fraction) and speed_fraction > 0):
            raise ValueError(f"ProgressCost.speed_fraction must be > 0, got {speed_fraction!r}")
        self.running = float(running)
        self.speed_fraction = float(speed_fraction)

    def score(self, batch, ctx):
        xy = torch.stack([batch.x, batch.y], -1)
        if ctx.nav is None:
            d = torch.linalg.vector_norm(xy - ctx.goal_xy, dim=-1)
        else:
            d = ctx.nav.query(xy)
        d = (d - 0.5 * ctx.goal.tolerance).clamp_min(0.0)
        speed = self.speed_fraction * ctx.robot.max_speed
        return (d[:, -1] + self.running * d.mean(-1)) / speed, None


class MapCost(ProbedTerm):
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

    def probe_spec(self, robot):
        hx, hy = robot.wheelbase / 2, robot.track / 2
        # the wheel contacts and the centre (shares over the 5 points: their order does not matter)
        return ProbeSpec(
            offsets=((hx, hy), (hx, -hy), (-hx, hy), (-hx, -hy), (0.0, 0.0)), lead=(False,) * 5, known=True
        )

    def score(self, batch, ctx):
        p = batch.probes(self)
        grid: MapGrid = ctx.map  # type: ignore[assignment]
        nx, ny = grid.shape
        x1, y1 = nx * grid.resolution, ny * grid.resolution  # local bounds (origin at 0)
        m = self.margin
        x, y = p.x, p.y
        ins = (x >= 0.0 + m) & (x <= x1 - m) & (y >= 0.0 + m) & (y <= y1 - m)
        dtype = batch.poses.dtype
        off = (~ins).to(dtype).mean(0)
        if p.known is not None or m < 0:
            # known_at = inside the map & a measured stencil; with margin >= 0, ins implies inside
            known = p.known if p.known is not None else torch.ones_like(ins)
            if m < 0:
                known = known & (x >= 0.0) & (x <= x1) & (y >= 0.0) & (y <= y1)
            unknown = (ins & ~known).to(dtype).mean(0)
            share = off + self.unknown_weight * unknown
        else:  # no unknown cell, margin >= 0: the unknown share is 0 (off + 0 == off exactly)
            share = off
        x0, x1w, y0, y1w = ctx.bounds
        cx, cy = batch.x, batch.y
        beyond = (
            (x0 + m - cx).clamp_min(0)
            + (cx - x1w + m).clamp_min(0)
            + (y0 + m - cy).clamp_min(0)
            + (cy - y1w + m).clamp_min(0)
        )
        return (share + beyond / 0.1).mean(-1), None


class ControlCost(BatchTerm):
    """Action smoothness: mean over the horizon of sum_d w_d (a_h,d - a_h-1,d)^2, the first step
    measured from the previous command (``state.actions[-1]``). Units: (action units per step)^2."""

    name = "control"

    def __init__(self, weight: float = 0.5, throttle: float = 1.0, steering: float = 1.0) -> None:
        super().__init__(weight)
        self.w = (float(throttle), float(steering))

    def score(self, batch, ctx):
        actions = batch.actions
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
