"""Trajectory cost terms for sampling planners (Nav2-critic style: one small class per job).

Every term scores whole batches: ``term(poses (K, H, 6), actions (K, H, 2), ctx) -> (K,)`` where
``poses[k, h]`` is the predicted pose AFTER applying ``actions[k, h]`` (the Dynamics convention) and
``ctx`` is a :class:`CostContext` (goal, map, current state, robot, dt). A term's value is
``weight * raw`` plus :data:`INFEASIBLE_COST` for samples the term declares infeasible. Raw values
are dimensionless or in metres (each class says which), non-negative and bounded, so a total is
always finite for finite inputs.

Terms (names as they appear in ``Plan.info["costs"]``):

| name          | job                                                                      |
|---------------|--------------------------------------------------------------------------|
| ``progress``  | time still to go (s) along the route-aware navigation function (default set) |
| ``goal``      | distance to the goal along the horizon (mean) and at its end (m; ``v1`` set) |
| ``rollover``  | tip-over risk vs the static tip angles (``v1``: tilt); infeasible past 60 deg   |
| ``stuck``     | little predicted progress while |throttle| >= 0.2 is commanded          |
| ``high_centre`` | terrain under the chassis higher than the wheel contact plane allows   |
| ``steep_face``| terrain ahead of the leading wheels steeper than the robot climbs        |
| ``map``       | leaving the map or driving over unknown (NaN) cells                     |
| ``control``   | action rate (smoothness), including the step from the previous command    |
| ``path``      | distance from a global path (global+local pipelines only)                 |
| ``cost_to_go``| global cost-to-go at the horizon's end (global+local pipelines only)      |

:class:`CostFunction` sums a list of terms and reports each term, the infeasible mask and why.

Modules, one job each (every name below is importable from ``vertiplan.costs``):

- :mod:`~vertiplan.costs.base`: the contract (:class:`CostContext`, :class:`CostTerm`,
  :data:`INFEASIBLE_COST`, :data:`MAX_RAW`);
- :mod:`~vertiplan.costs.batch`: the shared map query (:class:`TrajectoryBatch`, :class:`ProbeSpec`,
  :class:`TermProbes`) and the batch term bases (:class:`BatchTerm`, :class:`ProbedTerm`);
- :mod:`~vertiplan.costs.hazards`: ``rollover`` (tip risk / tilt), ``stuck``, ``high_centre``,
  ``steep_face``;
- :mod:`~vertiplan.costs.guidance`: ``goal``, ``progress``, ``map``, ``control``, ``path``,
  ``cost_to_go``;
- :mod:`~vertiplan.costs.sets`: the named cost sets and their weights (:data:`COST_SETS`,
  :data:`V2_WEIGHTS`, :data:`V1_WEIGHTS`, :func:`default_costs`), the one place for them;
- :mod:`~vertiplan.costs.function`: :class:`CostFunction`, :class:`CostResult`, :func:`may_reject`,
  :func:`summarize`.
"""

from __future__ import annotations

from vertiplan.costs.base import INFEASIBLE_COST, MAX_RAW, CostContext, CostTerm, normal_tensors
from vertiplan.costs.batch import BatchTerm, ProbedTerm, ProbeSpec, TermProbes, TrajectoryBatch
from vertiplan.costs.function import CostFunction, CostResult, may_reject, summarize
from vertiplan.costs.guidance import ControlCost, CostToGoCost, GoalCost, MapCost, PathCost, ProgressCost
from vertiplan.costs.hazards import (
    TIP_PITCH_DEG,
    TIP_RISK,
    TIP_ROLL_DEG,
    HighCentreCost,
    RolloverCost,
    SteepFaceCost,
    StuckCost,
    TipRiskCost,
    rolled_over,
)
from vertiplan.costs.sets import (
    COST_SET_TERMS,
    COST_SET_WEIGHTS,
    COST_SETS,
    V1_WEIGHTS,
    V2_WEIGHTS,
    default_costs,
)

__all__ = [
    "COST_SETS",
    "COST_SET_TERMS",
    "COST_SET_WEIGHTS",
    "INFEASIBLE_COST",
    "MAX_RAW",
    "TIP_PITCH_DEG",
    "TIP_RISK",
    "TIP_ROLL_DEG",
    "V1_WEIGHTS",
    "V2_WEIGHTS",
    "BatchTerm",
    "ControlCost",
    "CostContext",
    "CostFunction",
    "CostResult",
    "CostTerm",
    "CostToGoCost",
    "GoalCost",
    "HighCentreCost",
    "MapCost",
    "PathCost",
    "ProbeSpec",
    "ProbedTerm",
    "ProgressCost",
    "RolloverCost",
    "SteepFaceCost",
    "StuckCost",
    "TermProbes",
    "TipRiskCost",
    "TrajectoryBatch",
    "default_costs",
    "may_reject",
    "normal_tensors",
    "rolled_over",
    "summarize",
]
