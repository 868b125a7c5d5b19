"""Model Predictive Path Integral control (MPPI), the whole algorithm in one file.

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
The support pieces live beside this file: the noise and the stalled robot's widened search in
:mod:`vertiplan.planners.mppi_sampling`, the rollout + scoring of the samples and the chosen plan's
score (read when first asked for) in :mod:`vertiplan.planners.mppi_scoring`.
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

from vertiplan.checks import check_goal, check_map, check_state, check_type, resolve_robot
from vertiplan.costs import INFEASIBLE_COST, CostContext, CostFunction, CostResult, CostTerm, summarize
from vertiplan.dynamics import Dynamics
from vertiplan.frames import LocalFrame
from vertiplan.navigation import NavigationField, navigation_field, no_route
from vertiplan.planners.mppi_sampling import (
    PRIMITIVES,
    STALL_PROGRESS,
    STALL_REROUTE,
    STALL_SECONDS,
    STALL_WIDEN,
    StallMonitor,
    blocked_disc,
    primitive_actions,
    route_to_go,
    sample_noise,
)
from vertiplan.planners.mppi_scoring import (
    Chosen,
    Evaluation,
    Evaluator,
    Score,
    deferred_info,
    deferred_plan,
    rejected_by,
    sync_device,
)
from vertiplan.planning import MPPISettings
from vertiplan.safety import safe_stop, unactionable
from vertiplan.terrain import MapGrid
from vertiplan.types import DT, ElevationMap, Goal, Plan, PlanInfo, PlanTimings, RobotSpec, State

__all__ = [
    "MPPI",
    "MPPIPlanner",
    "MPPIResult",
    "Evaluation",
    "STALL_SECONDS",
    "STALL_PROGRESS",
    "STALL_WIDEN",
    "STALL_REROUTE",
    "PRIMITIVES",
]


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

    def _sigma(self, widen: float = 1.0) -> Tensor:
        sigma = self.settings.sigma if widen == 1.0 else tuple(widen * v for v in self.settings.sigma)
        return torch.tensor(sigma, dtype=torch.float32, device=self.device)

    def sample_noise(self, widen: float = 1.0) -> Tensor:
        """(K, H, 2) noise with per-step std ``widen * sigma`` (white or AR(1)-smoothed along H)."""
        return sample_noise(self.settings, self._sigma(widen), self.generator)

    def optimize(
        self, evaluate: Callable[[Tensor], Evaluation], widen: float = 1.0, extra: Tensor | None = None
    ) -> MPPIResult:
        """Run the iterations on the current nominal plan ``self.U`` and update it in place.

        ``widen`` scales ``sigma`` for this solve (noise and control term alike); ``extra`` (M, H, 2)
        fixed action sequences (e.g. reverse / full-lock primitives) replace the last M samples of
        every iteration, weighted like any other sample (their perturbation is ``extra - U``)."""
        s = self.settings
        self._fit_horizon()
        if not bool(torch.isfinite(self.U).all()):  # e.g. assigned by hand: start over from standing still
            self.U = torch.zeros(s.H, 2, device=self.device)
        t_start = time.perf_counter()
        t_eval = 0.0
        lam = s.temperature
        inv_var = 1.0 / self._sigma(widen) ** 2
        if extra is not None and not 0 < extra.shape[0] < s.K - int(s.include_nominal):
            extra = None  # no room beside the nominal and at least one random sample
        best_actions, best_cost = None, math.inf
        last = None
        it = 0
        while it < s.iterations:
            if it > 0 and s.time_budget is not None:
                per_iter = (time.perf_counter() - t_start) / it
                if time.perf_counter() - t_start + per_iter > s.time_budget:
                    break
            eps = self.sample_noise(widen)
            if s.include_nominal:
                eps[0] = 0.0
            V = (self.U + eps).clamp(-1.0, 1.0)
            if extra is not None:
                V[-extra.shape[0] :] = extra.to(V)
            eps_c = V - self.U  # the clamped perturbation (module docstring)
            sync_device(self.device)
            t0 = time.perf_counter()
            ev = evaluate(V)
            sync_device(self.device)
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

    The chosen plan is rolled out and checked by the terms that can reject it
    (:meth:`CostFunction.feasibility`) during the solve; ``Plan.cost``, ``info.costs`` and
    ``info.mean_costs`` are computed when first read (the same values as scoring at once, from the
    terms as they were at plan time), so a caller that only applies the actions does not pay for
    them. ``seconds`` covers the solve, not that later scoring.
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
        protocol = "vertiplan.dynamics.Dynamics (name, device, rollout(state, actions, map))"
        check_type(dynamics, Dynamics, "dynamics", what=protocol)
        self.dynamics = dynamics
        self.costs = costs if isinstance(costs, CostFunction) else CostFunction(costs)
        self.robot = resolve_robot(robot)
        self.optimizer = MPPI(
            settings, seed=seed, device=dynamics.device if device is None else device, **overrides
        )
        self.device = self.optimizer.device
        self.name = name or f"{dynamics.name}-mppi"
        self._stall = StallMonitor()
        self._blocked: list[tuple[float, float, float]] = []  # world (x, y, r) m, this episode's
        self.map: ElevationMap | None = None
        if map is not None:
            self.set_map(map)

    @property
    def blocked(self) -> tuple[tuple[float, float, float], ...]:
        """World discs (x, y, radius) m this episode's stalls blocked in the navigation field (the
        robot could not pass them); cleared by :meth:`reset`."""
        return tuple(self._blocked)

    @property
    def mppi(self) -> MPPISettings:
        """The live :class:`MPPISettings` (checked on assignment; used from the next solve)."""
        return self.optimizer.settings

    @mppi.setter
    def mppi(self, settings: MPPISettings) -> None:
        check_type(settings, MPPISettings, "mppi")
        self.optimizer.settings = settings

    # --- Planner protocol ----------------------------------------------------------------------
    def set_map(self, m: ElevationMap) -> None:
        """Plan on ``m`` from now on (the map grid for the costs is built once here).

        Planning runs in the map's local frame (:mod:`vertiplan.frames`: offsets from the map origin,
        taken in float64), so plans do not depend on where the map sits (UTM / odometry frames)."""
        check_map(m)
        self.map = m
        self._frame = LocalFrame.of_map(m)
        self._local_map = self._frame.map(m)
        self._grid = MapGrid.from_map(self._local_map, device=self.device)

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode: forget the warm start, re-seed (with ``seed`` if given)."""
        if seed is not None:
            self.optimizer.seed = int(seed)
        self.optimizer.reset()
        self._stall.reset()
        self._blocked.clear()

    def plan(self, state: State, goal: Goal, *, to_go: float | None = None) -> Plan:
        """One MPPI solve from ``state`` towards ``goal`` -> Plan (actions (H, 2), poses (H, 6)).

        ``to_go`` (m): the distance still to go that the stall monitor watches; default the route
        (or straight-line) distance to ``goal``. A tracker whose ``goal`` is a carrot moving ahead
        of the robot passes its remaining path length (the carrot's distance never shrinks)."""
        if self.map is None:
            raise ValueError("MPPIPlanner has no map: pass map= or call set_map(m) first")
        check_state(state)
        check_goal(goal)
        opt = self.optimizer
        bad = unactionable(state, self.map)
        if bad is not None:  # off the map / rolled over / beyond float32: the shared safety rule
            opt.U = torch.zeros(opt.settings.H, 2, device=self.device)  # restart from standing still
            return safe_stop(state, opt.settings.H, *bad, planner=self.name, dynamics=self.dynamics.name)
        t0 = time.perf_counter()
        frame = self._frame
        state, goal = frame.state(state), frame.goal(goal)  # everything below is in the local frame
        nav = self._navigation(goal) if self.costs.needs_nav else None
        stalled = self._watch(state, goal, nav, to_go)
        rerouted = self._reroute(state, goal, nav)
        if rerouted is not None:
            nav = self._navigation(goal)
        evaluate = self._evaluator(state, goal, nav)
        with torch.inference_mode():
            if opt.solves > 0:
                opt.shift()
            if stalled is None:
                r = opt.optimize(evaluate)
            else:  # wider noise, and fixed primitives among the samples
                extra = primitive_actions(opt.settings.H, self.device)
                r = opt.optimize(evaluate, widen=STALL_WIDEN, extra=extra)
            # The optimised plan itself: one more rollout (K = 1) and the terms that can reject it.
            # Whether it is feasible decides what is returned; its other terms only fill Plan.cost
            # and PlanInfo.costs, so they are scored when first read (the same numbers, bit for bit).
            # (A CostFunction subclass may score its own way: it is scored at once, as before.)
            U = r.U.clone()[None]
            poses = evaluate.rollout(U)
            later = type(self.costs) is CostFunction
            res = evaluate.feasibility(poses, U) if later else evaluate.score(poses, U)
            deferred = later and not bool(res.infeasible[0])
            if deferred:  # info.costs, info.mean_costs and Plan.cost filled from the results when first read
                score = Score(later=(self.costs.snapshot(), poses, U, evaluate.ctx))
                chosen = Chosen(U[0], poses[0], score)
                info = deferred_info(score, r.last.payload[1], planner=self.name, dynamics=self.dynamics.name)
            else:
                info = PlanInfo(planner=self.name, dynamics=self.dynamics.name)
                chosen = Chosen(U[0], poses[0], Score(result=evaluate.score(poses, U) if later else res))
                if bool(res.infeasible[0]):
                    chosen = self._recover(state, r, chosen, evaluate, info)
        last_poses, last_res = r.last.payload
        if not deferred:
            info.mean_costs = summarize(last_res)
        info.n_infeasible = int(last_res.infeasible.sum())
        if stalled is not None:
            info.search = "widened"
            info.extra["stall"] = {"seconds": round(stalled, 3), "widen": STALL_WIDEN}
        if rerouted is not None:
            info.extra.setdefault("stall", {})["blocked"] = rerouted
        self._flag_navigation(info, nav, state)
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
        if chosen.score.done:
            info.costs = summarize(chosen.score.result(), 0)
            return Plan(actions=a, poses=p, cost=min(chosen.cost, 10 * INFEASIBLE_COST), info=info)
        return deferred_plan(a, p, info, chosen.score)

    # --- helpers ---------------------------------------------------------------------------------
    def _watch(
        self, state: State, goal: Goal, nav: NavigationField | None, to_go: float | None
    ) -> float | None:
        """Feed the stall monitor (``to_go`` m, else the route distance to ``goal``) -> seconds
        stalled, or None (moving, or widening off)."""
        if to_go is not None and not (math.isfinite(to_go) and to_go >= 0):
            raise ValueError(f"to_go must be a finite distance >= 0 m, got {to_go!r}")
        progress = route_to_go(state, goal, nav) if to_go is None else float(to_go)
        stalled = self._stall.update(state.time, progress, 0.5 * goal.tolerance)
        return stalled if self.optimizer.settings.widen_on_stall else None

    def _navigation(self, goal: Goal) -> NavigationField:
        """The local map's navigation field towards (local) ``goal``, with this episode's blocked discs."""
        ox, oy = self._frame.offset
        blocked = tuple((x - ox, y - oy, r) for x, y, r in self._blocked)
        return navigation_field(self._local_map, goal, self.robot, blocked=blocked)

    def _reroute(
        self, state: State, goal: Goal, nav: NavigationField | None
    ) -> tuple[float, float, float] | None:
        """A robot without a new best route distance for :data:`STALL_REROUTE`: block the route
        ahead (-> the world disc (x, y, r) m, else None) and restart the stall clock, since progress
        is measured along the new route from here. Off with ``widen_on_stall``, as the widening."""
        if not self.optimizer.settings.widen_on_stall or nav is None:
            return None
        if self._stall.no_progress_for(state.time) < STALL_REROUTE - 1e-6:
            return None
        x, y, r = blocked_disc(state, nav)
        ox, oy = self._frame.offset
        disc = (round(x + ox, 4), round(y + oy, 4), r)
        self._blocked.append(disc)
        self._stall.reset()
        return disc

    def _evaluator(self, state: State, goal: Goal, nav: NavigationField | None) -> Evaluator:
        """The solve's ``evaluate``: rollouts on the local map, scored in this solve's CostContext."""
        ctx = CostContext(
            nav=nav,
            goal=goal,
            map=self._grid,
            state=state,
            robot=self.robot,
            dt=DT,
            device=self.device,
            bounds=self._local_map.bounds,
        )
        return Evaluator(self.dynamics, self.costs, self._local_map, state, ctx)

    @staticmethod
    def _flag_navigation(info: PlanInfo, nav: NavigationField | None, state: State) -> None:
        """The navigation function's fallback (or no route from here) in ``info.fallback`` / ``reason``."""
        if nav is None:
            return
        if nav.fallback is not None:
            kind, why = nav.fallback, nav.reason
        elif no_route(nav, state.pose[:2]):
            kind = "no_route"
            x, y = state.pose[:2]
            why = (
                f"no traversable route from ({x:.2f}, {y:.2f}) to the goal on this map (nearest cell "
                f"with one {nav.route_gap(state.pose[:2]):.2f} m away): progress through hard cells"
            )
        else:
            return
        info.extra["navigation"] = {"fallback": kind, "reason": why}
        if info.fallback is None:
            info.fallback, info.reason = kind, why
        else:
            info.reason = f"{info.reason}; {why}" if info.reason else why

    def _recover(
        self, state: State, r: MPPIResult, rejected: Chosen, evaluate: Evaluator, info: PlanInfo
    ) -> Chosen:
        """The optimised plan is infeasible: the best feasible sample, else the safe action (stop)."""
        opt = self.optimizer
        if r.any_feasible:
            # The weighted mean of good samples can still be bad (e.g. two ways round a rock
            # averaged into the rock): fall back to the best sample actually rolled out.
            b = r.best_actions[None]
            ev = evaluate(b)
            chosen = Chosen(b[0], ev.payload[0][0], Score(result=ev.payload[1]))
            opt.U = b[0].clone()
            info.fallback = "best_sample"
            by = rejected_by(rejected.score.result(), 0)
            info.reason = f"optimised plan infeasible ({by}); returned the best sample"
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
        return Chosen(actions=stop, poses=pose, score=rejected.score)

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
