"""CasADi NMPC tracker of a global path (the ``ompl-nmpc`` pipeline's local layer).

Model: the planar kinematic bicycle of :mod:`vertiplan.models.kinematic` (chassis-centre reference
point, slip angle beta = atan(tan(delta) / 2)), action u = (throttle, steering) in the action
bounds, v = throttle x max_speed, delta = steering x max_steer; multiple shooting over H steps of
dt = 0.1 s (one RK-free exact-arc step per interval, smooth in u).

Cost over the horizon (k = 1..H):
    w_track |xy_k - ref_k|^2 + w_yaw (1 - cos(yaw_k - ref_yaw_k))
  + w_terrain * T(xy_k)                        T = blurred, finite traversability cost (bspline)
  + w_rate |u_k - u_{k-1}|^2 (u_0 measured from the last applied command) + w_steer steer_k^2
  + terminal: w_terminal |xy_H - ref_H|^2
where ref_k = the path point at s0 + k * v_ref * dt (s0 = the robot's projection, v_ref =
``speed``), and T is :meth:`vertiplan.traversability.TraversabilityMap.smooth_cost` (hard cells set
to a finite value, then Gaussian-blurred: a gradient-based solver needs a smooth, finite field), as a
CasADi bspline interpolant. Solved by IPOPT, warm-started from the previous solution shifted one
step (primal and the multipliers), a capped iteration count; the NLP is built once per map.
"""

from __future__ import annotations

import math
import time
from typing import Any

import casadi as ca
import numpy as np

from vertiplan.planners.global_planner import GlobalPlanner
from vertiplan.planners.trackers import GlobalTracker
from vertiplan.types import DT, ElevationMap, Goal, Plan, PlanInfo, PlanTimings, RobotSpec, State

__all__ = ["NMPCTracker"]


