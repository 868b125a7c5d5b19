"""The planning-aware ranking metric (benchmarks/ranking.py) on a tiny real branched dataset."""

from __future__ import annotations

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
