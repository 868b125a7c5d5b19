"""Core value types shared by every part of vertiplan.

Conventions: world ENU frame, metres / radians / seconds; a pose is
(x, y, z, roll, pitch, yaw) with R = Rz(yaw) Ry(pitch) Rx(roll); an action is (throttle, steering),
each in [-1, 1], steering > 0 turns left. Control period ``DT`` = 0.1 s; model history ``HISTORY`` = 20.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from vertiplan.basic_checks import check_positive, check_type

if TYPE_CHECKING:
    from vertiplan.planning import MPPISettings

DT = 0.1
"""Control period in seconds (10 Hz)."""
HISTORY = 20
"""Number of past control steps the models see (2 s)."""

# The failure rules of the robot (DESIGN.md), applied by the simulator (vertiplan.sim) and to
# rolled-out poses (vertiplan.data.branched.failure_labels).
ROLLOVER_ANGLE = math.radians(60.0)
"""|roll| or |pitch| (rad) beyond which the robot has rolled over."""
STUCK_WINDOW = 3.0
"""Seconds of commanded motion without progress before ``failure = "stuck"``."""
STUCK_THROTTLE = 0.2
"""|throttle| at or above which a command counts as commanded motion (stuck rule)."""
STUCK_DISTANCE = 0.05
"""Metres (xy) the chassis must get within ``STUCK_WINDOW`` of commanded motion (stuck rule)."""


def _as_array(name: str, value: Any, shape: tuple[int | None, ...], dtype=np.float64) -> np.ndarray:
    arr = _real_array(name, value, dtype)
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    return arr


def _real_array(name: str, value: Any, dtype: Any, copy: bool = False) -> np.ndarray:
    """``value`` as a real array of ``dtype``; complex, boolean-free non-numeric input is refused
    (numpy would silently drop an imaginary part or raise a bare TypeError)."""
    raw = np.asarray(value)
    if raw.dtype.kind == "c":
        raise ValueError(f"{name} must be real numbers, got complex values ({raw.dtype})")
    if raw.dtype.kind not in "fiub":
        raise ValueError(f"{name} must be numbers, got dtype {raw.dtype}")
    with np.errstate(over="ignore"):  # values beyond float32 become inf, refused by the caller
        return np.array(raw, dtype=dtype, copy=copy) if copy else np.asarray(raw, dtype=dtype)


MAX_COORDINATE_CELLS = 1e11
"""A map's coordinates (origin and far edge) may be at most this many cells from 0: beyond it float64
cannot tell points a ten-thousandth of a cell apart (its spacing at 1e11 cells is ~2e-5 cells), so
queries there would silently land on the wrong cell. 1e11 cells of 1 cm is 1e9 m, far beyond any
UTM / odometry frame."""


@dataclass(frozen=True, eq=False)
class ElevationMap:
    """A 2.5D elevation grid.

    ``heights[ix, iy]`` is the terrain height (m) of the cell whose centre is
    ``origin + (i + 0.5) * resolution``; x and y ascend with the index. NaN marks unknown cells.
    ``layers`` holds extra float layers of the same shape (e.g. "variance"); ``frame_id`` names the
    frame the map is expressed in.
    """

    heights: np.ndarray
    resolution: float
    origin: tuple[float, float] = (0.0, 0.0)
    layers: Mapping[str, np.ndarray] = field(default_factory=dict)
    frame_id: str = "map"

    def __post_init__(self) -> None:
        # A private copy: the map is immutable, and freezing the caller's own array would surprise them.
        h = _real_array("heights", self.heights, np.float32, copy=True)
        if h.ndim != 2:
            raise ValueError(f"heights must be a 2D (nx, ny) array, got shape {h.shape}")
        if h.shape[0] < 2 or h.shape[1] < 2:
            raise ValueError(f"heights must be at least 2 x 2 cells, got shape {h.shape}")
        if np.isinf(h).any():
            raise ValueError(
                "heights contains +-inf (or values beyond float32's 3.4e38); use NaN for unknown cells"
            )
        if np.isnan(h).all():
            raise ValueError("heights is all NaN: the map has no known cell")
        res = check_positive("resolution", self.resolution)
        try:
            origin = tuple(float(o) for o in _real_array("origin", self.origin, np.float64).reshape(-1))
        except (TypeError, ValueError):
            origin = ()
        if len(origin) != 2 or not all(math.isfinite(o) for o in origin):
            raise ValueError(f"origin must be two finite numbers (x, y), got {self.origin!r}")
        # The far edge must be finite and every coordinate resolvable to a small part of a cell.
        limit = MAX_COORDINATE_CELLS * res
        for axis, o, n in (("x", origin[0], h.shape[0]), ("y", origin[1], h.shape[1])):
            far = o + n * res
            if not math.isfinite(far):
                raise ValueError(
                    f"map {axis} range overflows: origin {o:g} + {n} cells x {res:g} m is not finite"
                )
            if max(abs(o), abs(far)) > limit:
                raise ValueError(
                    f"map {axis} range [{o:g}, {far:g}] m is too far from 0 for resolution {res:g} m "
                    f"(at most {limit:g} m, {MAX_COORDINATE_CELLS:g} cells): float64 cannot resolve "
                    "cells there; shift the origin into a nearer frame"
                )
        if not isinstance(self.layers, Mapping):
            raise ValueError(
                f"layers must be a mapping name -> (nx, ny) array, got {type(self.layers).__name__}"
            )
        layers = {}
        for name, layer in dict(self.layers).items():
            # copied like heights: editing the caller's array must not change the map
            arr = _real_array(f"layer {name!r}", layer, np.float32, copy=True)
            if arr.shape != h.shape:
                raise ValueError(f"layer {name!r} has shape {arr.shape}, heights has {h.shape}")
            if np.isinf(arr).any():
                raise ValueError(f"layer {name!r} contains +-inf; use NaN for unknown cells")
            arr.setflags(write=False)
            layers[str(name)] = arr
        h.setflags(write=False)
        object.__setattr__(self, "heights", h)
        object.__setattr__(self, "resolution", res)
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "layers", layers)
        object.__setattr__(self, "frame_id", str(self.frame_id))

    @property
    def shape(self) -> tuple[int, int]:
        """(nx, ny) cell counts."""
        return self.heights.shape  # type: ignore[return-value]

    @property
    def size(self) -> tuple[float, float]:
        """(length along x, width along y) in metres."""
        nx, ny = self.shape
        return nx * self.resolution, ny * self.resolution

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the map's outer cell edges, metres."""
        lx, ly = self.size
        return self.origin[0], self.origin[0] + lx, self.origin[1], self.origin[1] + ly

    @property
    def unknown_fraction(self) -> float:
        return float(np.isnan(self.heights).mean())

    def height_range(self) -> tuple[float, float]:
        """(min, max) of the known heights, metres."""
        return float(np.nanmin(self.heights)), float(np.nanmax(self.heights))

    def replace(self, **changes: Any) -> ElevationMap:
        return dataclasses.replace(self, **changes)

    def __repr__(self) -> str:
        nx, ny = self.shape
        lo, hi = self.height_range()
        return (
            f"ElevationMap({nx}x{ny} cells @ {self.resolution:g} m, origin={self.origin}, "
            f"z in [{lo:.3f}, {hi:.3f}] m, unknown={self.unknown_fraction:.1%})"
        )


