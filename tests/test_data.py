"""Dataset format, WindowDataset alignment, train-only statistics, corrupt files, VertiEncoder importer."""

from __future__ import annotations

import json
import math
import pickle
import warnings

import numpy as np
import pytest
import torch

from vertiplan.data import (
    Episode,
    EpisodeError,
    WindowDataset,
    import_vertiencoder,
    load_episode,
    load_stats,
    save_episode,
    write_dataset,
)
from vertiplan.data.format import read_meta, write_meta
from vertiplan.geometry import pose_delta
from vertiplan.terrain import extract_patches, generate
from vertiplan.types import HISTORY


def synthetic_episode(T: int, seed: int = 0, scale: float = 1.0, patches: bool = True) -> Episode:
    """Known poses (a wiggly drive), known actions, and patches whose every cell equals k / 1000."""
    rng = np.random.default_rng(seed)
    k = np.arange(T + 1)
    yaw = 0.3 * np.sin(0.1 * k) * scale
    poses = np.stack(
        [
            0.05 * scale * k,
            0.2 * np.sin(0.05 * k) * scale,
            0.1 + 0.01 * np.cos(0.2 * k),
            0.05 * np.sin(0.3 * k),
            0.04 * np.cos(0.25 * k),
            yaw,
        ],
        -1,
    )
    actions = rng.uniform(-1, 1, size=(T, 2)).astype(np.float32)
    pt = np.broadcast_to((k / 1000.0)[:, None, None], (T + 1, 40, 40)).astype(np.float32) if patches else None
    return Episode(
        poses=poses,
        actions=actions,
        failure="none",
        terrain={"embedded": "patches"},
        kind="synthetic",
        starts_at_rest=True,
        patches=pt,
    )


@pytest.fixture()
def synth_root(tmp_path):
    eps = [synthetic_episode(60, 0), synthetic_episode(45, 1), synthetic_episode(40, 2, scale=5.0)]
    write_dataset(tmp_path / "ds", eps, ["train", "train", "test"])
    return tmp_path / "ds", eps


def test_window_alignment_matches_contract(synth_root):
    root, eps = synth_root
    ds = WindowDataset(root, "train")
    # padded at-rest start: windows t = 0..T-1 for every train episode
    assert len(ds) == 60 + 45
    for i in (0, 5, 19, 20, 37, 59, 60, 104):
        s = ds[i]
        e, t = int(s["episode"]), int(s["t"])
        ep = eps[e]
        P, A = ep.poses, ep.actions
        assert t == (i if i < 60 else i - 60)
        for row, kk in enumerate(range(t - HISTORY + 1, t + 1)):
            kc = max(kk, 0)
            np.testing.assert_allclose(s["poses"][row].numpy(), P[kc], atol=1e-6)
            want_a = A[kk] if kk >= 0 else np.zeros(2)
            np.testing.assert_array_equal(s["actions"][row].numpy(), want_a)
            if kk >= 1:
                d = pose_delta(torch.tensor(P[kk - 1]), torch.tensor(P[kk])).numpy()
            else:
                d = np.zeros(6)
            np.testing.assert_allclose(s["deltas"][row].numpy(), d, atol=1e-6)
            assert torch.all(s["patches"][row] == np.float32(kc / 1000.0))
        np.testing.assert_array_equal(s["target_action"].numpy(), A[t])
        np.testing.assert_array_equal(s["actions"][-1].numpy(), A[t])
        np.testing.assert_allclose(s["next_pose"].numpy(), P[t + 1], atol=1e-6)
        d = pose_delta(torch.tensor(P[t]), torch.tensor(P[t + 1])).numpy()
        np.testing.assert_allclose(s["target_delta"].numpy(), d, atol=1e-6)
        assert torch.all(s["next_patch"] == np.float32((t + 1) / 1000.0))
        g = min(t + 20, ep.steps)
        dx, dy = P[g, 0] - P[t, 0], P[g, 1] - P[t, 1]
        c, sn = math.cos(P[t, 5]), math.sin(P[t, 5])
        np.testing.assert_allclose(s["goal"].numpy(), [c * dx + sn * dy, -sn * dx + c * dy], atol=1e-5)
        assert s["patches"].shape == (20, 40, 40) and s["patches"].dtype == torch.float32
    # the pose delta composes back exactly
    s = ds[30]
    from vertiplan.geometry import compose_delta

    np.testing.assert_allclose(
        compose_delta(s["poses"][-1].double(), s["target_delta"].double()).numpy(),
        s["next_pose"].numpy(),
        atol=1e-5,
    )


