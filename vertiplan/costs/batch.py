"""The shared map query: a batch of trajectories split once into what the terms read
(:class:`TrajectoryBatch`), the body-frame points a term probes (:class:`ProbeSpec`,
:class:`TermProbes`) and the base classes of the terms scored on a batch (:class:`BatchTerm`,
:class:`ProbedTerm`).

Inside a :class:`~vertiplan.costs.CostFunction` the probe points of every probed term are gathered
into one set and looked up in one bilinear pass; each term reads its rows.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from torch import Tensor

from vertiplan.costs.base import CostContext, CostTerm, normal_tensors
from vertiplan.terrain.grid import MapGrid, Workspace, bilinear_local, into, local_xy, scratch
from vertiplan.types import RobotSpec


@dataclass(frozen=True)
class ProbeSpec:
    """Where a term reads the map: body-frame points (x forward, y left, metres) under every pose.

    ``lead[i]``: point i follows the driving direction (its x is mirrored, -x, on steps whose
    throttle is negative). ``known``: the term also needs whether each point lies on measured cells."""

    offsets: tuple[tuple[float, float], ...]
    lead: tuple[bool, ...]
    known: bool = False


class TermProbes:
    """One term's probe points of a :class:`TrajectoryBatch`, in its :class:`ProbeSpec` order, each
    (P, K, H): ``height`` (m, unknown cells filled), ``x`` / ``y`` (offsets from the map origin, m)
    and, when the spec asked for it, ``known`` (bool: every cell of the point's bilinear stencil was
    measured; None when the map has no unknown cell). Views of the shared query when the term's
    points are contiguous rows of it, gathered on first use otherwise."""

    def __init__(self, rows: slice | Tensor, h: Tensor, x: Tensor, y: Tensor, known: Tensor | None) -> None:
        self._rows, self._all = rows, {"height": h, "x": x, "y": y, "known": known}
        self._got: dict[str, Tensor | None] = {}

    def _pick(self, name: str) -> Tensor | None:
        if name not in self._got:
            t, r = self._all[name], self._rows
            self._got[name] = None if t is None else (t[r] if isinstance(r, slice) else t.index_select(0, r))
        return self._got[name]

    @property
    def height(self) -> Tensor:
        return self._pick("height")  # type: ignore[return-value]

    @property
    def x(self) -> Tensor:
        return self._pick("x")  # type: ignore[return-value]

    @property
    def y(self) -> Tensor:
        return self._pick("y")  # type: ignore[return-value]

    @property
    def known(self) -> Tensor | None:
        return self._pick("known")


class TrajectoryBatch:
    """A batch of trajectories split once into what the cost terms read, plus one shared map query.

    ``poses`` (K, H, 6) and ``actions`` (K, H, 2) float32; ``x``, ``y``, ``roll``, ``pitch``, ``yaw``,
    ``throttle``, ``steering`` (K, H) contiguous (elementwise kernels on strided slices of poses are
    several times slower); ``cos_yaw`` / ``sin_yaw`` (K, H). ``probes(term)`` -> :class:`TermProbes`:
    the probe points of every :class:`ProbedTerm` given are gathered into one (P, K, H) set (shared
    points once), rotated into the world and looked up in one bilinear pass (heights and, for the
    terms that ask, the unknown-cell mask), and each term reads its rows. With a ``work``
    :class:`~vertiplan.terrain.grid.Workspace` the query's (P, K, H) tensors live in its reused
    buffers: valid until the next batch built with the same workspace."""

    def __init__(
        self,
        poses: Tensor,
        actions: Tensor,
        ctx: CostContext,
        probed: Sequence[ProbedTerm] = (),
        work: Workspace | None = None,
    ) -> None:
        self.poses, self.actions = poses, actions
        cols = poses.permute(2, 0, 1).contiguous()
        self.x, self.y, self.z, self.roll, self.pitch, self.yaw = cols.unbind(0)
        self.throttle, self.steering = actions.permute(2, 0, 1).contiguous().unbind(0)
        self._probes: dict[int, TermProbes] = {}
        if probed:
            self._query(ctx, probed, work)

    @property
    def cos_yaw(self) -> Tensor:
        if not hasattr(self, "_cos"):
            self._cos, self._sin = torch.cos(self.yaw), torch.sin(self.yaw)
        return self._cos

    @property
    def sin_yaw(self) -> Tensor:
        self.cos_yaw  # noqa: B018 (computes both)
        return self._sin

    def set_probes(self, term: ProbedTerm, height: Tensor) -> None:
        """Give ``term`` its probe heights (P, K, H) (m, in its :class:`ProbeSpec` order) computed
        elsewhere instead of by the shared query: the traversability grid interpolates them for a
        whole lattice of poses at once (:mod:`vertiplan.traversability`). Only ``height`` is set."""
        self._probes[id(term)] = TermProbes(slice(None), height, height, height, None)

    def probes(self, term: ProbedTerm) -> TermProbes:
        """``term``'s probe points (it must have been among ``probed``)."""
        try:
            return self._probes[id(term)]
        except KeyError:
            raise ValueError(f"{term!r} was not probed in this batch") from None

    def _query(self, ctx: CostContext, probed: Sequence[ProbedTerm], work: Workspace | None) -> None:
        specs = [t.spec_for(ctx.robot) for t in probed]
        layout = _ProbeLayout.of(specs)
        grid: MapGrid = ctx.map  # type: ignore[assignment]
        dev = self.poses.device
        ox, oy = layout.offsets(dev)  # (P, 1, 1) each
        c, s = self.cos_yaw, self.sin_yaw
        shape = (ox.shape[0], *c.shape)
        buf = scratch(work, c, self.x, self.y)
        # x = x0 + c ox - s oy, y = y0 + s ox + c oy, in the order _body_points computes them; a
        # driving-direction point has ox = lead * ax, and (c ax) * lead == c (lead ax) exactly (lead = +-1)
        cox = into(torch.mul, c, ox, out=buf("cox", shape=shape))
        sox = into(torch.mul, s, ox, out=buf("sox", shape=shape))
        lead_rows = layout.lead_rows
        if lead_rows.stop > lead_rows.start:
            lead = torch.where(self.throttle >= 0, 1.0, -1.0).to(self.poses.dtype)
            cox[lead_rows] *= lead
            sox[lead_rows] *= lead
        tmp = into(torch.mul, s, oy, out=buf("tmp", shape=shape))
        wx = cox.add_(self.x).sub_(tmp)  # (c ox + x0) - s oy: the same sum, x0 + c ox is commutative
        wy = sox.add_(self.y).add_(into(torch.mul, c, oy, out=buf("tmp", shape=shape)))  # tmp is spent
        lx, ly = local_xy(grid, wx, wy)
        h, known = bilinear_local(grid, lx, ly, known_rows=layout.known_rows, work=work)
        for term, spec, rows in zip(probed, specs, layout.rows):
            # the known block starts at row 0, so a term's rows index it directly
            rows = rows if isinstance(rows, slice) else layout.rows_on(rows, dev)
            self._probes[id(term)] = TermProbes(rows, h, lx, ly, known if spec.known else None)


