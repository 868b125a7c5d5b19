"""MJCF model of a Verti-4-Wheeler-class robot on an ElevationMap heightfield.

Robot (all sizes from :class:`vertiplan.types.RobotSpec`):

- ``chassis``: free body; collision = one ellipsoid with semi-axes (``chassis_length``,
  ``chassis_width``, ``chassis_height``) / 2, its underside ``ground_clearance`` above flat ground at
  rest (``chassis_shape="ellipsoid"``, default), or three capsules along the body x axis (left, centre,
  right) spanning the same box (``"capsules"``). Both are smooth convex shapes: a flat box on an hfield
  hits MuJoCo's 50-contacts-per-pair limit and can fall through. The ellipsoid is the default
  because hfield collision cost grows with the number of chassis geoms (one geom instead of three),
  with the same outcomes in every physical test. Its belly is nearly flat
  across the tyre gap (it rises < 6 mm within 5 cm of the centre line), so a narrow rock between the
  tyre tracks still high-centres the robot; its nose reaches past the tyres, so a tall steep rock
  meets the bumper.
- four wheels (cylinder tyres) at (+-wheelbase/2, +-track/2), each on a sprung, damped vertical slide
  (``suspension_travel`` total range, ~1/3 of it used as static sag); the front wheels also have a
  steering hinge (Ackermann angles are computed by the simulator, see ``ackermann_controls``).
- actuators, in this order (``ACTUATORS``): position servos on the two steering hinges, velocity
  servos (kv = ``WHEEL_KV``) on the four wheel hinges whose torque saturates at
  ``RobotSpec.wheel_torque`` (the stall torque) via ``forcerange``.

Terrain: the map becomes an hfield whose samples sit at the map's cell centres (``hfield_layout``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import map_coordinates

from vertiplan.terrain.grid import fill_unknown
from vertiplan.types import ElevationMap, RobotSpec

CHASSIS_SHAPES = ("ellipsoid", "capsules")
TYRE_SHAPES = ("cylinder", "ellipsoid")
WHEEL_KV = 10.0
"""Velocity-servo gain of the wheel motors, N m per rad/s (~10 tracks commanded speeds on an hfield)."""
STEER_KP = 20.0
"""Position-servo gain of the steering hinges, N m per rad."""
STEER_TORQUE = 2.0
"""Steering servo torque limit, N m."""
WHEEL_MASS = 0.15
"""Mass of each wheel (tyre + rim), kg; the chassis gets ``RobotSpec.mass`` minus wheels and carriers."""
COM_HEIGHT = 0.03
"""Chassis centre of mass above the chassis frame's centre, metres: the sensor payload (camera mast,
computer, battery tray) of a Verti-4-Wheeler sits on top of the chassis, which puts the whole
robot's centre of mass ~0.13 m above flat ground (static side-tip angle ~45 deg)."""
KNUCKLE_MASS = 0.05
"""Mass of each wheel carrier (the sprung/steered body between chassis and wheel), kg."""
HFIELD_BASE = 0.1
"""Thickness of the hfield slab below its lowest sample, metres (hfield ``size[3]``)."""
STATIC_SAG_FRACTION = 0.35
"""Fraction of the suspension travel compressed by the robot's weight at rest on flat ground."""

ACTUATORS = ("steer_fl", "steer_fr", "wheel_fl", "wheel_fr", "wheel_rl", "wheel_rr")
WHEELS = ("fl", "fr", "rl", "rr")


@dataclass(frozen=True)
class HfieldLayout:
    """Where the hfield sits: samples at cell centres, ``data[row, col] = filled[col, row]``.

    MuJoCo hfields: rows run along y (row 0 at -y), columns along x; samples span
    [-size[0], size[0]] x [-size[1], size[1]] around the geom position; values in [0, 1] are scaled
    by ``size[2]`` and lifted by the geom's z.
    """

    nrow: int
    ncol: int
    size: tuple[float, float, float, float]
    pos: tuple[float, float, float]
    data: np.ndarray  # (nrow * ncol,) float32 in [0, 1]
    filled: np.ndarray  # (nx, ny) heights with NaN filled


def collision_grid(filled: np.ndarray, resolution: float, collision_resolution: float | None) -> np.ndarray:
    """Heights (mx, my) of the collision hfield: ``filled`` (nx, ny) itself when the map is at least
    as coarse as ``collision_resolution`` (or it is None), else the map resampled (bilinear) on the
    coarsest uniform grid with spacing <= ``collision_resolution`` whose first and last samples sit on
    the first and last cell centres (so the hfield covers exactly the same extent)."""
    if collision_resolution is None or resolution >= collision_resolution - 1e-12:
        return filled

    nx, ny = filled.shape
    mx = max(2, int(math.ceil((nx - 1) * resolution / collision_resolution - 1e-9)) + 1)
    my = max(2, int(math.ceil((ny - 1) * resolution / collision_resolution - 1e-9)) + 1)
    fx, fy = np.meshgrid(np.linspace(0.0, nx - 1, mx), np.linspace(0.0, ny - 1, my), indexing="ij")
    return map_coordinates(filled, [fx, fy], order=1, mode="nearest")


