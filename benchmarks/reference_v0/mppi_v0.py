"""Frozen reference (commit 67187f5) of planners/mppi.py.

Model Predictive Path Integral control (MPPI), the whole algorithm in one file.

One iteration (Williams et al. 2017, "Information theoretic MPC", algorithm 2; as in pytorch_mppi):

1. sample noise eps (K, H, 2) ~ N(0, diag(sigma^2)) -- white, or smooth (below);
2. perturb the nominal plan U (H, 2) and clamp to the action bounds: V = clip(U + eps, -1, 1);
   eps_c = V - U is the CLAMPED perturbation;
3. roll the K sequences V out through the dynamics and score them: S_k = cost(rollout_k);
4. add the importance-sampling (control) term  lambda * sum_h U_h^T Sigma^-1 eps_c_{k,h};
5. weights w = softmax(-(S - min S) / lambda) (log-sum-exp form, so any finite costs give finite
   weights); effective sample size ESS = 1 / sum w^2;
6. U <- clip(U + sum_k w_k eps_c_k, -1, 1).

Why the clamped perturbation in steps 4 and 6: the dynamics only ever saw V = U + eps_c. Using the
raw eps would (a) charge/credit a sample for noise that had no effect on its trajectory, and (b) move
U by noise the cost never evaluated, biasing U towards (and past) the bounds whenever samples saturate.
With eps_c the update is a weighted mean of sequences that were actually rolled out, so it stays
inside the bounds by convexity.

Smooth noise (``noise="smooth"``): a first-order low-pass (AR(1)) filter along the horizon,
eps_h = a * eps_{h-1} + sqrt(1 - a^2) * w_h, w_h ~ N(0, sigma^2), with a = ``smoothing``. Its
marginal per-step variance is exactly sigma^2 (so ``sigma`` means the same in both modes); successive
steps are correlated by a, which gives the low-frequency steering/throttle sweeps a car can follow
instead of per-step chatter. The control term keeps the per-step diagonal Sigma (the usual
approximation, also made by pytorch_mppi's smooth variants).

Warm start: before each solve the previous plan is shifted one step (the last action repeated).
Sample 0 is the nominal plan itself (zero noise) when ``include_nominal``, so the best sample is never
worse than doing what was planned. Optional ``time_budget`` (s): iterations stop when the next would
overrun it; the plan after the last finished iteration is returned. All randomness comes from a
``torch.Generator`` on the planner's device seeded with ``seed`` (and re-seeded by ``reset()``), so the
same seed gives the same plans.

:class:`MPPI` is the sampler/optimiser over any ``evaluate(actions (K, H, 2)) -> (cost (K,),
infeasible (K,) bool)``; :class:`MPPIPlanner` binds it to a :class:`vertiplan.dynamics.Dynamics`,
the cost terms (:mod:`vertiplan.costs`) and a map, and answers ``plan(state, goal) -> Plan``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from benchmarks.reference_v0.costs_v0 import (
    INFEASIBLE_COST,
    CostContext,
    CostFunction,
    CostResult,
    CostTerm,
    summarize,
)
from vertiplan.dynamics import Dynamics
from vertiplan.frames import LocalFrame
from vertiplan.planning import MPPISettings
from vertiplan.safety import safe_stop, unactionable
from vertiplan.terrain import MapGrid
from vertiplan.types import DT, ElevationMap, Goal, Plan, PlanInfo, PlanTimings, RobotSpec, State


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@dataclass
class Evaluation:
    """What ``evaluate`` returns for one batch: ``cost`` (K,), ``infeasible`` (K,) bool, and any
    ``payload`` the caller wants back for the last iteration (e.g. poses and per-term costs)."""

    cost: Tensor
    infeasible: Tensor
    payload: Any = None


@dataclass
class MPPIResult:
    """``U`` (H, 2) the optimised plan; ``best_actions`` (H, 2) / ``best_cost`` the lowest-cost
    feasible sample seen (None if none was feasible); ``last`` the last iteration's Evaluation,
    ``samples`` its (K, H, 2) actions and ``weights`` (K,); ``ess``; ``iterations`` run;
    ``any_feasible``; ``seconds`` (total, evaluate)."""

    U: Tensor
    best_actions: Tensor | None
    best_cost: float
    last: Evaluation
    samples: Tensor
    weights: Tensor
    ess: float
    iterations: int
    any_feasible: bool
    seconds: dict[str, float] = field(default_factory=dict)


class MPPI:
    """The MPPI optimiser (module docstring), configured by an :class:`MPPISettings` in ``settings``
    (checked on every assignment, so ``opt.settings.K = 512`` takes effect at the next solve).

    Args:
        settings: the settings (default: ``MPPISettings()``); ``**overrides`` replace single fields,
            e.g. ``MPPI(K=64, H=10)``.
        seed, device: the generator's seed and the device everything runs on.
    """

    def __init__(
        self,
        settings: MPPISettings | None = None,
        *,
        seed: int = 0,
        device: str | torch.device = "cpu",
        **overrides: Any,
    ) -> None:
        self.device = torch.device(device)
        self.settings = (settings or MPPISettings()).replace(**overrides)
        self.seed = int(seed)
        self.generator = torch.Generator(device=self.device)
        self.reset()

    def reset(self) -> None:
        """Forget the plan (U = 0, i.e. stopped) and re-seed the generator."""
        self.U = torch.zeros(self.settings.H, 2, device=self.device)
        self.generator.manual_seed(self.seed)
        self.solves = 0
        self.rejected_updates = 0

    def shift(self) -> None:
        """Warm start: drop the executed first action, repeat the last one."""
        self.U = torch.cat([self.U[1:], self.U[-1:]], 0)

    def _fit_horizon(self) -> None:
        # H may change at run time: truncate, or extend by repeating the last action.
        H = self.settings.H
        if self.U.shape[0] > H:
            self.U = self.U[:H]
        elif self.U.shape[0] < H:
            self.U = torch.cat([self.U, self.U[-1:].expand(H - self.U.shape[0], 2)], 0)

    def _sigma(self) -> Tensor:
        return torch.tensor(self.settings.sigma, dtype=torch.float32, device=self.device)

    def sample_noise(self) -> Tensor:
        """(K, H, 2) noise with per-step std ``sigma`` (white or AR(1)-smoothed along H)."""
        s = self.settings
        w = torch.randn(s.K, s.H, 2, generator=self.generator, device=self.device)
        if s.noise == "smooth" and s.smoothing > 0 and s.H > 1:
            a = s.smoothing
            b = math.sqrt(1.0 - a * a)
            out = torch.empty_like(w)
            out[:, 0] = w[:, 0]
            for h in range(1, s.H):  # H is short (10-50); K is vectorised
                out[:, h] = a * out[:, h - 1] + b * w[:, h]
            w = out
        return w * self._sigma()

    def optimize(self, evaluate: Callable[[Tensor], Evaluation]) -> MPPIResult:
        """Run the iterations on the current nominal plan ``self.U`` and update it in place."""
        s = self.settings
        self._fit_horizon()
        if not bool(torch.isfinite(self.U).all()):  # e.g. assigned by hand: start over from standing still
            self.U = torch.zeros(s.H, 2, device=self.device)
        t_start = time.perf_counter()
        t_eval = 0.0
        lam = s.temperature
        inv_var = 1.0 / self._sigma() ** 2
        best_actions, best_cost = None, math.inf
        last = None
        it = 0
        while it < s.iterations:
            if it > 0 and s.time_budget is not None:
                per_iter = (time.perf_counter() - t_start) / it
                if time.perf_counter() - t_start + per_iter > s.time_budget:
                    break
            eps = self.sample_noise()
            if s.include_nominal:
                eps[0] = 0.0
            V = (self.U + eps).clamp(-1.0, 1.0)
            eps_c = V - self.U  # the clamped perturbation (module docstring)
            _sync(self.device)
            t0 = time.perf_counter()
            ev = evaluate(V)
            _sync(self.device)
            t_eval += time.perf_counter() - t0
            # Guard: a NaN/inf cost never reaches the weights (treated as the worst finite cost).
            S = torch.nan_to_num(ev.cost.to(torch.float32), nan=1e30, posinf=1e30, neginf=-1e30).clamp(
                -1e30, 1e30
            )
            feasible = ~ev.infeasible
            if bool(feasible.any()):
                k = int(torch.where(feasible, S, torch.full_like(S, math.inf)).argmin())
                if float(S[k]) < best_cost:
                    best_cost, best_actions = float(S[k]), V[k].clone()
            # importance-sampling (control-cost) term, scaled by gamma = control_cost (Nav2's "gamma")
            control = s.control_cost * lam * (eps_c * (self.U * inv_var)).sum((1, 2))
            total = S + control
            weights = torch.softmax(-(total - total.min()) / lam, 0)  # log-sum-exp stable
            U_new = (self.U + (weights[:, None, None] * eps_c).sum(0)).clamp(-1.0, 1.0)
            if bool(torch.isfinite(U_new).all()):
                self.U = U_new
            else:  # never keep a non-finite nominal plan: the next solve must start from a usable one
                weights = torch.full_like(S, 1.0 / S.shape[0])
                self.rejected_updates += 1
            last, samples, last_w = ev, V, weights
            it += 1
        self.solves += 1
        ess = float(1.0 / (last_w.double() ** 2).sum())
        return MPPIResult(
            U=self.U,
            best_actions=best_actions,
            best_cost=best_cost,
            last=last,
            samples=samples,
            weights=last_w,
            ess=ess,
            iterations=it,
            any_feasible=best_actions is not None,
            seconds={"total": time.perf_counter() - t_start, "evaluate": t_eval},
        )


class MPPIPlanner:
    """MPPI over a Dynamics and cost terms on a map: a :class:`vertiplan.planning.Planner`.

    Args:
        dynamics: any :class:`vertiplan.dynamics.Dynamics` (``rollout(state, actions, map)``).
        costs: a :class:`vertiplan.costs.CostFunction` or a list of cost terms (default: the shared set).
        map: the ElevationMap to plan on (or set later with :meth:`set_map`).
        settings: the :class:`MPPISettings` (default ``MPPISettings()``); ``**overrides`` replace
            single fields (``K=64, return_rollouts=True``). ``self.mppi`` is the live settings object:
            ``planner.mppi.H = 10`` applies from the next solve.
        robot: geometry the costs use (default V4W).
        seed: seeds the sampling (``reset(seed)`` re-seeds). device: default ``dynamics.device``.
        name: the planner's name (default ``"<dynamics.name>-mppi"``).

    ``Plan.info`` (:class:`vertiplan.PlanInfo`): ``costs`` / ``mean_costs`` per term, ``infeasible``
    and ``reason`` (the plan is then the safe action, stop), ``fallback`` ("best_sample" when the
    optimised plan was infeasible but a sample was not), ``ess``, ``iterations``, ``n_infeasible``,
    ``settings`` (a copy), ``seconds`` (total, dynamics, costs, other) and, with
    ``settings.return_rollouts``, the top ``n_rollouts`` rollouts, their costs and actions.
    """

    def __init__(
        self,
        dynamics: Dynamics,
        costs: CostFunction | Iterable[CostTerm] | None = None,
        map: ElevationMap | None = None,
        *,
        settings: MPPISettings | None = None,
        robot: RobotSpec | None = None,
        seed: int = 0,
        device: str | torch.device | None = None,
        name: str | None = None,
        **overrides: Any,
    ) -> None:
        if not isinstance(dynamics, Dynamics):
            raise ValueError(
                "dynamics must be a vertiplan.dynamics.Dynamics (name, device, "
                f"rollout(state, actions, map)), got {type(dynamics).__name__}"
            )
        self.dynamics = dynamics
        self.costs = costs if isinstance(costs, CostFunction) else CostFunction(costs)
        self.robot = robot or RobotSpec.v4w()
        self.optimizer = MPPI(
            settings, seed=seed, device=dynamics.device if device is None else device, **overrides
        )
        self.device = self.optimizer.device
        self.name = name or f"{dynamics.name}-mppi"
        self.map: ElevationMap | None = None
        if map is not None:
            self.set_map(map)

    @property
    def mppi(self) -> MPPISettings:
        """The live :class:`MPPISettings` (checked on assignment; used from the next solve)."""
        return self.optimizer.settings

    @mppi.setter
    def mppi(self, settings: MPPISettings) -> None:
        if not isinstance(settings, MPPISettings):
            raise ValueError(f"mppi must be an MPPISettings, got {type(settings).__name__}")
        self.optimizer.settings = settings

    # --- Planner protocol ----------------------------------------------------------------------
    def set_map(self, m: ElevationMap) -> None:
        """Plan on ``m`` from now on (the map grid for the costs is built once here).

        Planning runs in the map's local frame (:mod:`vertiplan.frames`: offsets from the map origin,
        taken in float64), so plans do not depend on where the map sits (UTM / odometry frames)."""
        if not isinstance(m, ElevationMap):
            raise ValueError(f"map must be a vertiplan.ElevationMap, got {type(m).__name__}")
        self.map = m
        self._frame = LocalFrame.of_map(m)
        self._local_map = self._frame.map(m)
        self._grid = MapGrid.from_map(self._local_map, device=self.device)

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode: forget the warm start, re-seed (with ``seed`` if given)."""
        if seed is not None:
            self.optimizer.seed = int(seed)
        self.optimizer.reset()

    def plan(self, state: State, goal: Goal) -> Plan:
        """One MPPI solve from ``state`` towards ``goal`` -> Plan (actions (H, 2), poses (H, 6))."""
        if self.map is None:
            raise ValueError("MPPIPlanner has no map: pass map= or call set_map(m) first")
        if not isinstance(state, State):
            raise ValueError(f"state must be a vertiplan.State, got {type(state).__name__}")
        if not isinstance(goal, Goal):
            raise ValueError(f"goal must be a vertiplan.Goal, got {type(goal).__name__}")
        opt = self.optimizer
        bad = unactionable(state, self.map)
        if bad is not None:  # off the map / rolled over / beyond float32: the shared safety rule
            opt.U = torch.zeros(opt.settings.H, 2, device=self.device)  # restart from standing still
            return safe_stop(state, opt.settings.H, *bad, planner=self.name, dynamics=self.dynamics.name)
        t0 = time.perf_counter()
        frame = self._frame
        state, goal = frame.state(state), frame.goal(goal)  # everything below is in the local frame
        evaluate = _Evaluator(self, state, goal)
        with torch.inference_mode():
            if opt.solves > 0:
                opt.shift()
            r = opt.optimize(evaluate)
            # Score the optimised plan itself (one more rollout, K = 1).
            chosen = _Chosen.of(r.U.clone(), evaluate(r.U.clone()[None]))
            info = PlanInfo(planner=self.name, dynamics=self.dynamics.name)
            if bool(chosen.res.infeasible[0]):
                chosen = self._recover(state, r, chosen, evaluate, info)
        last_poses, last_res = r.last.payload
        info.costs, info.mean_costs = summarize(chosen.res, 0), summarize(last_res)
        info.n_infeasible = int(last_res.infeasible.sum())
        info.ess, info.iterations, info.settings = r.ess, r.iterations, opt.settings.replace()
        if opt.settings.return_rollouts:
            self._attach_rollouts(info, r, last_poses, last_res, frame)
        total = time.perf_counter() - t0
        dyn_s, cost_s = evaluate.seconds["dynamics"], evaluate.seconds["costs"]
        info.seconds = PlanTimings(
            total=total, dynamics=dyn_s, costs=cost_s, other=max(0.0, total - dyn_s - cost_s)
        )
        a = chosen.actions.float().cpu().numpy().astype(np.float64)
        p = chosen.poses.float().cpu().numpy().astype(np.float64)
        if not (np.isfinite(a).all() and np.isfinite(p).all()):  # defensive: never hand out NaN
            a = np.zeros_like(a)
            p = np.repeat(state.pose[None], a.shape[0], 0)
            info.infeasible, info.reason = True, "non-finite plan replaced by the safe action (stop)"
        p = frame.poses_to_world(p)
        return Plan(actions=a, poses=p, cost=min(chosen.cost, 10 * INFEASIBLE_COST), info=info)

    # --- helpers ---------------------------------------------------------------------------------
    def _recover(
        self, state: State, r: MPPIResult, rejected: _Chosen, evaluate: _Evaluator, info: PlanInfo
    ) -> _Chosen:
        """The optimised plan is infeasible: the best feasible sample, else the safe action (stop)."""
        opt = self.optimizer
        if r.any_feasible:
            # The weighted mean of good samples can still be bad (e.g. two ways round a rock
            # averaged into the rock): fall back to the best sample actually rolled out.
            b = r.best_actions[None]
            chosen = _Chosen.of(b[0], evaluate(b))
            opt.U = b[0].clone()
            info.fallback = "best_sample"
            info.reason = f"optimised plan infeasible ({_why(rejected.res, 0)}); returned the best sample"
            return chosen
        info.infeasible = True
        last_res: CostResult = r.last.payload[1]
        counts = {k: int(v.sum()) for k, v in last_res.reasons.items()}
        info.reason = (
            f"all {opt.settings.K} samples infeasible in all {r.iterations} iteration(s): "
            + ", ".join(f"{k} {n}" for k, n in counts.items())
            + "; returned the safe action (stop)"
        )
        H = opt.settings.H
        stop = torch.zeros(H, 2, device=self.device)
        opt.U = stop.clone()  # next solve starts from standing still
        pose = torch.as_tensor(state.pose, dtype=torch.float32, device=self.device).expand(H, 6)
        # the rejected plan's terms stay in info.costs: they say why it was rejected
        return _Chosen(actions=stop, poses=pose, cost=rejected.cost, res=rejected.res)

    def _attach_rollouts(
        self, info: PlanInfo, r: MPPIResult, poses: Tensor, res: CostResult, frame: LocalFrame
    ) -> None:
        k_all = res.total.shape[0]
        n = self.mppi.n_rollouts
        order = torch.argsort(res.total)[: k_all if n is None else min(n, k_all)]
        # back to the world frame; float64 there, float32 in a frame far from 0 would round them
        info.rollouts = frame.poses_to_world(poses[order].float().cpu().numpy())
        info.rollout_costs = res.total[order].float().cpu().numpy()
        info.rollout_actions = r.samples[order].float().cpu().numpy()


