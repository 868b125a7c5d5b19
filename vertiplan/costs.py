"""Trajectory cost terms for sampling planners (Nav2-critic style: one small class per job).

Every term scores whole batches: ``term(poses (K, H, 6), actions (K, H, 2), ctx) -> (K,)`` where
``poses[k, h]`` is the predicted pose AFTER applying ``actions[k, h]`` (the Dynamics convention) and
``ctx`` is a :class:`CostContext` (goal, map, current state, robot, dt). A term's value is
``weight * raw`` plus :data:`INFEASIBLE_COST` for samples the term declares infeasible. Raw values
are dimensionless or in metres (each class says which), non-negative and bounded, so a total is
always finite for finite inputs.

Terms (names as they appear in ``Plan.info["costs"]``):

| name          | job                                                                      |
|---------------|--------------------------------------------------------------------------|
| ``progress``  | time still to go (s) along the route-aware navigation function (default set) |
| ``goal``      | distance to the goal along the horizon (mean) and at its end (m; ``v1`` set) |
| ``rollover``  | tip-over risk vs the static tip angles (``v1``: tilt); infeasible past 60 deg   |
| ``stuck``     | little predicted progress while |throttle| >= 0.2 is commanded          |
| ``high_centre`` | terrain under the chassis higher than the wheel contact plane allows   |
| ``steep_face``| terrain ahead of the leading wheels steeper than the robot climbs        |
| ``map``       | leaving the map or driving over unknown (NaN) cells                     |
| ``control``   | action rate (smoothness), including the step from the previous command    |
| ``path``      | distance from a global path (global+local pipelines only)                 |
| ``cost_to_go``| global cost-to-go at the horizon's end (global+local pipelines only)      |

:class:`CostFunction` sums a list of terms and reports each term, the infeasible mask and why.
"""

from __future__ import annotations

import copy
import functools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from torch import Tensor

from vertiplan.checks import check_goal, check_state, check_type
from vertiplan.terrain.grid import MapGrid, Workspace, bilinear_local, into, local_xy, scratch
from vertiplan.types import DT, ElevationMap, Goal, RobotSpec, State

INFEASIBLE_COST = 1.0e6
"""Added (unweighted) to a sample's total for each term that declares it infeasible. Samples whose
total reaches this are treated as infeasible by the planner. Finite, so weights stay finite."""

_MAX_RAW = 1.0e4
"""Every raw term is clamped to [0, _MAX_RAW]: sums of weighted raws stay far below INFEASIBLE_COST."""


@dataclass
class CostContext:
    """What the cost terms know besides the trajectories.

    ``map`` is a :class:`vertiplan.terrain.MapGrid` (an ElevationMap is converted on construction);
    ``bounds`` (x_min, x_max, y_min, y_max) in metres; ``pose0`` (6,) the current pose and
    ``prev_action`` (2,) the last applied command, as tensors on ``device``. ``nav``: the
    navigation function towards ``goal`` on ``map`` (a :class:`vertiplan.navigation.NavigationField`,
    ``query(xy (..., 2)) -> (...)`` m-equivalent), which the ``progress`` term measures along; None:
    straight-line distance (:func:`vertiplan.navigation.cost_context` builds a context with it).
    """

    goal: Goal
    map: MapGrid | ElevationMap
    state: State
    robot: RobotSpec = field(default_factory=RobotSpec.v4w)
    dt: float = DT
    device: torch.device | str = "cpu"
    bounds: tuple[float, float, float, float] | None = None
    nav: Any = None
    pose0: Tensor = field(init=False)
    prev_action: Tensor = field(init=False)
    goal_xy: Tensor = field(init=False)

    def __post_init__(self) -> None:
        check_goal(self.goal, "CostContext.goal")
        check_state(self.state, "CostContext.state")
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"CostContext.dt must be a positive number of seconds, got {self.dt!r}")
        self.device = torch.device(self.device)
        check_type(self.map, (ElevationMap, MapGrid), "CostContext.map")
        if isinstance(self.map, ElevationMap):
            self.map = MapGrid.from_map(self.map, device=self.device)
        if self.bounds is None:
            self.bounds = tuple(float(v) for v in self.map.bounds)
        f32 = dict(dtype=torch.float32, device=self.device)
        self.pose0 = torch.as_tensor(self.state.pose, **f32)
        self.prev_action = torch.as_tensor(self.state.actions[-1], **f32)
        self.goal_xy = torch.tensor([self.goal.x, self.goal.y], **f32)


