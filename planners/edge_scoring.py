"""Edge scoring for the global planner: the map-scored edge cost (:class:`MapEdgeCost`, with the
start exemption, the allow_hard pricing and the shortcut pass built on it) and the model-scored
edges of the lazy mode (:class:`ModelEdgeScorer`).

Map edge cost = length (m) + ``cost_weight`` x integral of the traversability cost along the straight
segment (m), heading = the segment's direction (:func:`vertiplan.traversability.segment_cost`); an
edge is hard when a sample on it is.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from vertiplan.checks import resolve_robot
from vertiplan.costs import (
    CostContext,
    CostFunction,
    HighCentreCost,
    MapCost,
    RolloverCost,
    SteepFaceCost,
    StuckCost,
)
from vertiplan.terrain import MapGrid, rest_height_of, terrain_attitude
from vertiplan.traversability import TraversabilityMap, segment_cost
from vertiplan.types import ElevationMap, Goal, RobotSpec, State

__all__ = ["HARD_PENALTY", "MapEdgeCost", "ModelEdgeScorer", "shortcut", "soften"]

HARD_PENALTY = 20.0
"""allow_hard mode: m-equivalent added per metre of a hard edge (a hard metre counts like 20 m)."""


@dataclass(frozen=True)
class MapEdgeCost:
    """Map-scored straight edges over ``trav``: ``cost_weight`` weighs the traversability integral
    against length; ``start_radius`` (m, half the wheelbase) is the stretch next to the start whose
    hard cells :meth:`from_start` does not count (the robot is already there)."""

    trav: TraversabilityMap
    cost_weight: float
    start_radius: float

    def __call__(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Directed edge costs (E,) and hard flags (E,) of segments a -> b ((E, 2) each, m)."""
        length, integral, hard = segment_cost(self.trav, a, b)
        return length + self.cost_weight * integral, hard

    def from_start(self, start: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Edges start (2,) -> targets (E, 2), hard cells within ``start_radius`` of the start not
        counted."""
        a = np.repeat(start[None], len(targets), 0)
        d = targets - a
        L = np.hypot(d[:, 0], d[:, 1])
        r = self.start_radius
        frac = np.clip(r / np.maximum(L, 1e-9), 0.0, 1.0)[:, None]
        mid = a + frac * d
        c1, _ = self(a, np.where(L[:, None] > 1e-9, mid, a + 1e-6))
        c2, h2 = self(mid, targets)
        h2 = np.where(L > r, h2, False)
        return c1 + c2, h2


def soften(cost: np.ndarray, hard: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """allow_hard mode: hard edges a -> b priced at HARD_PENALTY per metre instead of removed."""
    L = np.hypot(*(np.asarray(b) - np.asarray(a)).reshape(-1, 2).T)
    return cost + HARD_PENALTY * L * hard, np.zeros_like(hard)


def shortcut(xy: np.ndarray, edge_cost: MapEdgeCost) -> np.ndarray:
    """Greedy shortcutting of the path ``xy`` (N, 2): from each kept point jump to the farthest later
    point whose straight segment is traversable and no dearer than the path between them."""
    seg_c, _ = edge_cost(xy[:-1], xy[1:])
    cum = np.concatenate([[0.0], np.cumsum(seg_c)])
    out = [0]
    i = 0
    n = len(xy)
    while i < n - 1:
        js = np.arange(i + 1, n)
        if i == 0:
            c, h = edge_cost.from_start(xy[0], xy[js])
        else:
            c, h = edge_cost(np.repeat(xy[i][None], len(js), 0), xy[js])
        ok = (~h) & (c <= cum[js] - cum[i] + 1e-9)
        ok[0] = True  # the next point is always reachable (it is on the found path)
        i = int(js[np.nonzero(ok)[0].max()])
        out.append(i)
    return xy[out]


class ModelEdgeScorer:
    """Model-scored edges: each straight edge becomes a short action sequence (throttle
    ``speed`` / max_speed, steering 0, enough steps to cover it plus the acceleration lag) rolled out
    with a pipeline's own ``Dynamics`` from the robot at rest at the edge's start (set on the
    terrain), and scored with the MPPI cost terms: rollover, stuck, high_centre, steep_face, map.
    An edge is hard when a term declares it infeasible (rollover past 60 deg) or the stuck term
    exceeds ``stuck_hard`` (the model predicts a stall); otherwise its cost is
    length x (1 + ``cost_weight`` x the summed weighted terms).

    Used lazily by :class:`GlobalPlanner` (LazySP): search on the cheap map cost, roll out only the
    edges of the current best path, update, search again, until the best path's edges are all
    model-verified (or the budget runs out: ``info["lazy"]`` says which)."""

    def __init__(
        self,
        dynamics: Any,
        robot: RobotSpec | None = None,
        speed: float = 0.5,
        stuck_hard: float = 0.5,
        cost_weight: float = 2.0,
        batch: int = 256,
    ) -> None:
        if not callable(getattr(dynamics, "rollout", None)):
            raise ValueError(
                f"dynamics must have rollout(state, actions, map), got {type(dynamics).__name__}"
            )
        self.dynamics = dynamics
        self.robot = resolve_robot(robot or getattr(dynamics, "robot", None))
        self.speed = float(speed)
        self.stuck_hard = float(stuck_hard)
        self.cost_weight = float(cost_weight)
        self.costs = CostFunction([RolloverCost(), StuckCost(), HighCentreCost(), SteepFaceCost(), MapCost()])
        if int(batch) < 1:
            raise ValueError(f"batch must be >= 1 edges per rollout call, got {batch!r}")
        self.batch = int(batch)
        self.calls = 0  # Dynamics.rollout calls
        self.edges = 0  # edges rolled out
        self.seconds = 0.0

    def score(self, m: ElevationMap, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Edges a -> b ((E, 2) each) -> (cost (E,), hard (E,)).

        All E edges are rolled out in one ``Dynamics.rollout`` call per ``batch`` edges, each sample
        from its own start state (the Dynamics protocol's list-of-States form), padded to the
        longest edge's step count: models are causal, so an edge's first n steps are what n steps
        alone would give; each edge is then scored on its own n steps."""
        t0 = time.perf_counter()
        a = np.asarray(a, dtype=np.float64).reshape(-1, 2)
        b = np.asarray(b, dtype=np.float64).reshape(-1, 2)
        E = len(a)
        cost = np.zeros(E)
        hard = np.zeros(E, dtype=bool)
        if E == 0:
            return cost, hard
        dev = torch.device(getattr(self.dynamics, "device", "cpu"))
        grid = MapGrid.from_map(m, device=dev)
        thr = min(1.0, self.speed / self.robot.max_speed)
        d = b - a
        L = np.hypot(d[:, 0], d[:, 1])
        yaw = np.arctan2(d[:, 1], d[:, 0])
        n = np.maximum(2, np.ceil(L / (self.speed * 0.1)).astype(np.int64)) + 3  # + the acceleration lag
        z, roll, pitch = terrain_attitude(
            grid,
            torch.tensor(a, dtype=torch.float32, device=dev),
            torch.tensor(yaw, dtype=torch.float32, device=dev),
            self.robot,
            rest_height_of(self.robot),
        )
        starts = np.stack(
            [a[:, 0], a[:, 1], z.cpu().numpy(), roll.cpu().numpy(), pitch.cpu().numpy(), yaw], -1
        )
        states = [State.at_rest(p) for p in starts]
        stuck_w = max(self.costs.terms[1].weight, 1e-9)
        for s0 in range(0, E, self.batch):
            idx = np.arange(s0, min(E, s0 + self.batch))
            acts = torch.zeros(len(idx), int(n[idx].max()), 2, device=dev)
            acts[..., 0] = thr
            with torch.inference_mode():
                poses = self.dynamics.rollout([states[e] for e in idx], acts, m).to(dev, torch.float32)
                self.calls += 1
                for r, e in enumerate(idx):
                    ctx = CostContext(
                        goal=Goal(float(b[e][0]), float(b[e][1])),
                        map=grid,
                        state=states[e],
                        robot=self.robot,
                        device=dev,
                        bounds=m.bounds,
                    )
                    res = self.costs(poses[r : r + 1, : n[e]], acts[r : r + 1, : n[e]], ctx)
                    stuck = float(res.terms["stuck"][0]) / stuck_w
                    hard[e] = bool(res.infeasible[0]) or stuck > self.stuck_hard
                    cost[e] = L[e] * (1.0 + self.cost_weight * float(res.total[0]))
        self.edges += E
        self.seconds += time.perf_counter() - t0
        return cost, hard
