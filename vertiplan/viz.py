"""Rerun visualisation of planning: the map, the robot, sampled rollouts, the plan, goal and metrics.

    import vertiplan as vp
    from vertiplan.viz import RerunLogger
    with RerunLogger("episode.rrd", map=m) as log:           # headless: writes an .rrd
        vp.sim.run_episode(sim, planner, goal, logger=log)
    # open it with `rerun episode.rrd` (the viewer ships with rerun-sdk)

Entity layout (all in the world frame, metres):

- ``world/map``            Mesh3D of the elevation map (static), coloured by height, NaN cells left out;
- ``world/robot``          Transform3D of the current pose, with static children ``world/robot/body``
                           (Boxes3D, the chassis), ``world/robot/wheels`` (Cylinders3D) and
                           ``world/robot/axes`` (Arrows3D, body x/y/z);
- ``world/rollouts``       LineStrips3D of the sampled rollouts (lowest cost first), coloured by cost
                           (green = cheap, red = expensive, dark grey = infeasible);
- ``world/plan``           LineStrips3D of the chosen trajectory (current pose + predicted poses), thick
                           magenta, drawn over the rollouts;
- ``world/goal``           Points3D at the goal (radius = the goal tolerance);
- ``world/path``           LineStrips3D of the driven path, a trail that grows every step;
- ``world/global_path``    LineStrips3D of the global path being followed (``Plan.info.global_path``);
- ``world/recorded_path``  LineStrips3D of a recorded run's whole path (bag replay only, static);
- ``legend``               TextDocument: what each colour means (cost ramp, plan, trail, robot axes);
- ``world/target``         Points3D of the point the planner steers at (``Plan.info.target``: a
                           tracker's carrot, pure pursuit's look-ahead point);
- ``world/traversability`` Points3D (static) of a traversability map's cells, 2 cm above the terrain,
                           coloured by the cheapest heading's cost (hard cells red), when the logger is
                           given ``traversability=``;
- ``metrics/cost/<term>``  Scalars: per-term cost of the chosen plan (``Plan.info.costs``),
                           ``metrics/cost/total`` its total;
- ``metrics/ess``, ``metrics/plan_ms``, ``metrics/roll_deg``, ``metrics/pitch_deg``: Scalars;
- ``log``                  TextLog of planner warnings (infeasible, fallback) and the episode result.

Everything is on the ``sim_time`` timeline (a duration, seconds: ``State.time``) and a ``step``
sequence (a bag replay adds ``ros_time``, the recording's own clock, and logs ``world/map`` on the
timeline, one mesh per received map).

Default view (:func:`default_blueprint`): the 3D eye sits high and oblique, looking down at the box
that holds the map and the robot's route (start to goal), so the robot, the rollouts and the plan are
in sight on opening (``follow=True``: the eye tracks the robot instead); on the right the legend, the
total plan cost, one small plot per cost term (each on its own scale), ESS, plan time, |roll|/|pitch|
and the text log. :class:`RerunLogger` sends this layout once it knows the route and the cost terms
(its first step). Each :class:`RerunLogger` owns an explicit ``rr.RecordingStream`` (never the global one), so
loggers in tests or parallel runs do not interfere. Wall-clock ``log_time`` is switched off, so two
runs with the same seed write the same data (up to rerun's row ids).

Size: the map mesh is downsampled (block mean over NaN-aware blocks) to at most ``max_map_vertices``
vertices and only the ``top_n`` lowest-cost rollouts are logged per step (``top_n=None``: all that the
plan carries; build the planner with ``return_rollouts=True, n_rollouts=K`` to get all K samples).
"""

from __future__ import annotations

import contextlib
import math
import os
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import torch

from vertiplan.checks import check_map, resolve_robot
from vertiplan.costs import INFEASIBLE_COST
from vertiplan.geometry import euler_to_matrix
from vertiplan.terrain import rest_height_of
from vertiplan.types import ElevationMap, Goal, Plan, RobotSpec, State

if TYPE_CHECKING:
    from vertiplan.sim import EpisodeResult, Simulator

__all__ = [
    "RerunLogger",
    "new_recording",
    "default_blueprint",
    "map_mesh_arrays",
    "mesh_normals",
    "log_map",
    "log_robot",
    "log_pose",
    "log_global_path",
    "log_target",
    "log_traversability",
    "log_goal",
    "log_rollouts",
    "log_plan",
    "log_metrics",
    "log_path",
    "cost_colors",
    "height_colors",
]

