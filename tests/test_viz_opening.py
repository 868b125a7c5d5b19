"""The recording as a newcomer first sees it, read back with rerun's RrdReader from a short demo run:
the viewer plays into a stretch of steps mid-run that logged rollouts and a plan and loops over it (the
time panel's selection and loop mode: rerun's blueprint holds no time cursor), and the 3D eye frames
the robot's whole driven path."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import rerun.blueprint as rrb
import rerun.chunk as rrc

import vertiplan as vp
from vertiplan.demo import run_demo
from vertiplan.planners import make_planner
from vertiplan.replan import start_state
from vertiplan.viz import OPENING_STEPS, RerunLogger, opening_steps

pytestmark = pytest.mark.usefixtures("one_thread")

FOV_Y = math.radians(55.0)  # the viewer's default vertical field of view (re_view_spatial eye.rs)


def _columns(reader: rrc.RrdReader, store=None) -> dict[str, dict[str, list]]:
    """entity path -> column -> values (the rows of every chunk, in file order)."""
    out: dict[str, dict[str, list]] = {}
    for chunk in reader.stream(store=store).to_chunks():
        rb = chunk.to_record_batch()
        cols = out.setdefault(chunk.entity_path, {})
        for name in rb.schema.names:
            if name.startswith("rerun.") or name == "log_time":  # row ids; the blueprint's wall clock
                continue
            values = rb.column(name)
            if name == "step":
                values = values.cast("int64")
            cols.setdefault(name, []).extend(values.to_pylist())
    return out


def _steps(cols: dict[str, list], column: str) -> set[int]:
    """The steps at which ``column`` was logged."""
    return {s for s, v in zip(cols["step"], cols[column]) if s is not None and v is not None}


def _one(cols: dict[str, list], column: str):
    (value,) = [v for row in cols[column] if row for v in row]
    return value


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> tuple[Path, object]:
    out = tmp_path_factory.mktemp("opening") / "demo.rrd"
    result = run_demo(
        "kinematic-mppi", seed=0, out=out, max_time=5.0, K=32, H=10, progress=False, latency="lockstep"
    )
    return out, result


def test_opens_looping_over_plans_mid_run(demo) -> None:
    path, result = demo
    reader = rrc.RrdReader(path)
    (bp,) = reader.blueprints()  # one layout, written on close
    panel = _columns(reader, bp)["/time_panel"]
    assert _one(panel, "TimePanelBlueprint:timeline") == "step"
    assert (
        rrb.components.LoopMode(_one(panel, "TimePanelBlueprint:loop_mode"))
        == rrb.components.LoopMode.Selection
    )
    window = _one(panel, "TimePanelBlueprint:time_selection")
    first, last = window["min"], window["max"]
    data = _columns(reader)
    planned = _steps(data["/world/rollouts"], "LineStrips3D:strips")
    n = len(result.plan_seconds)
    assert planned == set(range(n)) and n > OPENING_STEPS  # long enough for a stretch mid-run
    assert (first, last) == opening_steps(sorted(planned))
    assert last - first + 1 == OPENING_STEPS and 0 < first and last < n - 1
    # every step the cursor loops over draws that step's rollouts (a fan), its plan and the robot there
    shown = set(range(first, last + 1))
    assert shown <= planned and shown <= _steps(data["/world/plan"], "LineStrips3D:strips")
    assert shown <= _steps(data["/world/robot"], "Transform3D:translation")
    fans = [
        len(r)
        for s, r in zip(data["/world/rollouts"]["step"], data["/world/rollouts"]["LineStrips3D:strips"])
        if s in shown
    ]
    assert min(fans) >= 8
    # the plots hold the whole run whatever the cursor (a time series view shows every point)
    assert _steps(data["/metrics/cost/total"], "Scalars:scalars") == set(range(n))


def test_the_eye_frames_the_whole_driven_path(demo) -> None:
    path, result = demo
    reader = rrc.RrdReader(path)
    (bp,) = reader.blueprints()
    (eye,) = [c for e, c in _columns(reader, bp).items() if e.endswith("/EyeControls3D")]
    position = np.array(_one(eye, "EyeControls3D:position"))
    target = np.array(_one(eye, "EyeControls3D:look_target"))
    trail = [r for r in _columns(reader)["/world/path"]["LineStrips3D:strips"] if r][-1][0]
    pts = np.array(trail)
    np.testing.assert_allclose(pts, result.poses[:, :3], atol=1e-5)  # the whole driven path
    # project into the eye's camera frame: every point in front of it and inside a square view of
    # the default field of view (the 3D view is wider than tall, so this is the stricter test)
    forward = (target - position) / np.linalg.norm(target - position)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    d = pts - position
    depth = d @ forward
    assert (depth > 0).all()
    half = math.tan(FOV_Y / 2)
    assert np.abs(d @ right / depth).max() < half and np.abs(d @ up / depth).max() < half
    assert np.ptp(d @ right / depth) > 0.3 * half  # and not lost in a far-away eye


def test_opening_steps_mid_run_and_short_runs() -> None:
    assert opening_steps(range(100)) == (35, 64)
    assert opening_steps([4, 2, 3]) == (2, 4)  # a short run: all of it
    assert opening_steps(range(100), n=1) == (50, 50)
    assert opening_steps([]) is None


def test_no_loop_on_request_or_without_rollouts(tmp_path) -> None:
    m = vp.terrain.generate("rock_testbed", seed=0)
    goal = vp.Goal(2.8, 0.65)
    state = start_state(m, 0.3, 0.65, 0.0)
    sampled = make_planner("kinematic-mppi", map=m, seed=0, K=8, H=4, return_rollouts=True, n_rollouts=4)
    bare = vp.Plan(actions=np.zeros((4, 2)), poses=np.tile(state.pose, (4, 1)), cost=1.0)  # no rollouts
    for name, plan, kw in (("off", sampled.plan(state, goal), dict(open_on_plans=False)), ("bare", bare, {})):
        path = tmp_path / f"{name}.rrd"
        with RerunLogger(path, map=m, **kw) as log:
            log.log_plan_step(state, plan, goal)
            assert log.opening() is None
        reader = rrc.RrdReader(path)
        (bp,) = reader.blueprints()
        panel = _columns(reader, bp).get("/time_panel", {})
        assert "TimePanelBlueprint:time_selection" not in panel, name