class CostTerm:
    """Base class: ``weight`` (>= 0), ``name``; subclasses implement :meth:`evaluate`.

    ``term(poses, actions, ctx) -> (K,)`` = ``weight * raw + INFEASIBLE_COST * infeasible``.
    """

    name = "term"

    def __init__(self, weight: float = 1.0) -> None:
        weight = float(weight)
        if not math.isfinite(weight) or weight < 0:
            raise ValueError(f"{type(self).__name__}.weight must be finite and >= 0, got {weight!r}")
        self.weight = weight

    def evaluate(self, poses: Tensor, actions: Tensor, ctx: CostContext) -> tuple[Tensor, Tensor | None]:
        """-> (raw (K,) >= 0, infeasible (K,) bool or None)."""
        raise NotImplementedError

    def __call__(self, poses: Tensor, actions: Tensor, ctx: CostContext) -> Tensor:
        raw, infeasible = self.evaluate(poses, actions, ctx)
        return self._combine(raw, infeasible)

    def _combine(self, raw: Tensor, infeasible: Tensor | None) -> Tensor:
        out = self.weight * torch.nan_to_num(raw, nan=_MAX_RAW, posinf=_MAX_RAW).clamp(0.0, _MAX_RAW)
        if infeasible is not None:
            out = out + INFEASIBLE_COST * infeasible.to(out.dtype)
        return out

    def __repr__(self) -> str:
        return f"{type(self).__name__}(weight={self.weight:g})"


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
            with _normal_tensors():
                on = self._on[key] = rows.to(device)
        return on

    def offsets(self, device: torch.device) -> tuple[Tensor, Tensor]:
        """(ox, oy) as (P, 1, 1) tensors on ``device`` (copied there once)."""
        on = self._on.get(device)
        if on is None:
            with _normal_tensors():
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
            with _normal_tensors():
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


def _normal_tensors() -> torch.inference_mode:
    """For constants cached across calls: built as normal tensors even inside inference mode (an
    inference tensor cannot be used by a later call that autograd records)."""
    return torch.inference_mode(False)


def _body_points(poses: Tensor, offsets: Tensor) -> Tensor:
    """World xy (K, H, P, 2) of body-frame points ``offsets`` (P, 2) or (K, H, P, 2) under poses (K, H, 6).

    Rotated by yaw only: the planar footprint is what the map is queried at (roll/pitch tilt moves a
    wheel's ground contact by millimetres at the angles a feasible trajectory has)."""
    c, s = torch.cos(poses[..., 5:6]), torch.sin(poses[..., 5:6])
    ox, oy = offsets[..., 0], offsets[..., 1]  # (P,) or per pose (K, H, P)
    x = poses[..., 0:1] + c * ox - s * oy
    y = poses[..., 1:2] + s * ox + c * oy
    return torch.stack([x, y], -1)


class GoalCost(BatchTerm):
    """Distance (m) from the predicted xy to the goal: mean over the horizon + ``terminal`` x the last.

    Zero inside ``goal.tolerance`` / 2 so the planner settles instead of dithering at the goal."""

    name = "goal"

    def __init__(self, weight: float = 1.0, terminal: float = 1.0) -> None:
        super().__init__(weight)
        self.terminal = float(terminal)

    def score(self, batch, ctx):
        # vector_norm over the (x, y) pair, not sqrt(dx^2 + dy^2): the same rounding as before
        d = torch.linalg.vector_norm(batch.poses[..., :2] - ctx.goal_xy, dim=-1)
        d = (d - 0.5 * ctx.goal.tolerance).clamp_min(0.0)
        return d.mean(-1) + self.terminal * d[:, -1], None


