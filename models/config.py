"""JSON round trip shared by the model config dataclasses (SWAE, VertiCoder, E2E, TAL, WM-VCT).

Checkpoints store a config as a plain JSON dict (``save_checkpoint``'s ``<stem>.json``), so every
config turns its top-level tuple fields into lists and nested configs into dicts (:meth:`to_dict`),
and rebuilds itself from such a dict, rejecting field names it does not know (:meth:`from_dict`).
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

_C = TypeVar("_C", bound="ConfigDict")


class ConfigDict:
    """Mixin for a ``@dataclass`` config: ``to_dict()`` (JSON-ready) and ``from_dict(d)``."""

    def to_dict(self) -> dict[str, Any]:
        """``dataclasses.asdict`` with top-level tuples as lists and nested configs by their own
        ``to_dict`` (so the dict is what JSON gives back)."""
        d = dataclasses.asdict(self)  # type: ignore[call-overload]
        for name in d:
            value = getattr(self, name)
            if isinstance(value, ConfigDict):
                d[name] = value.to_dict()
            elif isinstance(value, tuple):
                d[name] = list(value)
        return d

    @classmethod
    def known_fields(cls, d: Mapping[str, Any]) -> dict[str, Any]:
        """A copy of ``d``; ValueError naming the fields ``cls`` does not have, or the first field
        whose value does not fit its annotation (:func:`check_field`)."""
        if not isinstance(d, Mapping):
            raise ValueError(f"{cls.__name__} must be a JSON object of fields, got {type(d).__name__}")
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        if unknown:
            raise ValueError(f"unknown {cls.__name__} fields: {sorted(unknown)}")
        hints = typing.get_type_hints(cls)
        for name, value in d.items():
            check_field(f"{cls.__name__}.{name}", hints[name], value)
        return dict(d)

    @classmethod
    def from_dict(cls: type[_C], d: Mapping[str, Any]) -> _C:
        """The config whose fields are ``d`` (missing ones take their defaults); the dataclass's
        ``__post_init__`` converts and validates the values."""
        return cls(**cls.known_fields(d))


def _number(name: str, value: Any, non_negative: bool) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number{' >= 0' if non_negative else ''}, got {value!r}")
    if non_negative and value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")


def _scalar(name: str, hint: Any, value: Any) -> None:
    if hint is bool and not isinstance(value, bool):
        raise ValueError(f"{name} must be true or false, got {value!r}")
    if hint is int and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if hint is float:
        _number(name, value, non_negative=True)
    if hint is str and not isinstance(value, str):
        raise ValueError(f"{name} must be a string, got {value!r}")


def _sequence(name: str, hint: Any, value: Any) -> None:
    if not isinstance(value, (list, tuple)):
        raise ValueError(f"{name} must be a list, got {value!r}")
    args = typing.get_args(hint)
    variadic = typing.get_origin(hint) is list or not args or args[-1] is Ellipsis
    if not variadic and len(value) != len(args):
        raise ValueError(f"{name} must hold {len(args)} values, got {value!r}")
    for i, v in enumerate(value):
        elem = (args[0] if args else Any) if variadic else args[i]
        if elem is float:  # a list of floats may hold signed values (e.g. offsets)
            _number(f"{name}[{i}]", v, non_negative=False)
        else:
            check_field(f"{name}[{i}]", elem, v)


def check_field(name: str, hint: Any, value: Any) -> None:
    """ValueError naming ``name`` unless ``value`` (from JSON) fits the annotation ``hint``.

    Every int in a model config is a size or a count, so ints must be >= 1; every float is a scale,
    weight or rate, so floats must be finite and >= 0 (the config's ``__post_init__`` checks tighter
    ranges); sequences are checked element by element; a nested config by its own fields."""
    origin = typing.get_origin(hint)
    if hint is Any:
        return
    if isinstance(hint, type) and issubclass(hint, ConfigDict):
        if not isinstance(value, hint):
            if not isinstance(value, Mapping):
                raise ValueError(f"{name} must be an object of {hint.__name__} fields, got {value!r}")
            hint.known_fields(value)
    elif origin in (tuple, list):
        _sequence(name, hint, value)
    elif origin is dict:
        if not isinstance(value, Mapping):
            raise ValueError(f"{name} must be an object, got {value!r}")
        vt = (typing.get_args(hint) or (Any, Any))[1]
        for k, v in value.items():
            if vt is float:
                _number(f"{name}.{k}", v, non_negative=False)
            else:
                check_field(f"{name}.{k}", vt, v)
    else:
        _scalar(name, hint, value)
