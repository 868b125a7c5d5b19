"""How :class:`~vertiplan.planners.mppi.MPPI` draws its samples: the noise (white or smooth, step 1 of
the algorithm in :mod:`vertiplan.planners.mppi`) and the widened search of a stalled robot.

Smooth noise is a first-order low-pass (AR(1)) filter along the horizon,
eps_h = a * eps_{h-1} + sqrt(1 - a^2) * w_h, w_h ~ N(0, sigma^2), a = ``smoothing``: its marginal
per-step variance is exactly sigma^2 (so ``sigma`` means the same in both modes).

Stall: a planner that gained less than :data:`STALL_PROGRESS` along the route over
:data:`STALL_SECONDS` (and is not at the goal) widens its noise by :data:`STALL_WIDEN` and adds the
fixed :data:`PRIMITIVES` to its samples until it moves again (:class:`StallMonitor` keeps the record).
A robot whose best route distance to go has not improved by :data:`STALL_PROGRESS` in
:data:`STALL_REROUTE` seconds (parked, or dithering back and forth in front of a rock) finds the way
the route takes not passable for it (a rock the map calls climbable, a gap too narrow): the planner then
blocks a disc of the route ahead (:func:`blocked_disc`, priced in the navigation function) so the route
goes round.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from vertiplan.navigation import NavigationField
from vertiplan.planning import MPPISettings
from vertiplan.types import Goal, State

STALL_SECONDS = 2.0
"""s; an MPPI planner that gained less than :data:`STALL_PROGRESS` along the route over this long
(and is not at the goal) is stalled: it widens its search until it moves again."""
STALL_PROGRESS = 0.05
"""m of route progress (navigation function, or straight-line distance without one)."""
STALL_WIDEN = 2.0
"""Noise scale of a stalled solve (sigma x 2, the control term with it)."""
STALL_REROUTE = 5.0
"""s without a new best route distance to go (by :data:`STALL_PROGRESS`) before the route ahead is
blocked: a stall (:data:`STALL_SECONDS`) plus 3 s of widened search, long enough for the primitives
to try backing off and both full locks."""
BLOCK_AHEAD = 0.3
"""m; the blocked disc's centre: where the route is this far from the robot (about the robot's
length: the rock it is pressed against, not the cells under it)."""
BLOCK_RADIUS = 0.2
"""m; radius of a blocked disc (a tall rock of the test beds, inflated by a wheel's width)."""
PRIMITIVES = ((-0.6, 0.0), (-0.6, 1.0), (-0.6, -1.0), (0.8, 1.0), (0.8, -1.0), (1.0, 0.0))
"""(throttle, steering) held over the horizon, added to a stalled solve's samples: back off
straight or turning, full lock either way, straight at full throttle (Ackermann: no turn in place)."""


def sample_noise(settings: MPPISettings, sigma: Tensor, generator: torch.Generator) -> Tensor:
    """(K, H, 2) noise with per-step std ``sigma`` (2,) (white, or AR(1)-smoothed along H when
    ``settings.noise == "smooth"``), drawn from ``generator`` on ``sigma``'s device."""
    s = settings
    w = torch.randn(s.K, s.H, 2, generator=generator, device=sigma.device)
    if s.noise == "smooth" and s.smoothing > 0 and s.H > 1:
        a = s.smoothing
        b = math.sqrt(1.0 - a * a)
        # the recursion runs along H on (H, K, 2) rows, each a contiguous block (two kernels a
        # step on strided slices cost several times more); same operations, same rounding
        bw = w.transpose(0, 1).mul(b)  # (H, K, 2) contiguous: b * w_h for every step at once
        bw[0] = w[:, 0]
        rows = bw.unbind(0)  # views, taken once
        for h in range(1, s.H):  # H is short (10-50); K is vectorised
            rows[h].add_(rows[h - 1] * a)  # b w_h + a out_{h-1} == a out_{h-1} + b w_h
        # back to (K, H, 2), written contiguously by the sigma product itself (no extra copy)
        return torch.mul(bw.transpose(0, 1), sigma, out=torch.empty_like(w))
    return w * sigma


def primitive_actions(H: int, device: torch.device) -> Tensor:
    """(len(PRIMITIVES), H, 2): each primitive held over the horizon."""
    return torch.tensor(PRIMITIVES, dtype=torch.float32, device=device)[:, None].expand(-1, H, 2)


def route_to_go(state: State, goal: Goal, nav: NavigationField | None) -> float:
    """Route distance (m-equivalent) from the robot to the goal; straight-line without a field."""
    xy = torch.as_tensor(state.pose[:2], dtype=torch.float32)
    if nav is None:
        return float(torch.linalg.vector_norm(xy - torch.tensor([goal.x, goal.y])))
    return float(nav.query(xy))


class StallMonitor:
    """Route distance to go at each plan (time, m): is the robot stalled? (module constants)."""

    def __init__(self) -> None:
        self.log: list[tuple[float, float]] = []
        self.best: tuple[float, float] | None = None  # (time, to_go) of the last new best to_go

    def reset(self) -> None:
        self.log.clear()
        self.best = None

    def update(self, t: float, to_go: float, done: float) -> float | None:
        """Record ``to_go`` (m) at time ``t`` (s); -> seconds stalled, or None when not stalled
        (moving, at the goal: ``to_go <= done``, or less than STALL_SECONDS of history)."""
        if self.log and t < self.log[-1][0]:  # time went back: a new episode without reset()
            self.reset()
        self.log.append((t, to_go))
        while len(self.log) > 2 and self.log[1][0] <= t - STALL_SECONDS:
            self.log.pop(0)
        if self.best is None or to_go <= done or to_go <= self.best[1] - STALL_PROGRESS:
            self.best = (t, to_go)
        t0, d0 = self.log[0]
        if to_go <= done or t - t0 < STALL_SECONDS - 1e-6:
            return None
        return None if d0 - to_go >= STALL_PROGRESS else t - t0

    def no_progress_for(self, t: float) -> float:
        """s at time ``t`` since the route distance to go last beat its best by STALL_PROGRESS."""
        return 0.0 if self.best is None else t - self.best[0]


def blocked_disc(state: State, nav: NavigationField) -> tuple[float, float, float]:
    """(x, y, radius) m: the disc to block ahead of a stalled robot, centred where the route leaves a
    circle of :data:`BLOCK_AHEAD` around it (the lowest cost-to-go on that circle, 32 directions)."""
    a = torch.arange(32, dtype=torch.float64) * (2 * math.pi / 32)
    xy = torch.as_tensor(state.pose[:2], dtype=torch.float64)
    ring = xy + BLOCK_AHEAD * torch.stack([a.cos(), a.sin()], -1)
    x, y = ring[int(torch.argmin(nav.query(ring)))].tolist()
    return (x, y, BLOCK_RADIUS)