class ProgressCost(BatchTerm):
    """Time still to go (s): the route-aware cost-to-go (``ctx.nav``, m-equivalent; the straight-line
    distance when the context has none) at the end of the horizon, plus ``running`` x its mean over
    the horizon, divided by the reference speed ``speed_fraction`` x ``robot.max_speed``.

    This is the price on time: a sample that stands still keeps the whole time-to-go, one that
    drives 0.3 m along the route saves 0.3 / speed seconds, whatever the straight line says. The
    running part prefers making that progress early (a plan that waits, then dashes, ends at the
    same point). Zero inside ``goal.tolerance`` / 2, so the planner settles at the goal."""

    name = "progress"
    needs_nav = True  # the planner builds ctx.nav for a cost function with this term

    def __init__(self, weight: float = 1.0, running: float = 0.5, speed_fraction: float = 0.5) -> None:
        super().__init__(weight)
        if not (math.isfinite(running) and running >= 0):
            raise ValueError(f"ProgressCost.running must be finite and >= 0, got {running!r}")
        if not (math.isfinite(speed_fraction) and speed_fraction > 0):
            raise ValueError(f"ProgressCost.speed_fraction must be > 0, got {speed_fraction!r}")
        self.running = float(running)
        self.speed_fraction = float(speed_fraction)

    def score(self, batch, ctx):
        xy = torch.stack([batch.x, batch.y], -1)
        if ctx.nav is None:
            d = torch.linalg.vector_norm(xy - ctx.goal_xy, dim=-1)
        else:
            d = ctx.nav.query(xy)
        d = (d - 0.5 * ctx.goal.tolerance).clamp_min(0.0)
        speed = self.speed_fraction * ctx.robot.max_speed
        return (d[:, -1] + self.running * d.mean(-1)) / speed, None


TIP_ROLL_DEG = 50.3
"""Static tip-over angle in roll (deg) of the default robot: atan(half the outer tyre track 0.151 m /
centre-of-mass height 0.125 m), both read off the MuJoCo model at rest on flat ground
(tests/test_costs_v2.py measures them again). Beyond it the robot falls over even standing still."""
TIP_PITCH_DEG = 52.0
"""Static tip-over angle in pitch (deg): atan(half the wheelbase 0.16 m / 0.125 m), as above."""


def rolled_over(batch: TrajectoryBatch, abs_roll: Tensor, abs_pitch: Tensor, limit: float) -> Tensor:
    """(K,) bool: some pose of the sample is past ``limit`` (rad) in |roll| or |pitch| (``abs_roll``,
    ``abs_pitch`` (K, H)), or upside down: the rollover terms' infeasibility rule."""
    past = (abs_roll > limit) | (abs_pitch > limit)
    if limit > 1.5707:
        # the up axis (z = cos(pitch) cos(roll)) can point down with both angles within the
        # limit only when the limit reaches 90 deg; below it the check can never fire
        past = past | (torch.cos(batch.pitch) * torch.cos(batch.roll) < 0)
    return past.any(-1)


TIP_RISK = ((0.3, 0.0), (1.0, 0.22), (1.154, 1.0))
"""The calibrated risk of a rollover within the next second, by the worst tilt of the horizon as a
share z of the static tip angle: (z, probability) knots, linear between them, 0 below the first and
1 past the last. Read off MuJoCo: the rollouts of 2,560 MPPI samples from 80 states of kinematic-mppi
driving on training rock beds, over 1.5 s plus 1 s holding the last command (``vertiplan collect
--branched``; ``benchmarks/tip_risk.py`` prints the table): 0.3 % below z = 0.3 (16 deg), 5-8 %
at 21-31 deg, 20-25 % at 31-57 deg (held-out states: 2-5 % at 21-47 deg, 23-29 % at 47-57 deg),
rounded to a line through 22 % at the static tip angle, reaching certainty at the simulator's
rollover angle (60 deg = 1.154 x 52 deg)."""