@dataclass(frozen=True)
class RobotSpec:
    """Geometry, mass and actuation of a Verti-4-Wheeler-class robot.

    Action mapping (used by the simulator and by every kinematic model):
    wheel speed = throttle * ``max_speed`` / ``wheel_radius`` (rad/s), front steering angle
    (bicycle-equivalent, Ackermann split per wheel) = steering * ``max_steer`` (rad).
    """

    wheelbase: float = 0.32
    track: float = 0.26
    wheel_radius: float = 0.06
    wheel_width: float = 0.045
    mass: float = 4.3
    max_steer: float = 0.6
    max_speed: float = 1.0
    """Ground speed at full throttle on flat ground, m/s."""
    wheel_torque: float = 1.2
    """Stall torque of each wheel motor, N m."""
    friction: float = 1.0
    chassis_length: float = 0.48
    """Bumper to bumper; the bumpers stick out ~3 cm beyond the tyres (a tall rock meets them first)."""
    chassis_width: float = 0.20
    chassis_height: float = 0.08
    ground_clearance: float = 0.07
    """Height of the chassis underside above flat ground at rest, metres."""
    suspension_travel: float = 0.04

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            check_positive(f"RobotSpec.{f.name}", getattr(self, f.name))

    @classmethod
    def v4w(cls) -> RobotSpec:
        """Default Verti-4-Wheeler-like robot."""
        return cls()

    def to_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RobotSpec:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown RobotSpec fields: {sorted(unknown)}")
        for k, v in d.items():
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise ValueError(f"RobotSpec.{k} must be a finite positive number, got {v!r}")
        return cls(**{k: float(v) for k, v in d.items()})


STATE_POSE_TOLERANCE = 1e-3
"""How far (m, or rad for the angles) ``State.pose`` may differ from ``State.poses[-1]``: rounding only
(float32 stores, bag stamps); anything more is a history that does not end at the robot."""
ACTION_TOLERANCE = 1e-6
"""How far past [-1, 1] a history action may lie (float32 rounding of a saturated command)."""


