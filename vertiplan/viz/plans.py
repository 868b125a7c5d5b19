"""One planning step's output: the sampled rollouts coloured by cost, the chosen plan, and the
plan's metrics (per-term costs, ESS, plan time, |roll|/|pitch|) as plotted scalars."""

from __future__ import annotations

import math

import numpy as np
import rerun as rr

from vertiplan.types import Plan
from vertiplan.viz.colors import PLAN_RGBA, cost_colors

__all__ = ["log_rollouts", "log_plan", "log_metrics"]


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