# Colour stops (value in [0, 1] -> RGB) for heights: dark blue-green floor up to light sand tops.
_HEIGHT_STOPS = np.array(
    [
        [0.0, 40, 60, 90],
        [0.25, 50, 120, 110],
        [0.5, 150, 160, 90],
        [0.75, 200, 170, 110],
        [1.0, 245, 235, 215],
    ]
)
# Costs: green (cheap) -> yellow -> red (expensive).
_COST_STOPS = np.array([[0.0, 30, 200, 60], [0.5, 240, 220, 40], [1.0, 220, 40, 30]])
_INFEASIBLE_RGBA = (70, 70, 70, 120)
PLAN_RGBA = (255, 0, 230, 255)
TRAIL_RGBA = (255, 140, 0, 255)
RECORDED_RGBA = (240, 240, 240, 200)


def _ramp(v: np.ndarray, stops: np.ndarray, alpha: int = 255) -> np.ndarray:
    """Piecewise-linear colour map: values (N,) in [0, 1] -> (N, 4) uint8 RGBA."""
    v = np.clip(np.nan_to_num(np.asarray(v, dtype=np.float64), nan=0.0), 0.0, 1.0)
    rgb = np.stack([np.interp(v, stops[:, 0], stops[:, c]) for c in (1, 2, 3)], -1)
    out = np.empty((len(v), 4), dtype=np.uint8)
    out[:, :3] = np.round(rgb).astype(np.uint8)
    out[:, 3] = alpha
    return out


