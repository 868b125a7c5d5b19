"""Input checks for the arguments entry points take: maps, robots, goals, states (any class), numbers.

One idiom, one message: a wrong argument is a ``ValueError`` (the project's error for bad input)
reading ``<name> must be a <public class name>, got <type received>``, e.g.
``map must be a vertiplan.ElevationMap, got ndarray`` (numbers: ``<name> must be a finite positive
number, got <value>``). Each check returns its argument, so a caller writes ``m = check_map(m)`` or
``self.robot = resolve_robot(robot)``.

The checks that know no vertiplan class (:func:`check_type`, the numbers, :func:`public_name`) live in
:mod:`vertiplan.basic_checks`, below :mod:`vertiplan.types` (which uses them); this module re-exports
them and adds the checks of the core types.
"""

from __future__ import annotations

from typing import Any

from vertiplan.basic_checks import check_nonneg, check_positive, check_type, public_name
from vertiplan.types import ElevationMap, Goal, RobotSpec, State

__all__ = [
    "check_type",
    "check_map",
    "check_goal",
    "check_state",
    "resolve_robot",
    "public_name",
    "check_positive",
    "check_nonneg",
]


def check_map(m: Any, name: str = "map") -> ElevationMap:
    """``m`` if it is a :class:`vertiplan.ElevationMap`, else a ValueError naming ``name`` and the type
    received."""
    return check_type(m, ElevationMap, name)


def check_goal(goal: Any, name: str = "goal") -> Goal:
    """``goal`` if it is a :class:`vertiplan.Goal`, else a ValueError naming ``name`` and the type
    received."""
    return check_type(goal, Goal, name)


def check_state(state: Any, name: str = "state") -> State:
    """``state`` if it is a :class:`vertiplan.State`, else a ValueError naming ``name`` and the type
    received."""
    return check_type(state, State, name)


def resolve_robot(robot: Any, name: str = "robot") -> RobotSpec:
    """The robot an entry point runs with: ``RobotSpec.v4w()`` (the default robot) when ``robot`` is
    None, ``robot`` if it is a :class:`vertiplan.RobotSpec`, else a ValueError naming ``name`` and the
    type received."""
    return RobotSpec.v4w() if robot is None else check_type(robot, RobotSpec, name)