def hfield_layout(m: ElevationMap, collision_resolution: float | None = None) -> HfieldLayout:
    """Convert an ElevationMap to MuJoCo hfield parameters (see :class:`HfieldLayout`).

    ``collision_resolution`` (m): maps finer than this collide against a resampled, coarser hfield
    over the same extent (:func:`collision_grid`); ``filled`` stays the full-resolution map.
    """
    # float64 from here on: the hfield scaling below is computed in double precision
    filled = fill_unknown(m.heights)[0].astype(np.float64)
    coll = collision_grid(filled, m.resolution, collision_resolution)
    nx, ny = filled.shape
    zmin = float(coll.min())
    zrange = max(float(coll.max()) - zmin, 1e-3)
    res = m.resolution
    half_x = 0.5 * (nx - 1) * res
    half_y = 0.5 * (ny - 1) * res
    cx = m.origin[0] + 0.5 * nx * res
    cy = m.origin[1] + 0.5 * ny * res
    data = ((coll - zmin) / zrange).T.astype(np.float32)  # (my, mx): row = y index, col = x index
    return HfieldLayout(
        nrow=coll.shape[1],
        ncol=coll.shape[0],
        size=(half_x, half_y, zrange, HFIELD_BASE),
        pos=(cx, cy, zmin),
        data=np.ascontiguousarray(data).reshape(-1),
        filled=filled,
    )


def suspension_params(robot: RobotSpec) -> tuple[float, float, float]:
    """(stiffness N/m, damping N s/m, spring reference m) of each wheel's slide joint.

    The spring is chosen so that a quarter of the weight compresses it by
    ``STATIC_SAG_FRACTION * suspension_travel``; the slide's qpos is 0 at that static sag (the
    nominal geometry), damping is ~0.5 of critical for a quarter-car mass.
    """
    sag = STATIC_SAG_FRACTION * robot.suspension_travel
    sprung = robot.mass - 4.0 * (WHEEL_MASS + KNUCKLE_MASS)  # the springs carry the chassis only
    load = sprung * 9.81 / 4.0
    k = load / sag
    c = 2.0 * 0.5 * math.sqrt(k * sprung / 4.0)
    return k, c, -sag


def nominal_geometry(robot: RobotSpec) -> dict[str, float]:
    """Rest-pose geometry on flat ground: chassis centre height and wheel-centre offset below it."""
    chassis_z = robot.ground_clearance + 0.5 * robot.chassis_height
    wheel_dz = robot.wheel_radius - chassis_z  # wheel centre relative to chassis centre (negative)
    return {"chassis_z": chassis_z, "wheel_dz": wheel_dz}


STEER_LIMIT = 1.45
"""Steering joint range, rad: the Ackermann inner angle for ``max_steer`` up to ~1.2 rad."""


def _wheel_xml(
    robot: RobotSpec, g: dict, name: str, x: float, y: float, steer: bool, tyre_shape: str = "cylinder"
) -> str:
    """MJCF of one wheel: a sprung knuckle (steered at the front) carrying a tyre at (x, y)."""
    k, c, springref = suspension_params(robot)
    half_travel = 0.5 * robot.suspension_travel
    r, w = robot.wheel_radius, robot.wheel_width
    wi_axis = 0.5 * WHEEL_MASS * r**2
    wi_side = WHEEL_MASS * (3 * r**2 + w**2) / 12.0
    if tyre_shape == "cylinder":
        tyre_geom = f'type="cylinder" size="{r:.6f} {0.5 * w:.6f}"\n                zaxis="0 1 0"'
    else:  # zaxis = the axle: semi-axes (r, r) in the rolling plane, w / 2 along the axle
        tyre_geom = f'type="ellipsoid" size="{r:.6f} {r:.6f} {0.5 * w:.6f}"\n                zaxis="0 1 0"'
    steer_joint = (
        f'<joint name="steer_{name}" type="hinge" axis="0 0 1" range="-{STEER_LIMIT} {STEER_LIMIT}" '
        f'limited="true" damping="0.2" armature="0.005"/>'
        if steer
        else ""
    )
    return f"""
      <body name="knuckle_{name}" pos="{x:.6f} {y:.6f} {g["wheel_dz"]:.6f}">
        <joint name="susp_{name}" type="slide" axis="0 0 1" range="-{half_travel:.6f} {half_travel:.6f}"
               limited="true" stiffness="{k:.4f}" damping="{c:.4f}" springref="{springref:.6f}"
               armature="0.01"/>
        {steer_joint}
        <inertial pos="0 0 0" mass="{KNUCKLE_MASS}" diaginertia="2e-5 2e-5 2e-5"/>
        <body name="wheel_{name}">
          <joint name="wheel_{name}" type="hinge" axis="0 1 0" damping="0.002" armature="0.0005"/>
          <inertial pos="0 0 0" mass="{WHEEL_MASS}" diaginertia="{wi_side:.3e} {wi_axis:.3e} {wi_side:.3e}"/>
          <geom name="tyre_{name}" class="tyre" {tyre_geom}/>
        </body>
      </body>"""