class TipRiskCost(BatchTerm):
    """Rollover priced as risk, not tilt: the probability of a rollover (:data:`TIP_RISK`, calibrated
    on MuJoCo rollouts) given the worst tilt of the horizon, z = max over steps of max(|roll| /
    tip_roll, |pitch| / tip_pitch), with the static tip angles :data:`TIP_ROLL_DEG` and
    :data:`TIP_PITCH_DEG`. The worst moment counts (a short excursion past the tip is a rollover),
    not the mean tilt. The weight is the price of a rollover in seconds, so ``weight * raw`` is the
    expected time lost. Infeasible, as :class:`RolloverCost`, past ``limit_deg`` (the simulator's
    rollover event, 60 deg) or with the up axis below horizontal. Dimensionless (a probability)."""

    name = "rollover"

    def __init__(
        self,
        weight: float = 20.0,
        risk: tuple[tuple[float, float], ...] = TIP_RISK,
        tip_roll_deg: float = TIP_ROLL_DEG,
        tip_pitch_deg: float = TIP_PITCH_DEG,
        limit_deg: float = 60.0,
    ) -> None:
        super().__init__(weight)
        knots = [(float(z), float(p)) for z, p in risk]
        zs, ps = [z for z, _ in knots], [p for _, p in knots]
        if len(knots) < 2 or zs != sorted(zs) or len(set(zs)) != len(zs) or ps != sorted(ps):
            raise ValueError(f"TipRiskCost.risk must be >= 2 (z, p) knots, z and p ascending, got {risk!r}")
        if not all(0.0 <= p <= 1.0 and math.isfinite(z) and z >= 0 for z, p in knots):
            raise ValueError(f"TipRiskCost.risk needs z >= 0 and p in [0, 1], got {risk!r}")
        if not (0 < tip_roll_deg <= 90 and 0 < tip_pitch_deg <= 90 and 0 < limit_deg <= 90):
            raise ValueError("TipRiskCost needs tip angles and limit_deg in (0, 90]")
        self.risk = tuple(knots)
        self.tip = (math.radians(tip_roll_deg), math.radians(tip_pitch_deg))
        self.limit = math.radians(limit_deg)

    def probability(self, z: Tensor) -> Tensor:
        """Rollover probability at tilt share ``z`` (any shape): the knots, linearly interpolated."""
        (z0, p0), out = self.risk[0], torch.zeros_like(z)
        for z1, p1 in self.risk[1:]:
            seg = p0 + (p1 - p0) * ((z - z0) / (z1 - z0)).clamp(0.0, 1.0)
            out = torch.where(z >= z0, seg, out)
            z0, p0 = z1, p1
        return torch.where(z >= self.risk[0][0], out, torch.zeros_like(z))

    def score(self, batch, ctx):
        ar, ap = batch.roll.abs(), batch.pitch.abs()
        z = torch.maximum(ar / self.tip[0], ap / self.tip[1]).amax(-1)
        return self.probability(z), rolled_over(batch, ar, ap, self.limit)


class RolloverCost(BatchTerm):
    """|roll| and |pitch| against soft limits, rising steeply towards ``limit`` (default 60 deg).

    Per step and angle: x = max(|a| - soft, 0) / (limit - soft); cost = x^2 / (1 - x) (a barrier,
    x capped just below 1 so it stays finite); mean over the horizon, summed over roll and pitch.
    A sample with any pose past ``limit`` or with the body's up axis below horizontal is infeasible.
    Dimensionless."""

    name = "rollover"

    def __init__(
        self,
        weight: float = 2.0,
        soft_roll_deg: float = 10.0,
        soft_pitch_deg: float = 15.0,
        limit_deg: float = 60.0,
    ) -> None:
        super().__init__(weight)
        if not 0 <= soft_roll_deg < limit_deg or not 0 <= soft_pitch_deg < limit_deg or limit_deg > 90:
            raise ValueError("RolloverCost needs 0 <= soft limits < limit_deg <= 90")
        self.soft_roll = math.radians(soft_roll_deg)
        self.soft_pitch = math.radians(soft_pitch_deg)
        self.limit = math.radians(limit_deg)

    def _barrier(self, abs_angle: Tensor, soft: float) -> Tensor:
        x = ((abs_angle - soft) / (self.limit - soft)).clamp(0.0, 1.0 - 1e-3)
        return x * x / (1.0 - x)

    def score(self, batch, ctx):
        ar, ap = batch.roll.abs(), batch.pitch.abs()
        raw = (self._barrier(ar, self.soft_roll) + self._barrier(ap, self.soft_pitch)).mean(-1)
        return raw, rolled_over(batch, ar, ap, self.limit)


