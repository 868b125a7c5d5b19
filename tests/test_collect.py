"""`vertiplan collect` on the real MuJoCo simulator: determinism across worker counts, resume after a
kill, episode contents, teleop policy behaviour, bad input."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest

from vertiplan.data import TeleopPolicy, WindowDataset, load_episode, load_stats
from vertiplan.data.collect import collect
from vertiplan.data.format import FAILURES, read_meta, write_meta
from vertiplan.terrain import generate
from vertiplan.types import State

# Tiny but real: 2 cm rock testbeds, a small 4 cm flat floor, 6 s episodes.
SMALL = dict(
    minutes_rock=0.25,
    minutes_flat=0.1,
    episode_seconds=6.0,
    rock_params={"resolution": 0.02},
    flat_params={"length": 3.0, "width": 3.0, "resolution": 0.04},
    progress=False,
    seed=3,
)
CLI_SMALL = [
    "--minutes-rock", "0.25", "--minutes-flat", "0.1", "--episode-seconds", "6", "--seed", "3",
    "--rock-params", '{"resolution": 0.02}',
    "--flat-params", '{"length": 3.0, "width": 3.0, "resolution": 0.04}',
]  # fmt: skip


def _files(root):
    return {p.name: p.read_bytes() for p in sorted((root / "episodes").iterdir())}


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    root = tmp_path_factory.mktemp("collect") / "one_worker"
    summary = collect(root, workers=1, **SMALL)
    return root, summary


def test_dataset_contents(base):
    root, summary = base
    meta = read_meta(root)
    assert meta["complete"] and meta["dt"] == 0.1 and meta["history"] == 20
    recs = meta["episodes"]
    assert summary["episodes"] == len(recs) > 2
    rock_steps = sum(r["steps"] for r in recs if r["kind"] == "rock")
    flat_steps = sum(r["steps"] for r in recs if r["kind"] == "flat")
    # each stream reaches its budget (15 s / 6 s) and stops within one episode of it
    assert 150 <= rock_steps < 150 + 60 and 60 <= flat_steps < 60 + 60
    names = sorted(p.stem for p in (root / "episodes").iterdir())
    assert names == sorted(r["name"] for r in recs)
    assert sorted(meta["splits"]["train"] + meta["splits"]["test"]) == names
    assert meta["splits"]["test"], "a held-out rock terrain is expected"
    train_t = {(r["kind"], r["terrain"]["seed"]) for r in recs if r["split"] == "train"}
    test_t = {(r["kind"], r["terrain"]["seed"]) for r in recs if r["split"] == "test"}
    assert not train_t & test_t, "test terrains must be unseen in training"
    for r in recs:
        ep = load_episode(root / "episodes" / f"{r['name']}.npz")
        assert ep.failure in FAILURES and ep.failure == r["failure"]
        assert ep.steps == r["steps"] and ep.poses.shape == (ep.steps + 1, 6)
        assert np.abs(ep.actions).max() <= 1.0
        assert ep.steps == 60 or ep.failure != "none"  # ended by the length limit or by a failure
        # the terrain reference regenerates the map the robot drove on
        m = generate(ep.terrain["generator"], seed=ep.terrain["seed"], **ep.terrain["params"])
        x0, x1, y0, y1 = m.bounds
        assert x0 <= ep.poses[0, 0] <= x1 and y0 <= ep.poses[0, 1] <= y1
        # commands are smooth (joystick-like): the stick filter bounds the change per 0.1 s to
        # 0.45 * 2 (steering), and typical changes are small
        jumps = np.abs(np.diff(ep.actions, axis=0))
        assert jumps.max() <= 0.9 + 1e-6 and jumps.mean() < 0.15
    st = load_stats(root)
    assert st["n_steps"] == sum(r["steps"] for r in recs if r["split"] == "train")
    assert (st["delta_scale"] > 0).all()
    ds = WindowDataset(root, "train")
    assert len(ds) == st["n_steps"]  # padded at-rest starts: one window per step
    s = ds[len(ds) // 2]
    assert s["patches"].shape == (20, 40, 40) and s["actions"].shape == (20, 2)


def test_two_workers_give_identical_bytes(base, tmp_path):
    root, _ = base
    summary = collect(tmp_path / "two", workers=2, **SMALL)
    assert summary["episodes"] > 0
    assert _files(tmp_path / "two") == _files(root)
    assert (tmp_path / "two" / "meta.json").read_bytes() == (root / "meta.json").read_bytes()


def test_ray_executor_gives_identical_bytes(base, tmp_path):
    """`--executor ray` (the shared executor of the closed-loop suite) on a local Ray instance."""
    root, _ = base
    ray = pytest.importorskip("ray")  # the `ray` extra (in requirements.lock, so CI has it)
    ray.init(num_cpus=1, include_dashboard=False)
    try:
        summary = collect(tmp_path / "ray", workers=2, executor="ray", **SMALL)
    finally:
        ray.shutdown()
    assert summary["episodes"] > 0
    assert _files(tmp_path / "ray") == _files(root)
    assert (tmp_path / "ray" / "meta.json").read_bytes() == (root / "meta.json").read_bytes()
    with pytest.raises(ValueError, match="executor must be one of process, ray"):
        collect(tmp_path / "bad", executor="dask", **SMALL)
    with pytest.raises(ValueError, match="ray_address needs executor='ray'"):
        collect(tmp_path / "bad", ray_address="auto", **SMALL)


def test_kill_and_resume_completes_without_duplicates(base, tmp_path):
    root, _ = base
    out = tmp_path / "killed"
    cmd = [
        sys.executable,
        "-m",
        "vertiplan.cli",
        "collect",
        "--out",
        str(out),
        "--workers",
        "1",
        "--no-progress",
    ]
    proc = subprocess.Popen(cmd + CLI_SMALL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline:
        eps = list((out / "episodes").glob("ep_*.npz")) if (out / "episodes").exists() else []
        if len(eps) >= 2 or proc.poll() is not None:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not read_meta(out, require_complete=False)["complete"], "killed before it finished"
    present = sorted((out / "episodes").glob("ep_*.npz"))
    assert present
    # also: a half-written leftover and a truncated episode (e.g. a disk filled up)
    (out / "episodes" / "ep_00099.npz.tmp1234").write_bytes(b"partial")
    data = present[0].read_bytes()
    present[0].write_bytes(data[: len(data) // 3])
    with pytest.raises(ValueError, match="unfinished"):
        WindowDataset(out)
    from vertiplan.cli import main

    with pytest.warns(UserWarning, match=present[0].name):
        assert main(["collect", "--out", str(out), "--workers", "1", "--no-progress", *CLI_SMALL]) == 0
    assert _files(out) == _files(root)  # nothing lost, nothing duplicated, same bytes
    assert (out / "meta.json").read_bytes() == (root / "meta.json").read_bytes()
    # a rerun of a finished collection simulates nothing
    again = collect(out, workers=1, **SMALL)
    assert again["simulated_now_s"] == 0 and again["reused"] == again["episodes"]


def test_finished_dataset_grows_but_never_shrinks(base, tmp_path):
    root, _ = base
    out = tmp_path / "grow"
    shutil.copytree(root, out)
    with pytest.raises(ValueError, match="not shrink"):
        collect(out, workers=1, **dict(SMALL, minutes_rock=0.1))
    # pretend it was a finished 0.1-minute-rock dataset: keep only that prefix of the rock stream
    meta = read_meta(out)
    rock = sorted((r for r in meta["episodes"] if r["kind"] == "rock"), key=lambda r: r["stream_index"])
    total, keep = 0, set()
    for r in rock:
        keep.add(r["name"])
        total += r["steps"]
        if total >= 60:
            break
    removed = [r["name"] for r in rock if r["name"] not in keep]
    assert removed
    for n in removed:
        (out / "episodes" / f"{n}.npz").unlink()
    meta["source"]["config"]["minutes_rock"] = 0.1
    write_meta(out, meta)
    s = collect(out, workers=1, **SMALL)  # grow back to 0.25 min: simulates exactly the removed ones
    assert s["reused"] == len(meta["episodes"]) - len(removed)
    assert _files(out) == _files(root)


def test_settings_mismatch_and_bad_input_are_refused(base, tmp_path):
    root, _ = base
    work = tmp_path / "copy"
    shutil.copytree(root, work)
    with pytest.raises(ValueError, match="seed"):
        collect(work, workers=1, **dict(SMALL, seed=4))
    with pytest.raises(ValueError, match="minutes_rock"):
        collect(tmp_path / "x", minutes_rock=-1.0, progress=False)
    with pytest.raises(ValueError, match="both 0"):
        collect(tmp_path / "x", minutes_rock=0, minutes_flat=0, progress=False)
    with pytest.raises(ValueError, match="unknown parameter"):
        collect(tmp_path / "x", **dict(SMALL, rock_params={"bogus": 1}))
    with pytest.raises(ValueError, match="unknown terrain generator"):
        collect(tmp_path / "x", **dict(SMALL, rock_generator="nope"))
    with pytest.raises(ValueError, match="rock_generator"):  # a resume with another terrain
        collect(work, workers=1, **dict(SMALL, rock_generator="slope_course", rock_params={}))
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not a vertiplan dataset"):
        collect(tmp_path / "junk", **SMALL)
    meta = read_meta(work)
    meta["source"]["type"] = "import:vertiencoder"
    write_meta(work, meta)
    with pytest.raises(ValueError, match="not by `vertiplan collect`"):
        collect(work, **SMALL)


def test_teleop_policy_is_seeded_and_biased_forward():
    m = generate("flat", length=4.0, width=4.0, resolution=0.05)

    def drive(seed):
        pol = TeleopPolicy(m, np.random.default_rng(seed))
        pose = np.array([2.0, 2.0, 0.1, 0.0, 0.0, 0.0])
        st = State.at_rest(pose)
        pol.reset(st)
        out = []
        for _ in range(600):
            a = pol.act(st)
            out.append(a)
            # crude unicycle so targets get reached and modes change
            pose = pose.copy()
            pose[5] += 0.1 * a[0] * a[1] * 2.0
            pose[0] += 0.1 * a[0] * np.cos(pose[5])
            pose[1] += 0.1 * a[0] * np.sin(pose[5])
            pose[:2] = np.clip(pose[:2], 0.3, 3.7)
            st = State.at_rest(pose)
        return np.array(out)

    a, b, c = drive(0), drive(0), drive(1)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.abs(a).max() <= 1.0
    assert a[:, 0].mean() > 0.1  # forward bias
    assert (a[:, 0] < -0.1).mean() > 0.01  # but it does reverse sometimes
    assert (np.abs(a[:, 0]) < 0.05).mean() > 0.005  # and stops
    assert a[:, 1].std() > 0.2  # and steers


def test_meta_is_json_without_timestamps(base):
    root, _ = base
    meta = json.loads((root / "meta.json").read_text())
    assert "workers" not in json.dumps(meta["source"])  # the dataset does not depend on it
    assert meta["source"]["config"]["seed"] == 3


def test_cli_reports_bad_input_in_one_line(base, tmp_path, capsys):
    from vertiplan.cli import main

    root, _ = base
    assert main(["collect", "--out", str(root), "--seed", "9", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and "seed" in err and "Traceback" not in err
    pkl = tmp_path / "x.pkl"
    pkl.write_bytes(b"not even a pickle")
    assert main(["collect", "--out", str(tmp_path / "imp"), "--import-vertiencoder", str(pkl)]) == 2
    assert "arbitrary code" in capsys.readouterr().err


def test_meta_records_mujoco_and_resume_with_another_version_warns(base, tmp_path):
    import mujoco

    root, _ = base
    assert read_meta(root)["versions"]["mujoco"] == mujoco.__version__
    out = tmp_path / "other_physics"
    shutil.copytree(root, out)
    meta = read_meta(out)
    meta["versions"]["mujoco"] = "3.1.0"
    write_meta(out, meta)
    with pytest.warns(UserWarning, match=r"collected with mujoco 3\.1\.0, this is mujoco"):
        collect(out, workers=1, **SMALL)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the same version resumes silently
        collect(root, workers=1, **SMALL)


def test_changed_test_fraction_is_refused_and_meta_kept(base, tmp_path):
    root, _ = base
    work = tmp_path / "split"
    shutil.copytree(root, work)
    before = (work / "meta.json").read_bytes()
    with pytest.raises(ValueError, match="--test-fraction 0.1, not 0.5"):
        collect(work, workers=1, **dict(SMALL, test_fraction=0.5))
    assert (work / "meta.json").read_bytes() == before  # not re-split, not rewritten
    collect(work, workers=1, **SMALL)  # the same fraction resumes as before


def test_rock_stream_on_another_generator(tmp_path):
    out = tmp_path / "slopes"
    s = collect(
        out, workers=1, **dict(SMALL, minutes_flat=0.0, rock_generator="slope_course", rock_params={})
    )
    assert s["minutes"]["flat"] == 0.0 and s["minutes"]["rock"] >= 0.25
    meta = read_meta(out)
    assert {e["terrain"]["generator"] for e in meta["episodes"]} == {"slope_course"}
    ep = load_episode(out / "episodes" / f"{meta['episodes'][0]['name']}.npz")
    assert ep.terrain["generator"] == "slope_course" and ep.poses.shape[0] == ep.steps + 1
