"""The viewer layout (blueprint) a recording opens with: the 3D world framed on the route, the
legend, one plot per cost term, ESS, plan time, |roll|/|pitch| and the text log; and the stretch of
the run it settles on (``opening``).

rerun's blueprint holds no time cursor (rerun-sdk 0.46: "The time panel blueprint has no field for the
position of the time cursor"): a file plays from step 0 and stops at its end. What it holds is a time
selection and a loop mode: with ``opening=(first, last)`` the viewer plays from step 0 into those
steps and loops over them (:func:`opening_steps`: a few seconds of plans mid-run), so it settles on the
planner at work instead of the end of the run; the loop button in the time panel turns it off.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import rerun.blueprint as rrb

__all__ = [
    "LEGEND_MD",
    "OPENING_STEPS",
    "camera_eye",
    "opening_steps",
    "eye_controls",
    "side_panels",
    "time_panel",
    "default_blueprint",
]

OPENING_STEPS = 30
"""Steps the opening loop spans: 3 s of the run at the 10 Hz control rate, 1 s at the viewer's 30 fps."""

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


def opening_steps(steps: list[int] | tuple[int, ...], n: int = OPENING_STEPS) -> tuple[int, int] | None:
    """(first, last) step of the ``n`` consecutive ``steps`` (those that logged rollouts, in any order)
    around the middle of the run: the stretch a recording opens on. None when ``steps`` is empty."""
    s = sorted(int(k) for k in steps)
    if not s:
        return None
    lo = max(0, len(s) // 2 - n // 2)
    hi = min(len(s), lo + n)
    lo = max(0, hi - n)
    return s[lo], s[hi - 1]


def eye_controls(
    box: tuple[float, float, float, float], z: tuple[float, float] = (0.0, 0.0), follow: bool = False
) -> rrb.EyeControls3D:
    """The 3D eye of :func:`camera_eye` on ``box`` (x0, x1, y0, y1), orbiting; ``follow`` tracks
    ``world/robot``."""
    position, target = camera_eye(box, z)
    return rrb.EyeControls3D(
        kind=rrb.Eye3DKind.Orbital,
        position=position,
        look_target=target,
        eye_up=(0.0, 0.0, 1.0),
        tracking_entity="/world/robot" if follow else None,
    )


def side_panels(
    terms: list[str] | tuple[str, ...] = (), extra_plots: dict[str, list[str]] | None = None
) -> rrb.Vertical:
    """The right-hand column: the legend, the total plan cost, ``extra_plots`` {panel name: entity
    paths}, one panel per cost term in ``terms`` (each on its own scale), ESS / plan time /
    |roll|, |pitch| tabs and the text log."""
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
    return rrb.Vertical(*right, row_shares=shares)


def time_panel(timeline: str | None = None, opening: tuple[int, int] | None = None) -> rrb.TimePanel | None:
    """The collapsed time panel on ``timeline``; with ``opening`` (first, last) steps, on the ``step``
    timeline, looping over that selection. None when neither is given (the viewer's own panel)."""
    if opening is None:
        return None if timeline is None else rrb.TimePanel(state="collapsed", timeline=timeline)
    return rrb.TimePanel(
        state="collapsed",
        timeline="step",
        loop_mode="selection",
        time_selection=rrb.components.AbsoluteTimeRange(int(opening[0]), int(opening[1])),
    )


def default_blueprint(
    box: tuple[float, float, float, float] | None = None,
    z: tuple[float, float] = (0.0, 0.0),
    terms: list[str] | tuple[str, ...] = (),
    follow: bool = False,
    timeline: str | None = None,
    extra_plots: dict[str, list[str]] | None = None,
    opening: tuple[int, int] | None = None,
) -> rrb.Blueprint:
    """Viewer layout: the 3D world on the left, eye framed on ``box`` (x0, x1, y0, y1; see
    :func:`camera_eye`; None: the viewer's own default); ``follow`` tracks ``world/robot``. On the right
    (:func:`side_panels`): the legend, the total plan cost, one panel per cost term in ``terms`` (each
    readable on its own scale), ESS, plan time, |roll|/|pitch| and the text log. ``extra_plots``
    {panel name: entity paths} adds panels (e.g. a replay's planned vs recorded commands) beside the
    total; ``timeline`` is the one the viewer opens on (default: the viewer's choice); ``opening``
    (first, last) ``step`` s the viewer plays into and loops over (:func:`time_panel`; it replaces
    ``timeline``)."""
    parts: list[Any] = [
        rrb.Horizontal(
            rrb.Spatial3DView(
                origin="/world",
                name="world",
                eye_controls=None if box is None else eye_controls(box, z, follow),
            ),
            side_panels(terms, extra_plots),
            column_shares=[2, 1],
        )
    ]
    panel = time_panel(timeline, opening)
    if panel is not None:
        parts.append(panel)
    return rrb.Blueprint(*parts, collapse_panels=True)
