"""benchmarks/rounds.py: rounds paired on the tasks every round of a pipeline ran, references on them."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from benchmarks import rounds  # noqa: E402


def _rec(task: str, pipeline: str, reason: str, config: str = "K32-H10-v2") -> dict:
    level = task.split("/")[0]
    key = f"{task}|{pipeline}|{config}|lockstep|1|0"
    return {"key": key, "task": task, "level": level, "pipeline": pipeline, "config": config,
            "success": reason == "goal", "reason": reason}  # fmt: skip


def _write(path: Path, recs: list[dict]) -> str:
    path.write_text("".join(json.dumps(r) + "\n" for r in recs))
    return str(path)


def test_rounds_pair_on_common_tasks_and_references_follow(tmp_path):
    p = "tal-mppi"
    before = [("slopes/00", "timeout"), ("slopes/01", "goal"), ("rock/00", "rollover"), ("rock/09", "goal")]
    after = [("slopes/00", "goal"), ("slopes/01", "goal"), ("rock/00", "goal")]
    r0 = _write(tmp_path / "r0.jsonl", [_rec(t, p, why) for t, why in before])
    # a record of another config (budget) does not count
    r1 = _write(
        tmp_path / "r1.jsonl", [_rec(t, p, why) for t, why in after] + [_rec("rock/09", p, "goal", "K64")]
    )
    ref = _write(
        tmp_path / "pp.jsonl",
        [_rec("slopes/00", "pure-pursuit", "stuck"), _rec("rock/09", "pure-pursuit", "goal")],
    )
    data = {n: rounds.by_task([f], "K32-H10-v2") for n, f in (("r0", r0), ("r1", r1))}
    rep = rounds.report(data, rounds.by_task([ref], "K32-H10-v2"))
    assert rep["tasks"] == 3  # rock/09 only in r0: not common
    (q,) = rep["paired"]
    assert (q["tasks"], q["before"], q["after"], q["gained"], q["lost"]) == (3, 1, 3, 2, 0)
    assert q["p"] == pytest.approx(0.5)
    rows = {r["row"]: r for r in rep["rows"]}
    assert rows["tal-mppi r1"]["levels"] == {"rock": "1/1", "slopes": "2/2"}
    assert rows["tal-mppi r0"]["timeout"] == 1 and rows["tal-mppi r0"]["rollover"] == 1
    (ref_row,) = [r for name, r in rows.items() if name.startswith("pure-pursuit")]
    assert ref_row["n"] == 1 and ref_row["stuck"] == 1  # only the task the rounds share
    assert "| tal-mppi | r1 vs r0 | 3 | 1 | 3 | 2 | 0 | 0.5 |" in rounds.markdown(rep)


def test_round_argument_is_checked():
    assert rounds.parse_round("r1=a.jsonl,b.jsonl") == ("r1", ["a.jsonl", "b.jsonl"])
    with pytest.raises(SystemExit, match="NAME=FILE"):
        rounds.parse_round("r1")


def test_last_round_is_paired_with_a_reference_that_ran_every_task(tmp_path):
    """The last round of a pipeline against each reference row that covers all its tasks (McNemar);
    a reference missing one of them is not paired (its row still shows the shared tasks)."""
    p = "verticoder-latent-mppi"
    tasks = [f"rock/{i:02d}" for i in range(6)]
    r3 = _write(tmp_path / "r3.jsonl", [_rec(t, p, "goal") for t in tasks])
    kin = _write(tmp_path / "kin.jsonl", [_rec(t, "kinematic-mppi", "goal" if i < 2 else "stuck")
                                          for i, t in enumerate(tasks)])  # fmt: skip
    part = _write(tmp_path / "o.jsonl", [_rec(tasks[0], "oracle-mppi", "goal")])
    rep = rounds.report({"r3": rounds.by_task([r3], "K32-H10-v2")}, rounds.by_task([kin, part], "K32-H10-v2"))
    (q,) = rep["paired"]
    assert q["rounds"] == "r3 vs kinematic-mppi"
    assert (q["tasks"], q["before"], q["after"], q["gained"], q["lost"]) == (6, 2, 6, 4, 0)
    assert q["p"] == pytest.approx(0.125)
    assert any(r["row"].startswith("oracle-mppi (reference, 1 of 6") for r in rep["rows"])


def test_only_certified_tasks_are_counted(tmp_path, monkeypatch):
    """A task the certificate search failed on is dropped from every round and reference, from the
    command line as from Python."""
    p = "verticoder-latent-mppi"
    lat = _write(tmp_path / "lat.jsonl", [_rec("rock/00", p, "goal"), _rec("rock/01", p, "timeout")])
    kin = _write(tmp_path / "kin.jsonl", [_rec("rock/00", "kinematic-mppi", "stuck"),
                                          _rec("rock/01", "kinematic-mppi", "goal")])  # fmt: skip
    certs = _write(tmp_path / "c.jsonl", [{"task": "rock/00", "certified": True},
                                          {"task": "rock/01", "certified": False}])  # fmt: skip
    assert set(rounds.by_task([lat], "K32-H10-v2", {"rock/00"})[p]) == {"rock/00"}
    assert rounds.by_task([lat], "K32-H10-v2", seeds={1}) == {}  # the records are of seed 0
    written = {}
    monkeypatch.setattr(rounds, "write_results", lambda name, rows, title, meta, notes: written.update(meta))
    rounds.main(["--round", f"r4={lat}", "--reference", kin, "--certs", certs])
    assert [(q["tasks"], q["gained"], q["lost"]) for q in written["paired"]] == [(1, 1, 0)]
