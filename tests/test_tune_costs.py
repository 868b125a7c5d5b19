"""The offline cost tuner (benchmarks/tune_costs.py) on a tiny real branched dataset."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from vertiplan.branched_collect import collect_branched
from vertiplan.data.branched import BranchedConfig

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

TINY = dict(seed=0, states=2, K=6, H=4, C=2, per_episode=1, stride=3)


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("tune")
    out = {}
    for split in ("train", "heldout"):
        out[split] = root / split
        collect_branched(out[split], BranchedConfig(split=split, **TINY), workers=1, progress=False)
    return out


@pytest.mark.parametrize("sampler", ["random", "tpe"])
def test_tuner_is_seeded_starts_at_the_defaults_and_writes_results(
    data, tmp_path: Path, sampler: str
) -> None:
    if sampler == "tpe":
        pytest.importorskip("optuna")
    from benchmarks.tune_costs import default_weights, main

    argv = ["--train", str(data["train"]), "--heldout", str(data["heldout"]), "--trials", "6",
            "--sampler", sampler, "--seed", "3"]  # fmt: skip
    assert main([*argv, "--out", str(tmp_path / "a")]) == 0
    assert main([*argv, "--out", str(tmp_path / "b")]) == 0
    a = json.loads((tmp_path / "a" / "cost_tuning.json").read_text())
    b = json.loads((tmp_path / "b" / "cost_tuning.json").read_text())
    strip = [{k: v for k, v in h.items()} for h in a["meta"]["history"]]
    assert strip == b["meta"]["history"]  # same seed, same trials
    hist = a["meta"]["history"]
    assert len(hist) == 6 and hist[0]["weights"] == default_weights()  # trial 0 = the default set
    assert set(a["meta"]["best_weights"]) == set(default_weights())  # the term set read at run time
    best = min(h["val_objective_s"] for h in hist)  # chosen on the train terrains kept out of the search
    assert a["meta"]["best_weights"] == next(h["weights"] for h in hist if h["val_objective_s"] == best)
    splits = {(r["weights"], r["split"]) for r in a["rows"]}
    want = {"train", "train_fit", "train_val", "heldout"}
    assert splits == {(w, s) for w in ("default", "best") for s in want}
    assert a["meta"]["chosen_by"] == "val_objective_s" and a["meta"]["val_states"] == 1  # 1 of 2 terrains
    assert a["meta"]["train"]["digest"] and a["meta"]["heldout"][0]["digest"]


def test_tuner_refuses_held_out_data_as_training_data(data, capsys) -> None:
    from benchmarks.tune_costs import main

    assert main(["--train", str(data["heldout"]), "--trials", "2", "--sampler", "random"]) == 2
    assert "training terrains only" in capsys.readouterr().err


def test_true_value_prices_failure_and_credits_the_goal(data) -> None:
    from benchmarks.tune_costs import FAILURE_PENALTY, true_value
    from vertiplan.data.branched import load_branched

    b = load_branched(data["train"])[0]
    v = true_value(b, FAILURE_PENALTY, 0.5)
    assert v.shape == (6,) and np.isfinite(v).all()
    failed = b.failure != 0
    assert (v[failed & (v > 0)] >= FAILURE_PENALTY).all()  # failed (not after reaching the goal)
    p = b.poses[0, 1]  # sample 0 is there at step 2
    b.goal = type(b.goal)(x=float(p[0]), y=float(p[1]), tolerance=1e-3)
    if b.failure[0] == 0 or b.fail_step[0] > 2:
        assert true_value(b, FAILURE_PENALTY, 0.5)[0] == pytest.approx((2 - b.poses.shape[1]) * 0.1)
