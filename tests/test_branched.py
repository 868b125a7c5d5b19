"""Branched MuJoCo rollouts (vertiplan.data.branched): real MuJoCo, tiny sizes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from vertiplan import branched_collect as bc
from vertiplan.branched_collect import collect_branched
from vertiplan.data import branched as br
from vertiplan.data.branched import (
    SPLITS,
    BranchedConfig,
    failure_labels,
    load_branched,
    terrain_seed,
)

ROOT = Path(__file__).resolve().parent.parent
TINY = dict(states=2, K=4, H=3, C=2, per_episode=1, stride=3)


def _arrays(path: Path) -> dict[str, np.ndarray]:
    out = {}
    for f in sorted((path / "episodes").glob("ep_*.npz")):
        with np.load(f) as z:
            for k in z.files:
                out[f"{f.stem}/{k}"] = z[k]
    return out


def _same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if k.endswith("/info"):  # holds wall / CPU timings
            ia, ib = json.loads(str(a[k])), json.loads(str(b[k]))
            for t in ("plan_s", "rollout_s", "cpu_s"):
                ia.pop(t, None), ib.pop(t, None)
            assert ia == ib, k
        else:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("branched") / "train"
    collect_branched(out, BranchedConfig(split="train", seed=0, **TINY), workers=1, progress=False)
    return out


# ------------------------------------------------------------------------------------ seeds
def _suite_seeds() -> set[int]:
    seeds = set()
    for name in ("closed_loop_v1.json", "closed_loop_v2.json"):
        for t in json.loads((ROOT / "benchmarks" / "suites" / name).read_text())["tasks"]:
            seeds.add(int(t["seed"]))
            if t.get("artifacts"):
                seeds.add(int(t["artifacts"]["seed"]))
    return seeds


def _range(split: str) -> set[int]:
    return {terrain_seed(split, s, i) for s in range(br.MAX_SEED + 1) for i in (0, br.SEEDS_PER_RUN - 1)}


def test_split_seed_ranges_are_disjoint_from_each_other_the_suite_and_the_training_data() -> None:
    lo = {k: terrain_seed(k, 0, 0) for k in SPLITS}
    hi = {k: terrain_seed(k, br.MAX_SEED, br.SEEDS_PER_RUN - 1) for k in SPLITS}
    assert hi["train"] < lo["heldout"]  # contiguous blocks, train entirely below held-out
    suite = _suite_seeds()
    assert len(suite) > 100  # the suites were read
    for k in SPLITS:
        assert not any(lo[k] <= s <= hi[k] for s in suite), k
    # the seeds `vertiplan collect` derives for the model training data (hashes in [0, 2^31))
    from vertiplan.data.collect import KINDS, CollectConfig, terrain_reference

    lo_all, hi_all = min(lo.values()), max(hi.values())
    for seed in range(10):
        cfg = CollectConfig(seed=seed)
        for kind in KINDS:
            for j in range(500):
                s = terrain_reference(cfg, kind, j)["seed"]
                assert not lo_all <= s <= hi_all, (seed, kind, j, s)
    # and every episode of a dataset gets its split's own seed
    cfg = BranchedConfig(split="heldout", seed=3, **TINY)
    assert br.episode_terrain(cfg, 7)["seed"] == terrain_seed("heldout", 3, 7)
    with pytest.raises(ValueError, match="seed must be in"):
        terrain_seed("train", br.MAX_SEED + 1, 0)


# ------------------------------------------------------------------------------------ labels
def test_failure_labels_follow_the_simulator_rules() -> None:
    bounds = (0.0, 3.0, 0.0, 2.0)
    hist_p = np.tile(np.array([1.0, 1.0, 0.1, 0, 0, 0]), (20, 1))
    hist_a = np.zeros((20, 2))
    T = 15
    poses = np.tile(hist_p[-1], (4, T, 1))
    actions = np.zeros((4, T, 2))
    poses[0, :, 0] = 1.0 + 0.02 * np.arange(1, T + 1)  # drives on: fine
    actions[0, :, 0] = 0.5
    poses[1, 5:, 3] = math.radians(70)  # rolls over at step 6
    poses[2, 8:, 0] = 2.95  # chassis inside but front wheels past x = 3 at step 9
    actions[3, :, 0] = 0.5  # full throttle, never moves: stuck once 30 commands are >= 0.2
    hist_a3 = np.tile([0.5, 0.0], (20, 1))
    code, step = failure_labels(poses, actions, hist_p, hist_a, bounds)
    assert code.tolist()[:3] == [0, 1, 3] and step.tolist()[:3] == [0, 6, 9]
    assert code[3] == 0  # 20 zero-throttle history commands + 15 at 0.5: no 30 s window of >= 0.2
    code, step = failure_labels(poses[3:], actions[3:], hist_p, hist_a3, bounds)
    # 30 commands >= 0.2 and 31 poses: the 20 of the history + 11 rolled out (as the simulator's window)
    assert code.tolist() == [2] and step.tolist() == [11]
    upside = poses[:1].copy()
    upside[0, 2:, 3] = math.pi  # upside down (|roll| 180 deg)
    assert failure_labels(upside, actions[:1], hist_p, hist_a, bounds)[0].tolist() == [1]


# ------------------------------------------------------------------------------------ dataset
def test_tiny_dataset_contents(tiny: Path) -> None:
    ds = load_branched(tiny)
    assert len(ds) == 2 and (ds.K, ds.H, ds.C) == (4, 3, 2)
    meta = json.loads((tiny / "meta.json").read_text())
    from vertiplan.machine import installed_version

    assert meta["complete"] and meta["simulator"]["mujoco"] == installed_version("mujoco")
    b = ds[0]
    assert b.actions.shape == (4, 5, 2) and b.poses.shape == (4, 5, 6) and b.U.shape == (3, 2)
    assert np.abs(b.actions).max() <= 1.0
    np.testing.assert_allclose(b.actions[0, :3], b.U, atol=1e-6)  # sample 0 is the nominal plan
    np.testing.assert_allclose(b.actions[:, 3:], b.actions[:, 2:3].repeat(2, 1))  # "hold" continuation
    assert b.category in br.CATEGORIES and b.terrain["seed"] == terrain_seed("train", 0, b.episode)
    # MuJoCo's rollouts are reproduced from the stored physics state
    from vertiplan.sim import Simulator

    sim = Simulator(b.map, n_threads=1)
    np.testing.assert_allclose(sim.rollout(b.actions, b.state.sim_state), b.poses, atol=1e-5)


def test_same_seed_same_dataset_and_resume_after_a_kill(tiny: Path, tmp_path: Path, monkeypatch) -> None:
    cfg = BranchedConfig(split="train", seed=0, **TINY)
    # a killed run: the second episode never finishes
    real = bc.collect_branched_episode
    calls = []

    def dies_on_second(c: BranchedConfig, i: int):
        calls.append(i)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(c, i)

    monkeypatch.setattr(bc, "collect_branched_episode", dies_on_second)
    out = tmp_path / "killed"
    with pytest.raises(KeyboardInterrupt):
        collect_branched(out, cfg, workers=1, progress=False)
    assert not json.loads((out / "meta.json").read_text())["complete"]
    with pytest.raises(ValueError, match="incomplete"):
        load_branched(out)
    (out / "episodes" / "ep_00001.npz").write_bytes(b"truncated")  # a half-written leftover
    monkeypatch.setattr(bc, "collect_branched_episode", real)
    s = collect_branched(out, cfg, workers=1, progress=False)
    assert s["reused"] == 1 and s["states"] == 2
    _same(_arrays(out), _arrays(tiny))  # same seed, same dataset, killed or not
    # other settings in the same folder: refused, nothing overwritten
    with pytest.raises(ValueError, match="other settings"):
        collect_branched(out, BranchedConfig(split="train", seed=0, **{**TINY, "K": 5}), progress=False)


def test_other_simulator_version_is_refused(tiny: Path, tmp_path: Path) -> None:
    import shutil

    old = tmp_path / "old"
    shutil.copytree(tiny, old)
    meta = json.loads((old / "meta.json").read_text())
    meta["simulator"]["mujoco"] = "0.0.1"
    (old / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"different simulator versions.*0\.0\.1"):
        load_branched([tiny, old])  # a mix
    # one episode file of another version, its folder saying this one: still refused
    f = old / "episodes" / "ep_00000.npz"
    with np.load(f) as z:
        arrays = {k: z[k] for k in z.files}
    info = json.loads(str(arrays["info"]))
    info["mujoco"] = "0.0.1"
    arrays["info"] = np.asarray(json.dumps(info))
    np.savez(f, **arrays)
    for p in (old / "episodes").glob("*.npz"):
        if p != f:
            p.unlink()
    meta["simulator"]["mujoco"] = json.loads((tiny / "meta.json").read_text())["simulator"]["mujoco"]
    meta["episodes"], meta["states"] = 1, 1
    (old / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="simulator versions"):
        load_branched(old)


def test_cli_branched_errors_are_one_line(tmp_path: Path, capsys) -> None:
    from vertiplan.cli import main

    rc = main(["collect", "--branched", "--policy", "pure-pursuit", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "error:" in err[0] and "MPPI" in err[0]
    rc = main(["collect", "--branched", "--policy", "nosuch-mppi", "--out", str(tmp_path / "y")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "unknown planner" in err[0]


def test_cli_branched_collects_and_resumes(tmp_path: Path, capsys) -> None:
    from vertiplan.cli import main

    argv = "collect --branched --states 1 --K 4 --H 3 --C 2 --per-episode 1 --split heldout --workers 1"
    argv = [*argv.split(), "--no-progress", "--seed", "2", "--out", str(tmp_path / "d")]
    assert main(argv) == 0
    assert "collected 1 branched states (1 episodes, 0 reused" in capsys.readouterr().out
    assert main(argv) == 0  # rerun: everything reused
    assert "1 reused" in capsys.readouterr().out
    ds = load_branched(tmp_path / "d")
    assert ds[0].terrain["seed"] == terrain_seed("heldout", 2, 0)


def test_a_resume_driven_by_other_weights_is_refused(tiny: Path, tmp_path: Path) -> None:
    """The meta records the sha256 of the weights the policy drives with; a resume under other
    weights (same pipeline name) would mix two policies in one folder and is refused. A folder from
    before the key existed resumes and stays without it (its weights are not known)."""
    import hashlib
    import shutil

    from vertiplan.models import weights_stem

    stem = weights_stem("verticoder-latent")
    sha = hashlib.sha256(stem.with_name(stem.name + ".safetensors").read_bytes()).hexdigest()
    assert bc.policy_weights("verticoder-latent-mppi") == sha
    assert bc.policy_weights("kinematic-mppi") is None
    cfg = BranchedConfig(split="train", seed=0, **TINY)
    other = tmp_path / "other"
    shutil.copytree(tiny, other)
    meta = json.loads((other / "meta.json").read_text())
    assert "policy_weights" in meta and meta["policy_weights"] is None
    meta["policy_weights"] = "0" * 64
    (other / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="other weights"):
        collect_branched(other, cfg, workers=1, progress=False)
    meta.pop("policy_weights")
    (other / "meta.json").write_text(json.dumps(meta))
    collect_branched(other, cfg, workers=1, progress=False)
    assert "policy_weights" not in json.loads((other / "meta.json").read_text())
