"""benchmarks/models.py end to end (--quick) and the shipped default weights against held-out data
collected here (fresh terrain seeds the shipped models never saw) and against the simulator."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
torch.set_num_threads(1)


@pytest.fixture(scope="module")
def heldout(tmp_path_factory) -> Path:
    """A tiny simulated dataset on terrain seeds no shipped model was trained on (~30 s of driving)."""
    from vertiplan.data.collect import collect

    root = tmp_path_factory.mktemp("heldout") / "data"
    collect(
        root,
        minutes_rock=0.35,
        minutes_flat=0.2,
        episode_seconds=6.0,
        workers=1,
        seed=4242,
        test_fraction=0.25,
        progress=False,
    )
    return root


def test_quick_benchmark_runs_end_to_end(heldout, tmp_path):
    from benchmarks.models import PAPER_TABLE1, run

    res = run(heldout, tmp_path / "runs", tmp_path / "out", quick=True)
    for name in ("models_table1", "models_ablations", "models_multistep"):
        for ext in ("json", "md", "png"):
            assert (tmp_path / "out" / f"{name}.{ext}").stat().st_size > 0, (name, ext)
    table = res["table1"]
    ours = [r for r in table if r["source"] == "vertiplan sim"]
    assert [r["model"].split(" ")[0] for r in ours] == ["E2E-18", "VertiCoder", "VertiCoder"]
    assert len(table) == len(ours) + len(PAPER_TABLE1)
    for r in ours:
        for k in ("fkd_train", "fkd_test", "ikd_train", "ikd_test", "bc_train", "bc_test"):
            assert math.isfinite(r[k]) and r[k] >= 0, (r["model"], k)
        assert 0 < r["pr_test_psnr"] < 80
        assert 0 < r["learnable_M"] <= r["total_M"]
    frozen, fine = ours[1], ours[2]
    assert frozen["learnable_M"] < fine["learnable_M"]  # frozen trains the head only
    assert [r["variant"] for r in res["ablations"]] == ["mask 75%", "mask 90%", "sequential", "interleaved"]
    ms = {r["model"]: r for r in res["multistep"]}
    assert set(ms) >= {
        "VertiCoder FKD (frozen)",
        "E2E-18 FKD",
        "TAL",
        "WM-VCT",
        "kinematic",
        "constant velocity",
    }
    for r in ms.values():
        assert all(math.isfinite(r[f"pos_{h}_m"]) for h in (1, 5, 10, 20))
    # errors grow with the horizon for a model that ignores the actions
    cv = ms["constant velocity"]
    assert cv["pos_1_m"] < cv["pos_20_m"]
    saved = json.loads((tmp_path / "out" / "models_table1.json").read_text())
    assert saved["meta"]["quick"] is True and saved["rows"][0]["model"] == ours[0]["model"]

    # the same runs exported as the shipped set (`vertiplan train export`, TRAIN.sh steps 3 and 5)
    from vertiplan.models.export import export_finetuned_head, export_weights, load_head

    w = tmp_path / "weights"
    sizes = export_weights(tmp_path / "runs", w)
    assert {"verticoder_ikd_frozen.safetensors", "e2e_bc.safetensors", "swae.safetensors"} <= set(sizes)
    assert "verticoder_ikd.safetensors" not in sizes  # the default IKD is the fine-tuned export below
    assert load_head(w / "verticoder_ikd_frozen").frozen
    export_finetuned_head(tmp_path / "runs" / "ikd_finetune" / "model", w / "verticoder_ikd")
    ikd = load_head(w / "verticoder_ikd")
    assert not ikd.frozen and json.loads((w / "verticoder_ikd.json").read_text())["swae_weights"] == "swae"


# ----------------------------------------------------------------------------------------------
# shipped weights


def _heldout_episodes(root: Path):
    from vertiplan.data import WindowDataset
    from vertiplan.data.cache import episode_maps
    from vertiplan.models.evaluate import EpisodeData

    episodes = []
    for split in ("train", "test"):  # every episode of this collect is held out for the shipped models
        ds = WindowDataset(root, split, patches=False)
        episodes += [
            EpisodeData(e.poses, e.actions, m, n) for e, m, n in zip(ds.episodes, episode_maps(ds), ds.names)
        ]
    return episodes


def test_shipped_fkd_beats_constant_velocity_on_heldout_terrain(heldout):
    from vertiplan.models import load_default
    from vertiplan.models.evaluate import ConstantVelocity, multistep_errors, start_points

    episodes = _heldout_episodes(heldout)
    starts = start_points(episodes, 10, 40, seed=0)
    vc = multistep_errors(load_default("verticoder"), episodes, starts, horizons=(1, 5, 10))
    cv = multistep_errors(ConstantVelocity(), episodes, starts, horizons=(1, 5, 10))
    # what a planner lives on: the pose 0.5 s and 1 s ahead under the commanded actions
    assert vc["pos_m"][10] < cv["pos_m"][10], (vc, cv)
    assert vc["pos_m"][5] < cv["pos_m"][5], (vc, cv)
    assert vc["rot_deg"][10] < cv["rot_deg"][10], (vc, cv)


def test_shipped_models_follow_the_simulator_on_a_flat_straight_drive():
    from vertiplan.models import load_default
    from vertiplan.sim import Simulator
    from vertiplan.terrain import generate

    m = generate("flat", length=6.0, width=4.0)
    sim = Simulator(m, seed=0)
    state = sim.reset((1.0, 2.0, 0.0))
    actions = np.tile([0.5, 0.0], (20, 1))
    truth = np.array([sim.step(a).pose for a in actions])
    assert truth[-1, 0] - state.pose[0] > 0.5  # the simulated robot really drove ahead
    acts = torch.tensor(actions, dtype=torch.float32)[None].expand(3, -1, -1).contiguous()
    for name in ("verticoder", "e2e", "tal", "wmvct"):
        poses = load_default(name).rollout(state, acts, m)
        assert poses.shape == (3, 20, 6) and torch.isfinite(poses).all(), name
        end = poses[0, -1].double().numpy()
        assert abs(end[0] - truth[-1, 0]) < 0.25, (name, end, truth[-1])  # distance driven
        assert abs(end[1] - truth[-1, 1]) < 0.15, (name, end, truth[-1])  # stays on the line
        assert abs(end[2] - truth[-1, 2]) < 0.05, (name, end, truth[-1])  # stays on the ground
        assert abs(end[3]) < 0.1 and abs(end[4]) < 0.1, (name, end)  # and level


def test_shipped_heads_load_and_answer_in_range(heldout):
    from vertiplan.data import WindowDataset
    from vertiplan.models import load_default_head
    from vertiplan.models.evaluate import predict
    from vertiplan.models.train import collate

    ds = WindowDataset(heldout, "test")
    batch = collate([ds[i] for i in range(0, len(ds), max(len(ds) // 16, 1))][:16])
    for kind in ("ikd", "ikd-frozen", "bc", "pr"):
        model = load_default_head(kind)
        assert model.frozen == (kind != "ikd")  # the default IKD is the fine-tuned one
        kind = kind.removesuffix("-frozen")
        out = predict(model, kind, batch)
        assert torch.isfinite(out).all(), kind
        assert out.abs().max() <= 1.0 + 1e-6, kind  # actions in [-1, 1]; patches in patch units
