"""The planning-aware ranking metric (benchmarks/ranking.py) on a tiny real branched dataset."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from vertiplan.branched_collect import collect_branched
from vertiplan.data.branched import BranchedConfig, load_branched

pytest.importorskip("scipy")


@pytest.fixture(scope="module")
def heldout(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ranking") / "heldout"
    cfg = BranchedConfig(split="heldout", seed=0, states=2, K=6, H=4, C=2, per_episode=1, stride=3)
    collect_branched(out, cfg, workers=1, progress=False)
    return out


class Replay:
    """A 'model' that answers MuJoCo's own rollouts of the dataset's states (a perfect model)."""

    name, device = "replay", torch.device("cpu")

    def __init__(self, ds) -> None:
        self.by_time = {}
        for i in range(len(ds)):
            b = ds[i]
            self.by_time[(round(float(b.state.time), 3), tuple(np.round(b.state.pose, 6)))] = b.poses

    def rollout(self, state, actions, map):
        p = self.by_time[(round(float(state.time), 3), tuple(np.round(state.pose, 6)))]
        return torch.as_tensor(p[:, : actions.shape[1]])  # rock/boulder/ramp maps keep the world frame


def test_a_perfect_model_scores_perfectly_and_a_broken_one_does_not(heldout: Path) -> None:
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from benchmarks.ranking import evaluate

    ds = load_branched(heldout)

    class Still(Replay):
        def rollout(self, state, actions, map):  # never moves: no ranking of progress at all
            return torch.as_tensor(np.repeat(state.pose[None, None], actions.shape[0], 0)).repeat(
                1, actions.shape[1], 1
            )

    res = evaluate(ds, {"replay": Replay(ds), "still": Still(ds)}, progress=False)
    row = next(r for r in res["rows"] if r["model"] == "replay" and r["category"] == "all")
    for k in ("cost_spearman", "progress_spearman", "progress_kendall", "top8_overlap", "update_cosine"):
        assert row[k] == pytest.approx(1.0, abs=1e-6), k
    assert row["update_ratio"] == pytest.approx(1.0, abs=1e-6)
    still = next(r for r in res["rows"] if r["model"] == "still" and r["category"] == "all")
    assert np.isnan(still["progress_spearman"])  # constant prediction: no ranking, not a fake 0 or 1


def test_ranking_section_writes_results(heldout: Path, tmp_path: Path) -> None:
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from benchmarks.models import main

    assert main(["--sections", "ranking", "--branched", str(heldout), "--ranking-models", "kinematic",
                 "--out", str(tmp_path)]) == 0  # fmt: skip
    d = json.loads((tmp_path / "models_ranking.json").read_text())
    assert d["meta"]["splits"] == ["heldout"] and d["meta"]["K"] == 6
    assert {r["model"] for r in d["rows"]} == {"kinematic"}
    assert "Spearman" in (tmp_path / "models_ranking.md").read_text()
    assert main(["--sections", "ranking", "--branched", str(tmp_path / "nothing")]) == 2


def test_ceiling_exact_level_is_perfect_and_noise_only_moves_the_chassis(heldout: Path) -> None:
    """benchmarks/ranking_ceiling.py: MuJoCo from the dataset's own state ranks perfectly (the harness
    is right); the perturbation touches the chassis free joint's position and velocity only."""
    import sys

    import mujoco

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from benchmarks.ranking_ceiling import evaluate, perturbed
    from vertiplan.sim.simulator import STATE_SPEC, Simulator

    ds = load_branched(heldout)
    per_state = evaluate(ds, {"exact": (0.0, 0.0, 0.0), "1cm": (0.01, 0.05, 0.1)}, None, 0)
    for r in per_state:
        for k in ("cost_spearman", "progress_spearman", "top8_overlap"):
            v = r["models"]["exact"][k]
            assert np.isnan(v) or v == pytest.approx(1.0, abs=1e-9), k
    b = ds[0]
    sim = Simulator(b.map, robot=ds.robot, seed=0, n_threads=1)
    s0 = b.state.sim_state
    s1 = perturbed(sim, s0, (0.01, 0.05, 0.1), np.random.default_rng(0))
    d0, d1 = mujoco.MjData(sim.model), mujoco.MjData(sim.model)
    mujoco.mj_setState(sim.model, d0, s0, STATE_SPEC)
    mujoco.mj_setState(sim.model, d1, s1, STATE_SPEC)
    assert not np.allclose(d0.qpos[:3], d1.qpos[:3]) and np.array_equal(d0.qpos[3:], d1.qpos[3:])
    assert not np.allclose(d0.qvel[:6], d1.qvel[:6]) and np.array_equal(d0.qvel[6:], d1.qvel[6:])


