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
"""

from __future__ import annotations

import inspect
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from vertiplan.costs import INFEASIBLE_COST, CostContext, CostFunction, CostResult, CostTerm, summarize
from vertiplan.dynamics import Dynamics
from vertiplan.types import DT, ElevationMap, Goal, Plan, RobotSpec, State

NOISE_KINDS = ("gaussian", "smooth")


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
    """The MPPI optimiser (module docstring). Every setting is a plain attribute, changeable at run time.

    Args:
        K: samples per iteration (>= 2). H: horizon steps (>= 1).
        temperature: lambda > 0, in cost units; smaller = greedier (ESS falls).
        sigma: noise std per action dim (throttle, steering), in action units.
        iterations: optimisation iterations per solve (>= 1).
        noise: "gaussian" (white) or "smooth" (AR(1) low-pass, correlation ``smoothing`` in [0, 1)).
        time_budget: seconds per solve, or None; at least one iteration always runs.
        include_nominal: sample 0 is the current plan without noise.
        seed, device: the generator's seed and the device everything runs on.
    """

    def __init__(
        self,
        K: int = 256,
        H: int = 20,
        temperature: float = 0.1,
        sigma: Sequence[float] = (0.4, 0.5),
        iterations: int = 1,
        noise: str = "smooth",
        smoothing: float = 0.6,
        time_budget: float | None = None,
        include_nominal: bool = True,
        control_cost: float = 0.05,
        seed: int = 0,
        device: str | torch.device = "cpu",
    ) -> None:
        self.device = torch.device(device)
        self.K, self.H = int(K), int(H)
        self.temperature = float(temperature)
        self.sigma = torch.as_tensor(sigma, dtype=torch.float32, device=self.device).reshape(-1)
        self.iterations = int(iterations)
        self.noise = str(noise)
        self.smoothing = float(smoothing)
        self.time_budget = None if time_budget is None else float(time_budget)
        self.include_nominal = bool(include_nominal)
        self.control_cost = float(control_cost)
        self.seed = int(seed)
        self.validate()
        self.generator = torch.Generator(device=self.device)
        self.reset()

    def validate(self) -> None:
        """Raise ValueError naming the first bad setting (called before every solve)."""
        if self.K < 2:
            raise ValueError(f"K (samples) must be >= 2, got {self.K}")
        if self.H < 1:
            raise ValueError(f"H (horizon) must be >= 1, got {self.H}")
        if not (math.isfinite(self.temperature) and self.temperature > 0):
            raise ValueError(f"temperature (lambda) must be > 0, got {self.temperature}")
        if (
            self.sigma.shape != (2,)
            or not bool(torch.isfinite(self.sigma).all())
            or bool((self.sigma <= 0).any())
        ):
            raise ValueError(
                f"sigma must be 2 positive numbers (throttle, steering), got {self.sigma.tolist()}"
            )
        if self.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        if self.noise not in NOISE_KINDS:
            raise ValueError(f"noise must be one of {NOISE_KINDS}, got {self.noise!r}")
        if not 0.0 <= self.smoothing < 1.0:
            raise ValueError(f"smoothing must be in [0, 1), got {self.smoothing}")
        if not (math.isfinite(self.control_cost) and self.control_cost >= 0):
            raise ValueError(f"control_cost (gamma) must be finite and >= 0, got {self.control_cost}")
        if self.time_budget is not None and not (math.isfinite(self.time_budget) and self.time_budget > 0):
            raise ValueError(
                f"time_budget must be a positive number of seconds or None, got {self.time_budget}"
            )

    def reset(self) -> None:
        """Forget the plan (U = 0, i.e. stopped) and re-seed the generator."""
        self.U = torch.zeros(self.H, 2, device=self.device)
        self.generator.manual_seed(self.seed)
        self.solves = 0

    def shift(self) -> None:
        """Warm start: drop the executed first action, repeat the last one."""
        self.U = torch.cat([self.U[1:], self.U[-1:]], 0)

    def _fit_horizon(self) -> None:
        # H may change at run time: truncate, or extend by repeating the last action.
        if self.U.shape[0] > self.H:
            self.U = self.U[: self.H]
        elif self.U.shape[0] < self.H:
            self.U = torch.cat([self.U, self.U[-1:].expand(self.H - self.U.shape[0], 2)], 0)

    def sample_noise(self) -> Tensor:
        """(K, H, 2) noise with per-step std ``sigma`` (white or AR(1)-smoothed along H)."""
        w = torch.randn(self.K, self.H, 2, generator=self.generator, device=self.device)
        if self.noise == "smooth" and self.smoothing > 0 and self.H > 1:
            a = self.smoothing
            b = math.sqrt(1.0 - a * a)
            out = torch.empty_like(w)
            out[:, 0] = w[:, 0]
            for h in range(1, self.H):  # H is short (10-50); K is vectorised
                out[:, h] = a * out[:, h - 1] + b * w[:, h]
            w = out
        return w * self.sigma

    def optimize(self, evaluate: Callable[[Tensor], Evaluation]) -> MPPIResult:
        """Run the iterations on the current nominal plan ``self.U`` and update it in place."""
        self.validate()
        self._fit_horizon()
        t_start = time.perf_counter()
        t_eval = 0.0
        lam = self.temperature
        inv_var = 1.0 / self.sigma**2
        best_actions, best_cost = None, math.inf
        last = None
        it = 0
        while it < self.iterations:
            if it > 0 and self.time_budget is not None:
                per_iter = (time.perf_counter() - t_start) / it
                if time.perf_counter() - t_start + per_iter > self.time_budget:
                    break
            eps = self.sample_noise()
            if self.include_nominal:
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
            control = self.control_cost * lam * (eps_c * (self.U * inv_var)).sum((1, 2))
            total = S + control
            weights = torch.softmax(-(total - total.min()) / lam, 0)  # log-sum-exp stable
            self.U = (self.U + (weights[:, None, None] * eps_c).sum(0)).clamp(-1.0, 1.0)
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
    """MPPI over a Dynamics and cost terms on a map: ``plan(state, goal) -> Plan``.

    Args:
        dynamics: any :class:`vertiplan.dynamics.Dynamics` (``rollout(state, actions, map)``).
        costs: a :class:`vertiplan.costs.CostFunction` or a list of cost terms (default: the shared set).
        map: the ElevationMap to plan on (or set later with :meth:`set_map`).
        robot: geometry the costs use (default: ``dynamics.robot`` if it has one, else V4W).
        return_rollouts: put the top-``n_rollouts`` sampled rollouts (by cost; None = all K) of the
            last iteration into ``Plan.info``.
        **mppi: K, H, temperature, sigma, iterations, noise, smoothing, time_budget, include_nominal,
            seed, device (see :class:`MPPI`); ``device`` defaults to ``dynamics.device``.

    ``Plan.info`` keys: "costs" {"plan": {term: value}, "mean": {term: sample mean}} (weighted; "mean"
    over the last iteration's samples; when infeasible, "plan" holds the rejected optimised plan's
    terms, which say why), "infeasible" (bool), "reason" (str, when infeasible or on fallback), "fallback",
    "ess", "iterations", "K", "H", "temperature", "seconds" {"total", "dynamics", "costs", "other"},
    "n_infeasible", and with ``return_rollouts``: "rollouts" (N, H, 6), "rollout_costs" (N,),
    "rollout_actions" (N, H, 2) as float32 numpy arrays, lowest cost first.
    """

    def __init__(
        self,
        dynamics: Dynamics,
        costs: CostFunction | Iterable[CostTerm] | None = None,
        map: ElevationMap | None = None,  # noqa: A002 - public name from the design
        *,
        robot: RobotSpec | None = None,
        return_rollouts: bool = False,
        n_rollouts: int | None = 64,
        **mppi: Any,
    ) -> None:
        if not callable(getattr(dynamics, "rollout", None)):
            raise ValueError(
                f"dynamics must have rollout(state, actions, map), got {type(dynamics).__name__}"
            )
        self.dynamics = dynamics
        self.costs = costs if isinstance(costs, CostFunction) else CostFunction(costs)
        self.robot = robot or getattr(dynamics, "robot", None) or RobotSpec.v4w()
        mppi.setdefault("device", getattr(dynamics, "device", "cpu"))
        unknown = set(mppi) - (set(inspect.signature(MPPI.__init__).parameters) - {"self"})
        if unknown:
            raise ValueError(f"unknown MPPI setting(s) {sorted(unknown)}")
        self.mppi = MPPI(**mppi)
        self.device = self.mppi.device
        self.return_rollouts = bool(return_rollouts)
        self.n_rollouts = None if n_rollouts is None else int(n_rollouts)
        if self.n_rollouts is not None and self.n_rollouts < 1:
            raise ValueError(f"n_rollouts must be >= 1 or None (all), got {n_rollouts}")
        self.name = f"{getattr(dynamics, 'name', 'custom')}-mppi"
        self.map: ElevationMap | None = None
        if map is not None:
            self.set_map(map)

    # --- planner interface -------------------------------------------------------------------
    def set_map(self, m: ElevationMap) -> None:
        """Plan on ``m`` from now on (the map grid for the costs is built once here)."""
        if not isinstance(m, ElevationMap):
            raise ValueError(f"map must be a vertiplan.ElevationMap, got {type(m).__name__}")
        from vertiplan.terrain import MapGrid

        self.map = m
        self._grid = MapGrid.from_map(m, device=self.device)

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode: forget the warm start, re-seed (with ``seed`` if given)."""
        if seed is not None:
            self.mppi.seed = int(seed)
        self.mppi.reset()

    def _rollout(self, state: State, actions: Tensor) -> Tensor:
        dev = getattr(self.dynamics, "device", self.device)
        with torch.inference_mode():
            poses = self.dynamics.rollout(state, actions.to(dev), self.map)
        if not isinstance(poses, Tensor) or tuple(poses.shape) != (*actions.shape[:2], 6):
            got = tuple(poses.shape) if isinstance(poses, Tensor) else type(poses).__name__
            raise ValueError(
                f"dynamics {getattr(self.dynamics, 'name', '?')} returned {got}, expected (K, H, 6)"
            )
        return poses.to(self.device, torch.float32)

    def plan(self, state: State, goal: Goal) -> Plan:
        """One MPPI solve from ``state`` towards ``goal`` -> Plan (actions (H, 2), poses (H, 6))."""
        if self.map is None:
            raise ValueError("MPPIPlanner has no map: pass map= or call set_map(m) first")
        if not isinstance(state, State):
            raise ValueError(f"state must be a vertiplan.State, got {type(state).__name__}")
        if not isinstance(goal, Goal):
            raise ValueError(f"goal must be a vertiplan.Goal, got {type(goal).__name__}")
        t0 = time.perf_counter()
        ctx = CostContext(
            goal=goal,
            map=self._grid,
            state=state,
            robot=self.robot,
            dt=DT,
            device=self.device,
            bounds=self.map.bounds,
        )
        timers = {"dynamics": 0.0, "costs": 0.0}

        def evaluate(V: Tensor) -> Evaluation:
            ta = time.perf_counter()
            poses = self._rollout(state, V)
            _sync(self.device)
            tb = time.perf_counter()
            with torch.inference_mode():
                res = self.costs(poses, V, ctx)
            _sync(self.device)
            timers["dynamics"] += tb - ta
            timers["costs"] += time.perf_counter() - tb
            return Evaluation(cost=res.total, infeasible=res.infeasible, payload=(poses, res))

        with torch.inference_mode():
            if self.mppi.solves > 0:
                self.mppi.shift()
            r = self.mppi.optimize(evaluate)
            # Score the optimised plan itself (one more rollout, K = 1).
            U = r.U.clone()
            final = evaluate(U[None])
            fposes, fres = final.payload
        info: dict[str, Any] = {"infeasible": False, "fallback": None}
        actions, poses, cost, res_idx = U, fposes[0], float(fres.total[0]), (fres, 0)
        if bool(fres.infeasible[0]):
            if r.any_feasible:
                # The weighted mean of good samples can still be bad (e.g. two ways round a rock
                # averaged into the rock): fall back to the best sample actually rolled out.
                b = r.best_actions[None]
                ev = evaluate(b)
                actions, poses, cost, res_idx = b[0], ev.payload[0][0], float(ev.cost[0]), (ev.payload[1], 0)
                self.mppi.U = b[0].clone()
                info["fallback"] = "best_sample"
                info["reason"] = "optimised plan infeasible (" + _why(fres, 0) + "); returned the best sample"
            else:
                info["infeasible"] = True
                last_res: CostResult = r.last.payload[1]
                counts = {k: int(v.sum()) for k, v in last_res.reasons.items()}
                info["reason"] = (
                    f"all {self.mppi.K} samples infeasible in all {r.iterations} iteration(s): "
                    + ", ".join(f"{k} {n}" for k, n in counts.items())
                    + "; returned the safe action (stop)"
                )
                actions = torch.zeros(self.mppi.H, 2, device=self.device)
                poses = torch.as_tensor(state.pose, dtype=torch.float32, device=self.device).expand(
                    self.mppi.H, 6
                )
                self.mppi.U = actions.clone()  # next solve starts from standing still
        last_poses, last_res = r.last.payload
        plan_res, i = res_idx
        info["costs"] = {"plan": summarize(plan_res, i), "mean": summarize(last_res)}
        info["n_infeasible"] = int(last_res.infeasible.sum())
        info.update(
            ess=r.ess,
            iterations=r.iterations,
            K=self.mppi.K,
            H=self.mppi.H,
            temperature=self.mppi.temperature,
            dynamics=getattr(self.dynamics, "name", "?"),
        )
        if self.return_rollouts:
            k_all = last_res.total.shape[0]
            n = k_all if self.n_rollouts is None else min(self.n_rollouts, k_all)
            order = torch.argsort(last_res.total)[:n]
            info["rollouts"] = last_poses[order].float().cpu().numpy()
            info["rollout_costs"] = last_res.total[order].float().cpu().numpy()
            info["rollout_actions"] = r.samples[order].float().cpu().numpy()
        total = time.perf_counter() - t0
        info["seconds"] = {
            "total": total,
            "dynamics": timers["dynamics"],
            "costs": timers["costs"],
            "other": max(0.0, total - timers["dynamics"] - timers["costs"]),
        }
        a = actions.float().cpu().numpy().astype(np.float64)
        p = poses.float().cpu().numpy().astype(np.float64)
        if not (np.isfinite(a).all() and np.isfinite(p).all()):  # defensive: never hand out NaN
            a = np.zeros_like(a)
            p = np.repeat(state.pose[None], a.shape[0], 0)
            info.update(infeasible=True, reason="non-finite plan replaced by the safe action (stop)")
        return Plan(actions=a, poses=p, cost=min(cost, 10 * INFEASIBLE_COST), info=info)


def _why(res: CostResult, i: int) -> str:
    bad = [k for k, v in res.reasons.items() if bool(v[i])]
    return ", ".join(bad) or "cost"