class NMPCTracker(GlobalTracker):
    """Bicycle-model NMPC (CasADi + IPOPT) tracking the global path (module docstring).

    Args:
        H: horizon steps. speed: reference speed along the path, m/s.
        w_track, w_yaw, w_terrain, w_rate, w_steer, w_terminal: cost weights.
        throttle_bounds, steering_bounds: action bounds (within [-1, 1]).
        max_iter: IPOPT iteration cap per solve. terrain_sigma: blur of the terrain penalty, m.
    """

    name = "ompl-nmpc"

    def __init__(
        self,
        map: ElevationMap | None = None,  # noqa: A002
        *,
        H: int = 20,
        speed: float = 0.5,
        w_track: float = 10.0,
        w_yaw: float = 1.0,
        w_terrain: float = 0.3,
        w_rate: float = 2.0,
        w_steer: float = 0.05,
        w_terminal: float = 20.0,
        throttle_bounds: tuple[float, float] = (0.0, 1.0),
        steering_bounds: tuple[float, float] = (-1.0, 1.0),
        max_iter: int = 30,
        terrain_sigma: float = 0.06,
        robot: RobotSpec | None = None,
        seed: int = 0,
        global_planner: GlobalPlanner | None = None,
        global_kwargs: dict[str, Any] | None = None,
        replan_distance: float = 0.35,
        lookahead: float = 0.6,
    ) -> None:
        self.H = int(H)
        if self.H < 2:
            raise ValueError(f"H must be >= 2, got {H}")
        for name, b in (("throttle_bounds", throttle_bounds), ("steering_bounds", steering_bounds)):
            lo, hi = float(b[0]), float(b[1])
            if not (-1.0 <= lo < hi <= 1.0):
                raise ValueError(f"{name} must satisfy -1 <= low < high <= 1, got {b!r}")
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be a positive number of m/s, got {speed!r}")
        self.speed = float(speed)
        self.weights = dict(
            track=float(w_track),
            yaw=float(w_yaw),
            terrain=float(w_terrain),
            rate=float(w_rate),
            steer=float(w_steer),
            terminal=float(w_terminal),
        )
        self.u_lo = np.array([throttle_bounds[0], steering_bounds[0]], dtype=np.float64)
        self.u_hi = np.array([throttle_bounds[1], steering_bounds[1]], dtype=np.float64)
        self.max_iter = int(max_iter)
        self.terrain_sigma = float(terrain_sigma)
        self._solver = None
        self._warm: dict[str, np.ndarray] | None = None
        super().__init__(
            map,
            robot=robot,
            seed=seed,
            global_planner=global_planner,
            global_kwargs=global_kwargs,
            replan_distance=replan_distance,
            lookahead=lookahead,
        )

    # --- NLP --------------------------------------------------------------------------------
    def _set_local_map(self, m: ElevationMap) -> None:
        self._solver = None  # rebuilt lazily with the new terrain field
        self._warm = None

    def _reset_local(self, seed: int | None) -> None:
        self._warm = None

    def _build(self) -> None:
        tm = self.global_planner.trav
        field = tm.smooth_cost(self.terrain_sigma)
        xs, ys = tm.centres()
        terrain = ca.interpolant(
            "terrain", "bspline", [xs.tolist(), ys.tolist()], field.ravel(order="F").tolist()
        )
        H, r = self.H, self.robot
        X = ca.SX.sym("X", 3, H + 1)
        U = ca.SX.sym("U", 2, H)
        P = ca.SX.sym("P", 3 + 3 * H + 2)  # x0 (3), ref (3 x H), previous action (2)
        x0 = P[0:3]
        ref = ca.reshape(P[3 : 3 + 3 * H], 3, H)
        u_prev = P[3 + 3 * H :]
        w = self.weights
        g = [X[:, 0] - x0]
        J = 0
        for k in range(H):
            v = U[0, k] * r.max_speed
            tan_d = ca.tan(U[1, k] * r.max_steer)
            beta = ca.atan(0.5 * tan_d)
            omega = v * tan_d / r.wheelbase
            yaw = X[2, k]
            # midpoint heading: the exact-arc step of the kinematic model to second order
            heading = yaw + beta + 0.5 * omega * DT
            nxt = ca.vertcat(
                X[0, k] + v / ca.cos(beta) * DT * ca.cos(heading),
                X[1, k] + v / ca.cos(beta) * DT * ca.sin(heading),
                yaw + omega * DT,
            )
            g.append(X[:, k + 1] - nxt)
            e = X[0:2, k + 1] - ref[0:2, k]
            J += w["track"] * ca.dot(e, e) + w["yaw"] * (1 - ca.cos(X[2, k + 1] - ref[2, k]))
            J += w["terrain"] * terrain(ca.vertcat(X[0, k + 1], X[1, k + 1]))
            du = U[:, k] - (u_prev if k == 0 else U[:, k - 1])
            J += w["rate"] * ca.dot(du, du) + w["steer"] * U[1, k] ** 2
        eT = X[0:2, H] - ref[0:2, H - 1]
        J += w["terminal"] * ca.dot(eT, eT)
        z = ca.vertcat(ca.reshape(X, -1, 1), ca.reshape(U, -1, 1))
        nlp = {"x": z, "f": J, "g": ca.vertcat(*g), "p": P}
        opts = {
            "ipopt.print_level": 0,
            "print_time": False,
            "ipopt.max_iter": self.max_iter,
            "ipopt.tol": 1e-4,
            "ipopt.acceptable_tol": 1e-3,
            "ipopt.warm_start_init_point": "yes",
            "ipopt.warm_start_bound_push": 1e-6,
            "ipopt.warm_start_mult_bound_push": 1e-6,
            "ipopt.mu_init": 1e-3,
            "ipopt.sb": "yes",
        }
        self._solver = ca.nlpsol("nmpc", "ipopt", nlp, opts)
        nX = 3 * (H + 1)
        inf = np.inf
        self._lbx = np.concatenate([np.full(nX, -inf), np.tile(self.u_lo, H)])
        self._ubx = np.concatenate([np.full(nX, inf), np.tile(self.u_hi, H)])
        self._ng = 3 * (H + 1)
        self._nX = nX

    def _reference(self, s0: float, goal: Goal) -> np.ndarray:
        s = s0 + self.speed * DT * np.arange(1, self.H + 1)
        ref = self.path.point_at(s)  # clamped at the path end = the goal
        return ref

    def _track(self, state: State, goal: Goal, carrot: np.ndarray, s0: float) -> Plan:
        if self._solver is None:
            self._build()
        t0 = time.perf_counter()
        H = self.H
        x0 = np.array([state.pose[0], state.pose[1], state.pose[5]], dtype=np.float64)
        ref = self._reference(s0, goal)
        # unwrap reference yaws next to the current heading so 1 - cos stays the only wrap
        ref[:, 2] = x0[2] + np.angle(np.exp(1j * (ref[:, 2] - x0[2])))
        u_prev = np.clip(np.asarray(state.actions[-1], dtype=np.float64), self.u_lo, self.u_hi)
        p = np.concatenate([x0, ref.T.ravel(order="F"), u_prev])
        if self._warm is None:
            Xg = np.concatenate([x0[:, None], ref.T], 1)
            Ug = np.tile(np.clip([self.speed / self.robot.max_speed, 0.0], self.u_lo, self.u_hi), (H, 1)).T
            zg = np.concatenate([Xg.ravel(order="F"), Ug.ravel(order="F")])
            kw: dict[str, Any] = {}
        else:
            zg = self._warm["z"]
            kw = {"lam_x0": self._warm["lam_x"], "lam_g0": self._warm["lam_g"]}
        zg = np.clip(zg, self._lbx, self._ubx)
        zg[:3] = x0
        sol = self._solver(x0=zg, p=p, lbx=self._lbx, ubx=self._ubx, lbg=0.0, ubg=0.0, **kw)
        stats = self._solver.stats()
        z = np.asarray(sol["x"]).ravel()
        X = z[: self._nX].reshape(H + 1, 3)
        U = z[self._nX :].reshape(H, 2)
        U = np.clip(U, self.u_lo, self.u_hi)  # IPOPT respects bounds to its tolerance; make it exact
        ok = bool(stats.get("success")) or stats.get("return_status") in (
            "Solved_To_Acceptable_Level",
            "Maximum_Iterations_Exceeded",
        )
        finite = bool(np.isfinite(z).all())
        # warm start: shift one step (primal and multipliers)
        Xs = np.concatenate([X[1:], X[-1:]], 0)
        Us = np.concatenate([U[1:], U[-1:]], 0)
        lam_x = np.asarray(sol["lam_x"]).ravel()
        lam_g = np.asarray(sol["lam_g"]).ravel()
        self._warm = (
            {"z": np.concatenate([Xs.ravel(), Us.ravel()]), "lam_x": lam_x, "lam_g": lam_g}
            if finite
            else None
        )
        seconds = time.perf_counter() - t0
        poses = np.zeros((H, 6))
        poses[:, 0], poses[:, 1], poses[:, 5] = X[1:, 0], X[1:, 1], X[1:, 2]
        poses[:, 2] = state.pose[2]
        info = PlanInfo(
            dynamics="bicycle",
            infeasible=not (ok and finite),
            iterations=int(stats.get("iter_count", -1)),
            seconds=PlanTimings(other=seconds),
            extra={"solver": str(stats.get("return_status")), "reference": ref, "nmpc_seconds": seconds},
        )
        if not ok:
            info.reason = f"IPOPT: {stats.get('return_status')}"
        if not finite:
            U = np.zeros((H, 2))
            info.reason = "NMPC returned non-finite values; safe action (stop)"
        return Plan(actions=U, poses=poses, cost=float(sol["f"]) if finite else 1e6, info=info)
