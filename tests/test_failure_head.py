"""The failure-head experiment's pieces (benchmarks/failure_head.py): metrics, seeded training, the
feature cache and the split check."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

pytest.importorskip("scipy")

from benchmarks import failure_head as fh  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")


def test_auc_and_average_precision_count_ties_honestly():
    y = np.array([1, 0, 1, 0, 0], dtype=bool)
    assert fh.auc(np.array([0.9, 0.1, 0.8, 0.2, 0.3]), y) == 1.0
    assert fh.auc(np.array([0.1, 0.9, 0.2, 0.8, 0.7]), y) == 0.0
    # a constant score ranks nothing: AUC 1/2, AP the base rate (not credited the data's order)
    assert fh.auc(np.zeros(5), y) == 0.5
    assert fh.average_precision(np.zeros(5), y) == pytest.approx(0.4)
    assert fh.average_precision(np.array([0.9, 0.1, 0.8, 0.2, 0.3]), y) == pytest.approx(1.0)
    # one positive ranked second of five: precision 1/2 at its recall step
    assert fh.average_precision(np.array([0.5, 0.9, 0.1, 0.2, 0.3]), y & np.eye(5, dtype=bool)[0]) == 0.5
    assert np.isnan(fh.auc(np.ones(3), np.zeros(3, dtype=bool)))


def test_state_spearman_conventions():
    y = np.array([0, 1, 0, 1], dtype=bool)
    assert np.isnan(fh._state_spearman(np.arange(4.0), np.zeros(4, dtype=bool)))  # nothing to rank
    assert fh._state_spearman(np.zeros(4), y) == 0.0  # a constant risk ranks nothing
    assert fh._state_spearman(np.array([0.0, 1.0, 0.1, 0.9]), y) > 0.8


def test_fit_head_is_seeded_and_learns():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(400, 5)).astype(np.float32)
    y = X[:, 0] + 0.3 * rng.normal(size=400) > 1.2
    for head in ("logistic", "mlp"):
        cfg = {"features": "full", "head": head, "weight_decay": 1e-3}
        a, b = fh.fit_head(X, y, cfg, seed=3, steps=100), fh.fit_head(X, y, cfg, seed=3, steps=100)
        for pa, pb in zip(a.state_dict().values(), b.state_dict().values()):
            assert torch.equal(pa, pb)
        p = fh.predict([a], X)
        assert p.shape == (400,) and ((p >= 0) & (p <= 1)).all()
        assert fh.auc(p, y) > 0.9


def test_records_cache_round_trip(tmp_path):
    rec = {
        "features": {"full": np.ones((3, 4), np.float32), "ctx_actions": np.zeros((3, 2), np.float32)},
        "y": np.array([True, False, False]),
        "category": "moving_rocks",
        "episode": (900_001, 1),
        "threshold": np.zeros(3),
        "model_cost": (np.arange(3.0), np.zeros(3)),
        "weight": 20.0,
    }
    fh.save_records(tmp_path / "c.npz", [rec, rec])
    back = fh.load_records(tmp_path / "c.npz")
    assert len(back) == 2 and back[1]["category"] == "moving_rocks" and back[1]["episode"] == (900_001, 1)
    np.testing.assert_array_equal(back[0]["model_cost"][0], np.arange(3.0))
    np.testing.assert_array_equal(back[0]["features"]["full"], rec["features"]["full"])
    assert back[0]["weight"] == 20.0


def test_training_refuses_held_out_data(tmp_path):
    (tmp_path / "meta.json").write_text(json.dumps({"config": {"split": "heldout"}}))
    with pytest.raises(ValueError, match="--train takes 'train'"):
        fh._check_splits([str(tmp_path)], "train")
