"""MPPI's cost terms scored on a lattice of poses: every cell centre of a grid over the map x
``n_yaw`` headings (the raw material of :func:`vertiplan.traversability.traversability_map`).

Each pose is set on the terrain the way the kinematic model does it (the plane through the heights
under the four wheel contacts gives z, roll and pitch) and scored by the SAME terms MPPI uses
(:mod:`vertiplan.costs`: rollover, high_centre, steep_face), each on a one-step "trajectory" driving
forward, plus the share of MapCost's probes on unknown cells.

The poses form a lattice (cell centres x headings), so every probe of every term -- a fixed
body-frame point -- lands, for one heading, on a shifted copy of that lattice: its bilinear heights
over all cells are one separable interpolation (gather + lerp along y, then along x), identical to
height_at's, instead of one gather per pose and probe. Headings that share a probe's world offset
(k and k + n_yaw / 2 for the symmetric wheel set) share its lattice. Each term's own probe spec
(body-frame points) and its own score(): the lattice heights are handed to the terms through
TrajectoryBatch.set_probes instead of the per-pose shared query.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from vertiplan.costs import CostContext, HighCentreCost, RolloverCost, SteepFaceCost, TrajectoryBatch
from vertiplan.terrain import MapGrid, attitude_from_heights, rest_height_of
from vertiplan.types import ElevationMap, Goal, RobotSpec, State

__all__ = ["TERMS", "LatticeScores", "lattice_sample", "lattice_shape", "score_lattice"]

TERMS = ("rollover", "high_centre", "steep_face", "map")


@dataclass
class LatticeScores:
    """The terms on the lattice. ``terms``: name (:data:`TERMS`) -> (n_yaw, nx, ny) float32, each
    cost term at its MPPI weight, "map" the share (0 to 1) of MapCost's probes (chassis centre and
    wheel contacts) on unknown cells; ``infeasible`` (n_yaw, nx, ny) bool: the rollover term's
    infeasible flag; ``yaws`` (n_yaw,) float64 headings, rad."""

    terms: dict[str, np.ndarray]
    infeasible: np.ndarray
    yaws: np.ndarray


def lattice_shape(bounds: tuple[float, float, float, float], res: float) -> tuple[int, int]:
    """(nx, ny) cells of ``res`` m covering ``bounds`` (x0, x1, y0, y1), m."""
    x0, x1, y0, y1 = bounds
    nx = max(1, int(math.ceil((x1 - x0) / res - 1e-9)))
    ny = max(1, int(math.ceil((y1 - y0) / res - 1e-9)))
    return nx, ny


def score_lattice(
    m: ElevationMap, robot: RobotSpec, n_yaw: int, res: float, dev: torch.device
) -> LatticeScores:
    """Score the cost terms on the ``res`` m cell centres over ``m`` x ``n_yaw`` headings, one heading
    slice at a time on ``dev`` (~15 x nx x ny floats of probe heights), returned on the CPU."""
    lat = _Lattice(m, robot, n_yaw, res, dev)
    with torch.inference_mode():
        for k in range(n_yaw):
            lat.score_slice(k)
    return LatticeScores(
        terms={t: v.cpu().numpy() for t, v in lat.out.items()},
        infeasible=lat.bad.cpu().numpy(),
        yaws=lat.yaws.cpu().numpy().astype(np.float64),
    )


class _Lattice:
    """The invariants of one lattice (probe rows, local cell coordinates, the batch templates) and
    its outputs, filled slice by slice by :meth:`score_slice`."""

    def __init__(self, m: ElevationMap, robot: RobotSpec, n_yaw: int, res: float, dev: torch.device) -> None:
        x0, x1, y0, y1 = m.bounds
        nx, ny = lattice_shape(m.bounds, res)
        self.n_yaw, self.nx, self.ny, self.robot = n_yaw, nx, ny, robot
        xs = x0 + (torch.arange(nx, dtype=torch.float32, device=dev) + 0.5) * res
        ys = y0 + (torch.arange(ny, dtype=torch.float32, device=dev) + 0.5) * res
        self.yaws = torch.arange(n_yaw, dtype=torch.float32, device=dev) * (2 * math.pi / n_yaw)
        self.grid = grid = MapGrid.from_map(m, device=dev)
        # the same terms (and default parameters) as the MPPI pipelines; MapCost's unknown share is
        # rescaled by the caller into the separate, finite unknown penalty
        self.rollover, self.high, self.steep = RolloverCost(), HighCentreCost(), SteepFaceCost()
        self.ctx = CostContext(
            goal=Goal(0.5 * (x0 + x1), 0.5 * (y0 + y1)),
            map=grid,
            state=State.at_rest(np.zeros(6)),
            robot=robot,
            device=dev,
            bounds=m.bounds,
        )
        self._probe_rows()
        ox, oy = grid.origin
        self.lx = (x0 - ox) + (torch.arange(nx, dtype=torch.float64, device=dev) + 0.5) * res  # local, m
        self.ly = (y0 - oy) + (torch.arange(ny, dtype=torch.float64, device=dev) + 0.5) * res
        self.lattice: dict[tuple[float, float], tuple[torch.Tensor, torch.Tensor | None]] = {}
        self.out = {t: torch.empty((n_yaw, nx, ny), dtype=torch.float32, device=dev) for t in TERMS}
        self.bad = torch.empty((n_yaw, nx, ny), dtype=torch.bool, device=dev)
        self.rest = rest_height_of(robot)
        ones = torch.ones(nx * ny, 1, 2, device=dev)
        self.actions = ones * torch.tensor([0.5, 0.0], device=dev)  # driving forward: face probes look ahead
        self.px, self.py = torch.meshgrid(xs, ys, indexing="ij")
        self.still = torch.zeros(nx * ny, 1, 6, device=dev)  # poses of a slice scored on its face probes only

    def _probe_rows(self) -> None:
        """The body-frame probe points of all terms, as rows: the 9 high-centre points (4 wheels,
        chassis centre, 4 chassis probes), then steep face's 4 points ahead (its lead points as
        given: driving forward)."""
        hc_spec, sf_spec = self.high.spec_for(self.robot), self.steep.spec_for(self.robot)
        if hc_spec.offsets[:4] != sf_spec.offsets[:4]:
            raise AssertionError("high-centre and steep-face probe specs no longer share the wheel contacts")
        self.body = list(hc_spec.offsets) + list(sf_spec.offsets[4:])
        self.n_hc = len(hc_spec.offsets)
        self.sf_rows = list(range(4)) + list(range(self.n_hc, len(self.body)))
        self.unknown_idx = [4, 0, 1, 2, 3]  # MapCost's probes: the chassis centre and the 4 wheel contacts
        if self.body[4] != (0.0, 0.0):
            raise AssertionError("the high-centre spec no longer starts its chassis probes at the centre")

    def _heights(self, yaw: float) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Probe heights (P, cells, 1 step) at heading ``yaw`` and each probe's (nx, ny) known mask."""
        c, sn = math.cos(yaw), math.sin(yaw)
        hs, ks = [], []
        for bx, by in self.body:
            key = (round(c * bx - sn * by, 9), round(sn * bx + c * by, 9))
            if key not in self.lattice:
                self.lattice[key] = lattice_sample(self.grid, self.lx + key[0], self.ly + key[1])
            h, known = self.lattice[key]
            hs.append(h)
            ks.append(known)
        return torch.stack(hs, 0).reshape(len(self.body), self.nx * self.ny, 1), ks

    def score_slice(self, k: int) -> None:
        """Fill heading slice ``k`` of every output."""
        n_yaw, nx, ny, out, ctx = self.n_yaw, self.nx, self.ny, self.out, self.ctx
        yaw = 2 * math.pi * k / n_yaw
        hh, ks = self._heights(yaw)
        out["map"][k] = sum((~ks[q]).to(torch.float32) for q in self.unknown_idx) / len(self.unknown_idx)
        mirrored = n_yaw % 2 == 0 and k >= n_yaw // 2
        if mirrored:
            poses = self.still
        else:
            z, roll, pitch = attitude_from_heights(hh[:4, :, 0], self.robot, self.rest)
            yawt = torch.full_like(z, yaw)
            poses = torch.stack([self.px.reshape(-1), self.py.reshape(-1), z, roll, pitch, yawt], -1)[:, None]
        batch = TrajectoryBatch(poses, self.actions, ctx)
        steep, high, rollover = self.steep, self.high, self.rollover
        batch.set_probes(steep, hh[self.sf_rows])
        out["steep_face"][k] = steep._combine(steep.score(batch, ctx)[0], None).reshape(nx, ny)
        if mirrored:
            # turned by 180 deg the wheel and chassis probes map onto themselves: roll and pitch
            # change sign only, so the rollover (|angles|) and high-centre terms are the same
            for t in ("rollover", "high_centre"):
                out[t][k] = out[t][k - n_yaw // 2]
            self.bad[k] = self.bad[k - n_yaw // 2]
            return
        batch.set_probes(high, hh[: self.n_hc])
        r_raw, r_bad = rollover.score(batch, ctx)
        out["rollover"][k] = rollover._combine(r_raw, None).reshape(nx, ny)
        out["high_centre"][k] = high._combine(high.score(batch, ctx)[0], None).reshape(nx, ny)
        self.bad[k] = r_bad.reshape(nx, ny)


def lattice_sample(grid: MapGrid, lx: torch.Tensor, ly: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Heights (nx, ny) float32 (m) at the lattice ``lx`` (nx,) x ``ly`` (ny,) (offsets from the map
    origin, m), exactly :func:`vertiplan.terrain.height_at`'s bilinear surface (edge-clamped, unknown
    cells at their filled value), and (nx, ny) bool: the point is
    known (:func:`vertiplan.terrain.known_at`: on the map and its 2 x 2 stencil measured)."""
    gx, gy = grid.shape
    res = grid.resolution
    u = (lx / res - 0.5).clamp(0.0, gx - 1)
    v = (ly / res - 0.5).clamp(0.0, gy - 1)
    i0 = u.floor().clamp(max=gx - 2)
    j0 = v.floor().clamp(max=gy - 2)
    fu = (u - i0).to(torch.float32)[:, None]
    fv = (v - j0).to(torch.float32)
    i0, j0 = i0.long(), j0.long()
    hh = grid.heights
    # along x first (contiguous row gathers; height_at lerps along y first: same surface, ~1e-7 m)
    b = torch.lerp(hh.index_select(0, i0), hh.index_select(0, i0 + 1), fu)  # (nx, gy)
    h = torch.lerp(b.index_select(1, j0), b.index_select(1, j0 + 1), fv)  # MapGrid heights: NaN-free
    inside = ((lx >= 0) & (lx <= gx * res))[:, None] & ((ly >= 0) & (ly <= gy * res))[None]
    if not grid.all_known:
        inside = inside & (grid.quad_known[i0][:, j0] > 0.5)
    return h, inside
