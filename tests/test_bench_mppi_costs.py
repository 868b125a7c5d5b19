"""benchmarks/mppi_costs.py runs end to end (a tiny setting) and writes its tables."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

pytestmark = pytest.mark.usefixtures("one_thread")


def test_benchmark_writes_before_and_after_for_every_part(tmp_path):
    from benchmarks.mppi_costs import main

    assert main(["--sections", "parts", "--K", "16", "--repeats", "2", "--out", str(tmp_path)]) == 0
    for ext in ("json", "md", "png"):
        assert (tmp_path / f"mppi_costs_parts.{ext}").stat().st_size > 0
    res = json.loads((tmp_path / "mppi_costs_parts.json").read_text())
    assert [r["part"] for r in res["rows"]] == ["plan", "dynamics", "costs", "sampling", "weights"]
    for r in res["rows"]:
        assert r["K"] == 16 and r["H"] == 20
        # weights = one iteration minus its sampling (a difference of medians: only finite for sure)
        assert all(
            math.isfinite(r[k]) and (r["part"] == "weights" or r[k] > 0) for k in ("before_ms", "after_ms")
        )
    assert res["machine"]["processor"] and "cpu_flags" in res["machine"]
