"""Rerun visualisation: mesh construction, cost colours, and a round trip through rerun's own .rrd reader."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rerun.chunk as rrc
import torch

import vertiplan as vp
from vertiplan.planners import make_planner
from vertiplan.replan import advance, start_state
from vertiplan.viz import (
    RerunLogger,
    cost_colors,
    log_rollouts,
    map_mesh_arrays,
    mesh_normals,
    new_recording,
)

torch.set_num_threads(1)


def read_rrd(path: Path) -> dict[str, list[dict]]:
    """entity path -> rows (dicts of column -> python value), read with rerun's RrdReader, by step."""
    reader = rrc.RrdReader(path)
    assert [r.application_id for r in reader.recordings()] == ["vertiplan"]
    out: dict[str, list[dict]] = {}
    for chunk in reader.stream().to_chunks():
        rb = chunk.to_record_batch()
        cols = [n for n in rb.schema.names if not n.startswith("rerun.")]
        data = {n: rb.column(n).to_pylist() for n in cols}
        for i in range(rb.num_rows):
            out.setdefault(chunk.entity_path, []).append({n: data[n][i] for n in cols})
    for rows in out.values():
        rows.sort(key=lambda r: r.get("step", -1))
    return out


def test_mesh_full_grid_vertices_at_cell_centres_and_upward_triangles():
    h = np.arange(9, dtype=np.float32).reshape(3, 3) * 0.01
    m = vp.ElevationMap(h, resolution=0.5, origin=(1.0, -2.0))
    v, t, c, s = map_mesh_arrays(m)
    assert s == 1 and v.shape == (9, 3) and t.shape == (8, 3) and c.shape == (9, 4)
    np.testing.assert_allclose(v[0], [1.25, -1.75, 0.0], atol=1e-6)
    np.testing.assert_allclose(v[-1], [2.25, -0.75, 0.08], atol=1e-6)
    # every triangle is counter-clockwise seen from above: its normal points up (+z)
    a, b, d = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    assert (np.cross(b - a, d - a)[:, 2] > 0).all()


def test_mesh_leaves_out_unknown_cells():
    h = np.zeros((3, 3), dtype=np.float32)
    h[0, 0] = np.nan
    v, t, _, _ = map_mesh_arrays(vp.ElevationMap(h, resolution=1.0))
    assert v.shape == (8, 3) and t.shape == (6, 3)  # the quad touching the NaN cell is dropped
    assert not np.any((np.abs(v[:, 0] - 0.5) < 1e-6) & (np.abs(v[:, 1] - 0.5) < 1e-6))
    h = h.copy()  # ElevationMap made the array it was given read-only
    h[1, 1] = np.nan  # the centre cell touches all four quads
    v, t, _, _ = map_mesh_arrays(vp.ElevationMap(h, resolution=1.0))
    assert v.shape == (7, 3) and t.shape == (0, 3)


def test_mesh_downsampling_block_means_nan_aware():
    h = np.array([[0, 1, 2, 3], [4, 5, 6, 7], [8, 9, np.nan, np.nan], [12, 13, np.nan, np.nan]], np.float32)
    v, t, _, s = map_mesh_arrays(vp.ElevationMap(h, resolution=1.0), max_vertices=4)
    assert s == 2
    assert v.shape == (3, 3) and t.shape == (0, 3)  # the all-NaN block is unknown
    np.testing.assert_allclose(sorted(v[:, 2]), [2.5, 4.5, 10.5])
    np.testing.assert_allclose(v[np.argmin(v[:, 2]), :2], [1.0, 1.0])
    big = vp.terrain.generate("rock_testbed", seed=0)
    v, t, _, s = map_mesh_arrays(big, max_vertices=20000)
    assert s == 2 and len(v) == 155 * 65 <= 20000 and len(t) == 2 * 154 * 64
    with pytest.raises(ValueError, match="max_vertices"):
        map_mesh_arrays(big, max_vertices=2)


