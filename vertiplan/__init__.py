"""vertiplan: kinodynamic planning over vertically challenging terrain.

>>> import vertiplan as vp
>>> m = vp.terrain.generate("rock_testbed", seed=3)
>>> planner = vp.planners.make_planner("verticoder-mppi", map=m, seed=0)
"""

from __future__ import annotations

import importlib
from typing import Any

from vertiplan.planning import MPPISettings, Planner
from vertiplan.types import DT, HISTORY, ElevationMap, Goal, Plan, PlanInfo, PlanTimings, RobotSpec, State

__version__ = "0.1.0"

__all__ = [
    "DT",
    "HISTORY",
    "ElevationMap",
    "Goal",
    "Plan",
    "PlanInfo",
    "PlanTimings",
    "Planner",
    "MPPISettings",
    "RobotSpec",
    "State",
    "load_map",
    "save_map",
    "iter_maps",
    "bags",
    "replay",
    "terrain",
    "sim",
    "data",
    "planners",
    "models",
    "geometry",
    "navigation",
]

# Submodules load on first use: `import vertiplan` stays light (no MuJoCo, no OMPL) and
# vertiplan.planners / vertiplan.models can import vertiplan without a cycle.
_SUBMODULES = {
    *("terrain", "sim", "data", "planners", "models", "geometry", "costs", "viz", "io", "planning"),
    *("bags", "replay", "navigation", "traversability"),
}
_LAZY_ATTRS = {"load_map": "vertiplan.io", "save_map": "vertiplan.io", "iter_maps": "vertiplan.bags"}


def __getattr__(name: str) -> Any:
    if name in _SUBMODULES:
        return importlib.import_module(f"vertiplan.{name}")
    if name in _LAZY_ATTRS:
        return getattr(importlib.import_module(_LAZY_ATTRS[name]), name)
    raise AttributeError(f"module 'vertiplan' has no attribute {name!r}")