@dataclass
class _ProbeLayout:
    """The union of several terms' probe points: ``ox``, ``oy`` (P,) float32 body offsets, points
    that follow the driving direction last (``lead_rows``), points some term needs the known mask
    of in one contiguous block (``known_rows``), and each term's rows (a slice when contiguous)."""

    ox: Tensor
    oy: Tensor
    lead_rows: slice
    known_rows: slice | None
    rows: list[slice | Tensor]
    _on: dict[Any, Any] = field(default_factory=dict)

    _cache: ClassVar[dict[tuple, _ProbeLayout]] = {}
    _by_id: ClassVar[dict[tuple, tuple[tuple[ProbeSpec, ...], _ProbeLayout]]] = {}

    def rows_on(self, rows: Tensor, device: torch.device) -> Tensor:
        """A term's row index tensor on ``device`` (copied there once)."""
        key = (id(rows), device)
        on = self._on.get(key)
        if on is None:
            with normal_tensors():
                on = self._on[key] = rows.to(device)
        return on

    def offsets(self, device: torch.device) -> tuple[Tensor, Tensor]:
        """(ox, oy) as (P, 1, 1) tensors on ``device`` (copied there once)."""
        on = self._on.get(device)
        if on is None:
            with normal_tensors():
                on = self._on[device] = (self.ox.to(device)[:, None, None], self.oy.to(device)[:, None, None])
        return on

    @classmethod
    def of(cls, specs: list[ProbeSpec]) -> _ProbeLayout:
        # keyed by the specs' identity (terms hand out one spec object per robot, and the entry holds
        # them, so an id is not reused while cached), with their content as the fallback key
        key = tuple(map(id, specs))
        hit = cls._by_id.get(key)
        if hit is not None and all(a is b for a, b in zip(hit[0], specs)):
            return hit[1]
        layout = cls._cache.get(tuple(specs))
        if layout is None:
            with normal_tensors():
                layout = cls._cache[tuple(specs)] = cls._build(specs)
        if len(cls._cache) > 64 or len(cls._by_id) > 64:  # term sets seen by one process are few
            cls._cache.clear()
            cls._by_id.clear()
        cls._by_id[key] = (tuple(specs), layout)
        return layout

    @classmethod
    def _build(cls, specs: list[ProbeSpec]) -> _ProbeLayout:
        def keys(spec: ProbeSpec) -> list[tuple[float, float, bool]]:
            return [(float(px), float(py), bool(lead)) for (px, py), lead in zip(spec.offsets, spec.lead)]

        needs_known = {k for spec in specs if spec.known for k in keys(spec)}
        # order: fixed points with the known mask, fixed without, driving-direction points with, then
        # without; first appearance within each group. The known block starts at row 0 and the
        # driving-direction block ends the set, and the default terms get contiguous rows.
        groups: dict[tuple[bool, bool], list[tuple[float, float, bool]]] = {
            (False, True): [],
            (False, False): [],
            (True, True): [],
            (True, False): [],
        }
        for spec in specs:
            for k in keys(spec):
                g = groups[(k[2], k in needs_known)]
                if k not in g:
                    g.append(k)
        points = [k for g in groups.values() for k in g]
        index = {k: i for i, k in enumerate(points)}
        rows: list[slice | Tensor] = []
        for spec in specs:
            ids = [index[k] for k in keys(spec)]
            contiguous = bool(ids) and ids == list(range(ids[0], ids[0] + len(ids)))
            rows.append(
                slice(ids[0], ids[0] + len(ids)) if contiguous else torch.tensor(ids, dtype=torch.long)
            )
        n_fixed = len(groups[(False, True)]) + len(groups[(False, False)])
        n_known = (
            len(groups[(False, True)]) if not groups[(True, True)] else n_fixed + len(groups[(True, True)])
        )
        return cls(
            ox=torch.tensor([k[0] for k in points], dtype=torch.float32),
            oy=torch.tensor([k[1] for k in points], dtype=torch.float32),
            lead_rows=slice(n_fixed, len(points)),
            known_rows=slice(0, n_known) if needs_known else None,
            rows=rows,
        )


