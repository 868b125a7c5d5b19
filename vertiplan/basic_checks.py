"""The argument checks that know no vertiplan class: any class (:func:`check_type`) and numbers.

They follow the idiom of :mod:`vertiplan.checks` (which re-exports them, and adds the checks of
maps, robots, goals and states): a wrong argument is a ``ValueError`` reading ``<name> must be a
<public class name>, got <type received>`` or ``<name> must be a finite positive number, got <value>``.

This module imports no other part of vertiplan, so the core types (:mod:`vertiplan.types`) can use it.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from typing import Any, TypeVar, overload

__all__ = ["check_type", "public_name", "check_positive", "check_nonneg"]

T = TypeVar("T")


def public_name(cls: type) -> str:
    """``cls``'s name as users import it: the shortest already-loaded package path that exports it
    (``vertiplan.ElevationMap``, ``vertiplan.sim.Simulator``, ``vertiplan.terrain.MapGrid``), else
    ``module.QualName``."""
    parts = cls.__module__.split(".")
    for i in range(1, len(parts) + 1):
        mod = sys.modules.get(".".join(parts[:i]))
        # getattr, not __dict__: a package may export lazily; a miss must not import anything new
        if mod is not None and getattr(mod, cls.__qualname__, None) is cls:
            return f"{mod.__name__}.{cls.__qualname__}"
    return f"{cls.__module__}.{cls.__qualname__}"


@overload
def check_type(value: Any, cls: type[T], name: str, *, what: str | None = None) -> T: ...


@overload
def check_type(value: Any, cls: tuple[type, ...], name: str, *, what: str | None = None) -> Any: ...


def check_type(value: Any, cls: type | tuple[type, ...], name: str, *, what: str | None = None) -> Any:
    """``value`` if it is an instance of ``cls`` (a class or a tuple of classes), else a ValueError
    ``"{name} must be a {what}, got {type(value).__name__}"``; ``what`` defaults to the public class
    name(s) joined by "or". Runtime-checkable protocols work as ``cls`` (pass ``what`` to spell
    out the methods they need)."""
    if isinstance(value, cls):
        return value
    if what is None:
        what = " or ".join(public_name(c) for c in (cls if isinstance(cls, tuple) else (cls,)))
    raise ValueError(f"{name} must be a {what}, got {type(value).__name__}")


def check_positive(name: str, value: Any) -> float:
    """``value`` as a float if it is a finite number > 0, else a ValueError naming ``name`` and ``value``."""
    return _finite(name, value, lambda v: v > 0.0, "a finite positive number")


def check_nonneg(name: str, value: Any) -> float:
    """``value`` as a float if it is a finite number >= 0, else a ValueError naming ``name`` and ``value``."""
    return _finite(name, value, lambda v: v >= 0.0, "a finite number >= 0")


def _finite(name: str, value: Any, ok: Callable[[float], bool], what: str) -> float:
    """``float(value)`` when it converts, is finite and passes ``ok``; else the ValueError
    ``"{name} must be {what}, got {value!r}"``."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = math.nan
    if not math.isfinite(v) or not ok(v):
        raise ValueError(f"{name} must be {what}, got {value!r}")
    return v
