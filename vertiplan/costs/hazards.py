"""The hazard terms, what can end a run on rough terrain: ``rollover`` (:class:`TipRiskCost`, the
``v1`` set's :class:`RolloverCost`, both infeasible by :func:`rolled_over`), ``stuck``
(:class:`StuckCost`), ``high_centre`` (:class:`HighCentreCost`) and ``steep_face``
(:class:`SteepFaceCost`), with the robot's static tip angles and the calibrated tip risk.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from vertiplan.costs.base import normal_tensors
from vertiplan.costs.batch import BatchTerm, ProbedTerm, ProbeSpec, TrajectoryBatch
from vertiplan.types import RobotSpec

TIP_ROLL_DEG = 50.3
"""Static tip-over angle in roll (deg) of the default robot: atan(half the outer tyre track 0.151 m /
centre-of-mass height 0.125 m), both read off the MuJoCo model at rest on flat ground
(tests/test_costs_v2.py measures them again). Beyond it the robot falls over even standing still."""
TIP_PITCH_DEG = 52.0
"""Static tip-over angle in pitch (deg): atan(half the wheelbase 0.16 m / 0.125 m), as above."""


def rolled_over(batch: TrajectoryBatch, abs_roll: Tensor, abs_pitch: Tensor, limit: float) -> Tensor:
    """(K,) bool: some pose of the sample is past ``limit`` (rad) in |roll| or |pitch| (``abs_roll``,
    ``abs_pitch`` (K, H)), or upside down: the rollover terms' infeasibility rule."""
    past = (abs_roll > limit) | (abs_pitch > limit)
    if limit > 1.5707:
        # the up axis (z = cos(pitch) cos(roll)) can point down with both angles within the
        # limit only when the limit reaches 90 deg; below it the check can never fire
        past = past | (torch.cos(batch.pitch) * torch.cos(batch.roll) < 0)
    return past.any(-1)


TIP_RISK = ((0.3, 0.0), (1.0, 0.22), (1.154, 1.0))
"""The calibrated risk of a rollover within the next second, by the worst tilt of the horizon as a
share z of the static tip angle: (z, probability) knots, linear between them, 0 below the first and
1 past the last. Read off MuJoCo: the rollouts of 2,560 MPPI samples from 80 states of kinematic-mppi
driving on training rock beds, over 1.5 s plus 1 s holding the last command (``vertiplan collect
--branched``; ``benchmarks/tip_risk.py`` prints the table): 0.3 % below z = 0.3 (16 deg), 5-8 %
at 21-31 deg, 20-25 % at 31-57 deg (held-out states: 2-5 % at 21-47 deg, 23-29 % at 47-57 deg),
rounded to a line through 22 % at the static tip angle, reaching certainty at the simulator's
rollover angle (60 deg = 1.154 x 52 deg)."""