def height_colors(z: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(N,) heights (m) -> (N, 4) uint8 RGBA, ``lo`` dark to ``hi`` light."""
    span = hi - lo if hi > lo else 1.0
    return _ramp((np.asarray(z) - lo) / span, _HEIGHT_STOPS)


def cost_colors(costs: np.ndarray, alpha: int = 200) -> np.ndarray:
    """(N,) rollout costs -> (N, 4) uint8 RGBA: green (lowest feasible) to red (highest feasible) by rank
    of log-cost; infeasible (cost >= INFEASIBLE_COST or non-finite) dark grey, translucent."""
    c = np.asarray(costs, dtype=np.float64).reshape(-1)
    out = np.empty((len(c), 4), dtype=np.uint8)
    out[:] = _INFEASIBLE_RGBA
    ok = np.isfinite(c) & (c < INFEASIBLE_COST)
    if ok.any():
        # log scale: MPPI costs span orders of magnitude; a linear map would paint all but one sample red
        lc = np.log1p(np.maximum(c[ok] - c[ok].min(), 0.0))
        span = lc.max()
        out[ok] = _ramp(lc / span if span > 0 else np.zeros_like(lc), _COST_STOPS, alpha)
    return out


LEGEND_MD = """\
**plan** thick magenta · **rollouts** by cost (log scale): green cheap → yellow → red costly,
grey infeasible · **trail** orange driven, white recorded · **robot** blue, red arrow = heading ·
**goal** pink sphere
"""


def camera_eye(
    box: tuple[float, float, float, float], z: tuple[float, float] = (0.0, 0.0)
) -> tuple[np.ndarray, np.ndarray]:
    """Eye position and look target (3,) that frame the xy ``box`` (x0, x1, y0, y1) from high up and to
    the side: about 56 deg above the horizon, from the -y side and a little behind (-x), far enough
    that the whole box fits the view (the viewer's default field of view is ~55 deg)."""
    x0, x1, y0, y1 = (float(v) for v in box)
    target = np.array([(x0 + x1) / 2, (y0 + y1) / 2, float(np.mean(z))])
    span = max(x1 - x0, 1.6 * (y1 - y0), 0.8)
    direction = np.array([-0.25, -0.8, 1.3])
    eye = target + direction / np.linalg.norm(direction) * 0.95 * span
    return eye, target


def default_blueprint(
    box: tuple[float, float, float, float] | None = None,
    z: tuple[float, float] = (0.0, 0.0),
    terms: list[str] | tuple[str, ...] = (),
    follow: bool = False,
    timeline: str | None = None,
    extra_plots: dict[str, list[str]] | None = None,
) -> rrb.Blueprint:
    """Viewer layout: the 3D world on the left, eye framed on ``box`` (x0, x1, y0, y1; see
    :func:`camera_eye`; None: the viewer's own default); ``follow`` tracks ``world/robot``. On the right:
    the legend, the total plan cost, one panel per cost term in ``terms`` (each readable on its own
    scale), ESS, plan time, |roll|/|pitch| and the text log. ``extra_plots`` {panel name: entity paths}
    adds panels (e.g. a replay's planned vs recorded commands) beside the total; ``timeline`` is the
    one the viewer opens on (default: the viewer's choice)."""
    eye = None
    if box is not None:
        position, target = camera_eye(box, z)
        eye = rrb.EyeControls3D(
            kind=rrb.Eye3DKind.Orbital,
            position=position,
            look_target=target,
            eye_up=(0.0, 0.0, 1.0),
            tracking_entity="/world/robot" if follow else None,
        )
    hidden = rrb.PlotLegend(visible=False)  # each panel's title names its one series
    term_views = [
        rrb.TimeSeriesView(contents=[f"/metrics/cost/{t}"], name=f"cost: {t}", plot_legend=hidden)
        for t in terms
    ]
    right: list[Any] = [
        rrb.TextDocumentView(origin="/legend", name="legend"),
        rrb.TimeSeriesView(contents=["/metrics/cost/total"], name="plan cost: total", plot_legend=hidden),
    ]
    shares = [1.0, 1.2]
    for name, paths in (extra_plots or {}).items():
        right.append(rrb.TimeSeriesView(contents=list(paths), name=name))
        shares.append(1.2)
    if term_views:
        right.append(rrb.Grid(*term_views, grid_columns=2, name="plan cost per term"))
        shares.append(1.0 * math.ceil(len(term_views) / 2))
    elif not terms:
        right.append(rrb.TimeSeriesView(origin="/metrics/cost", name="plan cost per term"))
        shares.append(1.5)
    right += [
        rrb.Tabs(
            rrb.TimeSeriesView(contents=["/metrics/ess"], name="effective sample size", plot_legend=hidden),
            rrb.TimeSeriesView(contents=["/metrics/plan_ms"], name="plan time (ms)", plot_legend=hidden),
            rrb.TimeSeriesView(
                contents=["/metrics/roll_deg", "/metrics/pitch_deg"], name="|roll|, |pitch| (deg)"
            ),
        ),
        rrb.TextLogView(origin="/log", name="log"),
    ]
    shares += [1.3, 0.8]
    parts: list[Any] = [
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/world", name="world", eye_controls=eye),
            rrb.Vertical(*right, row_shares=shares),
            column_shares=[2, 1],
        )
    ]
    if timeline is not None:
        parts.append(rrb.TimePanel(state="collapsed", timeline=timeline))
    return rrb.Blueprint(*parts, collapse_panels=True)


def _check_rrd_path(path: str | Path) -> Path:
    """``path`` as a Path when an .rrd can be written there (ValueError otherwise)."""
    path = Path(path)
    if path.suffix != ".rrd":
        raise ValueError(f"rerun recordings are .rrd files, got {str(path)!r}")
    if not path.parent.exists():
        raise ValueError(f"folder {str(path.parent)!r} for the recording does not exist")
    from vertiplan.files import check_writable

    check_writable(path, "recording")  # a directory or an unwritable place: say so before rerun does
    return path


def new_recording(
    path: str | Path | None = None,
    *,
    spawn: bool = False,
    recording_id: str | None = None,
    application_id: str = "vertiplan",
    blueprint: bool = True,
) -> rr.RecordingStream:
    """An explicit (non-global) recording stream writing to ``path`` (.rrd) and/or a spawned viewer.

    Args:
        path: .rrd file to write (its folder must exist); None with ``spawn=False`` raises ValueError.
        spawn: also start the rerun viewer and stream to it live.
        recording_id: rerun recording id (default a random UUID); same id = same recording in a viewer.
        blueprint: send :func:`default_blueprint` now (False: the caller sends its own layout later,
            e.g. :class:`RerunLogger` once it knows the route, so the file holds one layout).
    """
    if path is None and not spawn:
        raise ValueError("new_recording needs a path to write an .rrd to, or spawn=True for a live viewer")
    if path is not None:
        path = _check_rrd_path(path)
    # headless: batch rows into few large chunks (per-chunk overhead dominates small per-step logs);
    # live: the default low-latency batching so the viewer updates every step
    batcher = None if spawn else rr.ChunkBatcherConfig(flush_tick=5.0, flush_num_bytes=8 << 20)
    rec = rr.RecordingStream(
        application_id, recording_id=recording_id or str(uuid.uuid4()), batcher_config=batcher
    )
    rec.set_log_time_enabled(False)  # no wall-clock column: deterministic, smaller files
    if spawn:
        # start the viewer without connecting, then send to it and (optionally) the file at once
        rec.spawn(connect=False)
        sinks = [rr.GrpcSink()] + ([rr.FileSink(str(path))] if path is not None else [])
        rec.set_sinks(*sinks, default_blueprint=default_blueprint() if blueprint else None)
    else:
        rec.save(str(path), default_blueprint=default_blueprint() if blueprint else None)
    return rec


# ------------------------------------------------------------------------------------------------ map
def map_mesh_arrays(
    m: ElevationMap, max_vertices: int = 20000
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Triangle mesh of an elevation map, downsampled to at most ``max_vertices`` vertices.

    Cells are averaged in ``s x s`` blocks (NaN-aware; a block with no known cell is unknown), the
    smallest ``s`` that fits. One vertex per known (block) cell centre; each 2 x 2 group of known
    vertices gives two triangles, so unknown cells leave holes instead of being drawn at a made-up height.

    Returns:
        vertices (V, 3) float32 (x, y, z) m, triangles (T, 3) uint32, colours (V, 4) uint8, stride s.
    """
    check_map(m)
    if max_vertices < 4:
        raise ValueError(f"max_vertices must be >= 4, got {max_vertices}")
    h = np.asarray(m.heights, dtype=np.float64)
    nx, ny = h.shape
    s = max(1, math.ceil(math.sqrt(nx * ny / max_vertices)))
    while math.ceil(nx / s) * math.ceil(ny / s) > max_vertices:
        s += 1
    bx, by = math.ceil(nx / s), math.ceil(ny / s)
    if s > 1:
        pad = np.full((bx * s, by * s), np.nan)
        pad[:nx, :ny] = h
        blocks = pad.reshape(bx, s, by, s)
        known = np.isfinite(blocks)
        n = known.sum((1, 3))
        hb = np.where(n > 0, np.where(known, blocks, 0.0).sum((1, 3)) / np.maximum(n, 1), np.nan)
        # block centre = mean of the centres of its cells that exist (edge blocks may be partial)
        cx = np.array([(min((i + 1) * s, nx) + i * s) / 2.0 for i in range(bx)])
        cy = np.array([(min((j + 1) * s, ny) + j * s) / 2.0 for j in range(by)])
    else:
        hb = h
        cx, cy = np.arange(nx) + 0.5, np.arange(ny) + 0.5
    xs = m.origin[0] + cx * m.resolution
    ys = m.origin[1] + cy * m.resolution
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    ok = np.isfinite(hb)
    index = np.full(hb.shape, -1, dtype=np.int64)
    index[ok] = np.arange(int(ok.sum()))
    verts = np.stack([X[ok], Y[ok], hb[ok]], -1).astype(np.float32)
    a, b = index[:-1, :-1], index[1:, :-1]  # quad corners (i, j), (i+1, j), (i, j+1), (i+1, j+1)
    c, d = index[:-1, 1:], index[1:, 1:]
    quad = (a >= 0) & (b >= 0) & (c >= 0) & (d >= 0)
    # counter-clockwise seen from above (+z): normals point up
    t1 = np.stack([a[quad], b[quad], d[quad]], -1)
    t2 = np.stack([a[quad], d[quad], c[quad]], -1)
    tris = np.concatenate([t1, t2], 0).astype(np.uint32)
    lo, hi = m.height_range()
    return verts, tris, height_colors(verts[:, 2], lo, hi), s


def mesh_normals(verts: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Unit vertex normals (V, 3) float32: area-weighted sum of the normals of the triangles (T, 3) around
    each vertex (so the viewer shades the terrain's relief); (0, 0, 1) for a vertex in no triangle."""
    v = np.asarray(verts, dtype=np.float64)
    t = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
    face = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])  # length = 2 x area
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, t[:, k], face)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    out = np.where(norm > 0, n / np.where(norm > 0, norm, 1.0), [0.0, 0.0, 1.0])
    return out.astype(np.float32)