class StuckCost(BatchTerm):
    """Little predicted progress under a commanded |throttle| >= ``min_throttle``.

    expected = sum over commanded steps of ``fraction`` * |throttle| * max_speed * dt (m);
    travelled = predicted path length over those steps (m);
    raw = (share of the horizon under command) * max(0, 1 - travelled / expected), in [0, 1].
    A trajectory standing still under full throttle scores 1; one moving at >= ``fraction`` of the
    commanded speed scores 0. Summing over the horizon tolerates the model's acceleration lag."""

    name = "stuck"

    def __init__(self, weight: float = 3.0, min_throttle: float = 0.2, fraction: float = 0.3) -> None:
        super().__init__(weight)
        self.min_throttle = float(min_throttle)
        self.fraction = float(fraction)

    def score(self, batch, ctx):
        poses = batch.poses
        prev = torch.cat([ctx.pose0[:2].expand(poses.shape[0], 1, 2), poses[:, :-1, :2]], 1)
        step = torch.linalg.vector_norm(poses[..., :2] - prev, dim=-1)
        thr = batch.throttle.abs()
        cmd = (thr >= self.min_throttle).to(poses.dtype)
        expected = (cmd * thr).sum(-1) * (self.fraction * ctx.robot.max_speed * ctx.dt)
        travelled = (cmd * step).sum(-1)
        short = (1.0 - travelled / expected.clamp_min(1e-6)).clamp_min(0.0)
        return cmd.mean(-1) * short, None


class HighCentreCost(ProbedTerm):
    """Terrain under the chassis too high relative to the wheel contact points (from the map).

    For each pose, the wheel contacts (+-wheelbase/2, +-track/2) span a bilinear ground surface; the
    gap = terrain height - that surface is probed at 5 points under the chassis (3 on the centre line
    between the axles, 2 across the middle inside the tyres).
    x = max(0, gap - soft * clearance) / ((1 - soft) * clearance), clearance = robot.ground_clearance;
    raw = mean over the horizon of x^2 (capped); 1 when the chassis touches the terrain. Dimensionless."""

    name = "high_centre"

    def __init__(self, weight: float = 3.0, soft: float = 0.5) -> None:
        super().__init__(weight)
        if not 0 <= soft < 1:
            raise ValueError(f"HighCentreCost.soft must be in [0, 1), got {soft!r}")
        self.soft = float(soft)

    @staticmethod
    def _geometry(r: RobotSpec) -> tuple[float, float, list[tuple[float, float]], list[tuple[float, float]]]:
        hx, hy = r.wheelbase / 2, r.track / 2
        px = hx - r.wheel_radius  # stay clear of the tyres themselves
        py = hy - r.wheel_width
        wheels = [(hx, hy), (hx, -hy), (-hx, hy), (-hx, -hy)]
        # the chassis centre first (MapCost reads it too), then the centre line (a narrow rock
        # between the tyre tracks) and across the middle
        probes = [(0.0, 0.0), (-px, 0.0), (px, 0.0), (0.0, py), (0.0, -py)]
        return hx, hy, wheels, probes

    @staticmethod
    def _weights(probes: list[tuple[float, float]], hx: float, hy: float, like: Tensor) -> tuple[Tensor, ...]:
        """(u, v, 1 - u, 1 - v), (5, 1, 1) each: the probes' bilinear weights between the wheels."""
        pr = torch.tensor(probes, dtype=like.dtype, device=like.device)
        u = ((pr[:, 0] + hx) / (2 * hx))[:, None, None]  # 0 at the rear axle, 1 at the front
        v = ((pr[:, 1] + hy) / (2 * hy))[:, None, None]  # 0 on the right, 1 on the left
        return u, v, 1 - u, 1 - v

    def probe_spec(self, robot):
        _, _, wheels, probes = self._geometry(robot)
        return ProbeSpec(offsets=tuple(wheels + probes), lead=(False,) * 9)

    def score(self, batch, ctx):
        r = ctx.robot
        hx, hy, _, probes = self._geometry(r)
        h = batch.probes(self).height  # (9, K, H): fl, fr, rl, rr, then the probes
        key = (r, h.dtype, h.device)
        cache = self.__dict__.setdefault("_cache", {})
        if key not in cache:  # the probes' bilinear weights, (5, 1, 1) each
            with _normal_tensors():
                cache[key] = self._weights(probes, hx, hy, h)
        u, v, u1, v1 = cache[key]
        hfl, hfr, hrl, hrr = h[0], h[1], h[2], h[3]
        ground = u1 * (v1 * hrr + v * hrl) + u * (v1 * hfr + v * hfl)  # (1-u)((1-v) rr + v rl) + u (...)
        gap = (h[4:] - ground).amax(0)
        clear = r.ground_clearance
        x = ((gap - self.soft * clear) / ((1 - self.soft) * clear)).clamp(0.0, 30.0)
        return (x * x).mean(-1), None


