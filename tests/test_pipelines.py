"""Named pipelines: listing, errors, kinematic-mppi driving (open loop and closed loop in MuJoCo),
obstacle avoidance, and a finite plan from every pipeline on a rock testbed."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import vertiplan as vp
from vertiplan.costs import default_costs
from vertiplan.models.kinematic import KinematicDynamics
from vertiplan.planners import list_planners, make_planner
from vertiplan.planners.pipelines import MPPI_DEFAULTS, PipelineUnavailable
from vertiplan.sim.episode import run_episode
from vertiplan.terrain.generators import flat

pytestmark = pytest.mark.usefixtures("one_thread")


NAMES = [
    "verticoder-mppi",
    "verticoder-latent-mppi",
    "tal-mppi",
    "wmvct-mppi",
    "e2e-mppi",
    "kinematic-mppi",
    "oracle-mppi",
    "pure-pursuit",
    "ompl-kinematic-mppi",
    "ompl-verticoder-mppi",
    "ompl-verticoder-latent-mppi",
    "ompl-tal-mppi",
    "ompl-wmvct-mppi",
    "ompl-e2e-mppi",
    "ompl-nmpc",
    "ompl-ikd",
    "verticoder-bc",
    "e2e-bc",
]
REST_Z = 0.11


def _drive(planner, dyn, m, state, goal, steps):
    """Open loop in the kinematic model's world: apply plan.actions[0] and step ``dyn``."""
    traj = [state.pose]
    for _ in range(steps):
        plan = planner.plan(state, goal)
        a = torch.as_tensor(plan.actions[:1], dtype=torch.float32)[None]
        pose = dyn.rollout(state, a, m)[0, 0].double().numpy()
        state = vp.State(
            pose=pose,
            poses=np.concatenate([state.poses[1:], pose[None]]),
            actions=np.concatenate([state.actions[1:], plan.actions[:1]]),
            time=state.time + vp.DT,
        )
        traj.append(pose)
        if goal.reached(pose):
            break
    return np.array(traj)


def test_list_planners_and_unknown_name():
    listed = list_planners()
    assert [n for n, _ in listed] == NAMES
    assert all(isinstance(d, str) and len(d) > 10 for _, d in listed)
    assert dict(listed)["kinematic-mppi"].endswith("(default K 512 over 2 s)")
    assert dict(listed)["ompl-tal-mppi"].endswith("(default K 64 over 2 s)")
    assert "default K" not in dict(listed)["pure-pursuit"] + dict(listed)["ompl-nmpc"]
    with pytest.raises(ValueError, match="unknown planner 'nope'.*kinematic-mppi"):
        make_planner("nope")
    with pytest.raises(ValueError, match="map must be"):
        make_planner("kinematic-mppi", map=np.zeros((10, 10)))
    with pytest.raises(PipelineUnavailable, match="needs sim="):
        make_planner("oracle-mppi", map=flat())
    with pytest.raises(ValueError, match="pure-pursuit takes no"):
        make_planner("pure-pursuit", map=flat(), K=64)


def test_mppi_pipelines_share_costs_and_settings():
    m = flat()
    dyn = KinematicDynamics()
    a = make_planner("kinematic-mppi", map=m, K=64)
    # same model, same K: a fair-comparison check (their default K differ: tests below)
    b = make_planner("verticoder-mppi", map=m, dynamics=dyn, K=64)
    shared = {k: v for k, v in MPPI_DEFAULTS.items() if k not in ("K", "H")}
    for p in (a, b):
        assert {k: v for k, v in p.mppi.to_dict().items() if k in shared} == shared
        assert p.mppi.K == 64 and p.mppi.H == 20
    assert [repr(t) for t in a.costs.terms] == [repr(t) for t in b.costs.terms]
    st = vp.State.at_rest(np.array([0.5, 1.0, REST_Z, 0, 0, 0]))
    np.testing.assert_array_equal(a.plan(st, vp.Goal(3, 1)).actions, b.plan(st, vp.Goal(3, 1)).actions)
    c = make_planner("kinematic-mppi", map=m, K=32, H=7, weights={"progress": 3.0})
    assert c.mppi.K == 32 and c.mppi.H == 7
    assert {t.name: t.weight for t in c.costs.terms}["progress"] == 3.0
    v1 = make_planner("kinematic-mppi", map=m, cost_set="v1", weights={"goal": 2.0})
    assert {t.name: t.weight for t in v1.costs.terms}["goal"] == 2.0
    with pytest.raises(ValueError, match="not both"):
        make_planner("kinematic-mppi", map=m, costs=default_costs(), cost_set="v1")