def log_map(
    rec: rr.RecordingStream, m: ElevationMap, path: str = "world/map", max_vertices: int = 20000
) -> int:
    """Log ``m`` as a static Mesh3D at ``path`` (height colours, vertex normals); returns the stride used."""
    verts, tris, colors, s = map_mesh_arrays(m, max_vertices)
    mesh = rr.Mesh3D(
        vertex_positions=verts,
        triangle_indices=tris,
        vertex_normals=mesh_normals(verts, tris),
        vertex_colors=colors,
    )
    rec.log(path, mesh, static=True)
    return s


# ---------------------------------------------------------------------------------------------- robot
def _rotation(pose: np.ndarray) -> np.ndarray:
    return euler_to_matrix(torch.as_tensor(np.asarray(pose[3:6], dtype=np.float64))).numpy()


def log_robot(rec: rr.RecordingStream, robot: RobotSpec | None = None, path: str = "world/robot") -> None:
    """Log the robot's static geometry (chassis box, body axes) under ``path`` (body frame)."""
    robot = resolve_robot(robot)
    half = [robot.chassis_length / 2, robot.chassis_width / 2, robot.chassis_height / 2]
    rec.log(
        f"{path}/body",
        rr.Boxes3D(half_sizes=[half], colors=[(60, 130, 230, 255)], fill_mode="solid"),
        static=True,
    )
    # wheels: axles along body y, touching the ground when the chassis frame is at its rest height
    hx, hy = 0.5 * robot.wheelbase, 0.5 * robot.track
    zc = robot.wheel_radius - rest_height_of(robot)
    s = math.sqrt(0.5)
    rec.log(
        f"{path}/wheels",
        rr.Cylinders3D(
            lengths=[robot.wheel_width] * 4,
            radii=[robot.wheel_radius] * 4,
            centers=[[hx, hy, zc], [hx, -hy, zc], [-hx, hy, zc], [-hx, -hy, zc]],
            quaternions=[[s, 0.0, 0.0, s]] * 4,  # xyzw: +90 deg about x takes the cylinder's z axis to y
            colors=[(30, 30, 30, 255)] * 4,
            fill_mode="solid",
        ),
        static=True,
    )
    # from the top of the chassis, the x (heading) arrow reaching well past the front bumper: inside the
    # box, or starting at its centre, it would be hidden by the body
    L, top = robot.chassis_length, 0.5 * robot.chassis_height + 0.01
    rec.log(
        f"{path}/axes",
        rr.Arrows3D(
            origins=[[0, 0, top]] * 3,
            vectors=[[0.85 * L, 0, 0], [0, 0.35 * L, 0], [0, 0, 0.35 * L]],
            colors=[(240, 30, 30), (40, 210, 40), (60, 110, 255)],
            radii=[0.012, 0.007, 0.007],
        ),
        static=True,
    )


