"""MuJoCo ground truth: a Verti-4-Wheeler-class robot driving on an ElevationMap.

    sim = Simulator(m, seed=0)
    state = sim.reset((0.3, 0.65, 0.0))        # settles onto the terrain, at rest
    state = sim.step(np.array([0.5, 0.0]))     # one 0.1 s control step
    sim.failure                                # None | "rollover" | "stuck" | "off_map"

Failures: rollover = |roll| or |pitch| > 60 deg or the body's up axis below horizontal;
stuck = every command over the last 3 s had |throttle| >= 0.2 but the chassis never got 5 cm (in xy)
from where it was 3 s ago; off_map = the chassis or any wheel centre (xy) outside the map bounds, or
the chassis more than ``FALL_DEPTH`` below the terrain (fell through). Once a failure is set the
episode is over: ``step`` raises RuntimeError until the next ``reset``.

Actions: (throttle, steering) in [-1, 1] (anything else raises ValueError; nothing is clipped).
throttle * ``max_speed`` is the speed target at the rear-axle centre, each wheel's velocity servo
gets that times its distance to the turning centre (see :func:`vertiplan.sim.mjcf.ackermann_controls`);
throttle 0 holds the wheels (a geared crawler does not coast). steering * ``max_steer`` is the
bicycle angle, split into Ackermann inner/outer angles for the front wheels' position servos. Each
action is held for one control step (0.1 s = 50 physics steps of 2 ms).

Pose: the chassis frame (centre of the chassis box; at rest on flat ground z = ground_clearance +
chassis_height / 2), angles in the R = Rz(yaw) Ry(pitch) Rx(roll) convention.
"""

from __future__ import annotations

import math
import os
from collections import deque
from collections.abc import Sequence

import mujoco
import numpy as np
import torch
from mujoco import rollout as mj_rollout

from vertiplan.checks import check_map, resolve_robot
from vertiplan.dynamics import check_actions, per_sample_states, rollout_each
from vertiplan.frames import world_map
from vertiplan.geometry import quat_to_euler
from vertiplan.sim.mjcf import ACTUATORS, ackermann_controls, build_mjcf, nominal_geometry
from vertiplan.types import (  # the failure rules: defined with the other robot conventions
    DT,
    HISTORY,
    ROLLOVER_ANGLE,
    STUCK_DISTANCE,
    STUCK_THROTTLE,
    STUCK_WINDOW,
    ElevationMap,
    RobotSpec,
    State,
)

