"""The error every map reader and writer raises for a bad file."""

from __future__ import annotations


class MapFormatError(ValueError):
    """A map file is malformed, truncated, or does not hold what was asked for."""
