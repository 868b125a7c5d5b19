"""The default view of a recording, read back with rerun's RrdReader: the 3D eye high and oblique and
framed on the route, one plot per cost term, the legend, a trail that grows, a plan that stands out
and a heading arrow outside the robot's body."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import rerun.chunk as rrc

import vertiplan as vp
from vertiplan.planners import make_planner
from vertiplan.replan import advance, start_state
from vertiplan.viz import PLAN_RGBA, RerunLogger, camera_eye

pytestmark = pytest.mark.usefixtures("one_thread")


def _rows(path: Path, blueprint: bool = False) -> dict[str, list[dict]]:
    reader = rrc.RrdReader(path)
    store = reader.blueprints()[0] if blueprint else None
    out: dict[str, list[dict]] = {}
    for chunk in reader.stream(store=store).to_chunks():
        rb = chunk.to_record_batch()
        cols = [n for n in rb.schema.names if not n.startswith("rerun.") and n != "log_time"]
        data = {n: rb.column(n).to_pylist() for n in cols}
        for i in range(rb.num_rows):
            out.setdefault(chunk.entity_path, []).append({n: data[n][i] for n in cols})
    for rows in out.values():
        rows.sort(key=lambda r: r.get("step", -1))
    return out


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> tuple[Path, list, list, vp.ElevationMap, vp.Goal]:
    m = vp.terrain.generate("rock_testbed", seed=0)
    goal = vp.Goal(2.8, 0.65)
    planner = make_planner("kinematic-mppi", map=m, seed=0, K=24, H=8, return_rollouts=True, n_rollouts=8)
    path = tmp_path_factory.mktemp("view") / "view.rrd"
    state = start_state(m, 0.3, 0.65, 0.0)
    states, plans = [], []
    with RerunLogger(path, map=m, top_n=8, recording_id="test-view") as log:
        for _ in range(4):
            plan = planner.plan(state, goal)
            log.log_plan_step(state, plan, goal)
            states.append(state)
            plans.append(plan)
            state = advance(state, plan)
    return path, states, plans, m, goal


def test_one_layout_eye_high_oblique_on_the_route_and_a_panel_per_term(recording) -> None:
    path, states, plans, m, goal = recording
    assert len(rrc.RrdReader(path).blueprints()) == 1  # one layout, the framed one
    bp = _rows(path, blueprint=True)
    (eye,) = [r for e, rows in bp.items() if e.endswith("/EyeControls3D") for r in rows]
    pos = np.array(eye["EyeControls3D:position"][0])
    target = np.array(eye["EyeControls3D:look_target"][0])
    # the route (start x 0.3 -> goal x 2.8, y 0.65) lies inside the looked-at box; the eye is above it
    # at more than 45 deg, on the -y side
    assert 0.3 < target[0] < 2.8 and m.bounds[2] < target[1] < m.bounds[3]
    d = pos - target
    assert d[2] > np.hypot(d[0], d[1]) and d[1] < 0
    assert np.linalg.norm(d) > 0.5 * (goal.x - states[0].pose[0])  # far enough to see the route
    names = {
        r["ViewBlueprint:display_name"][0]
        for rows in bp.values()
        for r in rows
        if "ViewBlueprint:display_name" in r
    }
    terms = list(plans[0].info["costs"]["plan"])
    assert len(terms) >= 3
    assert {f"cost: {t}" for t in terms} <= names
    assert {"plan cost: total", "legend"} <= names
    data = _rows(path)
    (legend,) = data["/legend"]
    assert "infeasible" in legend["TextDocument:text"][0] and "magenta" in legend["TextDocument:text"][0]


def test_camera_eye_frames_a_box_and_follow_mode() -> None:
    eye, target = camera_eye((0.0, 10.0, 0.0, 2.0), (0.0, 1.0))
    assert target.tolist() == pytest.approx([5.0, 1.0, 0.5])
    assert np.linalg.norm(eye - target) > 5.0  # a 10 m box needs the eye >5 m away
    bp = vp.viz.default_blueprint((0.0, 1.0, 0.0, 1.0), terms=["goal"], follow=True)
    assert bp is not None


def test_trail_grows_each_step_and_plan_stands_out(recording) -> None:
    path, states, plans, m, goal = recording
    data = _rows(path)
    trail = data["/world/path"]
    lengths = [len(r["LineStrips3D:strips"][0]) for r in trail]
    assert lengths == list(range(2, len(states) + 1))  # logged from the second step on, one more each
    np.testing.assert_allclose(
        np.array(trail[-1]["LineStrips3D:strips"][0]), [s.pose[:3] for s in states], atol=1e-6
    )
    plan_row = data["/world/plan"][0]
    body_row = data["/world/robot/body"][0]
    assert tuple(plan_row["LineStrips3D:colors"][0].to_bytes(4, "big")) == PLAN_RGBA
    assert plan_row["LineStrips3D:colors"][0] != body_row["Boxes3D:colors"][0]
    rollout_r = data["/world/rollouts"][0]["LineStrips3D:radii"][0]
    assert plan_row["LineStrips3D:radii"][0] >= 3 * rollout_r


def test_heading_arrow_reaches_past_the_body(recording) -> None:
    path = recording[0]
    data = _rows(path)
    (axes,) = data["/world/robot/axes"]
    robot = vp.RobotSpec.v4w()
    origins = np.array(axes["Arrows3D:origins"])
    vectors = np.array(axes["Arrows3D:vectors"])
    assert (origins[:, 2] > robot.chassis_height / 2).all()  # starts on top of the box, not inside
    assert origins[0, 0] + vectors[0, 0] > robot.chassis_length / 2 + 0.1  # tip 10 cm past the bumper