class TipRiskCost(BatchTerm):
    """Rollover priced as risk, not tilt: the probability of a rollover (:data:`TIP_RISK`, calibrated
    on MuJoCo rollouts) given the worst tilt of the horizon, z = max over steps of max(|roll| /
    tip_roll, |pitch| / tip_pitch), with the static tip angles :data:`TIP_ROLL_DEG` and
    :data:`TIP_PITCH_DEG`. The worst moment counts (a short excursion past the tip is a rollover),
    not the mean tilt. The weight is the price of a rollover in seconds, so ``weight * raw`` is the
    expected time lost. Infeasible, as :class:`RolloverCost`, past ``limit_deg`` (the simulator's
    rollover event, 60 deg) or with the up axis below horizontal. Dimensionless (a probability)."""

    name = "rollover"

    def __init__(
        self,
        weight: float = 20.0,
        risk: tuple[tuple[float, float], ...] = TIP_RISK,
        tip_roll_deg: float = TIP_ROLL_DEG,
        tip_pitch_deg: float = TIP_PITCH_DEG,
        limit_deg: float = 60.0,
    ) -> None:
        super().__init__(weight)
        knots = [(float(z), float(p)) for z, p in risk]
        zs, ps = [z for z, _ in knots], [p for _, p in knots]
        if len(knots) < 2 or zs != sorted(zs) or len(set(zs)) != len(zs) or ps != sorted(ps):
            raise ValueError(f"TipRiskCost.risk must be >= 2 (z, p) knots, z and p ascending, got {risk!r}")
        if not all(0.0 <= p <= 1.0 and math.isfinite(z) and z >= 0 for z, p in knots):
            raise ValueError(f"TipRiskCost.risk needs z >= 0 and p in [0, 1], got {risk!r}")
        if not (0 < tip_roll_deg <= 90 and 0 < tip_pitch_deg <= 90 and 0 < limit_deg <= 90):
            raise ValueError("TipRiskCost needs tip angles and limit_deg in (0, 90]")
        self.risk = tuple(knots)
        self.tip = (math.radians(tip_roll_deg), math.radians(tip_pitch_deg))
        self.limit = math.radians(limit_deg)

    def probability(self, z: Tensor) -> Tensor:
        """Rollover probability at tilt share ``z`` (any shape): the knots, linearly interpolated."""
        (z0, p0), out = self.risk[0], torch.zeros_like(z)
        for z1, p1 in self.risk[1:]:
            seg = p0 + (p1 - p0) * ((z - z0) / (z1 - z0)).clamp(0.0, 1.0)
            out = torch.where(z >= z0, seg, out)
            z0, p0 = z1, p1
        return torch.where(z >= self.risk[0][0], out, torch.zeros_like(z))

    def score(self, batch, ctx):
        ar, ap = batch.roll.abs(), batch.pitch.abs()
        z = torch.maximum(ar / self.tip[0], ap / self.tip[1]).amax(-1)
        return self.probability(z), rolled_over(batch, ar, ap, self.limit)


class RolloverCost(BatchTerm):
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

    def _barrier(self, abs_angle: Tensor, soft: float) -> Tensor:
        x = ((abs_angle - soft) / (self.limit - soft)).clamp(0.0, 1.0 - 1e-3)
        return x * x / (1.0 - x)

    def score(self, batch, ctx):
        ar, ap = batch.roll.abs(), batch.pitch.abs()
        raw = (self._barrier(ar, self.soft_roll) + self._barrier(ap, self.soft_pitch)).mean(-1)
        return raw, rolled_over(batch, ar, ap, self.limit)


class StuckCost(BatchTerm):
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

    def score(self, batch, ctx):
        poses = batch.poses
        prev = torch.cat([ctx.pose0[:2].expand(poses.shape[0], 1, 2), poses[:, :-1, :2]], 1)
        step = torch.linalg.vector_norm(poses[..., :2] - prev, dim=-1)
        thr = batch.throttle.abs()
        cmd = (thr >= self.min_throttle).to(poses.dtype)
        expected = (cmd * thr).sum(-1) * (self.fraction * ctx.robot.max_speed * ctx.dt)
        travelled = (cmd * step).sum(-1)
        short = (1.0 - travelled / expected.clamp_min(1e-6)).clamp_min(0.0)
        return cmd.mean(-1) * short, None


