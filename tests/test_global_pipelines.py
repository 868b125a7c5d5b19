"""The ompl-* pipelines: built by make_planner, a cul-de-sac the local planner cannot leave."""

import numpy as np
import pytest

import vertiplan as vp
from vertiplan.planners.pipelines import GLOBAL_PIPELINES
from vertiplan.sim import Simulator, run_episode

pytestmark = pytest.mark.usefixtures("one_thread")


def test_every_global_pipeline_is_listed():
    names = dict(vp.planners.list_planners())
    for n in (
        "ompl-ikd",
        "ompl-nmpc",
        "ompl-kinematic-mppi",
        "ompl-verticoder-mppi",
        "ompl-tal-mppi",
        "ompl-wmvct-mppi",
        "ompl-e2e-mppi",
    ):
        assert n in names and n in GLOBAL_PIPELINES


def test_ompl_kinematic_mppi_leaves_the_cul_de_sac():
    """A U of 0.45 m rocks opening towards the robot: the global path goes round it (kinematic-mppi
    alone times out inside the U: benchmarks/global_planning.py)."""
    m = vp.terrain.generate("cul_de_sac")
    planner = vp.planners.make_planner("ompl-kinematic-mppi", map=m, seed=0, K=64, H=15)
    assert isinstance(planner, vp.Planner) and planner.name == "ompl-kinematic-mppi"
    sim = Simulator(m, seed=0, n_threads=1)
    r = run_episode(sim, planner, vp.Goal(5.5, 1.5), max_time=25.0, start=(0.5, 1.5, 0.0))
    assert r.success, r.reason
    # it went round an arm of the U, not through it
    assert np.abs(r.poses[:, 1] - 1.5).max() > 0.7


def test_model_scored_pipeline_plans_with_its_own_model():
    m = vp.terrain.generate("rock_testbed", seed=3)
    planner = vp.planners.make_planner(
        "ompl-wmvct-mppi", map=m, seed=0, K=16, H=8, global_kwargs={"lazy_iterations": 5}
    )
    state = vp.State.at_rest(np.array([0.3, 0.65, 0.11, 0.0, 0.0, 0.0]))
    plan = planner.plan(state, vp.Goal(2.8, 0.65))
    g = plan.info.extra["global"]
    assert plan.info.global_path.shape[1] == 3 and g["error"] is None
    assert planner.global_planner.scorer.dynamics.name == "wmvct"
    assert planner.global_planner.scorer.calls > 0
    with pytest.raises(ValueError, match="global_scoring"):
        vp.planners.make_planner("ompl-kinematic-mppi", map=m, global_scoring="exact")


def test_verticoder_bc_drives_towards_the_goal():
    m = vp.ElevationMap(np.zeros((150, 100), dtype=np.float32), 0.02)
    planner = vp.planners.make_planner("verticoder-bc", map=m, seed=0)
    assert isinstance(planner, vp.Planner)
    sim = Simulator(m, seed=0, n_threads=1)
    r = run_episode(sim, planner, vp.Goal(2.4, 1.0), max_time=3.0, start=(0.5, 1.0, 0.0))
    # on flat ground with the goal straight ahead the BC head drives forward, roughly straight
    assert r.poses[-1, 0] - r.poses[0, 0] > 0.4, r.poses[-1]
    assert np.abs(r.actions).max() <= 1.0
    with pytest.raises(ValueError, match="takes no"):
        vp.planners.make_planner("verticoder-bc", map=m, weights={"goal": 2.0})


def test_e2e_bc_drives_towards_the_goal_in_mujoco():
    """The shipped E2E BC policy, closed loop in MuJoCo: forward towards a goal straight ahead, and
    towards one to the left it turns left (as verticoder-bc's test, plus the turn)."""
    m = vp.ElevationMap(np.zeros((150, 100), dtype=np.float32), 0.02)
    planner = vp.planners.make_planner("e2e-bc", map=m, seed=0)
    assert isinstance(planner, vp.Planner) and planner.name == "e2e-bc"
    sim = Simulator(m, seed=0, n_threads=1)
    r = run_episode(sim, planner, vp.Goal(2.4, 1.0), max_time=3.0, start=(0.5, 1.0, 0.0))
    assert r.poses[-1, 0] - r.poses[0, 0] > 0.4, r.poses[-1]
    assert abs(r.poses[-1, 1] - 1.0) < 0.3 and np.abs(r.actions).max() <= 1.0
    r = run_episode(sim, planner, vp.Goal(1.2, 1.8), max_time=3.0, start=(0.5, 1.0, 0.0))
    assert r.poses[-1, 1] - 1.0 > 0.15 and r.poses[-1, 5] > 0.2, r.poses[-1]
    assert r.actions[:, 1].mean() > 0.1
    with pytest.raises(ValueError, match="takes no"):
        vp.planners.make_planner("e2e-bc", map=m, weights={"goal": 2.0})
    from vertiplan.models import WEIGHTS_DIR
    from vertiplan.models.baselines_common import load_baseline
    from vertiplan.planners.bc import BCPlanner

    with pytest.raises(ValueError, match="only with task 'bc'"):  # the FKD model is not a policy
        BCPlanner(m, head=load_baseline(WEIGHTS_DIR / "e2e"))


def test_ompl_verticoder_latent_mppi_plans_with_the_latent_model():
    m = vp.terrain.generate("rock_testbed", seed=3)
    planner = vp.planners.make_planner(
        "ompl-verticoder-latent-mppi", map=m, seed=0, K=16, H=8, global_kwargs={"lazy_iterations": 5}
    )
    state = vp.State.at_rest(np.array([0.3, 0.65, 0.11, 0.0, 0.0, 0.0]))
    plan = planner.plan(state, vp.Goal(2.8, 0.65))
    assert plan.info.extra["global"]["error"] is None and np.isfinite(plan.actions).all()
    assert planner.global_planner.scorer.dynamics.name == "verticoder-latent"
    assert planner.global_planner.scorer.calls > 0
