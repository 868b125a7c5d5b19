"""The viewer layout (blueprint) a recording opens with: the 3D world framed on the route, the
legend, one plot per cost term, ESS, plan time, |roll|/|pitch| and the text log."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import rerun.blueprint as rrb

__all__ = ["LEGEND_MD", "camera_eye", "default_blueprint"]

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