def test_unpadded_windows_start_at_history(synth_root):
    root, eps = synth_root
    ds = WindowDataset(root, "train", pad_start=False)
    assert len(ds) == (60 - HISTORY) + (45 - HISTORY)
    s = ds[0]
    assert int(s["t"]) == HISTORY
    # every delta of an unpadded window is a real one
    d = pose_delta(torch.tensor(eps[0].poses[0]), torch.tensor(eps[0].poses[1])).numpy()
    np.testing.assert_allclose(s["deltas"][0].numpy(), d, atol=1e-6)


def test_stats_come_from_train_split_only(synth_root):
    root, eps = synth_root
    P = [torch.tensor(e.poses) for e in eps]
    deltas_train = torch.cat([pose_delta(p[:-1], p[1:]) for p in P[:2]])
    deltas_test = pose_delta(P[2][:-1], P[2][1:])
    want = deltas_train.abs().max(0).values.numpy()
    st = load_stats(root)
    np.testing.assert_allclose(st["delta_scale"].numpy(), want, rtol=1e-5)
    # the test episode moves 5x more: its deltas would have changed the scale
    assert deltas_test[:, 0].abs().max() > 2 * want[0]
    acts = np.concatenate([eps[0].actions, eps[1].actions])
    np.testing.assert_allclose(st["action_mean"].numpy(), acts.mean(0), atol=1e-6)
    np.testing.assert_allclose(st["action_std"].numpy(), acts.std(0), atol=1e-5)
    assert st["n_steps"] == 105 and st["n_episodes"] == 2
    # the test split reports the same (train) statistics
    test = WindowDataset(root, "test")
    assert len(test) == 40
    assert torch.equal(test.stats["delta_scale"], st["delta_scale"])


def test_dataloader_batches(synth_root):
    root, _ = synth_root
    dl = torch.utils.data.DataLoader(WindowDataset(root, "train"), batch_size=8, shuffle=True)
    b = next(iter(dl))
    assert b["patches"].shape == (8, 20, 40, 40)
    assert b["deltas"].shape == (8, 20, 6) and b["goal"].shape == (8, 2)
    no_patch = WindowDataset(root, "train", patches=False)[0]
    assert "patches" not in no_patch and "next_patch" not in no_patch


def test_episode_files_are_deterministic_and_round_trip(tmp_path):
    ep = synthetic_episode(30, 3)
    save_episode(tmp_path / "a.npz", ep)
    save_episode(tmp_path / "b.npz", ep)
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    back = load_episode(tmp_path / "a.npz")
    np.testing.assert_array_equal(back.poses, ep.poses)
    np.testing.assert_array_equal(back.actions, ep.actions)
    np.testing.assert_array_equal(back.patches, ep.patches)
    assert back.failure == "none" and back.terrain == {"embedded": "patches"} and back.kind == "synthetic"
    # plain numpy can read it, nothing pickled
    with np.load(tmp_path / "a.npz", allow_pickle=False) as z:
        assert set(z.files) >= {"poses", "actions", "failure", "info", "patches"}


