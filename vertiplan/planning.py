"""What every planner offers (:class:`Planner`) and the settings of the MPPI planners (:class:`MPPISettings`).

A planner holds its map (``set_map``), because maps and robot states arrive at different rates, and
answers ``plan(state, goal) -> Plan`` with a :class:`vertiplan.types.PlanInfo` in ``Plan.info``. Local
planners (MPPI, trackers, pure pursuit) and global + local pipelines all implement :class:`Planner`,
so episode runners, replanning, the demo and the benchmarks call them without probing.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

from vertiplan.types import DT, ElevationMap, Goal, Plan, State

NOISE_KINDS = ("gaussian", "smooth")
"""Values of :attr:`MPPISettings.noise`."""


@runtime_checkable
class Planner(Protocol):
    """A planner: ``name``; ``plan(state, goal) -> Plan``; ``set_map(m)``; ``reset(seed=None)``.

    ``plan`` returns ``Plan.actions`` (H, 2) to apply from now (``actions[0]`` next), the predicted
    ``poses`` (H, 6) and a :class:`~vertiplan.types.PlanInfo`. ``set_map`` replaces the map planned on.
    ``reset`` starts a new episode: it forgets warm starts and re-seeds the planner's randomness
    (with ``seed`` when given, else with the seed it was built with), so the same seed replays the
    same plans.
    """

    name: str

    def plan(self, state: State, goal: Goal) -> Plan: ...

    def set_map(self, m: ElevationMap) -> None: ...

    def reset(self, seed: int | None = None) -> None: ...


def _int(name: str, value: Any, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or value != int(value):
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    if int(value) < low:
        raise ValueError(f"{name} must be >= {low}, got {value!r}")
    return int(value)


def _real(name: str, value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be {what}, got {value!r}")
    return float(value)


def _check_positive(name: str, value: Any) -> float:
    v = _real(name, value, "a finite number > 0")
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return v


def _check_flag(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return value


def _check_sigma(value: Any) -> tuple[float, float]:
    try:
        vals = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"sigma must be 2 positive numbers (throttle, steering), got {value!r}") from None
    if len(vals) != 2 or not all(math.isfinite(v) and v > 0 for v in vals):
        raise ValueError(f"sigma must be 2 positive numbers (throttle, steering), got {value!r}")
    # ... usable in float32, the dtype the solve runs in: 1 / sigma^2 overflows below ~1e-19
    if not all(_F32_SIGMA_MIN <= v <= 1e6 for v in vals):
        raise ValueError(
            f"sigma {vals} is outside float32's usable range [{_F32_SIGMA_MIN:g}, 1e6] (the solve's dtype: "
            "1 / sigma^2 must be finite; actions live in [-1, 1], so sigma ~0.05-1 is useful)"
        )
    return vals  # type: ignore[return-value]


_F32_SIGMA_MIN = 1e-18
"""Smallest sigma whose 1 / sigma^2 (1e36) is finite in float32 (max 3.4e38), with room to spare."""


def _check_temperature(value: Any) -> float:
    v = _check_positive("temperature (lambda)", value)
    # 1e-50 passes in float64 but is 0 in float32; 1e300 is inf there
    if not 1e-30 <= v <= 1e30:
        raise ValueError(
            f"temperature (lambda) {v:g} is 0 or infinite in float32 (the solve's dtype); use a value in "
            "[1e-30, 1e30]"
        )
    return v


def _check_noise(value: Any) -> str:
    if value not in NOISE_KINDS:
        raise ValueError(f"noise must be one of {NOISE_KINDS}, got {value!r}")
    return str(value)


def _check_smoothing(value: Any) -> float:
    v = _real("smoothing", value, "a number in [0, 1)")
    if not 0.0 <= v < 1.0:
        raise ValueError(f"smoothing must be in [0, 1), got {value!r}")
    return v


def _check_control_cost(value: Any) -> float:
    v = _real("control_cost", value, "a finite number >= 0")
    if not (math.isfinite(v) and v >= 0):
        raise ValueError(f"control_cost (gamma) must be finite and >= 0, got {value!r}")
    return v


def _check_time_budget(value: Any) -> float | None:
    if value is None:
        return None
    v = _real("time_budget", value, "a positive number of seconds or None")
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"time_budget must be a positive number of seconds or None, got {value!r}")
    return v


def _check_n_rollouts(value: Any) -> int | None:
    return None if value is None else _int("n_rollouts (None = all)", value, 1)


_CHECKS = {
    "K": lambda v: _int("K (samples)", v, 2),
    "H": lambda v: _int("H (horizon)", v, 1),
    "temperature": _check_temperature,
    "sigma": _check_sigma,
    "iterations": lambda v: _int("iterations", v, 1),
    "noise": _check_noise,
    "smoothing": _check_smoothing,
    "control_cost": _check_control_cost,
    "time_budget": _check_time_budget,
    "include_nominal": lambda v: _check_flag("include_nominal", v),
    "return_rollouts": lambda v: _check_flag("return_rollouts", v),
    "n_rollouts": _check_n_rollouts,
    "widen_on_stall": lambda v: _check_flag("widen_on_stall", v),
}


HORIZON_TOLERANCE = 1e-6
"""How far (in control steps) a horizon in seconds may sit from a whole number of ``DT`` steps: float
noise (0.3 / 0.1 = 2.9999999999999996), not a horizon of 2.05 s."""


def horizon_steps(seconds: Any) -> int:
    """The MPPI horizon ``H`` (control steps of ``DT`` = 0.1 s) of a horizon of ``seconds`` (s).

    ``horizon_steps(2.0) == 20``. ValueError for a non-positive or non-finite value, or one that is not
    a whole number of control steps (within :data:`HORIZON_TOLERANCE` steps): a planner cannot plan
    2.05 s ahead, and rounding it silently would change the horizon asked for.
    """
    v = _check_positive("horizon (seconds)", seconds)
    steps = v / DT
    if abs(steps - round(steps)) > HORIZON_TOLERANCE or round(steps) < 1:
        raise ValueError(
            f"horizon must be a whole number of {DT} s control steps (e.g. 2.0 s = 20 steps), "
            f"got {seconds!r} s"
        )
    return int(round(steps))


MAX_SAMPLE_STEPS = 1 << 20
"""Upper bound on K x H (samples x horizon steps) of one MPPI solve: 1,048,576, e.g. K = 52,428 at
H = 20 or K = 4,096 at H = 256. Every rollout buffer is (K, H, ...), a learned model's (K, 20 + H, d);
beyond this a solve needs gigabytes and minutes, so it is refused up front with a clear message
instead of failing inside an allocation (K = 1e9 asked for 64 GB)."""


@dataclass
class MPPISettings:
    """Settings of an MPPI solve, checked when built and on every assignment.

    ``settings.K = 32.7`` or ``settings.sigma = [0.3]`` raises ValueError naming the field;
    ``settings.sigma = [0.3, 0.3]`` stores ``(0.3, 0.3)``; integral floats (``K = 64.0``) are accepted.

    Attributes:
        K: samples per iteration (>= 2). H: horizon, control steps of 0.1 s (>= 1); the same in
            seconds is :attr:`horizon_s` (``make_planner(..., horizon=2.0)`` sets it in seconds,
            :func:`horizon_steps`). K x H is at most :data:`MAX_SAMPLE_STEPS`.
        temperature: lambda > 0, in cost units; smaller = greedier (the effective sample size falls).
        sigma: noise std per action dimension (throttle, steering), action units.
        iterations: optimisation iterations per solve (>= 1).
        noise: "gaussian" (white) or "smooth" (AR(1) low pass along the horizon, correlation
            ``smoothing`` in [0, 1); the per-step std stays ``sigma``).
        control_cost: gamma >= 0, scale of the importance-sampling (control) term.
        time_budget: seconds per solve, or None; at least one iteration always runs.
        include_nominal: sample 0 is the current plan without noise.
        return_rollouts: put the last iteration's sampled rollouts into ``Plan.info``.
        n_rollouts: how many of them, lowest cost first (None = all K).
        widen_on_stall: after 2 s without route progress, sample wider and add reverse / full-lock
            primitives until the robot moves again (:class:`vertiplan.planners.mppi.MPPIPlanner`).
    """

    K: int = 256
    H: int = 20
    temperature: float = 0.1
    sigma: tuple[float, float] = (0.4, 0.5)
    iterations: int = 1
    noise: str = "smooth"
    smoothing: float = 0.6
    control_cost: float = 0.05
    time_budget: float | None = None
    include_nominal: bool = True
    return_rollouts: bool = False
    n_rollouts: int | None = 64
    widen_on_stall: bool = True

    def __setattr__(self, name: str, value: Any) -> None:
        check = _CHECKS.get(name)
        if check is None:
            raise ValueError(f"unknown MPPI setting {name!r}; the settings are {', '.join(_CHECKS)}")
        value = check(value)
        if name in ("K", "H"):
            k, h = (value, getattr(self, "H", 1)) if name == "K" else (getattr(self, "K", 2), value)
            if k * h > MAX_SAMPLE_STEPS:
                raise ValueError(
                    f"K x H = {k} x {h} = {k * h:,} sample steps exceeds the bound of {MAX_SAMPLE_STEPS:,} "
                    "(vertiplan.planning.MAX_SAMPLE_STEPS); use fewer samples or a shorter horizon"
                )
        object.__setattr__(self, name, value)

    @property
    def horizon_s(self) -> float:
        """The horizon in seconds: ``H`` control steps of ``DT`` (read-only; set ``H``)."""
        return round(self.H * DT, 9)  # 15 x 0.1 is 1.5000000000000002 in floats; reports want 1.5

    def replace(self, **changes: Any) -> MPPISettings:
        """A copy with ``changes`` applied (ValueError naming any unknown or bad setting)."""
        unknown = sorted(set(changes) - set(_CHECKS))
        if unknown:
            raise ValueError(f"unknown MPPI setting(s) {unknown}; the settings are {', '.join(_CHECKS)}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """The settings as a plain dictionary (JSON-friendly)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> MPPISettings:
        """Settings from a mapping of field names (ValueError naming unknown or bad ones)."""
        return cls().replace(**dict(d))
