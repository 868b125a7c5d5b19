"""The visualisation's palette: height and cost colour ramps and the fixed colours of the plan, the
driven trail and a recorded path (RGBA, uint8)."""

from __future__ import annotations

import numpy as np

from vertiplan.costs import INFEASIBLE_COST

__all__ = ["height_colors", "cost_colors", "PLAN_RGBA", "TRAIL_RGBA", "RECORDED_RGBA"]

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