def test_terrain_ceiling_exact_map_is_perfect_and_blur_only_smooths_and_lifts(heldout: Path) -> None:
    """ranking_ceiling --terrain: MuJoCo on the exact map ranks perfectly; the blur keeps the map's
    shape and resolution but smooths it, and the chassis is lifted, never lowered, over the blurred map."""
    import sys

    import mujoco

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from benchmarks.ranking_ceiling import blurred, evaluate_terrain, lifted
    from vertiplan.sim.simulator import STATE_SPEC, Simulator

    ds = load_branched(heldout)
    per_state = evaluate_terrain(ds, {"exact": 0.0, "blur 2cm": 0.02}, 2, 0)
    assert len(per_state) == 2
    for r in per_state:
        for k in ("cost_spearman", "progress_spearman", "top8_overlap"):
            v = r["models"]["exact"][k]
            assert np.isnan(v) or v == pytest.approx(1.0, abs=1e-9), k
    b = ds[0]
    assert blurred(b.map, 0.0) is b.map
    m = blurred(b.map, 0.02)
    assert m.heights.shape == b.map.heights.shape and m.resolution == b.map.resolution
    assert np.abs(np.diff(m.heights, axis=0)).max() < np.abs(np.diff(b.map.heights, axis=0)).max()
    sim = Simulator(m, robot=ds.robot, seed=0, n_threads=1)
    s = lifted(sim, b.state.sim_state, b.map, m)
    d0, d1 = mujoco.MjData(sim.model), mujoco.MjData(sim.model)
    mujoco.mj_setState(sim.model, d0, b.state.sim_state, STATE_SPEC)
    mujoco.mj_setState(sim.model, d1, s, STATE_SPEC)
    assert d1.qpos[2] >= d0.qpos[2] and np.array_equal(np.delete(d0.qpos, 2), np.delete(d1.qpos, 2))
    nan_map = dataclasses.replace(
        b.map, heights=np.where(np.eye(*b.map.heights.shape) > 0, np.nan, b.map.heights)
    )
    with pytest.raises(ValueError, match="NaN"):
        blurred(nan_map, 0.02)


