"""Named planning pipelines: ``make_planner(name, map=m, seed=0, ...)`` and ``list_planners()``.

Every ``*-mppi`` pipeline is the same :class:`~vertiplan.planners.mppi.MPPIPlanner` with the same cost
terms (:func:`vertiplan.costs.default_costs`) and the same MPPI settings (:data:`MPPI_DEFAULTS`); only
the dynamics differ, so their results compare the models and nothing else.

    import vertiplan as vp
    m = vp.terrain.generate("rock_testbed", seed=3)
    planner = vp.planners.make_planner("kinematic-mppi", map=m, seed=0, K=128)
    plan = planner.plan(state, vp.Goal(2.8, 0.65))
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

from vertiplan.costs import CostFunction, default_costs
from vertiplan.types import ElevationMap

MPPI_DEFAULTS: dict[str, Any] = dict(
    K=256,
    H=20,
    temperature=0.1,
    sigma=(0.4, 0.5),
    iterations=1,
    noise="smooth",
    smoothing=0.6,
    control_cost=0.05,
    include_nominal=True,
)
"""MPPI settings shared by every ``*-mppi`` pipeline (override any of them per call)."""

_LEARNED = {"verticoder-mppi": "verticoder", "tal-mppi": "tal", "wmvct-mppi": "wmvct", "e2e-mppi": "e2e"}

_DESCRIPTIONS = {
    "verticoder-mppi": "MPPI with the VertiCoder FKD head (ctx of 2 s of patches/actions/poses) as dynamics",
    "tal-mppi": "MPPI with TAL (terrain-attentive 6-DoF forward model) as dynamics",
    "wmvct-mppi": "MPPI with WM-VCT (learned roll/pitch on the footprint + planar kinematics) as dynamics",
    "e2e-mppi": "MPPI with the end-to-end ResNet-18 FKD as dynamics",
    "kinematic-mppi": "MPPI with planar Ackermann kinematics, z/roll/pitch read off the map (non-learned)",
    "oracle-mppi": "MPPI with the MuJoCo simulator itself as dynamics (needs sim=; upper bound)",
    "pure-pursuit": "terrain-blind pure pursuit towards the goal (simulator baseline)",
}


class PipelineUnavailable(ValueError):
    """A pipeline cannot be built here (e.g. its shipped weights or a needed argument are missing)."""


def list_planners() -> list[tuple[str, str]]:
    """All pipeline names with a one-line description each."""
    return list(_DESCRIPTIONS.items())


def _learned_dynamics(model: str, device: str, pipeline: str) -> Any:
    try:
        from vertiplan.models import load_default
    except ImportError as e:
        raise PipelineUnavailable(
            f"{pipeline}: vertiplan.models.load_default is not available ({e}); pass dynamics= explicitly"
        ) from e
    kwargs = {}
    if "device" in inspect.signature(load_default).parameters:
        kwargs["device"] = device
    try:
        dyn = load_default(model, **kwargs)
    except (FileNotFoundError, OSError, ValueError) as e:  # load_default: ValueError when weights are missing
        raise PipelineUnavailable(
            f"{pipeline}: cannot load the shipped {model!r} model ({e}); or pass dynamics="
        ) from e
    if not kwargs and hasattr(dyn, "to"):
        dyn = dyn.to(device)
    return dyn


def make_planner(
    name: str,
    map: ElevationMap | None = None,  # noqa: A002 - public name from the design
    seed: int = 0,
    device: str = "cpu",
    dynamics: Any = None,
    sim: Any = None,
    weights: dict[str, float] | None = None,
    **overrides: Any,
):
    """Build the pipeline ``name`` (see :func:`list_planners`).

    Args:
        name: pipeline name.
        map: ElevationMap to plan on (can be set later with ``planner.set_map``); ``oracle-mppi``
            defaults to ``sim.map``.
        seed: seeds the planner's sampling (same seed, same plans).
        device: torch device for the dynamics and the planner.
        dynamics: replace the pipeline's dynamics (e.g. a randomly initialised model in tests).
        sim: the :class:`vertiplan.sim.Simulator` (required by ``oracle-mppi``).
        weights: cost-term weight overrides by term name, e.g. ``{"rollover": 5.0}``.
        **overrides: MPPI settings (K, H, temperature, sigma, iterations, noise, smoothing,
            control_cost, time_budget, include_nominal), ``return_rollouts``, ``n_rollouts``,
            ``costs`` (a list of cost terms replacing the default set), ``robot``; for
            ``pure-pursuit`` they go to its constructor.
    Returns:
        a planner with ``plan(state, goal) -> Plan``, ``set_map(m)``, ``reset()`` and ``name``.
    """
    if name not in _DESCRIPTIONS:
        raise ValueError(f"unknown planner {name!r}; choose one of {', '.join(_DESCRIPTIONS)}")
    if map is not None and not isinstance(map, ElevationMap):
        raise ValueError(f"map must be a vertiplan.ElevationMap, got {type(map).__name__}")
    if name == "pure-pursuit":
        from vertiplan.planners.pure_pursuit import PurePursuit

        params = inspect.signature(PurePursuit).parameters
        bad = set(overrides) - set(params)
        if bad or dynamics is not None:
            raise ValueError(
                f"pure-pursuit takes no {sorted(bad) or ['dynamics']}; its settings are {sorted(params)}"
            )
        kw = {k: v for k, v in (("map", map), ("seed", seed)) if k in params}
        planner = PurePursuit(**kw, **overrides)
        if map is not None and "map" not in params and hasattr(planner, "set_map"):
            planner.set_map(map)
        planner.name = name
        return planner

    from vertiplan.planners.mppi import MPPIPlanner

    if dynamics is None:
        if name == "kinematic-mppi":
            from vertiplan.models.kinematic import KinematicDynamics

            dynamics = KinematicDynamics(robot=overrides.get("robot"), device=device)
        elif name == "oracle-mppi":
            if sim is None:
                raise PipelineUnavailable(
                    "oracle-mppi needs sim= (a vertiplan.sim.Simulator): its dynamics is the simulator"
                )
            from vertiplan.sim import OracleDynamics

            dynamics = OracleDynamics(sim, device=device)
            if map is None:
                map = sim.map  # noqa: A001
            elif map is not sim.map:
                raise ValueError("oracle-mppi plans on its simulator's own map: pass map=sim.map or no map")
        else:
            dynamics = _learned_dynamics(_LEARNED[name], device, name)
    costs = overrides.pop("costs", None)
    if costs is None:
        costs = default_costs(**(weights or {}))
    elif weights:
        raise ValueError("pass either costs= or weights=, not both")
    settings = {**MPPI_DEFAULTS, **overrides}
    planner = MPPIPlanner(dynamics, CostFunction(costs), map=map, seed=seed, device=device, **settings)
    planner.name = name
    return planner


PIPELINES: dict[str, Callable[..., Any]] = {
    n: (lambda n=n, **kw: make_planner(n, **kw)) for n in _DESCRIPTIONS
}
"""name -> factory(**kwargs) (the same as ``make_planner(name, **kwargs)``)."""