class SteepFaceCost(ProbedTerm):
    """Climbing faces too steep: terrain rising ahead of the leading wheels faster than the robot climbs.

    For each pose the leading wheels (front when throttle >= 0, rear when reversing) probe the terrain
    at 1 and 2 wheel radii ahead along the heading; slope = max rise / distance. x =
    max(0, slope - tan(soft)) / (tan(hard) - tan(soft)); raw = mean over moving steps of x^2 (capped),
    so a face at ``hard_deg`` scores 1 per step. Dimensionless."""

    name = "steep_face"

    def __init__(self, weight: float = 2.0, soft_deg: float = 30.0, hard_deg: float = 55.0) -> None:
        super().__init__(weight)
        if not 0 <= soft_deg < hard_deg < 90:
            raise ValueError("SteepFaceCost needs 0 <= soft_deg < hard_deg < 90")
        self.t_soft = math.tan(math.radians(soft_deg))
        self.t_hard = math.tan(math.radians(hard_deg))

    def probe_spec(self, robot):
        hx, hy = robot.wheelbase / 2, robot.track / 2
        d0, d1 = robot.wheel_radius, 2 * robot.wheel_radius
        # the four wheel contacts (shared with the other terms: the leading pair is the front one
        # when driving forward, the rear one when reversing), then per side the probes 1 and 2 wheel
        # radii ahead of the leading contact (x mirrored when reversing)
        wheels = ((hx, hy), (hx, -hy), (-hx, hy), (-hx, -hy))
        ahead = tuple((ax, ay) for ay in (hy, -hy) for ax in (hx + d0, hx + d1))
        return ProbeSpec(offsets=wheels + ahead, lead=(False,) * 4 + (True,) * 4)

    def score(self, batch, ctx):
        r = ctx.robot
        h = batch.probes(self).height  # (8, K, H): fl, fr, rl, rr, left probes, right probes
        K, H = h.shape[1:]
        # the leading contact: a mirrored front contact (-hx, y) is the rear wheel's point exactly
        fwd = batch.throttle >= 0
        contact = torch.stack([torch.where(fwd, h[0], h[2]), torch.where(fwd, h[1], h[3])])[:, None]
        rise = h[4:].view(2, 2, K, H) - contact  # (side, probe, K, H)
        dists = self._dists(r, h)
        slope = (rise / dists).amax((0, 1))  # (K, H)
        moving = (batch.throttle.abs() > 0.05).to(h.dtype)
        x = ((slope - self.t_soft) / (self.t_hard - self.t_soft)).clamp(0.0, 30.0)
        return (moving * x * x).mean(-1), None

    def _dists(self, r: RobotSpec, like: Tensor) -> Tensor:
        """(2, 1, 1): the probes' distances ahead of the contact (m), cached per robot and device."""
        key = (r, like.dtype, like.device)
        cache = self.__dict__.setdefault("_cache", {})
        if key not in cache:
            with _normal_tensors():
                d = torch.tensor((r.wheel_radius, 2 * r.wheel_radius), dtype=like.dtype, device=like.device)
                cache[key] = d[:, None, None]
        return cache[key]


