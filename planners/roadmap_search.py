"""The global planner's search over its PRM* roadmap: informed, lazily costed, optionally
model-verified (LazySP).

The roadmap's directed edges are costed in vectorised numpy calls against the traversability map
(:class:`~vertiplan.planners.edge_scoring.MapEdgeCost`), lazily: only the edges inside the informed
ellipse of the current cost bound (an edge costs at least its length), the bound growing until the
best path found lies within it, so the result is the optimum over the whole roadmap while a first
solve costs only the edges it can use; edges through hard cells are dropped. Start and goal join
their nearest milestones (and each other); scipy's Dijkstra finds the cheapest path. With a
:class:`~vertiplan.planners.edge_scoring.ModelEdgeScorer`, the best path's unverified edges are
rolled out, the graph updated and searched again until its edges are all model-verified.

Why it stays beside OMPL's own planners: see the comment on ``ALGORITHMS`` in
:mod:`vertiplan.planners.global_planner` (the measurement).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from vertiplan.planners.edge_scoring import MapEdgeCost, ModelEdgeScorer, soften
from vertiplan.planners.global_path import NoPathError
from vertiplan.types import ElevationMap

__all__ = ["EdgeArrays", "Ends", "RoadmapResult", "RoadmapSearch", "connect_ends", "edge_arrays"]

EdgeArrays = dict[str, np.ndarray]
"""Per-roadmap-edge arrays, filled as solves need them: "cost" (E,), "hard" (E,) bool, "done" (E,)
bool (scored yet)."""


def edge_arrays(n_edges: int) -> EdgeArrays:
    """Empty :data:`EdgeArrays` for ``n_edges`` roadmap edges (nothing scored yet)."""
    return {
        "cost": np.zeros(n_edges),
        "hard": np.zeros(n_edges, dtype=bool),
        "done": np.zeros(n_edges, dtype=bool),
    }


@dataclass
class Ends:
    """Start and goal joined to the roadmap: ``near_s`` (k,) milestones the start tries, with the
    costs ``cs`` (k,) and hard flags ``hs`` (k,) of start -> them; ``near_g``, ``cg``, ``hg`` of them
    -> goal; ``cd``, ``hd`` (1,) of the direct start -> goal segment."""

    near_s: np.ndarray
    cs: np.ndarray
    hs: np.ndarray
    near_g: np.ndarray
    cg: np.ndarray
    hg: np.ndarray
    cd: np.ndarray
    hd: np.ndarray


def connect_ends(
    verts: np.ndarray, start: np.ndarray, goal: np.ndarray, k: int, edge_cost: MapEdgeCost, soft: bool
) -> Ends:
    """Join ``start`` and ``goal`` (2,) to their ``k`` nearest milestones of ``verts`` (V, 2) and to
    each other; ``soft``: hard edges priced (:func:`~vertiplan.planners.edge_scoring.soften`). Raises
    NoPathError when every edge leaving the start (or reaching the goal) is hard and so is the direct
    one."""
    tree = cKDTree(verts)
    k = min(k, verts.shape[0])
    _, near_s = tree.query(start, k)
    _, near_g = tree.query(goal, k)
    near_s, near_g = np.atleast_1d(near_s), np.atleast_1d(near_g)
    # the start is exempt from hard cells within a robot half-length (it is where the robot is)
    cs, hs = edge_cost.from_start(start, verts[near_s])
    cg, hg = edge_cost(verts[near_g], np.repeat(goal[None], len(near_g), 0))
    # direct start -> goal segment too (short problems)
    cd, hd = edge_cost.from_start(start, goal[None])
    if soft:
        cs, hs = soften(cs, hs, start[None], verts[near_s])
        cg, hg = soften(cg, hg, verts[near_g], goal[None])
        cd, hd = soften(cd, hd, start[None], goal[None])
    if (~hs).sum() == 0 and hd[0]:
        raise NoPathError(
            f"start ({start[0]:.3f}, {start[1]:.3f}) is boxed in: every edge leaving it crosses a hard cell",
            "start_boxed_in",
        )
    if (~hg).sum() == 0 and hd[0]:
        raise NoPathError(
            f"goal ({goal[0]:.3f}, {goal[1]:.3f}) is boxed in: every edge reaching it crosses a hard cell",
            "goal_boxed_in",
        )
    return Ends(near_s, cs, hs, near_g, cg, hg, cd, hd)


@dataclass
class RoadmapResult:
    """A roadmap search's path ``xy`` (N, 2) m (start, milestones, goal), its ``graph_cost``,
    ``rounds`` of the informed bound, the ``lazy`` counters, and seconds: ``t_cost`` costing map
    edges, ``t_model`` in the scorer, ``t_search`` the rest (connecting the ends, graphs, Dijkstra)."""

    xy: np.ndarray
    graph_cost: float
    rounds: int
    lazy: dict[str, Any]
    t_cost: float
    t_model: float
    t_search: float


class RoadmapSearch:
    """Informed lazy search of one roadmap (module docstring).

    Args:
        verts: (V, 2) milestones, m. edges: (E, 2) directed edges (vertex indices).
        edge_cost: the map edge cost. costed: its :data:`EdgeArrays` for these edges (filled here).
        scorer, m, scored, lazy_iterations: the model-scored mode (scorer None: off): the scorer, the
            map it rolls out on, its :data:`EdgeArrays` for these edges (persist across solves on the
            map, so replans are cheap), and the LazySP search budget.
    """

    def __init__(
        self,
        verts: np.ndarray,
        edges: np.ndarray,
        edge_cost: MapEdgeCost,
        costed: EdgeArrays,
        scorer: ModelEdgeScorer | None = None,
        m: ElevationMap | None = None,
        scored: EdgeArrays | None = None,
        lazy_iterations: int = 40,
    ) -> None:
        self.verts, self.edges = verts, edges
        self.edge_cost = edge_cost
        self.ec = costed
        self.scorer, self.map, self.mc = scorer, m, scored
        self.lazy_iterations = int(lazy_iterations)

    def solve(self, start: np.ndarray, goal: np.ndarray, connect_k: int, soft: bool = False) -> RoadmapResult:
        """Cheapest path ``start`` -> ``goal`` (2,) over the roadmap; ``soft``: hard edges priced
        instead of dropped. NoPathError when there is none."""
        verts, edges, ec = self.verts, self.edges, self.ec
        t1 = time.perf_counter()
        # Informed edge set: an edge costs at least its length, so every vertex p of a path of cost
        # <= C lies in the ellipse |s - p| + |p - g| <= C. Only the roadmap edges with both ends in
        # the ellipse of the current bound are costed and searched; when the best path found costs
        # more than the bound, the bound grows to that cost and the search repeats -- the result is
        # the optimum over the whole roadmap, but a first solve costs only the edges near the
        # straight line (roadmap edge costs are cached per map and roadmap as they are computed).
        dv = np.hypot(*(verts - start).T) + np.hypot(*(verts - goal).T)
        de = np.maximum(dv[edges[:, 0]], dv[edges[:, 1]])
        direct = float(np.hypot(*(goal - start)))
        ends = connect_ends(verts, start, goal, connect_k, self.edge_cost, soft)
        allv = np.concatenate([verts, start[None], goal[None]], 0)
        lazy = {"iterations": 0, "edges_scored": 0, "edges_rejected": 0, "converged": self.scorer is None}
        t_model = t_cost = 0.0
        bound = 1.02 * direct + 0.2  # m; a first guess (a near-straight path), grown as needed
        rounds = 0
        while True:
            rounds += 1
            everything = bound >= float(de.max(initial=0.0))
            sel = np.flatnonzero(de <= bound) if not everything else np.arange(edges.shape[0])
            t_cost += self._cost_edges(sel)
            graph = self._graph(sel, ends, soft)
            found, tm_used = self._lazy_search(*graph, allv, lazy)
            t_model += tm_used
            if found is not None:
                dist_g, order = found
                if everything or dist_g <= bound + 1e-9:
                    break
                bound = dist_g  # a cheaper path, if any, lies inside the ellipse of this cost
            elif everything:
                raise NoPathError(
                    f"no traversable path from ({start[0]:.3f}, {start[1]:.3f}) to ({goal[0]:.3f}, "
                    f"{goal[1]:.3f}) on the roadmap ({verts.shape[0]} milestones, {int(ec['hard'].sum())} "
                    f"of {edges.shape[0]} edges hard, {lazy['edges_rejected']} rejected by the model)",
                    "no_path",
                )
            else:
                bound = direct + 2.0 * (bound - direct)  # nothing inside: widen the ellipse
        t_search = time.perf_counter() - t1 - t_model - t_cost
        return RoadmapResult(allv[order], float(dist_g), rounds, lazy, t_cost, t_model, t_search)

    def _cost_edges(self, sel: np.ndarray) -> float:
        """Map-cost the not yet costed roadmap edges among ``sel`` -> seconds it took."""
        ec, verts, edges = self.ec, self.verts, self.edges
        todo = sel[~ec["done"][sel]]
        if not todo.size:
            return 0.0
        tc = time.perf_counter()
        c_new, h_new = self.edge_cost(verts[edges[todo, 0]], verts[edges[todo, 1]])
        ec["cost"][todo], ec["hard"][todo], ec["done"][todo] = c_new, h_new, True
        return time.perf_counter() - tc

    def _graph(
        self, sel: np.ndarray, ends: Ends, soft: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The search graph over the roadmap edges ``sel`` and the end edges: (rows, cols, vals,
        alive, verified, rm), where combined edge i < len(rm) is roadmap edge rm[i] and the start /
        goal are vertices V / V + 1."""
        verts, edges = self.verts, self.edges
        S, G = verts.shape[0], verts.shape[0] + 1
        cost, hard = self.ec["cost"][sel], self.ec["hard"][sel]
        if soft:
            cost, hard = soften(cost, hard, verts[edges[sel, 0]], verts[edges[sel, 1]])
        rm = sel[~hard]
        n_rm = len(rm)
        hs, hg, hd = ends.hs, ends.hg, ends.hd
        rows = np.concatenate(
            [edges[rm, 0], np.full(int((~hs).sum()), S), ends.near_g[~hg], [S] if not hd[0] else []]
        ).astype(np.int64)
        cols = np.concatenate(
            [edges[rm, 1], ends.near_s[~hs], np.full(int((~hg).sum()), G), [G] if not hd[0] else []]
        ).astype(np.int64)
        vals = np.concatenate([cost[~hard], ends.cs[~hs], ends.cg[~hg], ends.cd[~hd]])
        alive = np.ones(len(vals), dtype=bool)
        verified = np.zeros(len(vals), dtype=bool)
        if self.mc is not None:
            # model scores of roadmap edges persist across solves on this map (replans are cheap)
            mc = self.mc
            done = mc["done"][rm]
            vals[:n_rm] = np.where(done, mc["cost"][rm], vals[:n_rm])
            alive[:n_rm] = ~(done & mc["hard"][rm])
            verified[:n_rm] = done
        return rows, cols, vals, alive, verified, rm

    def _lazy_search(
        self,
        rows: np.ndarray,
        cols: np.ndarray,
        vals: np.ndarray,
        alive: np.ndarray,
        verified: np.ndarray,
        rm: np.ndarray,
        allv: np.ndarray,
        lazy: dict[str, Any],
    ) -> tuple[tuple[float, list[int]] | None, float]:
        """Dijkstra S -> G over the given edges; with a scorer, LazySP: roll out the best path's
        unverified edges, update, search again, until its edges are all verified (or the budget is
        spent). -> ((cost, vertex order) or None when G is unreachable, seconds in the model)."""
        S, G = self.verts.shape[0], self.verts.shape[0] + 1
        n_rm, mc = len(rm), self.mc
        n_nodes = allv.shape[0]
        t_model = 0.0
        while True:
            graph = csr_matrix((vals[alive], (rows[alive], cols[alive])), shape=(n_nodes, n_nodes))
            dist, pred = dijkstra(graph, indices=S, return_predecessors=True)
            if not math.isfinite(dist[G]):
                return None, t_model
            order = [G]
            while order[-1] != S:
                order.append(int(pred[order[-1]]))
            order.reverse()
            if mc is None or lazy["iterations"] >= self.lazy_iterations:
                return (float(dist[G]), order), t_model
            # the path's edges (first matching alive edge index for each consecutive pair)
            key = rows * n_nodes + cols
            want = np.array(order[:-1], dtype=np.int64) * n_nodes + np.array(order[1:], dtype=np.int64)
            idx = np.flatnonzero(np.isin(key, want) & alive)
            todo = idx[~verified[idx]]
            if todo.size == 0:
                lazy["converged"] = True
                return (float(dist[G]), order), t_model
            tm0 = time.perf_counter()
            c_m, h_m = self.scorer.score(self.map, allv[rows[todo]], allv[cols[todo]])
            t_model += time.perf_counter() - tm0
            vals[todo] = c_m
            alive[todo] = ~h_m
            verified[todo] = True
            in_rm = todo < n_rm
            mc["cost"][rm[todo[in_rm]]] = c_m[in_rm]
            mc["hard"][rm[todo[in_rm]]] = h_m[in_rm]
            mc["done"][rm[todo[in_rm]]] = True
            lazy["iterations"] += 1
            lazy["edges_scored"] += int(todo.size)
            lazy["edges_rejected"] += int(h_m.sum())