@dataclass
class State:
    """What a planner knows about the robot at one control step.

    ``pose`` (6,) is the current pose. ``poses`` (HISTORY, 6) and ``actions`` (HISTORY, 2) are the
    last HISTORY poses and the actions applied at them, oldest first; ``poses[-1] == pose`` and
    ``actions[-1]`` is the action applied at the previous step (zeros at rest). ``time`` in seconds.
    ``velocity`` (6,) is the world-frame twist (vx, vy, vz, wx, wy, wz) when known.
    ``sim_state`` holds the simulator's full physics state (for oracle models); None otherwise.
    """

    pose: np.ndarray
    poses: np.ndarray
    actions: np.ndarray
    time: float = 0.0
    velocity: np.ndarray | None = None
    sim_state: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.pose = _as_array("State.pose", self.pose, (6,))
        self.poses = _as_array("State.poses", self.poses, (None, 6))
        self.actions = _as_array("State.actions", self.actions, (None, 2))
        if self.poses.shape[0] != self.actions.shape[0] or self.poses.shape[0] < 1:
            raise ValueError(
                f"State.poses {self.poses.shape} and State.actions {self.actions.shape} must have "
                "the same, non-zero history length"
            )
        if not np.isfinite(self.pose).all() or not np.isfinite(self.poses).all():
            raise ValueError("State.pose / State.poses contain non-finite values")
        if not np.isfinite(self.actions).all():
            raise ValueError("State.actions contain non-finite values")
        # the models plan from the history: one that ends elsewhere than the robot, or holds actions
        # no robot can apply, gives a silently wrong plan (a latent model planned from 0.5 m behind)
        diff = self.pose - self.poses[-1]
        diff[3:] = np.remainder(diff[3:] + math.pi, 2 * math.pi) - math.pi  # angles compare mod 2 pi
        if float(np.abs(diff).max()) > STATE_POSE_TOLERANCE:
            raise ValueError(
                f"State.pose must equal State.poses[-1] (the history ends at the current pose); they differ "
                f"by up to {float(np.abs(diff).max()):.3g} (m / rad), more than {STATE_POSE_TOLERANCE:g}"
            )
        worst = float(np.abs(self.actions).max())
        if worst > 1.0 + ACTION_TOLERANCE:
            raise ValueError(
                f"State.actions must lie in [-1, 1] (normalised throttle, steering), got |a| = {worst:.3g}"
            )
        if self.velocity is not None:
            self.velocity = _as_array("State.velocity", self.velocity, (6,))
        self.time = float(self.time)

    @classmethod
    def at_rest(cls, pose: Any, history: int = HISTORY, time: float = 0.0) -> State:
        """A state whose whole history is the robot standing still at ``pose``."""
        pose = _as_array("pose", pose, (6,))
        return cls(
            pose=pose,
            poses=np.repeat(pose[None], history, axis=0),
            actions=np.zeros((history, 2)),
            time=time,
            velocity=np.zeros(6),
        )


@dataclass(frozen=True)
class Goal:
    """A goal position (x, y) in metres; reached within ``tolerance`` metres."""

    x: float
    y: float
    tolerance: float = 0.2

    def __post_init__(self) -> None:
        for name in ("x", "y"):
            if not math.isfinite(float(getattr(self, name))):
                raise ValueError(f"Goal.{name} must be finite, got {getattr(self, name)!r}")
        check_positive("Goal.tolerance", self.tolerance)

    @property
    def xy(self) -> np.ndarray:
        return np.array([self.x, self.y], dtype=np.float64)

    def reached(self, pose: np.ndarray) -> bool:
        return bool(np.hypot(pose[0] - self.x, pose[1] - self.y) <= self.tolerance)


@dataclass
class PlanTimings:
    """Wall time of one ``plan`` call, seconds: ``total``; inside it ``dynamics`` (rollouts), ``costs``
    (cost terms), ``global_plan`` (a global path search, 0 when none ran) and ``other`` (the rest)."""

    total: float = 0.0
    dynamics: float = 0.0
    costs: float = 0.0
    global_plan: float = 0.0
    other: float = 0.0