def _chassis_xml(robot: RobotSpec, chassis_shape: str) -> str:
    """MJCF of the chassis collision geometry: one ellipsoid, or three capsules (module docstring)."""
    cl, cw, ch = robot.chassis_length, robot.chassis_width, robot.chassis_height
    if chassis_shape == "capsules":
        cap_r = 0.5 * ch
        cap_half = max(0.5 * cl - cap_r, 1e-3)
        side_y = max(0.5 * cw - cap_r, 0.0)
        return "".join(
            f'<geom name="chassis_{tag}" class="body" type="capsule" size="{cap_r:.6f}" '
            f'fromto="{-cap_half:.6f} {y:.6f} 0 {cap_half:.6f} {y:.6f} 0"/>'
            for tag, y in (("left", side_y), ("centre", 0.0), ("right", -side_y))
        )
    return (
        f'<geom name="chassis_shell" class="body" type="ellipsoid" '
        f'size="{0.5 * cl:.6f} {0.5 * cw:.6f} {0.5 * ch:.6f}"/>'
    )


def build_mjcf(
    m: ElevationMap,
    robot: RobotSpec,
    physics_dt: float = 0.002,
    chassis_shape: str = "ellipsoid",
    tyre_shape: str = "cylinder",
    collision_resolution: float | None = None,
) -> tuple[str, HfieldLayout]:
    """MJCF text for ``robot`` on ``m``; the hfield data must be written into the compiled model.

    ``chassis_shape``: "ellipsoid" (default) or "capsules"; ``tyre_shape``: "cylinder" (default) or
    "ellipsoid" (semi-axes wheel radius, wheel radius, half width: round in the rolling plane,
    cheaper to collide, rounded across the tread); ``collision_resolution``: see :func:`hfield_layout`.
    """
    if chassis_shape not in CHASSIS_SHAPES:
        raise ValueError(f"chassis_shape must be one of {CHASSIS_SHAPES}, got {chassis_shape!r}")
    if tyre_shape not in TYRE_SHAPES:
        raise ValueError(f"tyre_shape must be one of {TYRE_SHAPES}, got {tyre_shape!r}")
    lay = hfield_layout(m, collision_resolution)
    g = nominal_geometry(robot)
    mu = robot.friction
    L, T, r = robot.wheelbase, robot.track, robot.wheel_radius
    cl, cw, ch = robot.chassis_length, robot.chassis_width, robot.chassis_height
    chassis_mass = robot.mass - 4 * (WHEEL_MASS + KNUCKLE_MASS)
    if chassis_mass <= 0.2 * robot.mass:
        raise ValueError(f"RobotSpec.mass {robot.mass} kg is too small for four {WHEEL_MASS} kg wheels")
    # Chassis inertia of a solid box with the chassis' outer dimensions.
    ixx = chassis_mass * (cw**2 + ch**2) / 12.0
    iyy = chassis_mass * (cl**2 + ch**2) / 12.0
    izz = chassis_mass * (cl**2 + cw**2) / 12.0
    max_ws = 3.0 * robot.max_speed / r  # per-wheel speed targets exceed the reference in turns
    tau = robot.wheel_torque
    wheels = "".join(
        [
            _wheel_xml(robot, g, "fl", 0.5 * L, 0.5 * T, True, tyre_shape),
            _wheel_xml(robot, g, "fr", 0.5 * L, -0.5 * T, True, tyre_shape),
            _wheel_xml(robot, g, "rl", -0.5 * L, 0.5 * T, False, tyre_shape),
            _wheel_xml(robot, g, "rr", -0.5 * L, -0.5 * T, False, tyre_shape),
        ]
    )
    caps = _chassis_xml(robot, chassis_shape)
    wheel_acts = "".join(
        f'<velocity name="wheel_{n}" joint="wheel_{n}" kv="{WHEEL_KV}" ctrllimited="true" '
        f'ctrlrange="-{max_ws:.4f} {max_ws:.4f}" forcelimited="true" forcerange="-{tau} {tau}"/>'
        for n in WHEELS
    )
    xml = f"""<mujoco model="verti4wheeler">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{physics_dt}" integrator="implicitfast" cone="pyramidal" gravity="0 0 -9.81"/>
  <size memory="20M"/>
  <default>
    <geom solref="0.01 1" friction="{mu} 0.005 0.0001" condim="3"/>
    <default class="tyre"><geom contype="1" conaffinity="2" rgba="0.1 0.1 0.1 1"/></default>
    <default class="body"><geom contype="1" conaffinity="2" density="0" rgba="0.8 0.3 0.1 1"/></default>
  </default>
  <asset>
    <hfield name="terrain" nrow="{lay.nrow}" ncol="{lay.ncol}"
            size="{lay.size[0]:.6f} {lay.size[1]:.6f} {lay.size[2]:.6f} {lay.size[3]:.6f}"/>
  </asset>
  <worldbody>
    <geom name="terrain" type="hfield" hfield="terrain" contype="2" conaffinity="1"
          pos="{lay.pos[0]:.6f} {lay.pos[1]:.6f} {lay.pos[2]:.6f}" rgba="0.55 0.5 0.45 1"/>
    <body name="chassis" pos="0 0 {g["chassis_z"] + 1.0:.6f}">
      <freejoint name="root"/>
      <inertial pos="0 0 {COM_HEIGHT}" mass="{chassis_mass:.6f}" diaginertia="{ixx:.4e} {iyy:.4e} {izz:.4e}"/>
      {caps}
      <site name="chassis" pos="0 0 0"/>
      {wheels}
    </body>
  </worldbody>
  <actuator>
    <position name="steer_fl" joint="steer_fl" kp="{STEER_KP}" ctrlrange="-{STEER_LIMIT} {STEER_LIMIT}"
              forcelimited="true" forcerange="-{STEER_TORQUE} {STEER_TORQUE}"/>
    <position name="steer_fr" joint="steer_fr" kp="{STEER_KP}" ctrlrange="-{STEER_LIMIT} {STEER_LIMIT}"
              forcelimited="true" forcerange="-{STEER_TORQUE} {STEER_TORQUE}"/>
    {wheel_acts}
  </actuator>
</mujoco>
"""
    return xml, lay