def test_mesh_normals_flat_and_ramp():
    v, t, _, _ = map_mesh_arrays(vp.terrain.generate("flat", seed=0, length=1.0, width=0.5))
    np.testing.assert_allclose(mesh_normals(v, t), np.tile([0.0, 0.0, 1.0], (len(v), 1)), atol=1e-6)
    x = (np.arange(20) + 0.5) * 0.05
    m = vp.ElevationMap(np.repeat((x * np.tan(np.radians(15)))[:, None], 10, 1), resolution=0.05)
    v, t, _, _ = map_mesh_arrays(m)
    expect = [-np.sin(np.radians(15)), 0.0, np.cos(np.radians(15))]
    np.testing.assert_allclose(mesh_normals(v, t), np.tile(expect, (len(v), 1)), atol=1e-5)
    lone = mesh_normals(np.zeros((3, 3)), np.zeros((0, 3), np.uint32))
    np.testing.assert_array_equal(lone, np.tile([0.0, 0.0, 1.0], (3, 1)))


def test_cost_colours_rank_cheap_green_expensive_red_infeasible_grey():
    c = cost_colors(np.array([5.0, 1.0, 1e6, np.nan, 100.0]))
    assert tuple(c[1, :3]) == (30, 200, 60)  # cheapest
    assert tuple(c[4, :3]) == (220, 40, 30)  # most expensive feasible
    assert tuple(c[2]) == tuple(c[3]) == (70, 70, 70, 120)  # infeasible / non-finite
    assert c[0, 0] > c[1, 0]  # redder than the cheapest


def test_recording_argument_errors(tmp_path):
    with pytest.raises(ValueError, match="path"):
        new_recording(None)
    with pytest.raises(ValueError, match=".rrd"):
        new_recording(tmp_path / "x.txt")
    with pytest.raises(ValueError, match="does not exist"):
        new_recording(tmp_path / "nope" / "x.rrd")
    rec = new_recording(tmp_path / "x.rrd")
    with pytest.raises(ValueError, match=r"\(N, H, 6\)"):
        log_rollouts(rec, np.zeros((3, 5, 6)), np.zeros(4))
    rec.disconnect()


