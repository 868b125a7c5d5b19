"""Scoring a batch with a set of terms: :class:`CostFunction` sums them (one shared
:class:`~vertiplan.costs.batch.TrajectoryBatch` and map query for the terms scored on it) and reports
each term, the infeasible mask and why (:class:`CostResult`); :func:`may_reject` says which terms can
declare a sample infeasible, :func:`summarize` reduces a result to floats.
"""

from __future__ import annotations

import copy
import functools
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from vertiplan.costs.base import INFEASIBLE_COST, MAX_RAW, CostContext, CostTerm, normal_tensors
from vertiplan.costs.batch import BatchTerm, ProbedTerm, TrajectoryBatch
from vertiplan.costs.guidance import ControlCost, CostToGoCost, GoalCost, MapCost, PathCost, ProgressCost
from vertiplan.costs.hazards import HighCentreCost, SteepFaceCost, StuckCost
from vertiplan.costs.sets import default_costs
from vertiplan.terrain.grid import Workspace


@dataclass
class CostResult:
    """``total`` (K,), ``terms`` name -> weighted (K,), ``infeasible`` (K,) bool, ``reasons`` name ->
    (K,) bool for each term (or "non_finite") that declared samples infeasible."""

    total: Tensor
    terms: dict[str, Tensor]
    infeasible: Tensor
    reasons: dict[str, Tensor]


class CostFunction:
    """Sum of cost terms. ``costs(poses, actions, ctx) -> CostResult``.

    Samples whose poses are not finite (a broken model) are scored on the current pose instead and
    marked infeasible with reason "non_finite", so NaN never reaches the MPPI weights."""

    def __init__(self, terms: Iterable[CostTerm] | None = None) -> None:
        self.terms: list[CostTerm] = list(default_costs() if terms is None else terms)
        if not self.terms:
            raise ValueError("CostFunction needs at least one cost term")
        names = [t.name for t in self.terms]
        if len(set(names)) != len(names):
            raise ValueError(f"cost term names must be unique, got {names}")
        for t in self.terms:
            if not isinstance(t, CostTerm):
                raise ValueError(f"{t!r} is not a vertiplan.costs.CostTerm")
        # the shared map query's scratch buffers, reused by every call (one CostFunction per planner)
        self._work = Workspace()

    @property
    def names(self) -> list[str]:
        return [t.name for t in self.terms]

    @property
    def needs_nav(self) -> bool:
        """Whether a term reads ``ctx.nav`` (the navigation field the planner then builds)."""
        return any(getattr(t, "needs_nav", False) for t in self.terms)

    def __call__(self, poses: Tensor, actions: Tensor, ctx: CostContext) -> CostResult:
        return self._score(poses, actions, ctx, self.terms, self._work)

    def feasibility(self, poses: Tensor, actions: Tensor, ctx: CostContext) -> CostResult:
        """The infeasible mask and ``reasons`` of ``costs(poses, actions, ctx)`` (the same tensors'
        values, bit for bit) without scoring the terms that never declare a sample infeasible
        (:func:`may_reject`: the built-in terms other than ``rollover``). ``terms`` / ``total`` hold
        only the terms scored. A planner decides on its chosen plan with this and scores the rest
        only when asked (:class:`vertiplan.planners.mppi.MPPIPlanner`)."""
        return self._score(poses, actions, ctx, [t for t in self.terms if may_reject(t)], self._work)

    def snapshot(self) -> CostFunction:
        """A CostFunction over shallow copies of the terms, with no shared scratch buffers: it scores
        as this one does now, whatever is later set on the terms (``PathCost.set_path``,
        ``CostToGoCost.set_field`` rebind their attributes), and it may run on another thread."""
        cf = copy.copy(self)
        cf.terms = [copy.copy(t) for t in self.terms]
        cf._work = None
        return cf

    def _score(
        self,
        poses: Tensor,
        actions: Tensor,
        ctx: CostContext,
        terms: list[CostTerm],
        work: Workspace | None,
    ) -> CostResult:
        if poses.ndim != 3 or poses.shape[-1] != 6:
            raise ValueError(f"poses must have shape (K, H, 6), got {tuple(poses.shape)}")
        if actions.shape[:2] != poses.shape[:2] or actions.shape[-1] != 2:
            raise ValueError(
                f"actions {tuple(actions.shape)} must be (K, H, 2) matching poses {tuple(poses.shape)}"
            )
        poses = poses.to(torch.float32)
        actions = actions.to(torch.float32)
        finite = _finite_rows(poses)
        reasons: dict[str, Tensor] = {}
        if not bool(finite.all()):
            poses = torch.where(finite[:, None, None], poses, ctx.pose0.expand_as(poses))
            reasons["non_finite"] = ~finite
        total = torch.zeros(poses.shape[0], dtype=torch.float32, device=poses.device)
        out: dict[str, Tensor] = {}
        # one batch for the terms that score on it: pose columns split once, one map query for all
        # their probe points; other terms (user-defined) get the plain tensors
        on_batch = [_on_batch(t) for t in terms]
        probed = [t for t, b in zip(terms, on_batch) if b and isinstance(t, ProbedTerm)]
        batch = TrajectoryBatch(poses, actions, ctx, probed, work) if any(on_batch) else None
        scored = [
            t.score(batch, ctx) if b else t.evaluate(poses, actions, ctx) for t, b in zip(terms, on_batch)
        ]
        for t, c, (_, bad) in zip(terms, self._combine(terms, scored, total), scored):
            out[t.name] = c
            total = total + c
            if bad is not None and bool(bad.any()):
                reasons[t.name] = bad
        infeasible = torch.zeros_like(finite)
        for bad in reasons.values():
            infeasible = infeasible | bad
        if "non_finite" in reasons:  # else every sample is finite: the penalty would add 0
            total = total + INFEASIBLE_COST * (~finite).to(total.dtype)
        return CostResult(total=total, terms=out, infeasible=infeasible, reasons=reasons)

    @staticmethod
    def _combine(
        terms: list[CostTerm], scored: list[tuple[Tensor, Tensor | None]], like: Tensor
    ) -> list[Tensor]:
        """Each term's ``weight * clamp(raw) + INFEASIBLE_COST * infeasible`` (CostTerm._combine),
        for all terms in one stacked pass when every raw is a (K,) tensor like ``like``."""
        raws = [raw for raw, _ in scored]
        if not raws:
            return []
        same = all(
            isinstance(r, Tensor)
            and r.shape == like.shape
            and r.dtype == like.dtype
            and r.device == like.device
            for r in raws
        )
        if not same:
            return [t._combine(raw, bad) for t, (raw, bad) in zip(terms, scored)]
        w = _weights(tuple(t.weight for t in terms), like.dtype, like.device)
        out = w * torch.nan_to_num(torch.stack(raws), nan=MAX_RAW, posinf=MAX_RAW).clamp_(0.0, MAX_RAW)
        for i, (_, bad) in enumerate(scored):
            if bad is not None:
                out[i] += INFEASIBLE_COST * bad.to(out.dtype)
        return list(out.unbind(0))