class MapCost(ProbedTerm):
    """Leaving the map or driving over unknown cells.

    Probed at the centre and the 4 wheel contacts of every pose. raw = mean over the horizon of
    (share of probes off the map within ``margin`` + ``unknown_weight`` x share on unknown cells +
    distance (m) of the centre beyond the margin / 0.1 m). The distance term gives samples that left
    the map a gradient back in. Dimensionless."""

    name = "map"

    def __init__(self, weight: float = 20.0, margin: float = 0.05, unknown_weight: float = 0.5) -> None:
        super().__init__(weight)
        self.margin = float(margin)
        self.unknown_weight = float(unknown_weight)

    def probe_spec(self, robot):
        hx, hy = robot.wheelbase / 2, robot.track / 2
        # the wheel contacts and the centre (shares over the 5 points: their order does not matter)
        return ProbeSpec(
            offsets=((hx, hy), (hx, -hy), (-hx, hy), (-hx, -hy), (0.0, 0.0)), lead=(False,) * 5, known=True
        )

    def score(self, batch, ctx):
        p = batch.probes(self)
        grid: MapGrid = ctx.map  # type: ignore[assignment]
        nx, ny = grid.shape
        x1, y1 = nx * grid.resolution, ny * grid.resolution  # local bounds (origin at 0)
        m = self.margin
        x, y = p.x, p.y
        ins = (x >= 0.0 + m) & (x <= x1 - m) & (y >= 0.0 + m) & (y <= y1 - m)
        dtype = batch.poses.dtype
        off = (~ins).to(dtype).mean(0)
        if p.known is not None or m < 0:
            # known_at = inside the map & a measured stencil; with margin >= 0, ins implies inside
            known = p.known if p.known is not None else torch.ones_like(ins)
            if m < 0:
                known = known & (x >= 0.0) & (x <= x1) & (y >= 0.0) & (y <= y1)
            unknown = (ins & ~known).to(dtype).mean(0)
            share = off + self.unknown_weight * unknown
        else:  # no unknown cell, margin >= 0: the unknown share is 0 (off + 0 == off exactly)
            share = off
        x0, x1w, y0, y1w = ctx.bounds
        cx, cy = batch.x, batch.y
        beyond = (
            (x0 + m - cx).clamp_min(0)
            + (cx - x1w + m).clamp_min(0)
            + (y0 + m - cy).clamp_min(0)
            + (cy - y1w + m).clamp_min(0)
        )
        return (share + beyond / 0.1).mean(-1), None


class ControlCost(BatchTerm):
    """Action smoothness: mean over the horizon of sum_d w_d (a_h,d - a_h-1,d)^2, the first step
    measured from the previous command (``state.actions[-1]``). Units: (action units per step)^2."""

    name = "control"

    def __init__(self, weight: float = 0.5, throttle: float = 1.0, steering: float = 1.0) -> None:
        super().__init__(weight)
        self.w = (float(throttle), float(steering))

    def score(self, batch, ctx):
        actions = batch.actions
        prev = torch.cat([ctx.prev_action.expand(actions.shape[0], 1, 2), actions[:, :-1]], 1)
        d2 = (actions - prev) ** 2
        return (self.w[0] * d2[..., 0] + self.w[1] * d2[..., 1]).mean(-1), None


class PathCost(CostTerm):
    """Following a global path: mean over the horizon of the distance (m) from each predicted xy to
    the nearest point of ``path`` (a (P, 2) polyline sampled densely, e.g. every 5 cm; set with
    :meth:`set_path`). Zero within ``deadband`` m. No path set: 0."""

    name = "path"

    def __init__(self, weight: float = 1.0, deadband: float = 0.05) -> None:
        super().__init__(weight)
        self.deadband = float(deadband)
        self.path: Tensor | None = None

    def set_path(self, xy: Any) -> None:
        """``xy`` (P, 2) metres, or None to switch the term off."""
        self.path = None if xy is None else torch.as_tensor(xy, dtype=torch.float32).reshape(-1, 2)

    def evaluate(self, poses, actions, ctx):
        if self.path is None or self.path.shape[0] == 0:
            return torch.zeros(poses.shape[0], device=poses.device), None
        p = self.path.to(poses.device)
        xy = poses[..., :2].reshape(-1, 2)
        d = torch.cdist(xy, p).amin(-1).reshape(poses.shape[:2])
        return (d - self.deadband).clamp_min(0.0).mean(-1), None


