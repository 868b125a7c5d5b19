"""Scoring for :class:`~vertiplan.planners.mppi.MPPIPlanner`: the samples of a solve (step 3 of the
algorithm in :mod:`vertiplan.planners.mppi`) and the chosen plan, now or when first read.

:class:`Evaluator` rolls a batch of action sequences out through the dynamics and scores them with the
cost terms, timing both. The chosen plan's terms only fill ``Plan.cost`` and ``PlanInfo.costs``, so a
planner may leave them to :class:`Score`: :func:`deferred_info` / :func:`deferred_plan` build a
PlanInfo / Plan that scores them on first read (the same values, bit for bit, from the terms as they
were at plan time); their copies and pickles are plain PlanInfos / Plans with the values filled in.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from vertiplan.costs import INFEASIBLE_COST, CostContext, CostFunction, CostResult, summarize
from vertiplan.dynamics import Dynamics
from vertiplan.types import ElevationMap, Plan, PlanInfo, State


def sync_device(device: torch.device) -> None:
    """Wait for the device's queued work (CUDA), so that wall-clock timings cover it."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@dataclass
class Evaluation:
    """What ``evaluate`` returns for one batch: ``cost`` (K,), ``infeasible`` (K,) bool, and any
    ``payload`` the caller wants back for the last iteration (e.g. poses and per-term costs)."""

    cost: Tensor
    infeasible: Tensor
    payload: Any = None


class Evaluator:
    """``evaluate(V (K, H, 2)) -> Evaluation`` for one solve: rollout + costs, timing both.

    Args:
        dynamics: rolls ``state`` out on ``local_map`` (the map in the planning frame).
        costs: the cost terms, scored in ``ctx`` (whose ``device`` the results land on).
    ``seconds`` sums the time spent in ``"dynamics"`` and ``"costs"``; the Evaluation's payload is
    (poses (K, H, 6), CostResult)."""

    def __init__(
        self, dynamics: Dynamics, costs: CostFunction, local_map: ElevationMap, state: State, ctx: CostContext
    ) -> None:
        self.dynamics, self.costs, self.local_map = dynamics, costs, local_map
        self.state, self.ctx = state, ctx
        self.device = ctx.device
        self.seconds = {"dynamics": 0.0, "costs": 0.0}

    def _rollout(self, actions: Tensor) -> Tensor:
        dyn = self.dynamics
        with torch.inference_mode():
            poses = dyn.rollout(self.state, actions.to(dyn.device), self.local_map)
        if not isinstance(poses, Tensor) or tuple(poses.shape) != (*actions.shape[:2], 6):
            got = tuple(poses.shape) if isinstance(poses, Tensor) else type(poses).__name__
            raise ValueError(f"dynamics {dyn.name} returned {got}, expected (K, H, 6)")
        return poses.to(self.device, torch.float32)

    def rollout(self, V: Tensor) -> Tensor:
        """(K, H, 2) actions -> (K, H, 6) poses, timed as dynamics."""
        ta = time.perf_counter()
        poses = self._rollout(V)
        sync_device(self.device)
        self.seconds["dynamics"] += time.perf_counter() - ta
        return poses

    def score(self, poses: Tensor, V: Tensor) -> CostResult:
        """Every cost term, timed as costs."""
        return self._timed(self.costs, poses, V)

    def feasibility(self, poses: Tensor, V: Tensor) -> CostResult:
        """Only the terms that can reject a sample (:meth:`CostFunction.feasibility`), timed as costs."""
        return self._timed(self.costs.feasibility, poses, V)

    def _timed(self, fn: Callable[..., CostResult], poses: Tensor, V: Tensor) -> CostResult:
        tb = time.perf_counter()
        with torch.inference_mode():
            res = fn(poses, V, self.ctx)
        sync_device(self.device)
        self.seconds["costs"] += time.perf_counter() - tb
        return res

    def __call__(self, V: Tensor) -> Evaluation:
        poses = self.rollout(V)
        res = self.score(poses, V)
        return Evaluation(cost=res.total, infeasible=res.infeasible, payload=(poses, res))


def rejected_by(res: CostResult, i: int) -> str:
    """The names of the terms that rejected sample ``i`` ("cost" when none did)."""
    bad = [k for k, v in res.reasons.items() if bool(v[i])]
    return ", ".join(bad) or "cost"


