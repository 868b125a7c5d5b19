"""Is one model's ranking really better than another's? Paired differences over states, with CIs.

    .venv/bin/python benchmarks/ranking_paired.py runs/s3/ranking_s0/models_ranking.json \
        runs/s3/ranking_s1/models_ranking.json --pair verticoder-latent-r3:verticoder-latent-r2

The ranking metric (benchmarks/ranking.py) is a mean over a few dozen states, and rounds move it by a
few hundredths, as much as two trainings of one recipe can differ. Here every model of a pair was
measured on the same states (one or more ``models_ranking.json`` of the ranking section, each with
its per-state metrics, e.g. the two held-out branched datasets), so the per-state difference A - B is
paired; its mean gets a 95 % percentile bootstrap CI over states (resampled with replacement, a
state whose metric is undefined for either model left out). Category ``moving_rocks`` by default.
Writes ``benchmarks/results/ranking_paired.{json,md}`` (``--name`` another stem).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks._common import write_results  # noqa: E402

METRICS = ("cost_spearman", "tilt_spearman", "top8_overlap", "progress_spearman", "update_cosine")
BOOT = 4000


def states(paths: list[Path], category: str) -> list[dict[str, Any]]:
    """The per-state records of every file, of ``category`` ("all": every state)."""
    out = []
    for p in paths:
        d = json.loads(Path(p).read_text())
        out += [s for s in d["meta"]["per_state"] if category == "all" or s["category"] == category]
    return out


def paired(per_state: list[dict[str, Any]], a: str, b: str, seed: int = 0) -> dict[str, Any]:
    """Row of A - B: per metric the mean paired difference and its 95 % bootstrap CI."""
    missing = [m for m in (a, b) if any(m not in s for s in per_state)]
    if missing:
        raise ValueError(f"model(s) {missing} not measured on every state (labels in the files?)")
    rng = np.random.default_rng(seed)
    row: dict[str, Any] = {"pair": f"{a} - {b}"}
    for k in METRICS:
        x = np.array([s[a][k] - s[b][k] for s in per_state], dtype=np.float64)
        x = x[np.isfinite(x)]
        means = rng.choice(x, (BOOT, x.size)).mean(1)
        row[k] = round(float(x.mean()), 4)
        row[f"{k}_ci"] = f"[{np.percentile(means, 2.5):+.3f}, {np.percentile(means, 97.5):+.3f}]"
    row["n_states"] = len(per_state)
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="+", type=Path, help="models_ranking.json files (per-state metrics)")
    ap.add_argument("--pair", nargs="+", required=True, help="A:B model labels (A - B is reported)")
    ap.add_argument("--category", default="moving_rocks")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--note", default="", help="what the labels are (appended to the notes)")
    ap.add_argument("--out-dir", default=None)
    ap.add_argument("--name", default="ranking_paired", help="results file stem")
    a = ap.parse_args(argv)
    per_state = states(a.files, a.category)
    if not per_state:
        ap.error(f"no {a.category!r} states in {[str(f) for f in a.files]}")
    pairs = [p.split(":") for p in a.pair]
    if any(len(p) != 2 for p in pairs):
        ap.error("--pair takes A:B")
    try:
        rows = [paired(per_state, x, y, a.seed) for x, y in pairs]
    except ValueError as e:
        ap.error(str(e))
    digests = [json.loads(f.read_text())["meta"]["dataset_digest"] for f in a.files]
    notes = (
        f"Paired differences A - B over {len(per_state)} {a.category} states of the branched datasets "
        f"{digests}: mean and 95 % percentile bootstrap CI over states ({BOOT} resamples, seed {a.seed}). "
        + a.note
    )
    meta = {"files": [str(f) for f in a.files], "digests": digests, "category": a.category, "boot": BOOT}
    write_results(a.name, rows, "Ranking differences between models, paired by state",
                  meta=meta, notes=notes, out_dir=a.out_dir)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