@dataclass
class PlanInfo:
    """What a planner reports with a :class:`Plan`, besides the plan itself.

    Per-term costs: ``costs`` {term: weighted cost} of the returned plan (when the plan is infeasible,
    the rejected optimised plan's terms, which say why) and ``mean_costs`` {term: mean over the last
    iteration's samples}. ``infeasible`` is True when no feasible plan was found (the plan is then the
    safe action, stop) and ``reason`` says why; ``safety`` names the shared safety rule that stopped the
    robot ("off_map", "rolled_over", "non_finite"; :mod:`vertiplan.safety`), None otherwise;
    ``fallback`` names a fallback taken (e.g.
    ``"best_sample"``, or the navigation function's ``"straight_line"`` / ``"no_route"``, with
    ``reason``). ``search`` is ``"widened"`` when an MPPI planner that made no progress for a while
    sampled wider and added reverse / full-lock primitives (``extra["stall"]`` says how long), else
    ``"normal"``. Sampling planners fill ``ess`` (effective sample size, 1..K),
    ``iterations``, ``n_infeasible`` (infeasible samples in the last iteration), ``settings`` (a copy
    of the :class:`vertiplan.planning.MPPISettings` used) and, when asked for, ``rollouts`` (N, H, 6)
    (world poses, float64: float32 would round them on a map far from 0), ``rollout_costs`` (N,) and
    ``rollout_actions`` (N, H, 2) as float32, lowest cost first.
    ``global_path`` (N, 3): the (x, y, yaw) waypoints (m, rad) of a global path being followed;
    ``target`` (2,): the world xy point (m) the planner steers at (pure pursuit's look-ahead point, a
    tracker's local goal). ``seconds``: :class:`PlanTimings`. ``extra``: planner-specific diagnostics
    that have no field here.

    ``info[key]`` reads the same values by their dictionary names (``info["costs"]["plan"]``,
    ``info["ess"]``, ``info["seconds"]["total"]``, ...; see :meth:`to_dict`).
    """

    planner: str = ""
    dynamics: str | None = None
    costs: dict[str, float] = field(default_factory=dict)
    mean_costs: dict[str, float] = field(default_factory=dict)
    infeasible: bool = False
    reason: str = ""
    fallback: str | None = None
    search: str = "normal"
    safety: str | None = None
    ess: float | None = None
    iterations: int = 0
    n_infeasible: int = 0
    settings: MPPISettings | None = None
    seconds: PlanTimings = field(default_factory=PlanTimings)
    rollouts: np.ndarray | None = None
    rollout_costs: np.ndarray | None = None
    rollout_actions: np.ndarray | None = None
    global_path: np.ndarray | None = None
    target: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.global_path is not None:
            self.global_path = _as_array("PlanInfo.global_path", self.global_path, (None, 3))
        if self.target is not None:
            self.target = _as_array("PlanInfo.target", self.target, (2,))
        check_type(self.seconds, PlanTimings, "PlanInfo.seconds")

    def to_dict(self) -> dict[str, Any]:
        """The values as a plain dictionary (for printing and JSON; arrays stay numpy arrays):
        "planner", "dynamics", "costs" {"plan": ..., "mean": ...}, "infeasible", "reason", "fallback",
        "ess", "iterations", "n_infeasible", "K", "H", "temperature" (with ``settings``), "seconds"
        {"total", "dynamics", "costs", "global_plan", "other"}, and the array fields that are set."""
        d: dict[str, Any] = {
            "planner": self.planner,
            "dynamics": self.dynamics,
            "costs": {"plan": dict(self.costs), "mean": dict(self.mean_costs)},
            "infeasible": self.infeasible,
            "reason": self.reason,
            "fallback": self.fallback,
            "search": self.search,
            "safety": self.safety,
            "ess": self.ess,
            "iterations": self.iterations,
            "n_infeasible": self.n_infeasible,
            "seconds": dataclasses.asdict(self.seconds),
        }
        if self.settings is not None:
            d.update(K=self.settings.K, H=self.settings.H, temperature=self.settings.temperature)
        arrays = {
            "rollouts": self.rollouts,
            "rollout_costs": self.rollout_costs,
            "rollout_actions": self.rollout_actions,
            "global_path": self.global_path,
            "target": self.target,
        }
        d.update({k: v for k, v in arrays.items() if v is not None})
        d.update(self.extra)
        return d

    def __getitem__(self, key: str) -> Any:
        d = self.to_dict()
        if key not in d:
            raise KeyError(f"PlanInfo has no {key!r}; it has {sorted(d)}")
        return d[key]


@dataclass
class Plan:
    """A planner's answer: ``actions`` (H, 2) to apply from now, predicted ``poses`` (H, 6) after each,
    total ``cost``, and ``info`` (:class:`PlanInfo`: per-term costs, effective sample size, timings,
    optionally the sampled rollouts)."""

    actions: np.ndarray
    poses: np.ndarray
    cost: float
    info: PlanInfo = field(default_factory=PlanInfo)

    def __post_init__(self) -> None:
        self.actions = _as_array("Plan.actions", self.actions, (None, 2))
        self.poses = _as_array("Plan.poses", self.poses, (None, 6))
        self.cost = float(self.cost)
        check_type(self.info, PlanInfo, "Plan.info")