def test_logged_entities_and_values_round_trip(tmp_path):
    m = vp.terrain.generate("step", seed=0, length=2.0, width=1.0, step_x=1.2)
    goal = vp.Goal(1.6, 0.5, tolerance=0.15)
    planner = make_planner("kinematic-mppi", map=m, seed=0, K=24, H=8, return_rollouts=True, n_rollouts=16)
    path = tmp_path / "viz.rrd"
    state = start_state(m, 0.3, 0.5, 0.0)
    plans, states = [], []
    with RerunLogger(path, map=m, top_n=10, recording_id="test-viz") as log:
        for _ in range(3):
            plan = planner.plan(state, goal)
            log.log_plan_step(state, plan, goal)
            plans.append(plan)
            states.append(state)
            state = advance(state, plan)
        log.top_n = None  # "all on request": every rollout the plan carries
        plan = planner.plan(state, goal)
        log.log_plan_step(state, plan, goal)
        plans.append(plan)
        states.append(state)
    data = read_rrd(path)
    world = ["map", "robot", "robot/body", "robot/wheels", "robot/axes", "goal", "rollouts", "plan"]
    metrics = ["ess", "plan_ms", "cost/total", "cost/progress", "cost/rollover", "roll_deg", "pitch_deg"]
    for entity in [f"/world/{w}" for w in world] + [f"/metrics/{k}" for k in metrics]:
        assert entity in data, f"{entity} missing; logged: {sorted(data)}"
    # map mesh: exactly the vertices map_mesh_arrays builds
    verts, tris, _, _ = map_mesh_arrays(m)
    (mesh,) = data["/world/map"]
    np.testing.assert_allclose(np.array(mesh["Mesh3D:vertex_positions"]), verts, atol=1e-6)
    assert len(mesh["Mesh3D:triangle_indices"]) == len(tris)
    np.testing.assert_allclose(np.array(mesh["Mesh3D:vertex_normals"]), mesh_normals(verts, tris), atol=1e-6)
    # goal: logged once (it did not change), at its coordinates, radius = tolerance
    (g,) = data["/world/goal"]
    gx, gy, gz = g["Points3D:positions"][0]
    assert (gx, gy) == pytest.approx((1.6, 0.5)) and gz == pytest.approx(0.15, abs=1e-6)  # step top + 5 cm
    assert g["Points3D:radii"][0] == pytest.approx(0.15)
    # rollouts: top 10 of the 16 carried for the first 3 steps, all 16 for the last; each starts at the pose
    rows = data["/world/rollouts"]
    assert [len(r["LineStrips3D:strips"]) for r in rows] == [10, 10, 10, 16]
    for r, st, pl in zip(rows, states, plans):
        strips = np.array(r["LineStrips3D:strips"])
        assert strips.shape == (len(strips), 9, 3)
        np.testing.assert_allclose(strips[:, 0], np.repeat(st.pose[None, :3], len(strips), 0), atol=1e-6)
        # drawn cheapest last: the last strip is the lowest-cost rollout
        np.testing.assert_allclose(strips[-1, 1:], pl.info.rollouts[0, :, :3], atol=1e-6)
    # chosen plan and robot pose per step
    for r, pl in zip(data["/world/plan"], plans):
        np.testing.assert_allclose(np.array(r["LineStrips3D:strips"][0])[1:], pl.poses[:, :3], atol=1e-5)
    for r, st in zip(data["/world/robot"], states):
        np.testing.assert_allclose(r["Transform3D:translation"][0], st.pose[:3], atol=1e-6)
        R = np.array(r["Transform3D:mat3x3"][0]).reshape(3, 3).T  # rerun stores 3x3 column-major
        np.testing.assert_allclose(
            R, vp.geometry.euler_to_matrix(torch.tensor(st.pose[3:])).numpy(), atol=1e-6
        )
    assert abs(states[-1].pose[5]) > 1e-3 or abs(states[-1].pose[3]) > 1e-3  # a non-trivial rotation checked
    # scalars on the sim_time timeline
    ess = data["/metrics/ess"]
    assert [r["sim_time"].total_seconds() for r in ess] == pytest.approx([0.0, 0.1, 0.2, 0.3])
    assert [r["Scalars:scalars"][0] for r in ess] == pytest.approx([p.info.ess for p in plans])
    assert [r["Scalars:scalars"][0] for r in data["/metrics/cost/progress"]] == pytest.approx(
        [p.info.costs["progress"] for p in plans], rel=1e-6
    )
    assert [r["Scalars:scalars"][0] for r in data["/metrics/cost/total"]] == pytest.approx(
        [p.cost for p in plans]
    )
    # the viewer layout travels in the file
    assert [b.application_id for b in rrc.RrdReader(path).blueprints()] == ["vertiplan"]
    # rerun's own CLI accepts the file
    rerun_cli = Path(sys.executable).parent / "rerun"
    proc = subprocess.run([str(rerun_cli), "rrd", "verify", str(path)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_global_pipeline_logs_path_target_and_traversability(tmp_path):
    m = vp.terrain.generate("cul_de_sac", length=3.0, width=2.0, bottom_x=2.0, depth=0.6, opening=1.0)
    planner = make_planner("ompl-kinematic-mppi", map=m, seed=0, K=16, H=8)
    state = start_state(m, 0.4, 1.0, 0.0)
    path = tmp_path / "global.rrd"
    with RerunLogger(path, map=m, traversability=planner.global_planner.trav, recording_id="g") as log:
        plan = planner.plan(state, vp.Goal(2.6, 1.0))
        log.log_plan_step(state, plan, vp.Goal(2.6, 1.0))
    data = read_rrd(path)
    for entity in ("/world/global_path", "/world/target", "/world/traversability"):
        assert entity in data, f"{entity} missing; logged: {sorted(data)}"
    tm = planner.global_planner.trav
    pts = next(v for r in data["/world/traversability"] for k, v in r.items() if k.endswith("positions"))
    assert len(pts) == tm.shape[0] * tm.shape[1]
    strip = next(v for r in data["/world/global_path"] for k, v in r.items() if k.endswith("strips"))
    np.testing.assert_allclose(np.asarray(strip[0])[:, :2], plan.info.global_path[:, :2], atol=1e-5)
