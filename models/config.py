"""JSON round trip shared by the model config dataclasses (SWAE, VertiCoder, E2E, TAL, WM-VCT).

Checkpoints store a config as a plain JSON dict (``save_checkpoint``'s ``<stem>.json``), so every
config turns its top-level tuple fields into lists and nested configs into dicts (:meth:`to_dict`),
and rebuilds itself from such a dict, rejecting field names it does not know (:meth:`from_dict`).
"""

from __future__ import annotations

import dataclasses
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
        """A copy of ``d``; ValueError naming the fields ``cls`` does not have."""
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        if unknown:
            raise ValueError(f"unknown {cls.__name__} fields: {sorted(unknown)}")
        return dict(d)

    @classmethod
    def from_dict(cls: type[_C], d: Mapping[str, Any]) -> _C:
        """The config whose fields are ``d`` (missing ones take their defaults); the dataclass's
        ``__post_init__`` converts and validates the values."""
        return cls(**cls.known_fields(d))
