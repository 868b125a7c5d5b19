"""Frozen reference (commit 67187f5) of models/kinematic.py.

Kinematic baseline: planar Ackermann bicycle + the map surface for z, roll and pitch.

This is the terrain-aware, non-learned forward model (the ``kinematic-mppi`` pipeline and the fallback
dynamics of the planner tests). It knows nothing of slip, suspension or getting stuck; it is exact on
flat ground at steady speed, which is what the simulator does there.

Model (one control step of ``dt`` seconds, action (throttle, steering) in [-1, 1]):
    v     = throttle * robot.max_speed                        rear-axle ground speed, m/s
    delta = steering * robot.max_steer                        bicycle-equivalent steering angle, rad
    omega = v * tan(delta) / robot.wheelbase                  yaw rate, rad/s
    beta  = atan(tan(delta) / 2)                              slip angle of the chassis centre
    yaw'  = yaw + omega * dt
    (x', y') = (x, y) + chord * (cos, sin)(yaw + beta + omega dt / 2),
               chord = v / cos(beta) * dt * sinc(omega dt / 2)
i.e. exact integration of the kinematic bicycle for the pose point, which is the chassis centre
(half a wheelbase ahead of the rear axle, as in the simulator): it moves on a circle of radius
sqrt(R^2 + (wheelbase/2)^2), R = wheelbase / tan(delta), at speed v / cos(beta), heading yaw + beta.
(Against the MuJoCo robot at steady speed this puts the pose ~2 cm off after 2 s of a tight turn,
versus ~16 cm when the centre is treated as the reference point; the simulator's yaw rate is ~2-4 %
below omega because its tyres slip.) Then the chassis is set on the terrain under the four wheels
(:func:`vertiplan.terrain.terrain_attitude`), ``rest_height`` above the ground along the normal
(default :func:`vertiplan.terrain.rest_height_of`, the simulator's flat-ground rest height).
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from benchmarks.reference_v0.grid_v0 import terrain_attitude
from vertiplan.geometry import wrap_angle
from vertiplan.terrain import MapGrid, rest_height_of
from vertiplan.types import DT, ElevationMap, RobotSpec, State

__all__ = ["KinematicDynamics", "planar_rollout"]


def planar_rollout(
    xy0: Tensor, yaw0: Tensor, actions: Tensor, robot: RobotSpec, dt: float = DT
) -> tuple[Tensor, Tensor]:
    """Planar Ackermann bicycle over a horizon, all steps at once (no loop).

    Args:
        xy0: (K, 2) start positions, m. yaw0: (K,) start headings, rad.
        actions: (K, H, 2) (throttle, steering) in [-1, 1].
    Returns:
        xy (K, H, 2) positions after each step, yaw (K, H) headings after each step (wrapped).
    """
    v = actions[..., 0] * robot.max_speed
    tan_d = torch.tan(actions[..., 1] * robot.max_steer)
    omega = v * tan_d / robot.wheelbase
    beta = torch.atan(0.5 * tan_d)  # the chassis centre sits half a wheelbase ahead of the rear axle
    dyaw = omega * dt
    yaw_after = yaw0.unsqueeze(-1) + torch.cumsum(dyaw, dim=-1)  # unwrapped, keeps the cumsum exact
    yaw_mid = yaw_after - 0.5 * dyaw + beta
    # chord of a constant-curvature arc: speed dt * sin(a) / a with a = omega dt / 2 (torch.sinc is
    # normalised: sinc(x) = sin(pi x) / (pi x)), so it is exact for turns and for straight lines.
    chord = v / torch.cos(beta) * dt * torch.sinc(dyaw / (2.0 * math.pi))
    step = torch.stack([chord * torch.cos(yaw_mid), chord * torch.sin(yaw_mid)], -1)
    xy = xy0.unsqueeze(-2) + torch.cumsum(step, dim=-2)
    return xy, wrap_angle(yaw_after)


def check_actions(actions: torch.Tensor) -> None:
    """Raise ValueError unless ``actions`` is a finite (K, H, 2) tensor in [-1, 1]."""
    if not isinstance(actions, torch.Tensor):
        raise ValueError(f"actions must be a torch.Tensor (K, H, 2), got {type(actions).__name__}")
    if actions.ndim != 3 or actions.shape[-1] != 2 or actions.shape[0] < 1 or actions.shape[1] < 1:
        raise ValueError(f"actions must have shape (K, H, 2), got {tuple(actions.shape)}")
    if not torch.isfinite(actions).all():
        raise ValueError("actions contain non-finite values")
    if actions.abs().max() > 1.0 + 1e-6:
        raise ValueError(f"actions must lie in [-1, 1], got max |a| = {actions.abs().max().item():.3f}")


class KinematicDynamics:
    """Planar Ackermann + terrain-surface forward model implementing the ``Dynamics`` protocol.

    Args:
        robot: geometry and action mapping (``max_speed``, ``max_steer``, ``wheelbase``, ``track``).
        device: torch device the rollout runs on.
        rest_height: chassis-frame height above flat ground at rest, m (default
            :func:`rest_height_of`, the simulator's value).
        dt: control period, s.
    """

    name = "kinematic"

    def __init__(
        self,
        robot: RobotSpec | None = None,
        device: Any = "cpu",
        rest_height: float | None = None,
        dt: float = DT,
    ) -> None:
        self.robot = robot if robot is not None else RobotSpec.v4w()
        if not isinstance(self.robot, RobotSpec):
            raise ValueError(f"robot must be a RobotSpec, got {type(self.robot).__name__}")
        self.device = torch.device(device)
        self.rest_height = rest_height_of(self.robot) if rest_height is None else float(rest_height)
        if not math.isfinite(self.rest_height) or self.rest_height < 0:
            raise ValueError(f"rest_height must be finite and >= 0, got {rest_height!r}")
        if not math.isfinite(dt) or dt <= 0:
            raise ValueError(f"dt must be finite and positive, got {dt!r}")
        self.dt = float(dt)

    def rollout(self, state: State, actions: Tensor, map: ElevationMap | MapGrid) -> Tensor:
        """(K, H, 2) actions from ``state.pose`` on ``map`` -> (K, H, 6) float32 poses (physical units).

        x, y, yaw follow :func:`planar_rollout`; z, roll, pitch :func:`terrain_attitude`. Only
        ``state.pose``'s x, y, yaw are used (the model has no memory)."""
        check_actions(actions)
        with torch.inference_mode():
            a = actions.to(self.device, torch.float32)
            K = a.shape[0]
            pose = torch.as_tensor(state.pose, dtype=torch.float32, device=self.device)
            xy, yaw = planar_rollout(pose[:2].expand(K, 2), pose[5].expand(K), a, self.robot, self.dt)
            grid = MapGrid.from_map(map, self.device)
            z, roll, pitch = terrain_attitude(grid, xy, yaw, self.robot, self.rest_height)
            return torch.stack([xy[..., 0], xy[..., 1], z, roll, pitch, yaw], -1)

    def __repr__(self) -> str:
        return f"KinematicDynamics(device={self.device}, rest_height={self.rest_height:.4f})"
