"""One safety rule for every planner: a state it cannot act on gets the safe stop, with the reason.

A planner cannot act on a state that is

- ``non_finite``: a pose, history or action value beyond float32's range (every model computes in
  float32, where it would become inf; :class:`~vertiplan.types.State` already refuses NaN / inf);
- ``off_map``: the robot's (x, y) lies outside the map's outer cell edges (there is no terrain to
  predict on; driving on would be a guess);
- ``rolled_over``: |roll| or |pitch| beyond 60 deg, or the body's up axis below horizontal (the
  simulator's rollover rule, DESIGN.md): no command helps, and wheels spinning in the air help least.

:func:`unactionable` says which (or None); :func:`safe_stop` builds the answer: zero actions for the
horizon, the current pose held, ``info.infeasible = True``, ``info.safety`` = the rule's name and
``info.reason`` a sentence. Every pipeline calls both first, so they all answer the same.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from vertiplan.types import ElevationMap, Plan, PlanInfo, State

__all__ = ["ROLLOVER_LIMIT", "unactionable", "safe_stop", "FLOAT32_MAX"]

ROLLOVER_LIMIT = math.radians(60.0)
"""|roll| or |pitch| beyond this (rad) is rolled over (the simulator's rule)."""
FLOAT32_MAX = float(np.finfo(np.float32).max)

SAFE_STOP_COST = 1.0e7
"""``Plan.cost`` of a safe stop (10 x the cost terms' INFEASIBLE_COST: worse than any scored plan)."""


def _up_z(roll: float, pitch: float) -> float:
    """z component of the body's up axis in the world (R = Rz Ry Rx): cos(pitch) cos(roll)."""
    return math.cos(pitch) * math.cos(roll)


def unactionable(state: State, map: ElevationMap | None) -> tuple[str, str] | None:  # noqa: A002
    """(rule, sentence) when ``state`` is one no planner can act on (module docstring), else None.

    ``map`` None skips the off-map rule (a terrain-blind planner without a map)."""
    for name, arr in (("pose", state.pose), ("pose history", state.poses), ("action history", state.actions)):
        big = np.abs(arr) > FLOAT32_MAX
        if big.any():
            v = float(np.asarray(arr)[big].reshape(-1)[0])
            return "non_finite", f"state {name} holds {v:.3g}, beyond float32's range (3.4e38)"
    x, y, _, roll, pitch, _ = (float(v) for v in state.pose)
    if map is not None:
        x0, x1, y0, y1 = map.bounds
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            return "off_map", (
                f"robot at ({x:.6g}, {y:.6g}) is off the map (x in [{x0:.6g}, {x1:.6g}], "
                f"y in [{y0:.6g}, {y1:.6g}])"
            )
    if abs(roll) > ROLLOVER_LIMIT or abs(pitch) > ROLLOVER_LIMIT or _up_z(roll, pitch) < 0.0:
        return "rolled_over", (
            f"robot is rolled over (roll {math.degrees(roll):.1f} deg, pitch {math.degrees(pitch):.1f} deg; "
            f"limit {math.degrees(ROLLOVER_LIMIT):.0f} deg)"
        )
    return None


def safe_stop(state: State, horizon: int, rule: str, reason: str, **info: Any) -> Plan:
    """The safe answer: ``horizon`` zero actions, the current pose held, infeasible with the reason.
    ``info``: further :class:`~vertiplan.types.PlanInfo` fields (e.g. ``planner``, ``dynamics``)."""
    pose = np.asarray(state.pose, dtype=np.float64)
    return Plan(
        actions=np.zeros((int(horizon), 2)),
        poses=np.repeat(pose[None], int(horizon), 0),
        cost=SAFE_STOP_COST,
        info=PlanInfo(
            infeasible=True,
            fallback="safe_stop",
            safety=rule,
            reason=f"{reason}; returned the safe action (stop)",
            **info,
        ),
    )
