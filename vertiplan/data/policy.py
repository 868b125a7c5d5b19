"""A teleoperation-like driving policy for collecting data, and start-pose sampling.

:class:`TeleopPolicy` imitates a person driving a small robot across a rock testbed with a joystick:
it aims roughly at a random target on the map (a new one when reached or after a while), pushes the
throttle forward with Ornstein-Uhlenbeck wobble on both sticks, sometimes pauses, sometimes backs
up (also when the robot stalls against a rock, or when the target is behind it), and sometimes keeps
pushing into a rock it cannot climb. The sticks are low-pass filtered, so commands are smooth like
a thumb on a joystick. Everything is driven by one ``numpy.random.Generator``: same seed, same
commands for the same poses.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from vertiplan.checks import resolve_robot
from vertiplan.types import DT, ElevationMap, RobotSpec, State

__all__ = ["TeleopConfig", "TeleopPolicy", "sample_start_pose"]


@dataclass(frozen=True)
class TeleopConfig:
    """Tunables of :class:`TeleopPolicy` (defaults give rock-crawling speeds of ~0.3-0.6 m/s)."""

    version: int = 2
    """Behaviour version of the policy code: bumped when the code changes what it does, so that a
    collection is never resumed with episodes from a different policy (it is part of the settings)."""

    throttle_range: tuple[float, float] = (0.3, 0.8)
    """Cruise throttle, drawn per target."""
    steer_gain: float = 1.6
    """Steering command per radian of heading error to the target."""
    ou_theta: float = 1.0
    """Mean reversion of the stick noise, 1/s."""
    ou_sigma_throttle: float = 0.35
    ou_sigma_steer: float = 0.7
    smooth_throttle: float = 0.3
    """First-order filter factor per 0.1 s step (1 = no smoothing)."""
    smooth_steer: float = 0.45
    p_stop: float = 0.01
    """Per-step chance of pausing (throttle 0) for 0.5-2 s."""
    p_reverse: float = 0.008
    """Per-step chance of backing up for 1-2.5 s."""
    p_push_when_stalled: float = 0.5
    """When stalled: chance of pushing on at full throttle (-> stuck) instead of backing off."""
    target_radius: float = 0.3
    """Target counts as reached within this distance, m."""
    target_timeout: float = 12.0
    """Seconds before giving up on a target."""
    edge_margin: float = 0.35
    """Targets are drawn at least this far inside the map edges, m."""
    lookahead: float = 0.45
    """A person backs up when the point this far ahead (behind, when reversing) nears the map edge, m."""
    low_target_height: float = 0.12
    """Targets prefer terrain below this height (a person aims at spots they can reach), m."""
    p_low_target: float = 0.7
    p_bold: float = 0.2
    """Chance per target that the driver ignores rocks and drives straight at it (climbs, rollovers)."""
    rock_step: float = 0.1
    """A careful driver steers around terrain this much higher than under the robot, m."""
    tilt_slowdown: float = 0.9
    """A careful driver scales throttle by 1 - (|roll| + |pitch|) / this (rad), at least 0.3."""
    recover_tilt: float = 0.5
    """A careful driver backs off when |roll| or |pitch| exceeds this (rad)..."""
    p_recover: float = 0.7
    """... if they react in time (chance per tilt event)."""

    def to_dict(self) -> dict:
        return asdict(self)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class TeleopPolicy:
    """Smooth random "person with a joystick" policy (see the module docstring).

    Args:
        map: the terrain (only its bounds are used: targets lie on the map).
        rng: the only source of randomness.
        config: tunables.

    ``act(state) -> (2,)`` float64 action (throttle, steering) in [-1, 1]; call ``reset(state)``
    at the start of each episode.
    """

    def __init__(
        self, map: ElevationMap, rng: np.random.Generator, config: TeleopConfig | None = None
    ) -> None:
        self.map = map
        self.rng = rng
        self.cfg = config or TeleopConfig()
        self._action = np.zeros(2)
        self._ou = np.zeros(2)
        self._mode = "drive"
        self._mode_left = 0.0
        self._mode_steer = 0.0
        self._mode_throttle = 0.0
        self._target = np.zeros(2)
        self._target_age = 0.0
        self._cruise = 0.5
        self._bold = False
        self._recent: list[np.ndarray] = []

    def reset(self, state: State) -> None:
        self._action = np.zeros(2)
        self._ou = np.zeros(2)
        self._mode, self._mode_left = "drive", 0.0
        self._recent = [state.pose[:2].copy()]
        self._new_target(state.pose)

    def _new_target(self, pose: np.ndarray) -> None:
        x0, x1, y0, y1 = self.map.bounds
        m = self.cfg.edge_margin
        # A person aims at a spot some distance away, not at their feet.
        low = self.rng.uniform() < self.cfg.p_low_target
        cands = self.rng.uniform([x0 + m, y0 + m], [x1 - m, y1 - m], size=(24, 2))
        far = np.hypot(*(cands - pose[:2]).T) > 0.6
        ok = far
        if low:
            ix = np.clip(
                ((cands[:, 0] - self.map.origin[0]) / self.map.resolution).astype(int),
                0,
                self.map.shape[0] - 1,
            )
            iy = np.clip(
                ((cands[:, 1] - self.map.origin[1]) / self.map.resolution).astype(int),
                0,
                self.map.shape[1] - 1,
            )
            hz = self.map.heights[ix, iy]
            ok = far & (np.nan_to_num(hz, nan=np.inf) < self.cfg.low_target_height)
        idx = np.flatnonzero(ok) if ok.any() else np.flatnonzero(far) if far.any() else np.arange(len(cands))
        self._target = cands[idx[0]]
        self._target_age = 0.0
        self._cruise = float(self.rng.uniform(*self.cfg.throttle_range))
        self._bold = bool(self.rng.uniform() < self.cfg.p_bold)

    def _start_mode(self, mode: str, seconds: float, throttle: float = 0.0, steer: float = 0.0) -> None:
        self._mode, self._mode_left = mode, seconds
        self._mode_throttle, self._mode_steer = throttle, steer

    def act(self, state: State) -> np.ndarray:
        c, rng = self.cfg, self.rng
        pose = state.pose
        xy, yaw = pose[:2], pose[5]
        self._recent.append(xy.copy())
        del self._recent[: max(0, len(self._recent) - 16)]
        self._target_age += DT

        # OU noise on both sticks (drawn every step so the random stream does not depend on mode).
        noise = rng.standard_normal(2)
        sig = np.array([c.ou_sigma_throttle, c.ou_sigma_steer])
        self._ou += -c.ou_theta * self._ou * DT + sig * math.sqrt(DT) * noise
        u = rng.uniform(size=3)

        d = self._target - xy
        dist = float(np.hypot(*d))
        err = _wrap(math.atan2(d[1], d[0]) - yaw)
        if dist < c.target_radius or self._target_age > c.target_timeout:
            self._new_target(pose)
            d = self._target - xy
            dist = float(np.hypot(*d))
            err = _wrap(math.atan2(d[1], d[0]) - yaw)

        # Stalled: pushing for 1.5 s but moved < 3 cm.
        moved = float(np.hypot(*(self._recent[-1] - self._recent[0]))) if len(self._recent) >= 16 else 1.0
        stalled = self._mode == "drive" and abs(self._action[0]) > 0.2 and moved < 0.03

        # Near the map edge: a person stops and backs up (or drives on after backing up).
        x0, x1, y0, y1 = self.map.bounds
        look = np.array([math.cos(yaw), math.sin(yaw)]) * c.lookahead
        ahead, behind = xy + look, xy - look
        m = 0.08

        def near_edge(p: np.ndarray) -> bool:
            return not (x0 + m < p[0] < x1 - m and y0 + m < p[1] < y1 - m)

        if self._mode in ("drive", "push") and near_edge(ahead) and self._action[0] > -0.05:
            self._start_mode("reverse", 1.2 + 1.0 * u[1], -0.55, -math.copysign(0.9, err))
        elif self._mode == "reverse" and near_edge(behind):
            self._mode, self._mode_left = "drive", 0.0

        if self._mode_left > 0.0:
            self._mode_left -= DT
        elif self._mode != "drive":
            self._mode = "drive"
        if self._mode == "drive":
            self._next_mode(pose, err, dist, stalled, u)
        return self._stick(pose, err)

    def _next_mode(self, pose: np.ndarray, err: float, dist: float, stalled: bool, u: np.ndarray) -> None:
        """While driving: start pushing, reversing or stopping (``u``: this step's 3 uniform draws)."""
        c = self.cfg
        if stalled:
            if u[0] < c.p_push_when_stalled:
                self._start_mode("push", 3.5, throttle=1.0, steer=float(np.clip(self._action[1], -1, 1)))
            else:
                self._start_mode("reverse", 1.0 + 1.5 * u[1], -0.6, -math.copysign(0.8, err))
        elif not self._bold and max(abs(pose[3]), abs(pose[4])) > c.recover_tilt and u[2] < c.p_recover:
            # Tipping: back down the way it came (undo the steering).
            self._start_mode("reverse", 1.0 + 0.8 * u[1], -0.5, -float(self._action[1]))
        elif abs(err) > 2.3 and dist < 1.2 and u[0] < 0.04:
            # Target behind and close: back up while turning (a three-point turn).
            self._start_mode("reverse", 1.0 + 1.5 * u[1], -0.5, -math.copysign(1.0, err))
        elif u[0] < c.p_stop:
            self._start_mode("stop", 0.5 + 1.5 * u[1])
        elif u[0] < c.p_stop + c.p_reverse:
            self._start_mode("reverse", 1.0 + 1.5 * u[1], -(0.3 + 0.3 * u[2]), float(self._ou[1]))

    def _stick(self, pose: np.ndarray, err: float) -> np.ndarray:
        """The smoothed (throttle, steering) of the current mode (heading error ``err`` to the target)."""
        c = self.cfg
        if self._mode == "drive":
            slow = 1.0
            if not self._bold:
                err = self._avoid_rocks(pose, err)
                slow = max(0.3, 1.0 - (abs(pose[3]) + abs(pose[4])) / c.tilt_slowdown)
            steer = c.steer_gain * err + self._ou[1]
            throttle = slow * self._cruise * (1.0 - 0.5 * min(abs(err) / math.pi, 1.0)) + self._ou[0]
            throttle = max(throttle, 0.05)  # biased forward: drive, don't dither in reverse
        elif self._mode == "stop":
            steer, throttle = self._action[1] + 0.3 * self._ou[1], 0.0
        else:  # reverse / push: hold the stick, with a little wobble
            steer = self._mode_steer + 0.3 * self._ou[1]
            throttle = self._mode_throttle + 0.2 * self._ou[0]
        cmd = np.clip([throttle, steer], -1.0, 1.0)
        alpha = np.array([c.smooth_throttle, c.smooth_steer])
        if self._mode == "stop":
            alpha[0] = 0.6  # letting go of the stick is quick
        self._action = np.clip(self._action + alpha * (cmd - self._action), -1.0, 1.0)
        return self._action.copy()

    def _height(self, xy: np.ndarray) -> np.ndarray:
        m = self.map
        ix = np.clip(((xy[..., 0] - m.origin[0]) / m.resolution).astype(int), 0, m.shape[0] - 1)
        iy = np.clip(((xy[..., 1] - m.origin[1]) / m.resolution).astype(int), 0, m.shape[1] - 1)
        return np.nan_to_num(m.heights[ix, iy], nan=0.0)

    def _avoid_rocks(self, pose: np.ndarray, err: float) -> float:
        """Heading error to steer by: the target direction, bent around tall rocks just ahead."""
        offsets = np.array([0.0, -0.4, 0.4, -0.8, 0.8])
        heads = pose[5] + err + offsets  # (H,)
        fwd = np.stack([np.cos(heads), np.sin(heads)], -1)  # (H, 2)
        left = np.stack([-fwd[:, 1], fwd[:, 0]], -1)
        along = np.array([0.2, 0.35, 0.5])
        across = np.array([-0.13, 0.0, 0.13])  # both tyre tracks and the belly
        pts = (
            pose[:2]
            + along[None, :, None, None] * fwd[:, None, None, :]
            + across[None, None, :, None] * left[:, None, None, :]
        )  # (H, 3, 3, 2)
        here = float(self._height(pose[:2]))
        rise = (self._height(pts) - here).reshape(len(offsets), -1).max(axis=1)
        cost = np.abs(offsets) + 10.0 * np.maximum(rise - self.cfg.rock_step, 0.0)
        return float(err + offsets[int(np.argmin(cost))])


def sample_start_pose(
    map: ElevationMap,
    rng: np.random.Generator,
    robot: RobotSpec | None = None,
    *,
    margin: float = 0.35,
    max_relief: float = 0.04,
    tries: int = 200,
) -> tuple[float, float, float]:
    """Random start (x, y, yaw) on a flat-ish spot of ``map``.

    Draws (x, y) at least ``margin`` m inside the map and a uniform yaw until the height range under
    the robot's bounding circle is below ``max_relief`` m; after ``tries`` draws it returns the
    flattest candidate seen. Deterministic given ``rng``.
    """
    robot = resolve_robot(robot)
    x0, x1, y0, y1 = map.bounds
    if x1 - x0 <= 2 * margin or y1 - y0 <= 2 * margin:
        raise ValueError(f"map {map.size} m is too small for a start pose {margin} m from its edges")
    r = 0.5 * math.hypot(robot.chassis_length, robot.chassis_width)
    h = np.where(np.isnan(map.heights), np.inf, map.heights)
    best, best_relief = None, math.inf
    for _ in range(tries):
        x, y = rng.uniform([x0 + margin, y0 + margin], [x1 - margin, y1 - margin])
        # Facing roughly into the map (a person sets the robot down pointing across the terrain).
        cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
        yaw = float(math.atan2(cy - y, cx - x) + rng.uniform(-1.2, 1.2))
        ix0 = max(0, int((x - r - map.origin[0]) / map.resolution))
        ix1 = int((x + r - map.origin[0]) / map.resolution) + 1
        iy0 = max(0, int((y - r - map.origin[1]) / map.resolution))
        iy1 = int((y + r - map.origin[1]) / map.resolution) + 1
        win = h[ix0:ix1, iy0:iy1]
        relief = float(win.max() - win.min()) if win.size and np.isfinite(win).all() else math.inf
        if relief < best_relief:
            best, best_relief = (float(x), float(y), yaw), relief
        if relief <= max_relief:
            break
    assert best is not None
    return best