# benchmarks/results/plan_budgets.md: the largest K whose plan p95 fits 100 ms at 2.0 s (2-core CPU);
# e2e fits none (32: the fewest sensible), the exact VertiCoder and the oracle take seconds (judges)
DEFAULT_K = {
    "verticoder-mppi": 64,
    "verticoder-latent-mppi": 256,
    "tal-mppi": 64,
    "wmvct-mppi": 128,
    "e2e-mppi": 32,
    "kinematic-mppi": 512,
    "oracle-mppi": 32,
}


def test_each_mppi_pipeline_has_its_own_budget_at_a_2_s_horizon():
    from vertiplan.planners.pipelines import MPPI_PIPELINES, PIPELINES, pipeline_settings

    expect = {**DEFAULT_K, **{f"ompl-{n}": k for n, k in DEFAULT_K.items() if f"ompl-{n}" in PIPELINES}}
    assert set(expect) == MPPI_PIPELINES  # every MPPI pipeline (local, or an ompl-*-mppi tracker)
    for name, k in expect.items():
        s = pipeline_settings(name)
        assert (s.K, s.H, s.horizon_s) == (k, 20, 2.0), name
        assert PIPELINES[name].defaults == {"K": k, "horizon": 2.0}, name
        others = {f: v for f, v in s.to_dict().items() if f not in ("K", "H")}
        assert others == {f: v for f, v in MPPI_DEFAULTS.items() if f not in ("K", "H")}, name
    m = flat()
    assert make_planner("kinematic-mppi", map=m).mppi == pipeline_settings("kinematic-mppi")
    assert make_planner("ompl-kinematic-mppi", map=m).mppi == pipeline_settings("ompl-kinematic-mppi")
    with pytest.raises(ValueError, match="not an MPPI pipeline"):
        pipeline_settings("pure-pursuit")


def test_settings_precedence_keywords_then_settings_then_pipeline_defaults():
    m = flat()
    given = vp.MPPISettings(K=32, H=10, temperature=0.2)
    for name in ("kinematic-mppi", "ompl-kinematic-mppi"):
        # an explicit settings= is taken whole: the pipeline's K = 512 / 2 s must not clobber it
        p = make_planner(name, map=m, settings=given)
        assert p.mppi == given and p.mppi is not given, name
        # keywords win over settings=, field by field
        q = make_planner(name, map=m, settings=given, K=64, horizon=1.5)
        assert (q.mppi.K, q.mppi.H, q.mppi.temperature) == (64, 15, 0.2), name
        # keywords over the pipeline's defaults: the other default stays
        r = make_planner(name, map=m, H=10)
        assert (r.mppi.K, r.mppi.H) == (512, 10), name
    assert given == vp.MPPISettings(K=32, H=10, temperature=0.2)  # not changed in place
    with pytest.raises(ValueError, match="settings must be a vertiplan.MPPISettings"):
        make_planner("kinematic-mppi", map=m, settings={"K": 32})


def test_horizon_in_seconds():
    from vertiplan.planning import horizon_steps

    m = flat()
    assert make_planner("kinematic-mppi", map=m, horizon=1.5).mppi.H == 15
    assert make_planner("kinematic-mppi", map=m, horizon=0.3).mppi.horizon_s == 0.3  # 2.9999... steps
    assert make_planner("pure-pursuit", map=m, horizon=1.0).H == 10
    assert horizon_steps(2.0) == 20 and horizon_steps(0.1) == 1 and horizon_steps(3) == 30
    for bad in (0, -1.0, float("nan"), float("inf"), True, "2"):
        with pytest.raises(ValueError, match="horizon .seconds. must be a finite number > 0"):
            make_planner("kinematic-mppi", map=m, horizon=bad)
    for bad in (2.05, 0.05, 1e-7):
        with pytest.raises(ValueError, match="whole number of 0.1 s control steps"):
            make_planner("kinematic-mppi", map=m, horizon=bad)
    with pytest.raises(ValueError, match="horizon= .seconds. or H= .*not both"):
        make_planner("kinematic-mppi", map=m, horizon=2.0, H=20)
    with pytest.raises(ValueError, match="verticoder-bc takes no horizon"):
        make_planner("verticoder-bc", map=m, horizon=2.0)
    with pytest.raises(ValueError, match="unknown MPPI setting 'horizon_s'"):
        vp.MPPISettings().horizon_s = 3.0  # read-only: set H (or make_planner's horizon=)