def log_pose(rec: rr.RecordingStream, pose: np.ndarray, path: str = "world/robot") -> None:
    """Log the robot's pose (6,) (x, y, z, roll, pitch, yaw) as a Transform3D at the current time."""
    pose = np.asarray(pose, dtype=np.float64).reshape(6)
    rec.log(path, rr.Transform3D(translation=pose[:3], mat3x3=_rotation(pose)))


def log_goal(rec: rr.RecordingStream, goal: Goal, z: float = 0.0, path: str = "world/goal") -> None:
    """Log ``goal`` as a Points3D at (x, y, z) with radius = its tolerance."""
    rec.log(
        path,
        rr.Points3D(
            [[goal.x, goal.y, z]], radii=[goal.tolerance], colors=[(250, 60, 200, 160)], labels=["goal"]
        ),
    )


def log_rollouts(
    rec: rr.RecordingStream,
    rollouts: np.ndarray,
    costs: np.ndarray,
    start: np.ndarray | None = None,
    top_n: int | None = 32,
    path: str = "world/rollouts",
) -> int:
    """Log sampled rollouts (N, H, 6) as LineStrips3D coloured by cost (N,); ``start`` (6,) prepended.

    Only the ``top_n`` lowest-cost ones are logged (None: all). Returns the number logged.
    """
    R = np.asarray(rollouts, dtype=np.float32)
    c = np.asarray(costs, dtype=np.float64).reshape(-1)
    if R.ndim != 3 or R.shape[-1] != 6 or R.shape[0] != len(c):
        raise ValueError(f"rollouts must be (N, H, 6) with N costs, got {R.shape} and {c.shape}")
    order = np.argsort(np.where(np.isfinite(c), c, np.inf), kind="stable")
    if top_n is not None:
        order = order[: max(0, int(top_n))]
    pts = R[order, :, :3]
    if start is not None:
        s = np.broadcast_to(np.asarray(start, dtype=np.float32)[:3], (len(order), 1, 3))
        pts = np.concatenate([s, pts], 1)
    # cheapest drawn last (on top) and widest
    rec.log(path, rr.LineStrips3D(list(pts[::-1]), colors=cost_colors(c[order])[::-1], radii=0.003))
    return len(order)