class BatchTerm(CostTerm):
    """A term scored on a :class:`TrajectoryBatch` (:meth:`score`): inside a :class:`CostFunction`
    the batch (contiguous pose columns, one shared map query) is built once for all such terms;
    called on its own (:meth:`evaluate`) the term builds its own."""

    def score(self, batch: TrajectoryBatch, ctx: CostContext) -> tuple[Tensor, Tensor | None]:
        """-> (raw (K,) >= 0, infeasible (K,) bool or None)."""
        raise NotImplementedError

    def evaluate(self, poses: Tensor, actions: Tensor, ctx: CostContext) -> tuple[Tensor, Tensor | None]:
        probed = [self] if isinstance(self, ProbedTerm) else []
        if probed and not bool(torch.isfinite(poses[..., [0, 1, 5]]).all()):
            raise ValueError(
                f"{self.name}: poses contain non-finite x, y or yaw (a CostFunction scores such samples "
                "on the current pose and marks them infeasible)"
            )
        return self.score(TrajectoryBatch(poses.float(), actions.float(), ctx, probed), ctx)


class ProbedTerm(BatchTerm):
    """A batch term that reads the map at body-frame points (:meth:`probe_spec`)."""

    def probe_spec(self, robot: RobotSpec) -> ProbeSpec:
        raise NotImplementedError

    def spec_for(self, robot: RobotSpec) -> ProbeSpec:
        """:meth:`probe_spec` of ``robot``, built once per robot (the same object each time)."""
        cache = self.__dict__.setdefault("_specs", {})
        spec = cache.get(robot)
        if spec is None:
            spec = cache[robot] = self.probe_spec(robot)
        return spec


def _body_points(poses: Tensor, offsets: Tensor) -> Tensor:
    """World xy (K, H, P, 2) of body-frame points ``offsets`` (P, 2) or (K, H, P, 2) under poses (K, H, 6).

    Rotated by yaw only: the planar footprint is what the map is queried at (roll/pitch tilt moves a
    wheel's ground contact by millimetres at the angles a feasible trajectory has)."""
    c, s = torch.cos(poses[..., 5:6]), torch.sin(poses[..., 5:6])
    ox, oy = offsets[..., 0], offsets[..., 1]  # (P,) or per pose (K, H, P)
    x = poses[..., 0:1] + c * ox - s * oy
    y = poses[..., 1:2] + s * ox + c * oy
    return torch.stack([x, y], -1)