def test_decomposition_hybrids_take_each_part_from_its_source(heldout: Path) -> None:
    """benchmarks/ranking_decomposition.py: MuJoCo's own poses rank perfectly; a hybrid takes its path
    from one source and its attitude from the other; the map attitude on a flat map is level."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    import vertiplan as vp
    from benchmarks.ranking_decomposition import evaluate, hybrid_poses
    from vertiplan.terrain import MapGrid

    ds = load_branched(heldout)
    for r in evaluate(ds, None, 0):
        for k in ("cost_spearman", "tilt_spearman", "top8_overlap"):
            v = r["models"]["mujoco"][k]
            assert np.isnan(v) or v == pytest.approx(1.0, abs=1e-9), k
    rng = np.random.default_rng(0)
    mj, kin = rng.uniform(0.5, 1.0, (2, 3, 4, 6))
    flat = MapGrid.from_map(vp.terrain.generate("flat"))
    h = hybrid_poses(mj, kin, flat, vp.RobotSpec.v4w(), 0.1)
    assert np.array_equal(h["mujoco"], mj) and np.array_equal(h["kinematic"], kin)
    mixed = h["map path + mujoco attitude"]
    assert np.array_equal(mixed[..., [0, 1, 5]], kin[..., [0, 1, 5]])
    assert np.array_equal(mixed[..., 2:5], mj[..., 2:5])
    on_map = h["mujoco path + map attitude"]
    assert np.allclose(on_map[..., [0, 1, 5]], mj[..., [0, 1, 5]], atol=1e-6)
    assert np.abs(on_map[..., 3:5]).max() < 1e-6  # level on flat ground


def test_wheel_envelope_attitude_rests_each_tyre_on_its_highest_point() -> None:
    """The wheel-envelope attitude: on a planar slope it tilts the chassis as the point-contact one
    does; a bump under the front of a front tyre (ahead of the axle, within the radius) lifts that
    wheel, which the point below the axle does not see."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    import vertiplan as vp
    from benchmarks.ranking_decomposition import wheel_envelope_attitude
    from vertiplan.terrain import MapGrid
    from vertiplan.terrain.attitude import attitude_xy

    robot, res = vp.RobotSpec.v4w(), 0.01
    xs = (np.arange(200) + 0.5) * res
    slope = vp.ElevationMap(np.repeat((0.2 * xs)[:, None], 200, 1), res)
    pose = [torch.tensor([v], dtype=torch.float64) for v in (1.0, 1.0, 0.3)]
    point = attitude_xy(MapGrid.from_map(slope), *pose, robot, 0.11)
    env = wheel_envelope_attitude(MapGrid.from_map(slope), *pose, robot, 0.11)
    assert torch.allclose(env[1], point[1], atol=1e-9) and torch.allclose(env[2], point[2], atol=1e-9)
    h = np.zeros((200, 200))
    front = 1.0 + 0.5 * robot.wheelbase  # front axle at heading 0, x = 1.16 m
    h[int((front + 0.03) / res) - 1 : int((front + 0.03) / res) + 2, :] = 0.03  # a ridge 3 cm ahead
    grid = MapGrid.from_map(vp.ElevationMap(h, res))
    level = [torch.tensor([v], dtype=torch.float64) for v in (1.0, 1.0, 0.0)]
    _, _, pitch_point = attitude_xy(grid, *level, robot, 0.11)
    _, _, pitch_env = wheel_envelope_attitude(grid, *level, robot, 0.11)
    assert abs(float(pitch_point)) < 1e-9 and float(pitch_env) < -0.02  # nose up


def test_paired_differences_and_their_interval(tmp_path: Path) -> None:
    """benchmarks/ranking_paired.py: a model better by 0.1 on every state is +0.1 with a CI that
    excludes 0; a label missing from the files is a clear error."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from benchmarks.ranking_paired import METRICS, main

    rng = np.random.default_rng(0)
    per_state = []
    for i in range(30):
        b = {k: float(rng.uniform(0, 0.8)) for k in METRICS}
        per_state.append(
            {"index": i, "category": "moving_rocks", "b": b, "a": {k: v + 0.1 for k, v in b.items()}}
        )
    f = tmp_path / "models_ranking.json"
    f.write_text(json.dumps({"meta": {"per_state": per_state, "dataset_digest": "x"}}))
    assert main([str(f), "--pair", "a:b", "--out-dir", str(tmp_path)]) == 0
    row = json.loads((tmp_path / "ranking_paired.json").read_text())["rows"][0]
    assert (
        row["cost_spearman"] == pytest.approx(0.1, abs=1e-9) and row["cost_spearman_ci"] == "[+0.100, +0.100]"
    )
    assert main([str(f), "--pair", "b:a", "--out-dir", str(tmp_path), "--name", "other"]) == 0
    other = json.loads((tmp_path / "other.json").read_text())["rows"][0]
    assert other["cost_spearman"] == pytest.approx(-0.1)
    with pytest.raises(SystemExit):
        main([str(f), "--pair", "a:nosuch", "--out-dir", str(tmp_path)])