def test_kinematic_mppi_drives_to_a_goal_on_flat_ground():
    m = flat(4.0, 2.0, 0.02)
    dyn = KinematicDynamics()
    pl = make_planner("kinematic-mppi", map=m, seed=0, K=128)
    goal = vp.Goal(3.0, 1.4)
    traj = _drive(pl, dyn, m, vp.State.at_rest(np.array([0.5, 1.0, REST_Z, 0, 0, 0])), goal, 60)
    assert goal.reached(traj[-1])
    assert len(traj) < 45  # 2.5 m at up to 1 m/s: no dithering


def test_kinematic_mppi_avoids_a_tall_block():
    h = np.zeros((200, 100), np.float32)
    h[75:100, 30:70] = 0.3  # 0.3 m block, x in [1.5, 2.0], y in [0.6, 1.4], straight in the way
    m = vp.ElevationMap(h, 0.02)
    dyn = KinematicDynamics()
    pl = make_planner("kinematic-mppi", map=m, seed=0, K=128)
    goal = vp.Goal(3.2, 1.0)
    traj = _drive(pl, dyn, m, vp.State.at_rest(np.array([0.5, 1.0, REST_Z, 0, 0, 0])), goal, 80)
    assert goal.reached(traj[-1])
    assert traj[:, 2].max() < REST_Z + 0.02  # never climbed onto the block
    on_block = (traj[:, 0] > 1.4) & (traj[:, 0] < 2.1) & (traj[:, 1] > 0.5) & (traj[:, 1] < 1.5)
    assert not on_block.any()


def test_kinematic_mppi_reaches_the_goal_closed_loop_in_the_simulator():
    m = flat(4.0, 2.0, 0.02)
    sim = vp.sim.Simulator(m, seed=0)
    pl = make_planner("kinematic-mppi", map=m, seed=0, K=128)
    res = run_episode(sim, pl, vp.Goal(3.0, 1.3), max_time=15.0, start=(0.5, 1.0, 0.0))
    assert res.success and res.reason == "goal"
    assert res.time < 6.0
    assert res.mean_abs_roll < 0.05 and res.mean_abs_pitch < 0.05


def _check_plan(plan, H):
    assert plan.actions.shape == (H, 2) and plan.poses.shape == (H, 6)
    assert np.isfinite(plan.actions).all() and np.isfinite(plan.poses).all() and np.isfinite(plan.cost)
    assert np.abs(plan.actions).max() <= 1.0


def _random_dynamics(name):
    """Randomly initialised learned models (shape/finiteness checks only, not planning quality)."""
    torch.manual_seed(0)
    if name == "verticoder-mppi":
        from vertiplan.models.heads import FKD
        from vertiplan.models.verticoder import VertiCoder

        return FKD(VertiCoder()).dynamics(dtype="fp32")
    if name == "e2e-mppi":
        from vertiplan.models.e2e import E2E

        return E2E().dynamics()
    if name == "tal-mppi":
        from vertiplan.models.tal import TAL

        return TAL().dynamics()
    from vertiplan.models.wmvct import WMVCT

    return WMVCT().dynamics()


ROCK = {}


def _rock():
    if not ROCK:
        m = vp.terrain.generate("rock_testbed", seed=2)
        sim = vp.sim.Simulator(m, seed=0)
        ROCK.update(map=m, sim=sim, state=sim.reset((0.3, 0.65, 0.0)), goal=vp.Goal(2.8, 0.65))
    return ROCK


@pytest.mark.parametrize("name", ["verticoder-mppi", "tal-mppi", "wmvct-mppi", "e2e-mppi"])
def test_learned_pipelines_plan_finite_with_random_models_on_a_rock_testbed(name):
    r = _rock()
    pl = make_planner(name, map=r["map"], seed=0, dynamics=_random_dynamics(name), K=16, H=6)
    _check_plan(pl.plan(r["state"], r["goal"]), 6)