@functools.lru_cache(maxsize=64)
def _weights(weights: tuple[float, ...], dtype: torch.dtype, device: torch.device) -> Tensor:
    """(T, 1) term weights as a tensor, built once per weight set (the same values every call)."""
    with normal_tensors():
        return torch.tensor(weights, dtype=dtype, device=device)[:, None]


def _finite_rows(poses: Tensor) -> Tensor:
    """(K,) bool: every value of ``poses[k]`` is finite. A finite row sum proves it (any NaN or inf
    makes the sum NaN or inf), one pass instead of isfinite's four; a non-finite sum (a broken
    sample, or finite values summing past float32's range) is settled element by element."""
    rows = poses.flatten(1)
    if bool(torch.isfinite(rows.sum(-1)).all()):
        return torch.ones(rows.shape[0], dtype=torch.bool, device=rows.device)
    return torch.isfinite(rows).all(-1)


def _on_batch(t: CostTerm) -> bool:
    """Whether ``t`` scores on the shared batch: a BatchTerm whose ``evaluate`` is not overridden
    (a subclass that overrides ``evaluate`` keeps its own)."""
    return isinstance(t, BatchTerm) and type(t).evaluate is BatchTerm.evaluate


def may_reject(t: CostTerm) -> bool:
    """Whether ``t`` can declare a sample infeasible: False only for the built-in terms whose code
    never does (``goal``, ``progress``, ``stuck``, ``high_centre``, ``steep_face``, ``map``, ``control``,
    ``path``, ``cost_to_go``) with the methods that score them not overridden; True for anything else (a user
    term, a subclass with its own ``score`` / ``evaluate``, ``rollover``)."""
    cls = type(t)
    if isinstance(t, BatchTerm):
        return not (cls.evaluate is BatchTerm.evaluate and cls.score in _NEVER_REJECTS)
    return cls.evaluate not in _NEVER_REJECTS


# the scoring methods that always return None for the infeasible mask (read them before adding one)
_NEVER_REJECTS = frozenset(
    {
        GoalCost.score,
        ProgressCost.score,
        StuckCost.score,
        HighCentreCost.score,
        SteepFaceCost.score,
        MapCost.score,
        ControlCost.score,
        PathCost.evaluate,
        CostToGoCost.evaluate,
    }
)


def summarize(result: CostResult, index: int | Sequence[int] | None = None) -> dict[str, float]:
    """Per-term value of one sample (``index``) or the sample mean (``index=None``), as floats."""
    out = {}
    for name, c in result.terms.items():
        out[name] = float(c.mean() if index is None else c[index].mean())
    return out
