"""Which tasks a closed-loop comparison runs (benchmarks/closed_loop.py's certified_per_level, used by
cost_sets.py, rounds' runs and bc.py)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from benchmarks import bc, closed_loop  # noqa: E402
from vertiplan import bench_suite as bs  # noqa: E402

CERTS, SUITE = closed_loop.CERTS, closed_loop.SUITE


def test_a_failed_certificate_is_not_a_certified_task(tmp_path):
    """The certificates file also records the tasks the search could not drive ("certified": false);
    those are left out and the next certified task of the level takes their place."""
    suite = bs.load_suite(SUITE)
    first = {t.id for t in (next(t for t in suite.tasks if t.level == lv) for lv in suite.levels)}
    path = tmp_path / "c.certs.jsonl"
    path.write_text(
        "".join(json.dumps({"task": t.id, "certified": t.id not in first}) + "\n" for t in suite.tasks)
    )
    certified = bs.certified_tasks(path)
    assert certified == {t.id for t in suite.tasks} - first
    chosen = closed_loop.certified_per_level(suite, certified, None, 3)
    assert [ts[0].level for ts in chosen] == list(suite.levels)
    for ts in chosen:
        level = [t.id for t in suite.tasks if t.level == ts[0].level]
        assert [t.id for t in ts] == level[1:4]
    assert closed_loop.certified_per_level(suite, certified, None, 2, skip=1)[0] == chosen[0][1:3]


def test_the_shipped_selection_holds_only_certified_tasks():
    suite, certs = bs.load_suite(SUITE), bs.load_certificates(CERTS)
    certified = bs.certified_tasks(CERTS)
    chosen = [
        t for ts in closed_loop.certified_per_level(suite, certified, None, len(suite.tasks)) for t in ts
    ]
    assert len(chosen) == sum(c["certified"] for c in certs.values() if c["task"] in suite.by_id())
    assert all(certs[t.id]["certified"] for t in chosen)
    assert bc.suite_tasks(2, SUITE) == [
        t for ts in closed_loop.certified_per_level(suite, certified, None, 2) for t in ts
    ]


def test_a_report_names_its_results_file_and_counts_certified_tasks(tmp_path, monkeypatch):
    """cost_sets.py --report-only writes NAME.{json,md} (a run for another table leaves the committed
    cost_sets table alone) and counts only certified tasks."""
    from benchmarks import cost_sets

    recs = tmp_path / "r.jsonl"
    for task, ok in (("rock/00", True), ("rock/01", False)):
        rec = {"key": f"{task}|kin", "task": task, "level": "rock", "pipeline": "kinematic-mppi"}
        bs.append_record(
            recs, {**rec, "config": "K32-H10-v2", "success": ok, "reason": "goal" if ok else "stuck"}
        )
    certs = tmp_path / "c.jsonl"
    certs.write_text('{"task": "rock/00", "certified": true}\n{"task": "rock/01", "certified": false}\n')
    written = {}
    monkeypatch.setattr(cost_sets, "write_results", lambda name, rows, *a, **k: written.update({name: rows}))
    cost_sets.main(["--report-only", "--out", str(recs), "--certs", str(certs), "--name", "t_table"])
    assert list(written) == ["t_table"]
    (row,) = written["t_table"]
    assert (row["row"], row["n"], row["success"]) == ("kinematic-mppi v2", 1, 1)