# ------------------------------------------------------------------------- the chosen plan's score
class Score:
    """The chosen plan's CostResult (batch of one): given (``result``), or scored on first
    :meth:`result` from ``later`` = (a :meth:`CostFunction.snapshot`, poses (1, H, 6), actions
    (1, H, 2), the solve's CostContext), exactly as the planner would have scored it at once."""

    def __init__(self, result: CostResult | None = None, later: tuple | None = None) -> None:
        self._result, self._later = result, later

    @property
    def done(self) -> bool:
        return self._result is not None

    def result(self) -> CostResult:
        if self._result is None:
            costs, poses, actions, ctx = self._later
            with torch.inference_mode():
                self._result = costs(poses, actions, ctx)
            self._later = None  # the inputs are no longer needed
        return self._result


@dataclass
class Chosen:
    """The plan handed out: ``actions`` (H, 2), ``poses`` (H, 6) and its :class:`Score`, whose
    terms go into ``PlanInfo.costs`` and total into ``Plan.cost``."""

    actions: Tensor
    poses: Tensor
    score: Score

    @property
    def cost(self) -> float:
        return float(self.score.result().total[0])


def deferred_info(score: Score, last: CostResult, **fields: Any) -> PlanInfo:
    """A PlanInfo (``fields``) whose ``costs`` are ``score``'s terms and ``mean_costs`` the means of
    ``last`` (the last iteration's samples), both summarised on first read."""
    info = _ScoredInfo(**fields)
    info._score, info._last = score, last
    return info


def deferred_plan(actions: np.ndarray, poses: np.ndarray, info: PlanInfo, score: Score) -> Plan:
    """A Plan whose ``cost`` is ``score``'s total (capped at 10 x INFEASIBLE_COST), scored on first read."""
    return _ScoredPlan(actions=actions, poses=poses, info=info, score=score)


# The two classes stay private: built by deferred_info / deferred_plan, copied and pickled as plain ones.
class _ScoredInfo(PlanInfo):
    """A PlanInfo whose ``costs`` (the chosen plan's terms, from ``_score``) and ``mean_costs`` (the
    last iteration's sample means, from the CostResult ``_last``) are summarised on first read.
    Copies and pickles are plain PlanInfos with the values filled in."""

    _score: Score | None = None
    _last: CostResult | None = None

    @property  # type: ignore[override]
    def costs(self) -> dict[str, float]:
        d = self.__dict__
        if d.get("_score") is not None:
            d["_costs"], d["_score"] = summarize(d["_score"].result(), 0), None
        return d["_costs"]

    @costs.setter
    def costs(self, value: dict[str, float]) -> None:
        self.__dict__["_costs"], self.__dict__["_score"] = value, None

    @property  # type: ignore[override]
    def mean_costs(self) -> dict[str, float]:
        d = self.__dict__
        if d.get("_last") is not None:
            d["_mean_costs"], d["_last"] = summarize(d["_last"]), None
        return d["_mean_costs"]

    @mean_costs.setter
    def mean_costs(self, value: dict[str, float]) -> None:
        self.__dict__["_mean_costs"], self.__dict__["_last"] = value, None

    def __reduce__(self) -> tuple:
        return _plain_info, (self._fields(),)

    def _fields(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(PlanInfo)}


def _plain_info(fields: dict[str, Any]) -> PlanInfo:
    info = PlanInfo.__new__(PlanInfo)
    info.__dict__.update(fields)  # already checked when the original was built
    return info


class _ScoredPlan(Plan):
    """A Plan whose ``cost`` is scored on first read (with ``info.costs``, from one :class:`Score`).
    Copies and pickles are plain Plans with the values filled in; ``dataclasses.replace`` works."""

    def __init__(
        self,
        actions: Any,
        poses: Any,
        cost: float = 0.0,
        info: PlanInfo | None = None,
        score: Score | None = None,
    ) -> None:
        super().__init__(actions=actions, poses=poses, cost=cost, info=PlanInfo() if info is None else info)
        self.__dict__["_score"] = score

    @property  # type: ignore[override]
    def cost(self) -> float:
        s = self.__dict__.get("_score")
        if s is not None:
            self.__dict__["_cost"] = min(float(s.result().total[0]), 10 * INFEASIBLE_COST)
            self.__dict__["_score"] = None
        return self.__dict__["_cost"]

    @cost.setter
    def cost(self, value: float) -> None:
        self.__dict__["_cost"], self.__dict__["_score"] = float(value), None

    def __reduce__(self) -> tuple:
        info = self.info
        if isinstance(info, _ScoredInfo):
            info = _plain_info(info._fields())
        return _plain_plan, (self.actions, self.poses, self.cost, info)


def _plain_plan(actions: np.ndarray, poses: np.ndarray, cost: float, info: PlanInfo) -> Plan:
    return Plan(actions=actions, poses=poses, cost=cost, info=info)
