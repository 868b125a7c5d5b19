"""The named cost sets (``v2``, ``v1``): which terms each holds, in order, and their weights.

The one place for the cost-set weights: :data:`V2_WEIGHTS` and :data:`V1_WEIGHTS`, by term name.
A new term in a set is a class in :data:`COST_SET_TERMS` plus its weight in that set's table (and,
if it never declares a sample infeasible, an entry in :func:`vertiplan.costs.function.may_reject`'s list).
"""

from __future__ import annotations

from vertiplan.costs.base import CostTerm
from vertiplan.costs.guidance import ControlCost, GoalCost, MapCost, ProgressCost
from vertiplan.costs.hazards import HighCentreCost, RolloverCost, SteepFaceCost, StuckCost, TipRiskCost

V2_WEIGHTS = {
    "progress": 1.0,
    "rollover": 20.0,
    "stuck": 1.0,
    "high_centre": 1.0,
    "steep_face": 0.5,
    "map": 20.0,
    "control": 0.5,
}
"""The shared default weights of the ``v2`` set (seconds per unit of each raw term; ``progress`` is
already in seconds). See the README's "Costs" section for how they were chosen."""

V1_WEIGHTS = {
    "goal": 1.0,
    "rollover": 2.0,
    "stuck": 3.0,
    "high_centre": 3.0,
    "steep_face": 2.0,
    "map": 20.0,
    "control": 0.5,
}
"""The weights of the ``v1`` set, frozen: each term's constructor default when the set was retired
(the set was built from those defaults), so that its results stay comparable."""

COST_SET_TERMS: dict[str, tuple[type[CostTerm], ...]] = {
    "v2": (ProgressCost, TipRiskCost, StuckCost, HighCentreCost, SteepFaceCost, MapCost, ControlCost),
    "v1": (GoalCost, RolloverCost, StuckCost, HighCentreCost, SteepFaceCost, MapCost, ControlCost),
}
"""Each set's term classes in scoring order (the order of ``Plan.info["costs"]``)."""

COST_SET_WEIGHTS: dict[str, dict[str, float]] = {"v2": V2_WEIGHTS, "v1": V1_WEIGHTS}
"""Each set's weights by term name (every term of the set has one)."""

COST_SETS = tuple(COST_SET_TERMS)
"""Named cost sets, newest (the default) first: ``v2`` prices time along the route and hazards as
risk (:class:`ProgressCost`, :class:`TipRiskCost`); ``v1`` is the set every pipeline used before
(straight-line :class:`GoalCost`, tilt :class:`RolloverCost`), kept so that results stay comparable."""


def default_costs(cost_set: str = "v2", **weights: float) -> list[CostTerm]:
    """The shared cost set of every MPPI pipeline; ``weights`` override by term name, e.g.
    ``progress=2.0``. ``cost_set``: one of :data:`COST_SETS` (``"v1"``: the set before the costs were
    calibrated, with a ``goal`` term instead of ``progress``)."""
    if cost_set not in COST_SETS:
        raise ValueError(f"unknown cost set {cost_set!r}; choose one of {COST_SETS}")
    base = COST_SET_WEIGHTS[cost_set]
    terms = [cls(base[cls.name]) for cls in COST_SET_TERMS[cost_set]]
    names = {t.name for t in terms}
    unknown = set(weights) - names
    if unknown:
        raise ValueError(f"unknown cost term(s) {sorted(unknown)}; terms of {cost_set} are {sorted(names)}")
    for t in terms:
        if t.name in weights:
            CostTerm.__init__(t, weights[t.name])  # re-validates the weight
    return terms
