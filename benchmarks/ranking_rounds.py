"""The ranking metric (benchmarks/ranking.py) of every training round in one table.

Each round's numbers come from ``benchmarks/models.py --sections ranking`` run from a checkout whose
``models/weights`` hold that round's weights (``--out`` a folder of its own); this script joins them
(and the rows of an earlier joined table, ``--keep``) on the same held-out branched states::

    .venv/bin/python benchmarks/ranking_rounds.py --keep benchmarks/results/models_ranking_rounds.json \
        --round r2=runs/s2/ranking_r2/models_ranking.json

Refuses rounds measured on different branched datasets (digest), or whose kinematic rows (the same
model every round) disagree: then they did not measure the same states.
Writes benchmarks/results/models_ranking_rounds.*.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks._common import write_results  # noqa: E402

COLUMNS = ("n_states", "cost_spearman", "progress_spearman", "tilt_spearman", "top8_overlap",
           "update_cosine", "rollover_recall", "rollover_precision")  # fmt: skip
NOTES = (
    "The ranking metric (benchmarks/ranking.py) of each training round's weights (models/weights/"
    "TRAIN.sh steps 9-11; r3: the branched rows, TAL / WM-VCT as 20-step fine-tunes), on the same "
    "60 held-out branched states (K = 64 kinematic-MPPI samples, "
    "H = 15, MuJoCo 4.0.1 the truth) with the same v2 costs. Kinematic is the same model in every round "
    "(a check that the runs agree). A perfect model whose chassis state is 1 cm / 5 cm/s / 0.1 rad/s "
    "off scores, moving in rocks, cost 0.75, tilt 0.72, top-8 0.61 (ranking_ceiling.md)."
)


def round_rows(name: str, path: Path) -> tuple[list[dict[str, Any]], Any]:
    """Rows of one ``models_ranking.json`` tagged with round ``name``, and the dataset it measured."""
    d = json.loads(path.read_text())
    rows = [{"round": name, "model": r["model"], "category": r["category"], **{c: r[c] for c in COLUMNS}}
            for r in d["rows"]]  # fmt: skip
    return rows, d["meta"].get("dataset_digest")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--round", action="append", required=True, help="NAME=models_ranking.json")
    ap.add_argument("--keep", type=Path, help="an earlier joined table whose rounds stay")
    args = ap.parse_args(argv)
    rows: list[dict[str, Any]] = []
    if args.keep is not None:
        rows = json.loads(args.keep.read_text())["rows"]
    datasets = set()
    for text in args.round:
        name, _, path = text.partition("=")
        if not name or not path:
            raise SystemExit(f"error: --round wants NAME=FILE, got {text!r}")
        new, branched = round_rows(name, Path(path))
        datasets.add(json.dumps(branched, sort_keys=True, default=str))
        rows = [r for r in rows if r["round"] != name] + new
    if len(datasets) > 1:
        raise SystemExit("error: the rounds were measured on different branched datasets")
    kin = {(r["category"], json.dumps([r[c] for c in COLUMNS])) for r in rows if r["model"] == "kinematic"}
    if len(kin) != len({c for c, _ in kin}):
        raise SystemExit("error: the kinematic rows differ between rounds: not the same states")
    rows.sort(key=lambda r: (r["category"] != "moving_rocks", r["category"], r["model"], r["round"]))
    rounds = sorted({r["round"] for r in rows})
    write_results(
        "models_ranking_rounds",
        rows,
        f"Model ranking vs MuJoCo, rounds {', '.join(rounds)}",
        meta={"rounds": args.round, "keep": str(args.keep)},
        notes=NOTES,
    )


if __name__ == "__main__":
    main()