@pytest.mark.parametrize("name", ["kinematic-mppi", "oracle-mppi", "pure-pursuit"])
def test_non_learned_pipelines_plan_finite_on_a_rock_testbed(name):
    r = _rock()
    kw = {"pure-pursuit": {}, "oracle-mppi": dict(sim=r["sim"], K=8, H=5)}.get(name, dict(K=64, H=10))
    pl = make_planner(name, map=r["map"], seed=0, **kw)
    plan = pl.plan(r["state"], r["goal"])
    _check_plan(plan, plan.actions.shape[0])
    if name != "pure-pursuit":
        assert plan.actions[0, 0] > 0  # heads towards the goal (ahead, +x)


@pytest.mark.parametrize(
    "name", ["verticoder-mppi", "verticoder-latent-mppi", "tal-mppi", "wmvct-mppi", "e2e-mppi"]
)
def test_learned_pipelines_with_shipped_weights_plan_finite_on_a_rock_testbed(name):
    r = _rock()
    pl = make_planner(name, map=r["map"], seed=0, K=16, H=6)  # load_default: the shipped weights
    plan = pl.plan(r["state"], r["goal"])
    _check_plan(plan, 6)
    assert plan.info.dynamics == pl.dynamics.name
    assert plan.actions[0, 0] > 0  # the goal is straight ahead (+x): a trained model drives forward


def test_verticoder_mppi_with_shipped_weights_reaches_a_goal_closed_loop():
    """The product path end to end: shipped VertiCoder weights as MPPI dynamics, judged by MuJoCo."""
    m = vp.terrain.generate("flat", seed=0)
    sim = vp.sim.Simulator(m, seed=0)
    x0, y0 = 0.5, m.size[1] / 2
    pl = make_planner("verticoder-mppi", map=m, seed=0, K=32, H=10)
    res = run_episode(sim, pl, vp.Goal(x0 + 1.2, y0), max_time=8.0, start=(x0, y0, 0.0))
    assert res.success and res.reason == "goal", res.summary()
    assert res.time < 5.0


def test_verticoder_latent_mppi_with_shipped_weights_reaches_a_goal_closed_loop():
    """The shipped latent rollout as MPPI dynamics, judged by MuJoCo."""
    m = vp.terrain.generate("flat", seed=0)
    sim = vp.sim.Simulator(m, seed=0)
    x0, y0 = 0.5, m.size[1] / 2
    pl = make_planner("verticoder-latent-mppi", map=m, seed=0, K=128, H=15)
    res = run_episode(sim, pl, vp.Goal(x0 + 1.2, y0), max_time=8.0, start=(x0, y0, 0.0))
    assert res.success and res.reason == "goal", res.summary()
    assert res.time < 5.0


def test_the_registry_is_the_one_table_every_pipeline_list_reads():
    from vertiplan.planners import PIPELINES, PipelineSpec, list_planners, pipeline_spec
    from vertiplan.planners.pipelines import BC_PIPELINES, GLOBAL_PIPELINES, LEARNED_PIPELINES, MPPI_PIPELINES

    assert [n for n, _ in list_planners()] == list(PIPELINES)
    assert all(isinstance(s, PipelineSpec) and s.name == n and s.description for n, s in PIPELINES.items())
    assert {s.kind for s in PIPELINES.values()} == {"mppi", "global", "bc", "pure-pursuit"}
    assert MPPI_PIPELINES == {n for n in PIPELINES if n.endswith("-mppi")}
    assert set(GLOBAL_PIPELINES) == {n for n in PIPELINES if n.startswith("ompl-")}
    assert BC_PIPELINES == {"verticoder-bc": "verticoder", "e2e-bc": "e2e"}
    assert set(LEARNED_PIPELINES) == {
        "verticoder-mppi",
        "verticoder-latent-mppi",
        "tal-mppi",
        "wmvct-mppi",
        "e2e-mppi",
    }
    for n in GLOBAL_PIPELINES:  # a global pipeline's tracker, layer and local dynamics
        s = pipeline_spec(n)
        assert s.tracker in ("mppi", "nmpc", "ikd") and s.global_layer in ("map", "model")
        assert (s.local is not None) == (s.tracker == "mppi")
        assert s.local is None or PIPELINES[s.local].dynamics == s.dynamics
    assert pipeline_spec("ompl-kinematic-mppi").global_layer == "map"
    with pytest.raises(ValueError, match="unknown planner 'nope'"):
        pipeline_spec("nope")
