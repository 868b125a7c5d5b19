"""Golden outputs: what earlier code computed on fixed, seeded inputs, stored as small .npz files.

The tests that check an optimised rewrite against the code it replaced need only the old outputs,
not the old code: ``golden("costs_v0")`` holds the outputs of the cost terms, map queries, kinematic
model, noise and MPPI plans as they were at commit 67187f5 (before the shared map query; the code
itself is kept in benchmarks/reference_v0/ only because a benchmark times it).

    G = golden("costs_v0")
    torch.testing.assert_close(new_value, G.expect("terms/seed0/goal", new_value))

``G.expect(key, value)`` returns the recorded array. To record on purpose after a deliberate
behaviour change (review the diff of the values, not only the tests): run the tests that use the
file in one process, ``VERTIPLAN_WRITE_GOLDEN=1 pytest -p no:xdist tests/test_costs_reference.py
tests/test_mppi_scored_later.py``; ``expect`` then records ``value`` and returns it, and the file is
written when the process exits.
"""

from __future__ import annotations

import atexit
import os
from pathlib import Path
from typing import Any

import numpy as np

DIR = Path(__file__).resolve().parent
_OPEN: dict[str, Golden] = {}


class Golden:
    """The recorded arrays of one golden file, by key (``"<test>/<case>/<what>"``)."""

    def __init__(self, name: str) -> None:
        self.path = DIR / f"{name}.npz"
        self.writing = os.environ.get("VERTIPLAN_WRITE_GOLDEN") == "1"
        self.data: dict[str, np.ndarray] = {}
        if self.writing:
            if os.environ.get("PYTEST_XDIST_WORKER"):
                raise RuntimeError("record golden files in one process: pytest -p no:xdist")
            if self.path.exists():
                with np.load(self.path) as z:  # keep what this run does not re-record
                    self.data = {k: z[k] for k in z.files}
            atexit.register(self.save)
        else:
            with np.load(self.path) as z:
                self.data = {k: z[k] for k in z.files}

    def expect(self, key: str, value: Any) -> np.ndarray:
        """The recorded value for ``key`` (KeyError naming it if missing); records ``value`` when writing."""
        if self.writing:
            arr = np.asarray(value.detach().cpu() if hasattr(value, "detach") else value)
            self.data[key] = arr
            return arr
        if key not in self.data:
            raise KeyError(f"{key!r} is not in {self.path.name}: record it (see tests/reference/__init__.py)")
        return self.data[key]

    def save(self) -> None:
        np.savez_compressed(self.path, **self.data)


def golden(name: str) -> Golden:
    """The golden file ``tests/reference/<name>.npz`` (one object per process)."""
    if name not in _OPEN:
        _OPEN[name] = Golden(name)
    return _OPEN[name]