def test_corrupt_and_truncated_files_are_reported_by_name(synth_root):
    root, _ = synth_root
    f0 = root / "episodes" / "ep_00000.npz"
    data = f0.read_bytes()
    f0.write_bytes(data[: len(data) // 2])  # truncated: the zip directory is gone
    with pytest.warns(UserWarning, match="ep_00000"):
        ds = WindowDataset(root, "train")
    assert ds.skipped == ["ep_00000"] and len(ds) == 45
    with pytest.raises(ValueError, match="ep_00000"):
        WindowDataset(root, "train", strict=True)
    # flipped bytes inside a member: the CRC catches it
    f1 = root / "episodes" / "ep_00001.npz"
    b = bytearray(f1.read_bytes())
    mid = len(b) // 2
    b[mid : mid + 8] = bytes(x ^ 0xFF for x in b[mid : mid + 8])
    f1.write_bytes(bytes(b))
    with pytest.raises(EpisodeError, match="ep_00001"):
        load_episode(f1)
    with pytest.warns(UserWarning):
        assert len(WindowDataset(root, "train")) == 0


def test_inconsistent_episode_is_rejected(tmp_path):
    ep = synthetic_episode(10)
    ep.actions = ep.actions[:-1]
    with pytest.raises(ValueError, match="actions must have shape"):
        save_episode(tmp_path / "x.npz", ep)
    ep = synthetic_episode(10)
    ep.failure = "exploded"
    with pytest.raises(ValueError, match="failure"):
        save_episode(tmp_path / "x.npz", ep)


def test_unfinished_or_foreign_folder_is_refused(synth_root, tmp_path):
    root, _ = synth_root
    meta = read_meta(root)
    meta["complete"] = False
    write_meta(root, meta)
    with pytest.raises(ValueError, match="unfinished"):
        WindowDataset(root)
    with pytest.raises(ValueError, match="not a vertiplan dataset"):
        WindowDataset(tmp_path / "nothing")
    meta["complete"] = True
    write_meta(root, meta)
    with pytest.raises(ValueError, match="unknown split"):
        WindowDataset(root, "validation")


def test_regenerated_terrain_patches_and_caches(tmp_path):
    params = {"length": 2.0, "width": 1.0, "resolution": 0.04}
    ref = {"generator": "boulder_field", "seed": 5, "params": params}
    m = generate("boulder_field", seed=5, **params)
    T = 30
    k = np.arange(T + 1)
    poses = np.stack([0.5 + 0.05 * k, 0.5 + 0.0 * k, 0.1 + 0.0 * k, 0 * k, 0 * k, 0.01 * k], -1)
    ep = Episode(poses=poses, actions=np.full((T, 2), 0.3, np.float32), terrain=ref, kind="rock")
    write_dataset(tmp_path / "ds", [ep], ["train"])
    want, valid = extract_patches(m, poses)
    ds_mem = WindowDataset(tmp_path / "ds", "train")
    ds_disk = WindowDataset(tmp_path / "ds", "train", cache="disk")
    assert (tmp_path / "ds" / "patch_cache" / "ep_00000.npz").exists()
    ds_disk2 = WindowDataset(tmp_path / "ds", "train", cache="disk")  # reads the cache
    ds_none = WindowDataset(tmp_path / "ds", "train", cache=False)
    for t in (0, 10, 25, 29):
        rows = np.maximum(np.arange(t - 19, t + 1), 0)
        for d in (ds_mem, ds_disk, ds_disk2, ds_none):
            s = d[t]
            torch.testing.assert_close(s["patches"], want[rows])
            torch.testing.assert_close(s["next_patch"], want[t + 1])
            assert torch.equal(s["patch_valid"], valid[rows])
    # the robot drives off the map's far edge: later patches are invalid and can be dropped
    assert valid[0] and not valid[-1]
    ds_valid = WindowDataset(tmp_path / "ds", "train", drop_invalid=True)
    n_ok = sum(bool(valid[max(0, t - 19) : t + 2].all()) for t in range(T))
    assert 0 < len(ds_valid) == n_ok < len(ds_mem)
    assert all(
        bool(ds_valid[i]["patch_valid"].all() and ds_valid[i]["next_patch_valid"]) for i in range(n_ok)
    )
    st = load_stats(tmp_path / "ds")
    assert st["patch_valid_fraction"] == pytest.approx(valid.float().mean().item())
    assert st["patch_mean"].item() == pytest.approx(want.double().mean().item(), abs=1e-5)


# ------------------------------------------------------------------------------------ importer
def _write_vertiencoder(tmp_path, bags):
    """bags: list of (N, pose_fn) -> writes footprints and the pickle; returns the pickle path."""
    data, names = [], []
    fp_dir = tmp_path / "footprints"
    fp_dir.mkdir()
    for b, (n, pose7) in enumerate(bags):
        k = np.arange(n)
        pose = np.stack([0.1 * k, 0.0 * k, 0.2 + 0.01 * k, 0 * k, 0 * k, 0.02 * k], -1)
        if pose7:
            yaw = pose[:, 5]
            pose = np.concatenate(
                [pose[:, :3], np.stack([0 * k, 0 * k, np.sin(yaw / 2), np.cos(yaw / 2)], -1)], 1
            )
        cmd = np.stack([np.linspace(-1, 1, n), 0.5 * np.ones(n)], -1)
        fps = []
        for i in range(n):
            # 40 across x 100 along the heading (rows across: the importer must transpose);
            # heights ramp along the heading: 0.25 m below z at the rear to 0.25 m above at the front
            along = np.linspace(-0.25, 0.25, 100)
            fp = np.broadcast_to(along[None, :], (40, 100)) + (0.2 + 0.01 * i)
            if i == 3:
                fp = fp.copy()
                fp[5, 5] = np.nan
            name = f"footprints/b{b}_{i:03d}.npy"
            np.save(tmp_path / name, fp)
            fps.append(name)
        data.append({"cmd_vel": cmd.tolist(), "pose": pose.tolist(), "footprint": fps, "dt": [0.1] * n})
        names.append(f"bag{b}")
    path = tmp_path / "data_train.pkl"
    with open(path, "wb") as f:
        pickle.dump({"bag_name": names, "data": data}, f)
    return path


def test_vertiencoder_import_requires_trust_and_converts(tmp_path):
    pkl = _write_vertiencoder(tmp_path, [(50, False), (45, True), (30, False), (1, False)])
    with pytest.raises(ValueError, match="arbitrary code"):
        import_vertiencoder(pkl, tmp_path / "out", trust=False)
    assert not (tmp_path / "out").exists()
    with pytest.warns(UserWarning, match="bag3"):
        summary = import_vertiencoder(pkl, tmp_path / "out", trust=True, test_fraction=0.34, seed=0)
    assert summary["episodes"] == 3 and summary["test_episodes"] == 1 and summary["skipped_bags"] == ["bag3"]
    meta = json.loads((tmp_path / "out" / "meta.json").read_text())
    assert meta["source"]["type"] == "import:vertiencoder"
    by_name = {r["name"]: r for r in meta["episodes"]}
    ep0 = load_episode(tmp_path / "out" / "episodes" / "ep_00000.npz")
    assert by_name["ep_00000"]["bag_name"] == "bag0"
    assert ep0.poses.shape == (50, 6) and ep0.actions.shape == (49, 2) and not ep0.starts_at_rest
    np.testing.assert_allclose(ep0.actions[:, 0], np.linspace(-1, 1, 50)[:-1], atol=1e-6)
    # patches: ramp along the heading axis i (rear -1 -> front +1 after /0.5), constant across j
    p = ep0.patches[7]
    assert p.shape == (40, 40)
    assert np.all(np.diff(p[:, 20]) > 0) and np.allclose(p[:, 0], p[:, 39], atol=1e-6)
    assert p[0, 0] == pytest.approx(-0.5 * 0.99, abs=0.03) and p[-1, 0] == pytest.approx(0.5 * 0.99, abs=0.03)
    assert np.isfinite(ep0.patches[3]).all()
    # quaternion poses became the same yaw
    ep1 = load_episode(tmp_path / "out" / "episodes" / "ep_00001.npz")
    np.testing.assert_allclose(ep1.poses[:, 5], 0.02 * np.arange(45), atol=1e-9)
    # windows from real logs start at t = 20 (no at-rest padding)
    train_names = meta["splits"]["train"]
    ds = WindowDataset(tmp_path / "out", "train")
    lens = {"ep_00000": 49 - 20, "ep_00001": 44 - 20, "ep_00002": 29 - 20}
    assert len(ds) == sum(lens[n] for n in train_names)
    s = ds[0]
    assert int(s["t"]) == 20
    np.testing.assert_array_equal(
        s["patches"][-1].numpy(),
        load_episode(tmp_path / "out" / "episodes" / f"{train_names[0]}.npz").patches[20],
    )


def test_vertiencoder_import_rejects_bad_commands(tmp_path):
    pkl = _write_vertiencoder(tmp_path, [(25, False)])
    with open(pkl, "rb") as f:
        obj = pickle.load(f)
    obj["data"][0]["cmd_vel"][4] = [3.0, 0.0]
    with open(pkl, "wb") as f:
        pickle.dump(obj, f)
    with pytest.raises(ValueError, match="bag0.*cmd_vel"):
        import_vertiencoder(pkl, tmp_path / "out", trust=True)


def test_no_warning_on_clean_dataset(synth_root):
    root, _ = synth_root
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        WindowDataset(root, "train")
