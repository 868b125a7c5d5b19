"""Rollover risk by the worst tilt of a horizon, read off MuJoCo: the table behind ``TIP_RISK``.

    .venv/bin/python benchmarks/tip_risk.py --train data/branched_train --heldout data/branched_heldout

For every sample of a branched dataset (``vertiplan collect --branched``: MPPI's own samples at
visited states, rolled out by MuJoCo over the horizon H and a continuation C), the worst tilt over
the horizon as a share z of the static tip angle (:data:`vertiplan.costs.TIP_ROLL_DEG`,
:data:`~vertiplan.costs.TIP_PITCH_DEG`) against whether MuJoCo rolled over within H + C. Prints the
rollover rate per z bin (train and held-out), the calibrated curve :data:`vertiplan.costs.TIP_RISK`
at the bin centres, and its log-loss against a constant rate on the held-out samples; writes
benchmarks/results/tip_risk.{json,md}. Tune the knots on train states only.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks._common import write_results  # noqa: E402
from vertiplan.costs import TIP_PITCH_DEG, TIP_ROLL_DEG, TipRiskCost  # noqa: E402
from vertiplan.data.branched import FAILURES, load_branched  # noqa: E402

EDGES = (0.0, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2)
"""Bins of z (worst tilt / static tip angle)."""


def tilt_share_and_rollover(paths: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """z (N,) and rolled over (N,) bool for every sample of the branched datasets at ``paths`` (each
    loaded on its own: their K may differ)."""
    parts = [_one(p) for p in paths]
    return np.concatenate([z for z, _ in parts]), np.concatenate([y for _, y in parts])


def _one(path: str) -> tuple[np.ndarray, np.ndarray]:
    ds = load_branched(path)
    tips = (math.radians(TIP_ROLL_DEG), math.radians(TIP_PITCH_DEG))
    rollover = FAILURES.index("rollover")
    zs, ys = [], []
    for i in range(len(ds)):
        b = ds[i]
        h = b.poses[:, : ds.H]
        z = np.maximum(np.abs(h[..., 3]) / tips[0], np.abs(h[..., 4]) / tips[1]).max(-1)
        zs.append(z)
        ys.append(b.failure == rollover)
    return np.concatenate(zs), np.concatenate(ys)


def log_loss(p: np.ndarray, y: np.ndarray) -> float:
    p = np.clip(p, 1e-4, 1 - 1e-4)
    return float(-(y * np.log(p) + (1 - y) * np.log(1 - p)).mean())


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--train", nargs="+", required=True, help="branched datasets of training terrains")
    ap.add_argument("--heldout", nargs="*", default=None, help="branched datasets of held-out terrains")
    args = ap.parse_args(argv)
    term = TipRiskCost()
    splits = {"train": tilt_share_and_rollover(args.train)}
    if args.heldout:
        splits["heldout"] = tilt_share_and_rollover(args.heldout)
    rows = []
    for lo, hi in zip(EDGES[:-1], EDGES[1:]):
        row = {"z": f"{lo:.1f}-{hi:.1f}", "deg": f"{math.degrees(lo * math.radians(TIP_PITCH_DEG)):.0f}-"
               f"{math.degrees(hi * math.radians(TIP_PITCH_DEG)):.0f}"}  # fmt: skip
        row["TIP_RISK"] = round(float(term.probability(torch.tensor(0.5 * (lo + hi)))), 3)
        for name, (z, y) in splits.items():
            m = (z >= lo) & (z < hi)
            row[f"{name}_n"] = int(m.sum())
            row[f"{name}_rollover"] = round(float(y[m].mean()), 3) if m.any() else None
        rows.append(row)
    meta = {}
    # the risk prices samples the term does not reject: past the rollover angle it declares them
    # infeasible instead, so the log-loss is over the samples below it
    below = term.limit / math.radians(TIP_PITCH_DEG)
    for name, (z, y) in splits.items():
        keep = z < below
        p = term.probability(torch.as_tensor(z[keep], dtype=torch.float32)).numpy()
        meta[name] = {
            "samples": int(len(z)),
            "rollovers": int(y.sum()),
            "samples_below_limit": int(keep.sum()),
            "log_loss_TIP_RISK": log_loss(p, y[keep]),
            "log_loss_constant": log_loss(np.full_like(p, y[keep].mean()), y[keep]),
        }
    notes = "; ".join(
        f"{k}: {v['samples']} samples, {v['rollovers']} rollovers; below 60 deg ({v['samples_below_limit']}) "
        f"log-loss TIP_RISK {v['log_loss_TIP_RISK']:.3f} vs constant rate {v['log_loss_constant']:.3f}"
        for k, v in meta.items()
    )
    paths = write_results(
        "tip_risk", rows, "Rollover rate by the horizon's worst tilt (MuJoCo branched rollouts)", meta=meta,
        notes=notes,
    )  # fmt: skip
    print(Path(paths["md"]).read_text())


if __name__ == "__main__":
    main()
