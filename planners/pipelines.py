"""Named planning pipelines: ``make_planner(name, map=m, seed=0, ...)`` and ``list_planners()``.

Every ``*-mppi`` pipeline is the same :class:`~vertiplan.planners.mppi.MPPIPlanner` with the same cost
terms (:func:`vertiplan.costs.default_costs`) and the same MPPI settings (``MPPISettings()``, also
readable as :data:`MPPI_DEFAULTS`); only the dynamics differ, so their results compare the models and
nothing else.

    import vertiplan as vp
    m = vp.terrain.generate("rock_testbed", seed=3)
    planner = vp.planners.make_planner("kinematic-mppi", map=m, seed=0, K=128)
    plan = planner.plan(state, vp.Goal(2.8, 0.65))
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any

from vertiplan.checks import check_map
from vertiplan.costs import CostFunction, default_costs
from vertiplan.dynamics import Dynamics
from vertiplan.planners.mppi import MPPIPlanner
from vertiplan.planners.pure_pursuit import PURE_PURSUIT_SETTINGS, PurePursuit
from vertiplan.planning import MPPISettings, Planner
from vertiplan.types import ElevationMap, RobotSpec

MPPI_DEFAULTS: Mapping[str, Any] = MappingProxyType(MPPISettings().to_dict())
"""The MPPI settings every ``*-mppi`` pipeline starts from (read-only; override any per call)."""

_LEARNED = {"verticoder-mppi": "verticoder", "tal-mppi": "tal", "wmvct-mppi": "wmvct", "e2e-mppi": "e2e"}
_LEARNED["verticoder-latent-mppi"] = "verticoder-latent"

_DESCRIPTIONS = {
    "verticoder-mppi": "MPPI with the VertiCoder FKD head (ctx of 2 s of patches/actions/poses) as dynamics",
    "verticoder-latent-mppi": "MPPI with the VertiCoder latent rollout (ctx once per plan, a GRU unrolls)",
    "tal-mppi": "MPPI with TAL (terrain-attentive 6-DoF forward model) as dynamics",
    "wmvct-mppi": "MPPI with WM-VCT (learned roll/pitch on the footprint + planar kinematics) as dynamics",
    "e2e-mppi": "MPPI with the end-to-end ResNet-18 FKD as dynamics",
    "kinematic-mppi": "MPPI with planar Ackermann kinematics, z/roll/pitch read off the map (non-learned)",
    "oracle-mppi": "MPPI with the MuJoCo simulator itself as dynamics (needs sim=; upper bound)",
    "pure-pursuit": "terrain-blind pure pursuit towards the goal (simulator baseline)",
    "ompl-kinematic-mppi": "OMPL path on the map-geometry traversability grid, tracked by kinematic MPPI",
    "ompl-verticoder-mppi": "OMPL path scored with VertiCoder rollouts (lazy), tracked by VertiCoder MPPI",
    "ompl-verticoder-latent-mppi": "OMPL path scored with VertiCoder latent rollouts, tracked by its MPPI",
    "ompl-tal-mppi": "OMPL global path scored with TAL rollouts (lazy), tracked by TAL MPPI",
    "ompl-wmvct-mppi": "OMPL global path scored with WM-VCT rollouts (lazy), tracked by WM-VCT MPPI",
    "ompl-e2e-mppi": "OMPL global path scored with E2E rollouts (lazy), tracked by E2E MPPI",
    "ompl-nmpc": "OMPL global path (VertiCoder-scored), tracked by a CasADi/IPOPT bicycle NMPC",
    "ompl-ikd": "OMPL global path (VertiCoder-scored), tracked by the VertiCoder IKD head (one-step deltas)",
    "verticoder-bc": "the VertiCoder BC head drives towards the goal (goal pulled in to ~2 s ahead)",
    "e2e-bc": "the E2E ResNet-18 BC model drives towards the goal (goal pulled in to ~2 s ahead)",
}
BC_PIPELINES = {"verticoder-bc": "verticoder", "e2e-bc": "e2e"}
"""Behaviour-cloning pipelines -> the BC model each drives with (planners/bc.py BCPlanner)."""

_GLOBAL_MPPI = {
    "ompl-kinematic-mppi": "kinematic-mppi",
    "ompl-verticoder-mppi": "verticoder-mppi",
    "ompl-verticoder-latent-mppi": "verticoder-latent-mppi",
    "ompl-tal-mppi": "tal-mppi",
    "ompl-wmvct-mppi": "wmvct-mppi",
    "ompl-e2e-mppi": "e2e-mppi",
}
"""ompl-<model>-mppi -> the local pipeline whose dynamics it uses."""
GLOBAL_PIPELINES = (*_GLOBAL_MPPI, "ompl-nmpc", "ompl-ikd")
"""Names of the global + local pipelines (an OMPL global path tracked locally)."""
_TRACKER_KEYS = {"global_kwargs", "global_planner", "replan_distance", "lookahead"}

MPPI_PIPELINES = frozenset(n for n in _DESCRIPTIONS if n.endswith("-mppi"))
"""Names of the pipelines that take MPPI settings (K, H, ...)."""
LEARNED_PIPELINES = tuple(_LEARNED)
"""Names of the pipelines whose dynamics is a learned model (shipped weights, or ``learned_dynamics``)."""


class PipelineUnavailable(ValueError):
    """A pipeline cannot be built here (e.g. its shipped weights or a needed argument are missing)."""


def list_planners() -> list[tuple[str, str]]:
    """All pipeline names with a one-line description each."""
    return list(_DESCRIPTIONS.items())


def check_planner_name(name: str) -> None:
    """Raise ValueError unless ``name`` is a pipeline of :func:`list_planners` (the message lists them)."""
    if name not in _DESCRIPTIONS:
        raise ValueError(f"unknown planner {name!r}; choose one of {', '.join(_DESCRIPTIONS)}")


def mppi_budget(name: str, K: int | None = None, H: int | None = None) -> dict[str, int]:
    """``{"K": K, "H": H}`` (the ones given) for the pipeline ``name``; ValueError when ``name`` is not
    an MPPI pipeline and K or H is given (the demo's and replan's ``--K`` / ``--H``)."""
    check_planner_name(name)
    given = {k: int(v) for k, v in (("K", K), ("H", H)) if v is not None}
    if given and name not in MPPI_PIPELINES:
        raise ValueError(f"{name} is not an MPPI pipeline: it takes no K / H")
    return given


def learned_dynamics(pipeline: str, stem: str | Path | None = None, device: str = "cpu") -> Dynamics:
    """The Dynamics of the learned pipeline ``pipeline`` (``verticoder-mppi``, ``tal-mppi``, ...) from the
    checkpoint ``stem`` (``<stem>.safetensors`` + ``<stem>.json``; None: the shipped weights).
    ValueError for a pipeline without a learned model or missing files."""
    check_planner_name(pipeline)
    if pipeline not in _LEARNED:
        raise ValueError(f"weights are for the learned pipelines ({', '.join(_LEARNED)}), not {pipeline!r}")
    from vertiplan.models import load_dynamics

    return load_dynamics(_LEARNED[pipeline], stem, device=device)


def _dynamics(name: str, device: str, robot: RobotSpec | None, sim: Any) -> Dynamics:
    """The default dynamics of the ``*-mppi`` pipeline ``name``."""
    if name == "kinematic-mppi":
        from vertiplan.models.kinematic import KinematicDynamics

        return KinematicDynamics(robot=robot, device=device)
    if name == "oracle-mppi":
        from vertiplan.sim import OracleDynamics

        return OracleDynamics(sim, device=device)
    try:
        return learned_dynamics(name, None, device)
    except (FileNotFoundError, OSError, ValueError) as e:  # ValueError when the weights are missing
        raise PipelineUnavailable(
            f"{name}: cannot load the shipped {_LEARNED[name]!r} model ({e}); or pass dynamics="
        ) from e


def _pure_pursuit(
    map: ElevationMap | None, seed: int, dynamics: Any, overrides: dict[str, Any]
) -> PurePursuit:
    bad = sorted(set(overrides) - set(PURE_PURSUIT_SETTINGS)) + (["dynamics"] if dynamics is not None else [])
    if bad:
        raise ValueError(f"pure-pursuit takes no {bad}; its settings are {list(PURE_PURSUIT_SETTINGS)}")
    return PurePursuit(map=map, seed=seed, **overrides)


def make_planner(
    name: str,
    map: ElevationMap | None = None,
    seed: int = 0,
    device: str = "cpu",
    dynamics: Dynamics | None = None,
    sim: Any = None,
    weights: dict[str, float] | None = None,
    settings: MPPISettings | None = None,
    **overrides: Any,
) -> Planner:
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
            ``cost_set`` (an override, ``*-mppi`` only): the named cost set, "v2" (default) or "v1"
            (:data:`vertiplan.costs.COST_SETS`).
        settings: the :class:`vertiplan.MPPISettings` to start from (default ``MPPISettings()``).
        **overrides: single MPPI settings (K, H, temperature, sigma, iterations, noise, smoothing,
            control_cost, time_budget, include_nominal, return_rollouts, n_rollouts), ``costs`` (a
            list of cost terms replacing the default set), ``robot``; for ``pure-pursuit`` its
            settings (robot, lookahead, speed, H).
    Returns:
        a :class:`vertiplan.Planner` named ``name``.
    """
    check_planner_name(name)
    from vertiplan.machine import check_device

    check_device(device)  # an unknown device or no CUDA here: a ValueError now, not torch's error later
    if map is not None:
        check_map(map)
    if name in GLOBAL_PIPELINES:
        return _make_global(name, map, seed, device, dynamics, weights, settings, overrides)
    if name in BC_PIPELINES:
        from vertiplan.planners.bc import BCPlanner

        if dynamics is not None or weights or settings is not None:
            raise ValueError(f"{name} takes no dynamics=, weights= or MPPI settings=")
        return BCPlanner(map, seed=seed, device=device, model=BC_PIPELINES[name], **overrides)
    if name == "pure-pursuit":
        if settings is not None or weights is not None:
            raise ValueError("pure-pursuit takes no MPPI settings= or cost weights=")
        return _pure_pursuit(map, seed, dynamics, overrides)
    if name == "oracle-mppi":
        if sim is None:
            raise PipelineUnavailable(
                "oracle-mppi needs sim= (a vertiplan.sim.Simulator): its dynamics is the simulator"
            )
        if map is None:
            map = sim.map
        elif map is not sim.map:
            raise ValueError("oracle-mppi plans on its simulator's own map: pass map=sim.map or no map")
    robot = overrides.pop("robot", None)
    costs = overrides.pop("costs", None)
    cost_set = overrides.pop("cost_set", "v2")
    if costs is None:
        costs = default_costs(cost_set, **(weights or {}))
    elif weights or cost_set != "v2":
        raise ValueError("pass either costs= or weights= / cost_set=, not both")
    mppi = (settings or MPPISettings()).replace(**overrides)
    if dynamics is None:
        dynamics = _dynamics(name, device, robot, sim)
    return MPPIPlanner(
        dynamics,
        CostFunction(costs),
        map=map,
        settings=mppi,
        robot=robot,
        seed=seed,
        device=device,
        name=name,
    )