def log_plan(
    rec: rr.RecordingStream, plan: Plan, start: np.ndarray | None = None, path: str = "world/plan"
) -> None:
    """Log the chosen trajectory ``plan.poses`` (H, 6) (with ``start`` (6,) prepended) as a thick strip."""
    pts = np.asarray(plan.poses, dtype=np.float32)[:, :3]
    if start is not None:
        pts = np.concatenate([np.asarray(start, dtype=np.float32)[None, :3], pts], 0)
    # magenta and thick: it must stand out from the robot (blue) and the rollouts (green to red)
    rec.log(path, rr.LineStrips3D([pts], colors=[PLAN_RGBA], radii=0.014, labels=["plan"]))


def log_metrics(
    rec: rr.RecordingStream, plan: Plan, pose: np.ndarray | None = None, prefix: str = "metrics"
) -> dict:
    """Log the plan's per-term costs, total cost, ESS and plan time (ms) as Scalars; and |roll|, |pitch|
    (deg) of ``pose``. Returns {entity path: value} of what was logged."""
    info = plan.info
    vals: dict[str, float] = {f"{prefix}/cost/total": float(plan.cost)}
    for term, v in info.costs.items():
        vals[f"{prefix}/cost/{term}"] = float(v)
    if info.ess is not None:
        vals[f"{prefix}/ess"] = float(info.ess)
    vals[f"{prefix}/plan_ms"] = 1e3 * info.seconds.total
    if pose is not None:
        vals[f"{prefix}/roll_deg"] = math.degrees(abs(float(pose[3])))
        vals[f"{prefix}/pitch_deg"] = math.degrees(abs(float(pose[4])))
    for p, v in vals.items():
        if math.isfinite(v):
            rec.log(p, rr.Scalars([v]))
    return vals


def log_global_path(
    rec: rr.RecordingStream, waypoints: np.ndarray, m: ElevationMap | None, path: str = "world/global_path"
) -> None:
    """Log a global path's (N, 3) (x, y, yaw) waypoints as one strip, 3 cm above the map surface."""
    xy = np.asarray(waypoints, dtype=np.float64)[:, :2]
    z = np.zeros(len(xy))
    if m is not None:
        from vertiplan.terrain import height_at

        z = np.nan_to_num(np.asarray(height_at(m, xy), dtype=np.float64), nan=0.0)
    pts = np.concatenate([xy, z[:, None] + 0.03], 1).astype(np.float32)
    rec.log(path, rr.LineStrips3D([pts], colors=[(180, 60, 255, 255)], radii=0.005, labels=["global path"]))


def log_target(rec: rr.RecordingStream, xy: np.ndarray, z: float, path: str = "world/target") -> None:
    """Log the point (x, y) the planner steers at, ``z`` m high."""
    pt = np.array([[float(xy[0]), float(xy[1]), z]], dtype=np.float32)
    rec.log(path, rr.Points3D(pt, colors=[(255, 220, 0, 255)], radii=0.03, labels=["target"]))


def log_traversability(
    rec: rr.RecordingStream, tm: Any, m: ElevationMap | None, path: str = "world/traversability"
) -> None:
    """Log a :class:`vertiplan.traversability.TraversabilityMap` as static coloured points (one per
    cell, cheapest heading; hard-at-every-heading cells red), 2 cm above the map surface."""
    xs, ys = tm.centres()
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    xy = np.stack([X.ravel(), Y.ravel()], -1)
    z = np.zeros(len(xy))
    if m is not None:
        from vertiplan.terrain import height_at

        z = np.nan_to_num(np.asarray(height_at(m, xy), dtype=np.float64), nan=0.0)
    cost = tm.min_cost().ravel()
    colors = cost_colors(cost / max(float(tm.hard_cost), 1e-9), alpha=160)
    hard = tm.hard_all().ravel()
    colors[hard] = (220, 30, 30, 200)
    pts = np.concatenate([xy, z[:, None] + 0.02], 1).astype(np.float32)
    rec.log(path, rr.Points3D(pts, colors=colors, radii=0.4 * tm.resolution), static=True)


def log_path(
    rec: rr.RecordingStream,
    poses: np.ndarray,
    path: str = "world/path",
    color: tuple[int, int, int, int] = TRAIL_RGBA,
    label: str = "driven",
    static: bool = False,
) -> None:
    """Log a driven path (T, 6) as one strip (orange; ``color``/``label`` for a recorded path)."""
    pts = np.asarray(poses, dtype=np.float32).reshape(-1, 6)[:, :3]
    rec.log(path, rr.LineStrips3D([pts], colors=[color], radii=0.006, labels=[label]), static=static)


