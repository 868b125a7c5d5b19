"""benchmarks/plan_budgets.py: timing rows from a moving state inside the rocks."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from benchmarks import plan_budgets  # noqa: E402


def test_the_start_state_is_moving_inside_the_testbed_and_rows_are_timings():
    sim, state, goal = plan_budgets.start_state()
    assert 0.5 < state.pose[0] < 1.2  # 1 s in from x = 0.3: driven on, still inside the rocks
    row = plan_budgets.time_plans("kinematic-mppi", 8, sim, state, goal, plans=3)
    assert row["K"] == 8 and row["H"] == plan_budgets.H == 20
    assert 0 < row["plan_ms_p50"] <= row["plan_ms_p95"]
    assert row["sample_steps_per_s"] == 8 * 20 / (row["plan_ms_p50"] / 1e3)