def _make_global(
    name: str,
    m: ElevationMap | None,
    seed: int,
    device: str,
    dynamics: Dynamics | None,
    weights: dict[str, float] | None,
    settings: MPPISettings | None,
    overrides: dict[str, Any],
) -> Planner:
    """The ``ompl-*`` pipelines: a GlobalPlanner (the map-geometry grid for ompl-kinematic-mppi, the
    model-scored lazy roadmap with the pipeline's own model for the learned ones and VertiCoder's for
    ompl-nmpc / ompl-ikd, unless ``global_scoring="map"``) and a tracker. ``global_kwargs`` go to
    :class:`~vertiplan.planners.global_planner.GlobalPlanner`; ``replan_distance`` / ``lookahead`` to
    the tracker; the rest to the tracker (MPPI settings for ``ompl-*-mppi``)."""
    from vertiplan.planners.global_planner import ModelEdgeScorer
    from vertiplan.planners.trackers import IKDTracker, MPPITracker

    scoring = overrides.pop("global_scoring", "map" if name == "ompl-kinematic-mppi" else "model")
    if scoring not in ("map", "model"):
        raise ValueError(f"global_scoring must be 'map' or 'model', got {scoring!r}")
    robot = overrides.pop("robot", None)
    local = _GLOBAL_MPPI.get(name, "verticoder-mppi")
    if dynamics is None and (name in _GLOBAL_MPPI or scoring == "model"):
        dynamics = _dynamics(local, device, robot, None)
    gkw = dict(overrides.pop("global_kwargs", None) or {})
    if scoring == "model" and "scorer" not in gkw:
        gkw["scorer"] = ModelEdgeScorer(dynamics, robot=robot)
    tracker_kw = {k: overrides.pop(k) for k in list(overrides) if k in _TRACKER_KEYS}
    common = dict(robot=robot, seed=seed, global_kwargs=gkw, **tracker_kw)
    if name == "ompl-nmpc":
        from vertiplan.planners.nmpc import NMPCTracker

        if weights or settings is not None:
            raise ValueError(
                "ompl-nmpc takes no cost weights= or MPPI settings=: pass w_track, w_terrain, ..."
            )
        planner: Planner = NMPCTracker(m, **common, **overrides)
    elif name == "ompl-ikd":
        if weights or settings is not None:
            raise ValueError("ompl-ikd takes no cost weights= or MPPI settings=")
        planner = IKDTracker(m, device=device, **common, **overrides)
    else:
        if "costs" in overrides:
            raise ValueError(f"{name} builds its own cost set; pass weights= to re-weight terms")
        mppi = (settings or MPPISettings()).replace(**overrides)
        planner = MPPITracker(dynamics, m, weights=weights, settings=mppi, device=device, **common)
    planner.name = name
    return planner