class CostToGoCost(CostTerm):
    """Terminal cost: the global cost-to-go (m-equivalent, from
    :func:`vertiplan.traversability.cost_to_go`) at the last predicted pose, nearest cell of a grid
    set with :meth:`set_field` (``values`` (nx, ny), ``origin``, ``resolution``); off the grid: the
    grid's largest value. No field set: 0."""

    name = "cost_to_go"

    def __init__(self, weight: float = 0.5) -> None:
        super().__init__(weight)
        self.values: Tensor | None = None
        self.origin = (0.0, 0.0)
        self.resolution = 1.0

    def set_field(self, values: Any, origin: Sequence[float], resolution: float) -> None:
        self.values = None if values is None else torch.as_tensor(values, dtype=torch.float32)
        self.origin = (float(origin[0]), float(origin[1]))
        self.resolution = float(resolution)

    def evaluate(self, poses, actions, ctx):
        if self.values is None:
            return torch.zeros(poses.shape[0], device=poses.device), None
        v = self.values.to(poses.device)
        nx, ny = v.shape
        u = torch.floor((poses[:, -1, 0] - self.origin[0]) / self.resolution).long()
        w = torch.floor((poses[:, -1, 1] - self.origin[1]) / self.resolution).long()
        on = (u >= 0) & (u < nx) & (w >= 0) & (w < ny)
        val = v[u.clamp(0, nx - 1), w.clamp(0, ny - 1)]
        return torch.where(on, val, v.max()), None


COST_SETS = ("v2", "v1")
"""Named cost sets, newest (the default) first: ``v2`` prices time along the route and hazards as
risk (:class:`ProgressCost`, :class:`TipRiskCost`); ``v1`` is the set every pipeline used before
(straight-line :class:`GoalCost`, tilt :class:`RolloverCost`), kept so that results stay comparable."""

V2_WEIGHTS = {
    "progress": 1.0,
    "rollover": 20.0,
    "stuck": 1.0,
    "high_centre": 1.0,
    "steep_face": 0.5,
    "map": 20.0,
    "control": 0.5,
}
"""The shared default weights of the ``v2`` set (seconds per unit of each raw term; ``progress`` is
already in seconds). See the README's "Costs" section for how they were chosen."""


def default_costs(cost_set: str = "v2", **weights: float) -> list[CostTerm]:
    """The shared cost set of every MPPI pipeline; ``weights`` override by term name, e.g.
    ``progress=2.0``. ``cost_set``: one of :data:`COST_SETS` (``"v1"``: the set before the costs were
    calibrated, with a ``goal`` term instead of ``progress``)."""
    if cost_set == "v2":
        terms: list[CostTerm] = [
            ProgressCost(V2_WEIGHTS["progress"]),
            TipRiskCost(V2_WEIGHTS["rollover"]),
            StuckCost(V2_WEIGHTS["stuck"]),
            HighCentreCost(V2_WEIGHTS["high_centre"]),
            SteepFaceCost(V2_WEIGHTS["steep_face"]),
            MapCost(V2_WEIGHTS["map"]),
            ControlCost(V2_WEIGHTS["control"]),
        ]
    elif cost_set == "v1":
        terms = [
            GoalCost(),
            RolloverCost(),
            StuckCost(),
            HighCentreCost(),
            SteepFaceCost(),
            MapCost(),
            ControlCost(),
        ]
    else:
        raise ValueError(f"unknown cost set {cost_set!r}; choose one of {COST_SETS}")
    names = {t.name for t in terms}
    unknown = set(weights) - names
    if unknown:
        raise ValueError(f"unknown cost term(s) {sorted(unknown)}; terms of {cost_set} are {sorted(names)}")
    for t in terms:
        if t.name in weights:
            CostTerm.__init__(t, weights[t.name])  # re-validates the weight
    return terms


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
        out = w * torch.nan_to_num(torch.stack(raws), nan=_MAX_RAW, posinf=_MAX_RAW).clamp_(0.0, _MAX_RAW)
        for i, (_, bad) in enumerate(scored):
            if bad is not None:
                out[i] += INFEASIBLE_COST * bad.to(out.dtype)
        return list(out.unbind(0))


@functools.lru_cache(maxsize=64)
def _weights(weights: tuple[float, ...], dtype: torch.dtype, device: torch.device) -> Tensor:
    """(T, 1) term weights as a tensor, built once per weight set (the same values every call)."""
    with _normal_tensors():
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