def _cost_terms(plan: Plan) -> list[str]:
    """Names of the plan's per-term costs (the plots the layout gets one panel each for)."""
    return [str(k) for k in plan.info.costs]


# --------------------------------------------------------------------------------------------- logger
class RerunLogger:
    """Episode logger for :func:`vertiplan.sim.run_episode` (``log_step(sim, state, plan, goal)``) and for
    open-loop planning (:meth:`log_plan_step`), writing one recording.

    Args:
        path: .rrd file to write, or None with ``spawn=True``.
        map: the map to log (else taken from ``sim.map`` at the first step).
        spawn: also open the live viewer.
        top_n: rollouts logged per step, lowest cost first (None: all the plan carries).
        robot: geometry for the chassis box (else ``sim.robot``, else V4W).
        max_map_vertices: mesh size bound (see :func:`map_mesh_arrays`).
        recording_id: rerun recording id (default random).
        follow: the default 3D eye tracks the robot (else it stays framed on the map and the route).
        route: (x0, x1, y0, y1) box the default eye frames (default: the start pose and the goal of
            the first step, 0.5 m around them, within the map).
        timeline, extra_plots: see :func:`default_blueprint`.
        traversability: a :class:`vertiplan.traversability.TraversabilityMap` to show as a layer
            (e.g. ``planner.global_planner.trav`` of an ``ompl-*`` pipeline).
    """

    def __init__(
        self,
        path: str | Path | None = None,
        *,
        map: ElevationMap | None = None,
        spawn: bool = False,
        top_n: int | None = 32,
        robot: RobotSpec | None = None,
        max_map_vertices: int = 20000,
        recording_id: str | None = None,
        follow: bool = False,
        route: tuple[float, float, float, float] | None = None,
        timeline: str | None = None,
        extra_plots: dict[str, list[str]] | None = None,
        traversability: Any = None,
    ) -> None:
        self.path = None if path is None else _check_rrd_path(path)
        # rerun writes the file as it goes: write a temporary .rrd beside it and move it into place on
        # close(), so a failed or interrupted run never replaces an earlier recording (abort() drops it)
        self._tmp = None
        if self.path is not None:
            self._tmp = self.path.with_name(f".{self.path.name}.tmp{os.getpid()}.rrd")
        self.rec = new_recording(self._tmp, spawn=spawn, recording_id=recording_id, blueprint=False)
        self.top_n = top_n
        self.max_map_vertices = int(max_map_vertices)
        self.robot = robot
        self.map = map
        self.steps = 0
        self._map_logged = False
        self._robot_logged = False
        self._goal: Goal | None = None
        self._closed = False
        self.follow = bool(follow)
        self.route = route
        self.timeline = timeline
        self.extra_plots = extra_plots
        self._trail: list[np.ndarray] = []
        self._blueprint_sent = False
        self.rec.log("legend", rr.TextDocument(LEGEND_MD, media_type=rr.MediaType.MARKDOWN), static=True)
        self.traversability = traversability
        if map is not None:
            self._log_map(map)

    def _log_map(self, m: ElevationMap) -> None:
        log_map(self.rec, m, max_vertices=self.max_map_vertices)
        self.map = m
        self._map_logged = True
        if self.traversability is not None:
            log_traversability(self.rec, self.traversability, m)

    def log_map_at(self, m: ElevationMap, t: float) -> None:
        """Log ``m`` as the map from time ``t`` (s) on (a map stream: each received map replaces the
        last on the timeline). Use instead of a static ``map=``: a static map hides the timeline's."""
        self.set_time(t)
        verts, tris, colors, _ = map_mesh_arrays(m, self.max_map_vertices)
        mesh = rr.Mesh3D(
            vertex_positions=verts,
            triangle_indices=tris,
            vertex_normals=mesh_normals(verts, tris),
            vertex_colors=colors,
        )
        self.rec.log("world/map", mesh)
        self.map = m
        self._map_logged = True

    def send_blueprint(self, state: State, goal: Goal, terms: list[str]) -> None:
        """Send the default layout framed on the route (``route``, else the start and the goal) and
        with one panel per cost term (done by the first logged step)."""
        if self.route is not None:
            box = tuple(float(v) for v in self.route)
        else:
            xs = (float(state.pose[0]), goal.x)
            ys = (float(state.pose[1]), goal.y)
            box = (min(xs) - 0.5, max(xs) + 0.5, min(ys) - 0.5, max(ys) + 0.5)
            if self.map is not None:
                b = self.map.bounds
                clipped = (max(box[0], b[0]), min(box[1], b[1]), max(box[2], b[2]), min(box[3], b[3]))
                if clipped[1] > clipped[0] and clipped[3] > clipped[2]:
                    box = clipped
        z = self.map.height_range() if self.map is not None else (float(state.pose[2]),) * 2
        bp = default_blueprint(
            box, z, terms, follow=self.follow, timeline=self.timeline, extra_plots=self.extra_plots
        )
        self.rec.send_blueprint(bp)
        self._blueprint_sent = True

    def _log_trail(self, pose: np.ndarray) -> None:
        """Grow the driven-path trail by ``pose`` (6,) and log it (visible during playback)."""
        self._trail.append(np.asarray(pose, dtype=np.float64)[:6].copy())
        if len(self._trail) > 1:
            log_path(self.rec, np.asarray(self._trail))

    def _ground(self, x: float, y: float) -> float:
        if self.map is None:
            return 0.0
        from vertiplan.terrain import height_at

        z = float(height_at(self.map, np.array([x, y])))
        return z if math.isfinite(z) else 0.0

    def set_time(self, t: float, step: int | None = None) -> None:
        """Set the ``sim_time`` (s) and ``step`` timelines for what is logged next."""
        self.rec.set_time("sim_time", duration=float(t))
        self.rec.set_time("step", sequence=int(self.steps if step is None else step))

    def log_plan_step(self, state: State, plan: Plan, goal: Goal, robot: RobotSpec | None = None) -> None:
        """Log one planning step: pose, goal (when it changes), rollouts, plan, metrics, warnings."""
        if self._closed:
            raise ValueError("this RerunLogger is closed")
        if not self._robot_logged:
            log_robot(self.rec, robot or self.robot)
            self._robot_logged = True
        self.set_time(state.time)
        if not self._blueprint_sent:
            self.send_blueprint(state, goal, _cost_terms(plan))
        log_pose(self.rec, state.pose)
        self._log_trail(state.pose)
        if goal != self._goal:
            log_goal(self.rec, goal, self._ground(goal.x, goal.y) + 0.05)
            self._goal = goal
        info = plan.info
        if info.rollouts is not None and info.rollout_costs is not None:
            log_rollouts(self.rec, info.rollouts, info.rollout_costs, state.pose, self.top_n)
        if info.global_path is not None:
            log_global_path(self.rec, info.global_path, self.map)
        if info.target is not None:
            log_target(self.rec, info.target, self._ground(*info.target[:2]) + 0.05)
        log_plan(self.rec, plan, state.pose)
        log_metrics(self.rec, plan, state.pose)
        if info.infeasible or info.fallback:
            level = rr.TextLogLevel.WARN if info.infeasible else rr.TextLogLevel.INFO
            self.rec.log("log", rr.TextLog(info.reason or str(info.fallback), level=level))
        self.steps += 1

    def log_step(self, sim: Simulator, state: State, plan: Plan, goal: Goal) -> None:
        """``run_episode`` hook: called each control step before the plan's first action is applied."""
        if not self._map_logged:
            self._log_map(sim.map)
        self.log_plan_step(state, plan, goal, robot=self.robot or sim.robot)

    def log_result(self, result: EpisodeResult) -> None:
        """``run_episode`` hook at the end: the final pose, the driven path and the outcome text."""
        self.set_time(result.time)
        poses = np.asarray(result.poses)
        if len(poses):
            log_pose(self.rec, poses[-1])
            log_path(self.rec, poses)
            self._trail = [p for p in poses]
        level = rr.TextLogLevel.INFO if result.success else rr.TextLogLevel.WARN
        self.rec.log("log", rr.TextLog(f"episode end: {result.summary()}", level=level))

    def close(self) -> None:
        """Flush everything to the file/viewer (the .rrd is complete after this)."""
        if not self._closed:
            if not self._blueprint_sent:  # nothing was planned: the generic layout, framed on the map
                self.rec.send_blueprint(default_blueprint(self.map.bounds if self.map is not None else None))
                self._blueprint_sent = True
            self.rec.flush()
            self.rec.disconnect()
            self._closed = True
            if self._tmp is not None:
                os.replace(self._tmp, self.path)

    def abort(self) -> None:
        """Stop recording and drop the file being written: ``path`` keeps what it held before."""
        if not self._closed:
            self._closed = True
            with contextlib.suppress(Exception):
                self.rec.disconnect()
            if self._tmp is not None:
                with contextlib.suppress(FileNotFoundError):
                    self._tmp.unlink()

    def __enter__(self) -> RerunLogger:
        return self

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