class HighCentreCost(ProbedTerm):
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

    @staticmethod
    def _geometry(r: RobotSpec) -> tuple[float, float, list[tuple[float, float]], list[tuple[float, float]]]:
        hx, hy = r.wheelbase / 2, r.track / 2
        px = hx - r.wheel_radius  # stay clear of the tyres themselves
        py = hy - r.wheel_width
        wheels = [(hx, hy), (hx, -hy), (-hx, hy), (-hx, -hy)]
        # the chassis centre first (MapCost reads it too), then the centre line (a narrow rock
        # between the tyre tracks) and across the middle
        probes = [(0.0, 0.0), (-px, 0.0), (px, 0.0), (0.0, py), (0.0, -py)]
        return hx, hy, wheels, probes

    @staticmethod
    def _weights(probes: list[tuple[float, float]], hx: float, hy: float, like: Tensor) -> tuple[Tensor, ...]:
        """(u, v, 1 - u, 1 - v), (5, 1, 1) each: the probes' bilinear weights between the wheels."""
        pr = torch.tensor(probes, dtype=like.dtype, device=like.device)
        u = ((pr[:, 0] + hx) / (2 * hx))[:, None, None]  # 0 at the rear axle, 1 at the front
        v = ((pr[:, 1] + hy) / (2 * hy))[:, None, None]  # 0 on the right, 1 on the left
        return u, v, 1 - u, 1 - v

    def probe_spec(self, robot):
        _, _, wheels, probes = self._geometry(robot)
        return ProbeSpec(offsets=tuple(wheels + probes), lead=(False,) * 9)

    def score(self, batch, ctx):
        r = ctx.robot
        hx, hy, _, probes = self._geometry(r)
        h = batch.probes(self).height  # (9, K, H): fl, fr, rl, rr, then the probes
        key = (r, h.dtype, h.device)
        cache = self.__dict__.setdefault("_cache", {})
        if key not in cache:  # the probes' bilinear weights, (5, 1, 1) each
            with normal_tensors():
                cache[key] = self._weights(probes, hx, hy, h)
        u, v, u1, v1 = cache[key]
        hfl, hfr, hrl, hrr = h[0], h[1], h[2], h[3]
        ground = u1 * (v1 * hrr + v * hrl) + u * (v1 * hfr + v * hfl)  # (1-u)((1-v) rr + v rl) + u (...)
        gap = (h[4:] - ground).amax(0)
        clear = r.ground_clearance
        x = ((gap - self.soft * clear) / ((1 - self.soft) * clear)).clamp(0.0, 30.0)
        return (x * x).mean(-1), None


class SteepFaceCost(ProbedTerm):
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

    def probe_spec(self, robot):
        hx, hy = robot.wheelbase / 2, robot.track / 2
        d0, d1 = robot.wheel_radius, 2 * robot.wheel_radius
        # the four wheel contacts (shared with the other terms: the leading pair is the front one
        # when driving forward, the rear one when reversing), then per side the probes 1 and 2 wheel
        # radii ahead of the leading contact (x mirrored when reversing)
        wheels = ((hx, hy), (hx, -hy), (-hx, hy), (-hx, -hy))
        ahead = tuple((ax, ay) for ay in (hy, -hy) for ax in (hx + d0, hx + d1))
        return ProbeSpec(offsets=wheels + ahead, lead=(False,) * 4 + (True,) * 4)

    def score(self, batch, ctx):
        r = ctx.robot
        h = batch.probes(self).height  # (8, K, H): fl, fr, rl, rr, left probes, right probes
        K, H = h.shape[1:]
        # the leading contact: a mirrored front contact (-hx, y) is the rear wheel's point exactly
        fwd = batch.throttle >= 0
        contact = torch.stack([torch.where(fwd, h[0], h[2]), torch.where(fwd, h[1], h[3])])[:, None]
        rise = h[4:].view(2, 2, K, H) - contact  # (side, probe, K, H)
        dists = self._dists(r, h)
        slope = (rise / dists).amax((0, 1))  # (K, H)
        moving = (batch.throttle.abs() > 0.05).to(h.dtype)
        x = ((slope - self.t_soft) / (self.t_hard - self.t_soft)).clamp(0.0, 30.0)
        return (moving * x * x).mean(-1), None

    def _dists(self, r: RobotSpec, like: Tensor) -> Tensor:
        """(2, 1, 1): the probes' distances ahead of the contact (m), cached per robot and device."""
        key = (r, like.dtype, like.device)
        cache = self.__dict__.setdefault("_cache", {})
        if key not in cache:
            with normal_tensors():
                d = torch.tensor((r.wheel_radius, 2 * r.wheel_radius), dtype=like.dtype, device=like.device)
                cache[key] = d[:, None, None]
        return cache[key]