def ackermann_controls(actions: np.ndarray, robot: RobotSpec) -> np.ndarray:
    """(..., 2) actions (throttle, steering) -> (..., 6) actuator controls in ``ACTUATORS`` order.

    Bicycle angle delta = steering * max_steer; reference speed v = throttle * max_speed at the rear
    axle centre (so the reference wheel speed is v / wheel_radius, RobotSpec's mapping). Turning
    radius R = wheelbase / tan(delta) (signed, > 0 left). Front wheel i at lateral offset y_i gets
    atan(wheelbase / (R - y_i)); each wheel's speed target is v times its distance to the
    instantaneous centre of rotation divided by |R| (an electronic differential, so no wheel scrubs
    in a steady turn).
    """
    a = np.asarray(actions, dtype=np.float64)
    thr, st = a[..., 0], a[..., 1]
    L, half_t = robot.wheelbase, 0.5 * robot.track
    v = thr * robot.max_speed
    delta = st * robot.max_steer
    tan_d = np.tan(delta)
    straight = np.abs(tan_d) < 1e-9
    safe_tan = np.where(straight, 1.0, tan_d)
    R = np.where(straight, np.inf, L / safe_tan)
    out = np.empty(a.shape[:-1] + (6,), dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        # Front steering angles: atan2 keeps the sign right for both turn directions.
        inv_R = np.where(straight, 0.0, safe_tan / L)  # 1 / R
        out[..., 0] = np.arctan(L * inv_R / (1.0 - half_t * inv_R))  # left wheel, y = +T/2
        out[..., 1] = np.arctan(L * inv_R / (1.0 + half_t * inv_R))  # right wheel, y = -T/2
        absR = np.abs(R)
        f_rl = np.where(straight, 1.0, np.abs(R - half_t) / absR)
        f_rr = np.where(straight, 1.0, np.abs(R + half_t) / absR)
        f_fl = np.where(straight, 1.0, np.hypot(L, R - half_t) / absR)
        f_fr = np.where(straight, 1.0, np.hypot(L, R + half_t) / absR)
    w_ref = v / robot.wheel_radius
    out[..., 2] = w_ref * f_fl
    out[..., 3] = w_ref * f_fr
    out[..., 4] = w_ref * f_rl
    out[..., 5] = w_ref * f_rr
    return out