FALL_DEPTH = 0.5
"""Chassis this far (m) below the terrain under it counts as off_map (it fell through or off)."""
SETTLE_TIME = 0.8
"""Seconds of zero-command physics after placing the robot in ``reset``."""
SETTLE_MAX = 2.0
"""Longest settling (s): settling continues past ``SETTLE_TIME`` while the chassis still moves faster
than ``SETTLED_SPEED`` m/s or ``SETTLED_RATE`` rad/s."""
SETTLED_SPEED = 0.02
SETTLED_RATE = 0.1
DROP_CLEARANCE = 0.02
"""Gap (m) between the highest terrain under the footprint and the tyres when the robot is placed."""
ROLLOUT_CHUNK_STEPS = 200_000
"""Physics steps (summed over sequences) per ``mujoco.rollout`` call in :meth:`Simulator.rollout`."""
COLLISION_RESOLUTION = 0.02
"""Default collision hfield spacing (m): a finer map (the 1 cm rock testbed) collides against its
bilinear resampling at this spacing (:func:`vertiplan.sim.mjcf.collision_grid`). Narrow-phase
hfield collision dominates the step cost and grows with the number of cells under each geom, so
1 cm -> 2 cm makes stepping ~2x faster (benchmarks/sim.py); maps at 2 cm or coarser are unchanged."""
STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION
"""What ``get_physics_state`` saves: everything the integrator needs, incl. ctrl and warm-start."""


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z) -> (3, 3) rotation matrix."""
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, np.asarray(q, dtype=np.float64))
    return R.reshape(3, 3)


def _bilinear(filled: np.ndarray, m: ElevationMap, xy: np.ndarray) -> np.ndarray:
    """Bilinear height of the NaN-filled grid at world xy (..., 2), clamped to the cell-centre box."""
    fx = (xy[..., 0] - m.origin[0]) / m.resolution - 0.5
    fy = (xy[..., 1] - m.origin[1]) / m.resolution - 0.5
    nx, ny = filled.shape
    fx = np.clip(fx, 0.0, nx - 1.0)
    fy = np.clip(fy, 0.0, ny - 1.0)
    ix = np.minimum(np.floor(fx).astype(int), nx - 2)
    iy = np.minimum(np.floor(fy).astype(int), ny - 2)
    tx, ty = fx - ix, fy - iy
    h00, h10 = filled[ix, iy], filled[ix + 1, iy]
    h01, h11 = filled[ix, iy + 1], filled[ix + 1, iy + 1]
    return (h00 * (1 - tx) + h10 * tx) * (1 - ty) + (h01 * (1 - tx) + h11 * tx) * ty


MJ_MAXVAL = 1e10
"""MuJoCo's mjMAXVAL: a position, velocity or acceleration beyond it makes MuJoCo warn and silently
reset the robot to its initial pose, so such a physics state is refused up front."""


def _check_physics_state(s: np.ndarray, what: str) -> None:
    """Raise ValueError unless every entry of the physics state ``s`` is finite and within MJ_MAXVAL."""
    bad = ~np.isfinite(s)
    if bad.any():
        raise ValueError(f"{what} contains non-finite values (at {np.flatnonzero(bad)[:5].tolist()})")
    big = np.abs(s) > MJ_MAXVAL
    if big.any():
        i = int(np.flatnonzero(big)[0])
        raise ValueError(
            f"{what} has |value| {abs(s[i]):.3g} at index {i}, beyond MuJoCo's limit {MJ_MAXVAL:g} "
            "(MuJoCo would reset the robot and return poses of a different state)"
        )


def validate_action(action: object) -> np.ndarray:
    """Return ``action`` as a float64 (2,) array, or raise ValueError (never clips)."""
    try:
        a = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"action must be a numeric (throttle, steering) pair, got {action!r}") from exc
    if a.shape != (2,):
        raise ValueError(f"action must have shape (2,) = (throttle, steering), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"action contains non-finite values: {a}")
    if np.abs(a).max() > 1.0 + 1e-9:
        raise ValueError(f"action must lie in [-1, 1] (throttle, steering), got {a}")
    return a


def validate_action_batch(actions: object) -> np.ndarray:
    """Return ``actions`` as a float64 (K, H, 2) array in [-1, 1], or raise ValueError."""
    try:
        a = np.asarray(actions, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError("actions must be a numeric (K, H, 2) array") from exc
    if a.ndim != 3 or a.shape[-1] != 2 or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"actions must have shape (K, H, 2), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError("actions contain non-finite values")
    if np.abs(a).max() > 1.0 + 1e-9:
        raise ValueError(f"actions must lie in [-1, 1], got max |a| = {np.abs(a).max():.3f}")
    return a


class Simulator:
    """MuJoCo simulation of ``robot`` on the elevation map ``map`` (see module docstring).

    Args:
        map: the terrain. NaN cells are filled with the nearest known height
            (:func:`vertiplan.terrain.grid.fill_unknown`).
        robot: geometry, mass, actuation and friction.
        seed: drives the only randomness, the optional per-reset friction jitter; with
            ``friction_jitter=0`` (default) the simulator is fully deterministic.
        physics_dt: MuJoCo timestep, seconds; must divide the 0.1 s control period.
        friction_jitter: relative half-width of a uniform per-episode multiplier on tyre and terrain
            friction (0 = off).
        n_threads: threads used by :meth:`rollout` (default: all CPUs, at most the batch size).
        chassis_shape: chassis collision shape, "ellipsoid" (default, faster) or "capsules"
            (:mod:`vertiplan.sim.mjcf`).
        tyre_shape: tyre collision shape, "cylinder" (default) or "ellipsoid" (~1.3x faster on
            rocks but rounder across the tread: it changes the physics, see benchmarks/sim.py).
        collision_resolution: spacing (m) of the collision hfield for maps finer than it
            (default ``COLLISION_RESOLUTION`` = 2 cm, the resolution the physical tests check);
            None collides against the map at its own resolution (the pre-2026-12 behaviour).
    """

    def __init__(
        self,
        map: ElevationMap,
        robot: RobotSpec | None = None,
        seed: int = 0,
        physics_dt: float = 0.002,
        *,
        friction_jitter: float = 0.0,
        n_threads: int | None = None,
        chassis_shape: str = "ellipsoid",
        tyre_shape: str = "cylinder",
        collision_resolution: float | None = COLLISION_RESOLUTION,
    ) -> None:
        check_map(map)
        robot = resolve_robot(robot)
        physics_dt = float(physics_dt)
        if not math.isfinite(physics_dt) or physics_dt <= 0.0:
            raise ValueError(f"physics_dt must be a positive number of seconds, got {physics_dt}")
        n_sub = DT / physics_dt
        if abs(n_sub - round(n_sub)) > 1e-6 or round(n_sub) < 1:
            raise ValueError(f"physics_dt {physics_dt} s must divide the control period {DT} s")
        if not (0.0 <= float(friction_jitter) < 1.0):
            raise ValueError(f"friction_jitter must be in [0, 1), got {friction_jitter}")
        self.map = map
        self.robot = robot
        self.seed = int(seed)
        self.physics_dt = physics_dt
        self.substeps = int(round(n_sub))
        self.friction_jitter = float(friction_jitter)
        self.n_threads = max(1, int(n_threads if n_threads is not None else (os.cpu_count() or 1)))
        self._rng = np.random.default_rng(self.seed)

        if collision_resolution is not None:
            collision_resolution = float(collision_resolution)
            if not math.isfinite(collision_resolution) or collision_resolution <= 0.0:
                raise ValueError(
                    "collision_resolution must be a positive number of metres or None, "
                    f"got {collision_resolution}"
                )
        self.collision_resolution = collision_resolution
        xml, lay = build_mjcf(
            map,
            robot,
            physics_dt,
            chassis_shape=chassis_shape,
            tyre_shape=tyre_shape,
            collision_resolution=collision_resolution,
        )
        self.mjcf = xml
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.model.hfield_data[:] = lay.data
        self._filled = lay.filled
        self.data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, self.data)
        self._chassis = self.model.body("chassis").id
        jnt = self.model.joint("root")
        if jnt.qposadr[0] != 0 or jnt.dofadr[0] != 0:
            raise RuntimeError("the chassis free joint must come first in qpos / qvel")
        self._base_friction = self.model.geom_friction.copy()
        self._act_ids = [self.model.actuator(n).id for n in ACTUATORS]
        if self._act_ids != list(range(len(ACTUATORS))):
            raise RuntimeError("unexpected actuator order in the compiled model")
        self._rollout_datas: list[mujoco.MjData] = []

        self.state: State | None = None
        self.failure: str | None = None
        self._steps = 0
        self._window = int(round(STUCK_WINDOW / DT))
        self._recent_xy: deque[np.ndarray] = deque(maxlen=self._window + 1)
        self._recent_thr: deque[float] = deque(maxlen=self._window)

    # ------------------------------------------------------------------ queries
    @property
    def time(self) -> float:
        """Simulated seconds since the last ``reset`` (a multiple of DT)."""
        return self._steps * DT

    def terrain_height(self, xy: np.ndarray) -> np.ndarray:
        """Bilinear height (m) of the simulated (NaN-filled) terrain at world xy (..., 2)."""
        return _bilinear(self._filled, self.map, np.asarray(xy, dtype=np.float64))

    def chassis_pose(self, data: mujoco.MjData | None = None) -> np.ndarray:
        """(6,) pose (x, y, z, roll, pitch, yaw) of the chassis frame."""
        # From qpos, not xpos: after mj_step, xpos is one physics step stale (kinematics are
        # computed before the integration).
        d = self.data if data is None else data
        q = d.qpos[:7]
        return np.concatenate([q[:3], quat_to_euler(q[3:7])])

    def chassis_velocity(self) -> np.ndarray:
        """(6,) world-frame twist (vx, vy, vz, wx, wy, wz) of the chassis."""
        qvel = self.data.qvel[:6]
        R = quat_to_matrix(self.data.qpos[3:7])
        # free joint: linear velocity is world-frame, angular velocity is body-frame.
        return np.concatenate([qvel[:3], R @ qvel[3:6]])

    def _is_settled(self) -> bool:
        v = self.data.qvel[:6]
        return bool(np.linalg.norm(v[:3]) < SETTLED_SPEED and np.linalg.norm(v[3:6]) < SETTLED_RATE)

    def on_map(self, xy: np.ndarray, margin: float = 0.0) -> bool:
        x0, x1, y0, y1 = self.map.bounds
        return bool(x0 + margin <= xy[0] <= x1 - margin and y0 + margin <= xy[1] <= y1 - margin)

    # ------------------------------------------------------------------ physics state
    def get_physics_state(self) -> np.ndarray:
        """Full integration state (mjSTATE_INTEGRATION: time, qpos, qvel, ctrl, warm-start, ...)."""
        n = mujoco.mj_stateSize(self.model, STATE_SPEC)
        s = np.empty(n, dtype=np.float64)
        mujoco.mj_getState(self.model, self.data, s, STATE_SPEC)
        return s

    def set_physics_state(self, s: np.ndarray) -> None:
        """Restore a state from :meth:`get_physics_state` (the step history is not changed)."""
        s = np.asarray(s, dtype=np.float64)
        n = mujoco.mj_stateSize(self.model, STATE_SPEC)
        if s.shape != (n,):
            raise ValueError(f"physics state must have shape ({n},), got {s.shape}")
        _check_physics_state(s, "physics state")
        mujoco.mj_setState(self.model, self.data, s, STATE_SPEC)
        mujoco.mj_forward(self.model, self.data)

    # ------------------------------------------------------------------ episode
    def reset(self, pose: object) -> State:
        """Place the robot at (x, y, yaw), let it settle with zero commands, return the at-rest State.

        The robot is dropped from ``DROP_CLEARANCE`` above the highest terrain under its footprint
        and simulated with braked wheels (zero commands) for ``SETTLE_TIME`` s, or longer (up to
        ``SETTLE_MAX`` s) while it still moves; time is then reset to 0. On rough ground the settled
        pose can differ from the requested one (it slid off a rock), and a spot too steep to stand on
        can already end the episode: check ``sim.failure`` after ``reset``. Raises ValueError if
        (x, y) is not on the map or closer to its edge than half the robot's length.
        """
        try:
            p = np.asarray(pose, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"reset pose must be (x, y, yaw), got {pose!r}") from exc
        if p.shape != (3,) or not np.isfinite(p).all():
            raise ValueError(f"reset pose must be three finite numbers (x, y, yaw), got {pose!r}")
        x, y, yaw = p
        r = self.robot
        half_len = 0.5 * max(r.chassis_length, r.wheelbase + 2 * r.wheel_radius)
        if not self.on_map(p[:2], margin=0.0):
            raise ValueError(f"reset pose ({x:.3f}, {y:.3f}) is outside the map bounds {self.map.bounds}")
        if not self.on_map(p[:2], margin=min(half_len, 0.25 * min(self.map.size))):
            raise ValueError(
                f"reset pose ({x:.3f}, {y:.3f}) is too close to the map edge {self.map.bounds} "
                f"for the robot (needs {half_len:.2f} m)"
            )
        qpos7 = self._placement(x, y, yaw)

        if self.friction_jitter > 0.0:
            f = self._rng.uniform(1.0 - self.friction_jitter, 1.0 + self.friction_jitter)
            self.model.geom_friction[:] = self._base_friction
            self.model.geom_friction[:, 0] *= f
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:7] = qpos7
        self.data.ctrl[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        mujoco.mj_step(self.model, self.data, nstep=int(round(SETTLE_TIME / self.physics_dt)))
        # Dropped onto a rock it may still be sliding or tipping: settle longer, up to SETTLE_MAX.
        extra = 0.0
        while extra < SETTLE_MAX - SETTLE_TIME - 1e-9 and not self._is_settled():
            mujoco.mj_step(self.model, self.data, nstep=self.substeps)
            extra += DT
        self.data.time = 0.0

        self.failure = None
        self._steps = 0
        pose6 = self.chassis_pose()
        self._recent_xy.clear()
        self._recent_thr.clear()
        self._recent_xy.append(pose6[:2].copy())
        st = State.at_rest(pose6, history=HISTORY, time=0.0)
        st.velocity = self.chassis_velocity()
        st.sim_state = self.get_physics_state()
        self.state = st
        self._check_failure(pose6)  # e.g. placed on a slope too steep to stand on
        return st

    def _placement(self, x: float, y: float, yaw: float) -> np.ndarray:
        """Free-joint qpos (7,) that puts the robot just above the terrain at (x, y, yaw).

        Roll and pitch follow the plane through the terrain under the four wheels (so a robot put on
        a slope lands on all four wheels instead of dropping its downhill side), and the height is
        the lowest one at which no tyre or belly sample point is below the terrain, plus
        ``DROP_CLEARANCE``.
        """
        r = self.robot
        g = nominal_geometry(r)
        c, s = math.cos(yaw), math.sin(yaw)
        hl, ht = 0.5 * r.wheelbase, 0.5 * r.track
        wx = np.array([hl, hl, -hl, -hl])
        wy = np.array([ht, -ht, ht, -ht])
        hw = self.terrain_height(np.stack([x + c * wx - s * wy, y + s * wx + c * wy], -1))
        s_x = ((hw[0] + hw[1]) - (hw[2] + hw[3])) / (2.0 * r.wheelbase)
        s_y = ((hw[0] + hw[2]) - (hw[1] + hw[3])) / (2.0 * r.track)
        pitch = -math.atan(s_x)
        roll = math.atan2(s_y, math.sqrt(1.0 + s_x * s_x))
        # Body-frame sample points of everything that can touch the ground: the lower half of each
        # tyre (3 lines across its width) and the chassis underside (a grid over its footprint).
        phi = np.linspace(-0.5 * math.pi, 0.5 * math.pi, 9)
        pts = []
        for cx, cy in zip(wx, wy):
            for dy in (-0.5 * r.wheel_width, 0.0, 0.5 * r.wheel_width):
                pts.append(
                    np.stack(
                        [
                            cx + r.wheel_radius * np.sin(phi),
                            np.full_like(phi, cy + dy),
                            g["wheel_dz"] - r.wheel_radius * np.cos(phi),
                        ],
                        -1,
                    )
                )
        step = max(0.5 * self.map.resolution, 0.01)
        u = np.arange(-0.5 * r.chassis_length, 0.5 * r.chassis_length + 1e-9, step)
        v = np.arange(-0.5 * r.chassis_width, 0.5 * r.chassis_width + 1e-9, step)
        uu, vv = np.meshgrid(u, v, indexing="ij")
        pts.append(np.stack([uu.ravel(), vv.ravel(), np.full(uu.size, -0.5 * r.chassis_height)], -1))
        body = np.concatenate(pts, 0)
        q = np.empty(4)
        mujoco.mju_euler2Quat(q, np.array([roll, pitch, yaw]), "XYZ")  # extrinsic x, y, z = Rz Ry Rx
        R = quat_to_matrix(q)
        world = body @ R.T
        h = self.terrain_height(world[:, :2] + np.array([x, y]))
        z = float(np.max(h - world[:, 2])) + DROP_CLEARANCE
        return np.concatenate([[x, y, z], q])

    def step(self, action: object) -> State:
        """Apply ``action`` = (throttle, steering) for one control step (0.1 s) and return the State.

        Raises ValueError for a bad action, RuntimeError before ``reset`` or after a failure.
        """
        a = validate_action(action)
        if self.state is None:
            raise RuntimeError("Simulator.step called before reset()")
        if self.failure is not None:
            raise RuntimeError(f"episode is over (failure = {self.failure!r}); call reset()")
        self.data.ctrl[:] = ackermann_controls(a, self.robot)
        mujoco.mj_step(self.model, self.data, nstep=self.substeps)
        self._steps += 1
        pose6 = self.chassis_pose()
        prev = self.state
        st = State(
            pose=pose6,
            poses=np.concatenate([prev.poses[1:], pose6[None]], 0),
            actions=np.concatenate([prev.actions[1:], a[None]], 0),
            time=self.time,
            velocity=self.chassis_velocity(),
            sim_state=self.get_physics_state(),
        )
        self.state = st
        self._recent_xy.append(pose6[:2].copy())
        self._recent_thr.append(abs(float(a[0])))
        self._check_failure(pose6)
        return st

    def _check_failure(self, pose6: np.ndarray) -> None:
        if not np.isfinite(pose6).all():
            self.failure = "off_map"  # numerical blow-up: treat as leaving the valid world
            return
        R = quat_to_matrix(self.data.qpos[3:7])
        roll, pitch = pose6[3], pose6[4]
        if abs(roll) > ROLLOVER_ANGLE or abs(pitch) > ROLLOVER_ANGLE or R[2, 2] < 0.0:
            self.failure = "rollover"
            return
        # Off the map as soon as a wheel centre leaves it: past the edge the hfield ends in a cliff,
        # so anything simulated there (nose-diving off the edge) is an artifact, not terrain.
        r = self.robot
        hl, ht = 0.5 * r.wheelbase, 0.5 * r.track
        offs = np.array([[hl, ht, 0.0], [hl, -ht, 0.0], [-hl, ht, 0.0], [-hl, -ht, 0.0]])
        wheels_xy = pose6[:2] + (offs @ R.T)[:, :2]
        if not self.on_map(pose6[:2]) or not all(self.on_map(w) for w in wheels_xy):
            self.failure = "off_map"
            return
        if pose6[2] < float(self.terrain_height(pose6[:2])) - FALL_DEPTH:
            self.failure = "off_map"
            return
        if len(self._recent_thr) == self._window and min(self._recent_thr) >= STUCK_THROTTLE:
            pts = np.asarray(self._recent_xy)
            moved = np.hypot(*(pts - pts[0]).T).max()
            if moved < STUCK_DISTANCE:
                self.failure = "stuck"

    # ------------------------------------------------------------------ oracle
    def rollout(self, actions: np.ndarray, physics_state: np.ndarray | None = None) -> np.ndarray:
        """Oracle dynamics: simulate K action sequences from one physics state.

        ``actions`` (K, H, 2) in [-1, 1]; each control step holds its controls for 0.1 s.
        ``physics_state``: from :meth:`get_physics_state` / ``State.sim_state`` (default: now).
        Returns the chassis poses (K, H, 6) at the end of each control step. Uses
        ``mujoco.rollout`` on ``n_threads`` threads; the simulator's own state is not changed.
        """
        a = validate_action_batch(actions)
        K, H, _ = a.shape
        s = self.get_physics_state() if physics_state is None else np.asarray(physics_state, np.float64)
        n = mujoco.mj_stateSize(self.model, STATE_SPEC)
        if s.shape != (n,):
            raise ValueError(f"physics_state must have shape ({n},), got {s.shape}")
        _check_physics_state(s, "physics_state")

        scratch = mujoco.MjData(self.model)
        mujoco.mj_setState(self.model, scratch, s, STATE_SPEC)
        full_spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        init = np.empty(mujoco.mj_stateSize(self.model, full_spec))
        mujoco.mj_getState(self.model, scratch, init, full_spec)
        warm = scratch.qacc_warmstart.copy()
        nthread = min(self.n_threads, K)
        while len(self._rollout_datas) < nthread:
            self._rollout_datas.append(mujoco.MjData(self.model))
        out = np.empty((K, H, 6))
        # mujoco.rollout returns every physics step's state; chunks over K bound that buffer.
        chunk = max(nthread, ROLLOUT_CHUNK_STEPS // (H * self.substeps))
        for k0 in range(0, K, chunk):
            k1 = min(K, k0 + chunk)
            ctrl = ackermann_controls(a[k0:k1], self.robot)  # (k, H, nu)
            ctrl = np.repeat(ctrl, self.substeps, axis=1)  # (k, H * substeps, nu)
            states, _ = mj_rollout.rollout(
                self.model,
                self._rollout_datas[:nthread],
                np.tile(init, (k1 - k0, 1)),
                np.ascontiguousarray(ctrl),
                initial_warmstart=np.tile(warm, (k1 - k0, 1)),
            )
            # FULLPHYSICS layout starts with time (1) then qpos; the chassis free joint is qpos[0:7].
            q = states[:, self.substeps - 1 :: self.substeps, 1:8]  # (k, H, 7) at control-step ends
            out[k0:k1, :, :3] = q[..., :3]
            out[k0:k1, :, 3:] = quat_to_euler(q[..., 3:7])
        return out


class OracleDynamics:
    """The simulator itself as a :class:`vertiplan.dynamics.Dynamics` (the best possible model).

    ``rollout(state, actions, map)`` rolls out from ``state.sim_state`` (which must come from this
    simulator); ``map`` must be the simulator's map (the oracle cannot change terrain).
    """

    name = "oracle"

    def __init__(self, sim: Simulator, device: str = "cpu") -> None:
        self.sim = sim
        self.device = torch.device(device)

    def rollout(self, state: State | Sequence[State], actions, map: ElevationMap):
        """(K, H, 6) float32 poses from ``state`` (or a list of K States, one per sample)."""
        check_actions(actions)
        # the simulator's map itself, or its copy in a planner's local frame (vertiplan.frames)
        if world_map(map) is not self.sim.map:
            raise ValueError("OracleDynamics can only roll out on its simulator's own map")
        states = per_sample_states(state, actions.shape[0])
        if states is not None:  # one mujoco.rollout per distinct start (each has its own physics state)
            return rollout_each(self._rollout_one, states, actions, map)
        return self._rollout_one(state, actions, map)

    def _rollout_one(self, state: State, actions, map: ElevationMap):
        if state.sim_state is None:
            raise ValueError("OracleDynamics needs State.sim_state (a State produced by the Simulator)")
        poses = self.sim.rollout(actions.detach().cpu().double().numpy(), state.sim_state)
        # simulated in the world frame (float64); answered in the frame of the map given
        poses[..., 0] -= self.sim.map.origin[0] - map.origin[0]
        poses[..., 1] -= self.sim.map.origin[1] - map.origin[1]
        return torch.as_tensor(poses, dtype=torch.float32, device=self.device)
