"""Named planning pipelines: ``make_planner(name, map=m, seed=0, ...)`` and ``list_planners()``.

Every ``*-mppi`` pipeline is the same :class:`~vertiplan.planners.mppi.MPPIPlanner` with the same cost
terms (:func:`vertiplan.costs.default_costs`) and the same MPPI settings (``MPPISettings()``, also
readable as :data:`MPPI_DEFAULTS`) but two: its sample count K and its horizon, stated in seconds, come
from its :attr:`PipelineSpec.defaults` (:func:`pipeline_settings`), sized so that a plan's p95 fits
the 100 ms control step on a 2-core CPU where the model allows it (``benchmarks/plan_budgets.py``).
Compare models at one K and H by passing them (``K=32, H=10``), as the closed-loop benchmarks do.

    import vertiplan as vp
    m = vp.terrain.generate("rock_testbed", seed=3)
    planner = vp.planners.make_planner("kinematic-mppi", map=m, seed=0, K=128, horizon=1.5)
    plan = planner.plan(state, vp.Goal(2.8, 0.65))

Settings are layered, the first that names a setting wins: keyword overrides (``K=``, ``H=`` or
``horizon=`` in seconds, ``temperature=``, ...) > ``settings=`` (an :class:`MPPISettings`, taken whole:
the pipeline's defaults do not apply to it) > the pipeline's defaults > ``MPPISettings()``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from vertiplan.checks import check_map
from vertiplan.costs import CostFunction, default_costs
from vertiplan.dynamics import Dynamics
from vertiplan.machine import check_device
from vertiplan.models import load_dynamics
from vertiplan.models.kinematic import KinematicDynamics
from vertiplan.planners.bc import BCPlanner
from vertiplan.planners.global_planner import ModelEdgeScorer
from vertiplan.planners.mppi import MPPIPlanner
from vertiplan.planners.nmpc import NMPCTracker
from vertiplan.planners.pure_pursuit import PURE_PURSUIT_SETTINGS, PurePursuit
from vertiplan.planners.trackers import IKDTracker, MPPITracker
from vertiplan.planning import MPPISettings, Planner, horizon_steps
from vertiplan.sim import OracleDynamics
from vertiplan.types import DT, ElevationMap, RobotSpec

MPPI_DEFAULTS: Mapping[str, Any] = MappingProxyType(MPPISettings().to_dict())
"""``MPPISettings()`` as a read-only mapping: the settings every ``*-mppi`` pipeline shares; its K and H
are overridden per pipeline by :attr:`PipelineSpec.defaults` (see :func:`pipeline_settings`)."""


@dataclass(frozen=True)
class PipelineSpec:
    """One named pipeline: what :func:`make_planner` builds for ``name``.

    Attributes:
        name: the pipeline's name (``make_planner(name)``, ``vertiplan demo --planner``).
        description: one line for :func:`list_planners` and the CLI's help.
        kind: how it is built: ``"mppi"`` (MPPIPlanner over ``dynamics``), ``"global"`` (an OMPL
            global path tracked by ``tracker``), ``"bc"`` (a behaviour-cloning policy) or
            ``"pure-pursuit"``.
        dynamics: the model it plans with: a learned model's name (``vertiplan.models.load_dynamics``;
            shipped weights), ``"kinematic"``, ``"oracle"`` (the simulator) or None (none).
        tracker: the local layer of a global pipeline (``"mppi"``, ``"nmpc"``, ``"ikd"``), else None.
        global_layer: None (local only), ``"map"`` (the map-geometry traversability grid) or
            ``"model"`` (edges scored with ``dynamics``' rollouts); the default of ``global_scoring``.
        local: for ``ompl-<model>-mppi``, the local pipeline whose dynamics it uses.
        defaults: keyword defaults the pipeline starts from (overridable per call); for the MPPI
            pipelines its K and ``horizon`` (seconds), which apply only when no ``settings=`` is given.
    """

    name: str
    description: str
    kind: str
    dynamics: str | None = None
    tracker: str | None = None
    global_layer: str | None = None
    local: str | None = None
    defaults: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))

    @property
    def learned(self) -> bool:
        """True when the pipeline's own dynamics is a learned model with shipped weights."""
        return self.kind == "mppi" and self.dynamics not in (None, "kinematic", "oracle")

    @property
    def takes_mppi_settings(self) -> bool:
        """True for the pipelines that take MPPI settings (K, H, ...): MPPI itself or an MPPI tracker."""
        return self.kind == "mppi" or self.tracker == "mppi"

    @property
    def takes_horizon(self) -> bool:
        """True for the pipelines with a horizon (``H`` steps or ``horizon`` seconds): MPPI, an MPPI or
        NMPC tracker, pure pursuit (its predicted arc)."""
        return self.takes_mppi_settings or self.kind == "pure-pursuit" or self.tracker == "nmpc"


def _mppi(name: str, dynamics: str, description: str, K: int, horizon: float = 2.0) -> PipelineSpec:
    """A local MPPI pipeline whose default budget is K samples over ``horizon`` seconds."""
    defaults = MappingProxyType({"K": K, "horizon": horizon})
    return PipelineSpec(name, description, "mppi", dynamics=dynamics, defaults=defaults)


def _global(name: str, tracker: str, layer: str, description: str, local: str | None = None) -> PipelineSpec:
    """A global pipeline; an ``ompl-<model>-mppi`` tracker plans with its local pipeline's model and
    budget (K, horizon): the same model costs the same per plan whether or not a global path leads it."""
    spec = None if local is None else _SPECS_LOCAL[local]
    return PipelineSpec(
        name,
        description,
        "global",
        dynamics=None if spec is None else spec.dynamics,
        tracker=tracker,
        global_layer=layer,
        local=local,
        defaults=MappingProxyType({}) if spec is None else spec.defaults,
    )


# Default K per local MPPI pipeline at a 2.0 s horizon (H = 20): the largest K of 32-512 whose plan p95
# is <= 100 ms (the control step), one torch thread, 2-core AMD EPYC at load ~1, one moving state in the
# rocks: benchmarks/plan_budgets.py -> benchmarks/results/plan_budgets.md (the p95s quoted below).


_SPECS_LOCAL = {
    s.name: s
    for s in (
        _mppi(
            "verticoder-mppi",
            "verticoder",
            "MPPI with the VertiCoder FKD head (ctx of 2 s of patches/actions/poses) as dynamics",
            # cannot fit 100 ms: the exact rollout runs the transformer once per horizon step, p95 946 ms
            # at K = 64 (benchmarks/results/demo_rate.md); it is the judge of the latent rollout
            K=64,
        ),
        _mppi(
            "verticoder-latent-mppi",
            "verticoder-latent",
            "MPPI with the VertiCoder latent rollout (ctx once per plan, a GRU unrolls)",
            K=256,  # p95 85 ms (K = 512: 132 ms)
        ),
        # K = 64: p95 82 ms (K = 128: 105 ms)
        _mppi("tal-mppi", "tal", "MPPI with TAL (terrain-attentive 6-DoF forward model) as dynamics", K=64),
        _mppi(
            "wmvct-mppi",
            "wmvct",
            "MPPI with WM-VCT (learned roll/pitch on the footprint + planar kinematics) as dynamics",
            K=128,  # p95 69 ms (K = 256: 126 ms)
        ),
        # cannot fit 100 ms on 2 cores: p95 243 ms already at K = 32, the fewest samples we call sensible
        # (a ResNet-18 per horizon step); on a GPU, pass a larger K
        _mppi("e2e-mppi", "e2e", "MPPI with the end-to-end ResNet-18 FKD as dynamics", K=32),
        _mppi(
            "kinematic-mppi",
            "kinematic",
            "MPPI with planar Ackermann kinematics, z/roll/pitch read off the map (non-learned)",
            K=512,  # p95 8.5 ms at K = 512, the largest K plan_budgets.py tries
        ),
        _mppi(
            "oracle-mppi",
            "oracle",
            "MPPI with the MuJoCo simulator itself as dynamics (needs sim=; upper bound)",
            # cannot fit 100 ms: K x H MuJoCo rollouts, ~2.3 s a plan at K = 32, H = 20 (one thread, the
            # same state as plan_budgets.py); the reference / judge, run in lockstep
            K=32,
        ),
        PipelineSpec(
            "pure-pursuit", "terrain-blind pure pursuit towards the goal (simulator baseline)", "pure-pursuit"
        ),
    )
}
_SPECS_GLOBAL = (
    _global(
        "ompl-kinematic-mppi",
        "mppi",
        "map",
        "OMPL path on the map-geometry traversability grid, tracked by kinematic MPPI",
        local="kinematic-mppi",
    ),
    _global(
        "ompl-verticoder-mppi",
        "mppi",
        "model",
        "OMPL path scored with VertiCoder rollouts (lazy), tracked by VertiCoder MPPI",
        local="verticoder-mppi",
    ),
    _global(
        "ompl-verticoder-latent-mppi",
        "mppi",
        "model",
        "OMPL path scored with VertiCoder latent rollouts, tracked by its MPPI",
        local="verticoder-latent-mppi",
    ),
    _global(
        "ompl-tal-mppi",
        "mppi",
        "model",
        "OMPL global path scored with TAL rollouts (lazy), tracked by TAL MPPI",
        local="tal-mppi",
    ),
    _global(
        "ompl-wmvct-mppi",
        "mppi",
        "model",
        "OMPL global path scored with WM-VCT rollouts (lazy), tracked by WM-VCT MPPI",
        local="wmvct-mppi",
    ),
    _global(
        "ompl-e2e-mppi",
        "mppi",
        "model",
        "OMPL global path scored with E2E rollouts (lazy), tracked by E2E MPPI",
        local="e2e-mppi",
    ),
    # ompl-nmpc / ompl-ikd score their roadmap with VertiCoder's rollouts (the model their trackers come from)
    _global(
        "ompl-nmpc",
        "nmpc",
        "model",
        "OMPL global path (VertiCoder-scored), tracked by a CasADi/IPOPT bicycle NMPC",
    ),
    _global(
        "ompl-ikd",
        "ikd",
        "model",
        "OMPL global path (VertiCoder-scored), tracked by the VertiCoder IKD head (one-step deltas)",
    ),
)
_SPECS_BC = (
    PipelineSpec(
        "verticoder-bc",
        "the VertiCoder BC head drives towards the goal (goal pulled in to ~2 s ahead)",
        "bc",
        dynamics="verticoder",
    ),
    PipelineSpec(
        "e2e-bc",
        "the E2E ResNet-18 BC model drives towards the goal (goal pulled in to ~2 s ahead)",
        "bc",
        dynamics="e2e",
    ),
)
# the order of list_planners (and of the CLI's help): local MPPI, pure pursuit, global, BC
PIPELINES: Mapping[str, PipelineSpec] = MappingProxyType(
    {s.name: s for s in (*_SPECS_LOCAL.values(), *_SPECS_GLOBAL, *_SPECS_BC)}
)
"""The pipeline registry: name -> :class:`PipelineSpec`. make_planner, list_planners, the CLI and the
benchmarks all read it; the name tables below are views of it."""

GLOBAL_SCORER_DYNAMICS = "verticoder-mppi"
"""The local pipeline whose model scores ompl-nmpc's and ompl-ikd's roadmap edges."""

BC_PIPELINES = {n: s.dynamics for n, s in PIPELINES.items() if s.kind == "bc"}
"""Behaviour-cloning pipelines -> the BC model each drives with (planners/bc.py BCPlanner)."""
GLOBAL_PIPELINES = tuple(n for n, s in PIPELINES.items() if s.kind == "global")
"""Names of the global + local pipelines (an OMPL global path tracked locally)."""
MPPI_PIPELINES = frozenset(n for n, s in PIPELINES.items() if s.takes_mppi_settings)
"""Names of the pipelines that take MPPI settings (K, H, ...)."""
LEARNED_PIPELINES = tuple(n for n, s in PIPELINES.items() if s.learned)
"""Names of the pipelines whose dynamics is a learned model (shipped weights, or ``learned_dynamics``)."""
_TRACKER_KEYS = {"global_kwargs", "global_planner", "replan_distance", "lookahead"}


class PipelineUnavailable(ValueError):
    """A pipeline cannot be built here (e.g. its shipped weights or a needed argument are missing)."""


def list_planners() -> list[tuple[str, str]]:
    """All pipeline names with a one-line description each (from :data:`PIPELINES`); an MPPI
    pipeline's ends with its default budget, e.g. ``"... (default K 512 over 2 s)"``."""
    return [(n, s.description + _budget_note(n)) for n, s in PIPELINES.items()]


def _budget_note(name: str) -> str:
    if not PIPELINES[name].takes_mppi_settings:
        return ""
    s = pipeline_settings(name)
    return f" (default K {s.K} over {s.horizon_s:g} s)"


def pipeline_spec(name: str) -> PipelineSpec:
    """The :class:`PipelineSpec` of ``name``; ValueError listing the pipelines for an unknown one."""
    check_planner_name(name)
    return PIPELINES[name]


def check_planner_name(name: str) -> None:
    """Raise ValueError unless ``name`` is a pipeline of :func:`list_planners` (the message lists them)."""
    if name not in PIPELINES:
        raise ValueError(f"unknown planner {name!r}; choose one of {', '.join(PIPELINES)}")


def _with_steps(name: str, kw: Mapping[str, Any]) -> dict[str, Any]:
    """``kw`` with ``horizon`` (seconds) turned into ``H`` (control steps of ``DT``); ValueError when
    both are given (two horizons, and no way to tell which one was meant)."""
    out = dict(kw)
    if "horizon" in out:
        if "H" in out:
            raise ValueError(
                f"{name}: pass horizon= (seconds) or H= (control steps of {DT} s), not both "
                f"(got horizon={out['horizon']!r}, H={out['H']!r})"
            )
        out["H"] = horizon_steps(out.pop("horizon"))
    return out


def _mppi_layers(
    spec: PipelineSpec, settings: MPPISettings | None, overrides: Mapping[str, Any]
) -> MPPISettings:
    """The MPPI settings of ``spec``: ``overrides`` (MPPI keywords only, ``horizon`` already turned
    into ``H``) > ``settings`` (taken whole) > the spec's defaults > ``MPPISettings()``."""
    if settings is None:
        base = MPPISettings().replace(**_with_steps(spec.name, spec.defaults))
    elif isinstance(settings, MPPISettings):
        base = settings  # its K and H were chosen (or accepted) by the caller: no pipeline default over them
    else:
        raise ValueError(f"settings must be a vertiplan.MPPISettings, got {type(settings).__name__}")
    return base.replace(**overrides)


def pipeline_settings(name: str) -> MPPISettings:
    """The MPPI settings ``make_planner(name)`` plans with when given none (its spec's K and horizon
    over ``MPPISettings()``); ValueError for a pipeline that takes no MPPI settings."""
    spec = pipeline_spec(name)
    if not spec.takes_mppi_settings:
        raise ValueError(f"{name} is not an MPPI pipeline: it has no MPPI settings")
    return _mppi_layers(spec, None, {})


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
    spec = pipeline_spec(pipeline)
    if not spec.learned:
        raise ValueError(
            f"weights are for the learned pipelines ({', '.join(LEARNED_PIPELINES)}), not {pipeline!r}"
        )
    return load_dynamics(spec.dynamics, stem, device=device)


def _dynamics(name: str, device: str, robot: RobotSpec | None, sim: Any) -> Dynamics:
    """The default dynamics of the local MPPI pipeline ``name`` (its spec's ``dynamics``)."""
    kind = PIPELINES[name].dynamics
    if kind == "kinematic":
        return KinematicDynamics(robot=robot, device=device)
    if kind == "oracle":
        return OracleDynamics(sim, device=device)
    try:
        return learned_dynamics(name, None, device)
    except (FileNotFoundError, OSError, ValueError) as e:  # ValueError when the weights are missing
        raise PipelineUnavailable(
            f"{name}: cannot load the shipped {kind!r} model ({e}); or pass dynamics="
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
        settings: the :class:`vertiplan.MPPISettings` to start from, taken whole (default: the
            pipeline's own, :func:`pipeline_settings`); keyword overrides still apply over it.
        **overrides: single MPPI settings (K, H, temperature, sigma, iterations, noise, smoothing,
            control_cost, time_budget, include_nominal, return_rollouts, n_rollouts), ``costs`` (a
            list of cost terms replacing the default set), ``robot``; for ``pure-pursuit`` its
            settings (robot, lookahead, speed, H). ``horizon``: the horizon in seconds instead of
            ``H`` (control steps of 0.1 s): ``horizon=2.0`` is ``H=20``; ValueError for both, for a
            non-positive one or one that is not a whole number of steps.
    Returns:
        a :class:`vertiplan.Planner` named ``name``.
    """
    spec = pipeline_spec(name)
    check_device(device)  # an unknown device or no CUDA here: a ValueError now, not torch's error later
    if map is not None:
        check_map(map)
    if "horizon" in overrides and not spec.takes_horizon:
        raise ValueError(f"{name} takes no horizon: it plans no trajectory ahead")
    overrides = _with_steps(name, overrides)
    if spec.kind == "global":
        return _make_global(spec, map, seed, device, dynamics, weights, settings, overrides)
    if spec.kind == "bc":
        if dynamics is not None or weights or settings is not None:
            raise ValueError(f"{name} takes no dynamics=, weights= or MPPI settings=")
        return BCPlanner(map, seed=seed, device=device, model=spec.dynamics, **overrides)
    if spec.kind == "pure-pursuit":
        if settings is not None or weights is not None:
            raise ValueError("pure-pursuit takes no MPPI settings= or cost weights=")
        return _pure_pursuit(map, seed, dynamics, overrides)
    return _make_mppi(spec, map, seed, device, dynamics, sim, weights, settings, overrides)


def _make_mppi(
    spec: PipelineSpec,
    map: ElevationMap | None,
    seed: int,
    device: str,
    dynamics: Dynamics | None,
    sim: Any,
    weights: dict[str, float] | None,
    settings: MPPISettings | None,
    overrides: dict[str, Any],
) -> Planner:
    """A local ``*-mppi`` pipeline: MPPIPlanner over the spec's dynamics (or ``dynamics``)."""
    name = spec.name
    if spec.dynamics == "oracle":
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
    mppi = _mppi_layers(spec, settings, overrides)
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
    spec: PipelineSpec,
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
    name = spec.name
    overrides = dict(overrides)  # the spec's defaults are the MPPI tracker's budget: _mppi_layers
    scoring = overrides.pop("global_scoring", spec.global_layer)
    if scoring not in ("map", "model"):
        raise ValueError(f"global_scoring must be 'map' or 'model', got {scoring!r}")
    robot = overrides.pop("robot", None)
    local = spec.local or GLOBAL_SCORER_DYNAMICS
    if dynamics is None and (spec.tracker == "mppi" or scoring == "model"):
        dynamics = _dynamics(local, device, robot, None)
    gkw = dict(overrides.pop("global_kwargs", None) or {})
    if scoring == "model" and "scorer" not in gkw:
        gkw["scorer"] = ModelEdgeScorer(dynamics, robot=robot)
    tracker_kw = {k: overrides.pop(k) for k in list(overrides) if k in _TRACKER_KEYS}
    common = dict(robot=robot, seed=seed, global_kwargs=gkw, **tracker_kw)
    if spec.tracker == "nmpc":
        if weights or settings is not None:
            raise ValueError(
                "ompl-nmpc takes no cost weights= or MPPI settings=: pass w_track, w_terrain, ..."
            )
        planner: Planner = NMPCTracker(m, **common, **overrides)
    elif spec.tracker == "ikd":
        if weights or settings is not None:
            raise ValueError("ompl-ikd takes no cost weights= or MPPI settings=")
        planner = IKDTracker(m, device=device, **common, **overrides)
    else:
        if "costs" in overrides:
            raise ValueError(f"{name} builds its own cost set; pass weights= to re-weight terms")
        cost_set = overrides.pop("cost_set", "v2")
        mppi = _mppi_layers(spec, settings, overrides)
        planner = MPPITracker(
            dynamics, m, weights=weights, cost_set=cost_set, settings=mppi, device=device, **common
        )
    planner.name = name
    return planner