@dataclass
class _Chosen:
    """The plan handed out: ``actions`` (H, 2), ``poses`` (H, 6), ``cost`` and the cost result
    (batch of one) whose terms go into ``PlanInfo.costs``."""

    actions: Tensor
    poses: Tensor
    cost: float
    res: CostResult

    @classmethod
    def of(cls, actions: Tensor, ev: Evaluation) -> _Chosen:
        poses, res = ev.payload
        return cls(actions=actions, poses=poses[0], cost=float(res.total[0]), res=res)


class _Evaluator:
    """``evaluate(V (K, H, 2)) -> Evaluation`` for one solve: rollout + costs, timing both."""

    def __init__(self, planner: MPPIPlanner, state: State, goal: Goal) -> None:
        self.planner, self.state = planner, state
        self.ctx = CostContext(
            goal=goal,
            map=planner._grid,
            state=state,
            robot=planner.robot,
            dt=DT,
            device=planner.device,
            bounds=planner._local_map.bounds,
        )
        self.seconds = {"dynamics": 0.0, "costs": 0.0}

    def _rollout(self, actions: Tensor) -> Tensor:
        pl = self.planner
        with torch.inference_mode():
            poses = pl.dynamics.rollout(self.state, actions.to(pl.dynamics.device), pl._local_map)
        if not isinstance(poses, Tensor) or tuple(poses.shape) != (*actions.shape[:2], 6):
            got = tuple(poses.shape) if isinstance(poses, Tensor) else type(poses).__name__
            raise ValueError(f"dynamics {pl.dynamics.name} returned {got}, expected (K, H, 6)")
        return poses.to(pl.device, torch.float32)

    def __call__(self, V: Tensor) -> Evaluation:
        dev = self.planner.device
        ta = time.perf_counter()
        poses = self._rollout(V)
        _sync(dev)
        tb = time.perf_counter()
        with torch.inference_mode():
            res = self.planner.costs(poses, V, self.ctx)
        _sync(dev)
        self.seconds["dynamics"] += tb - ta
        self.seconds["costs"] += time.perf_counter() - tb
        return Evaluation(cost=res.total, infeasible=res.infeasible, payload=(poses, res))


def _why(res: CostResult, i: int) -> str:
    bad = [k for k, v in res.reasons.items() if bool(v[i])]
    return ", ".join(bad) or "cost"
