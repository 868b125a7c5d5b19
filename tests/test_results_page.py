"""docs/RESULTS.md is built from benchmarks/results/ by one command, and the committed page is current."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import results_page  # noqa: E402
from benchmarks._common import write_results  # noqa: E402


def test_page_renders_every_json_result_and_the_recorded_results(tmp_path):
    res = tmp_path / "benchmarks" / "results"
    write_results("alpha", [{"pipeline": "a", "ms": 1.5}], "Alpha bench", meta={"K": 32}, out_dir=res)
    (res / "recorded.md").write_text("## Recorded\n\n| old | table |\n|---|---|\n| 1 | 2 |\n")
    out = tmp_path / "RESULTS.md"
    assert results_page.main(["--results", str(res), "--out", str(out)]) == 0
    text = out.read_text()
    assert text.startswith("# vertiplan results") and "Built 20" in text  # the stamp: date, CPU, versions
    assert "### Alpha bench" in text and "| a | 1.5 |" in text and "Settings: K = 32." in text
    assert "Machine: " in text and "torch" in text
    assert text.index("### Alpha bench") < text.index("## Recorded")
    assert results_page.main(["--results", str(res), "--out", str(out), "--check"]) == 0
    (res / "beta.json").write_text(json.dumps({"name": "beta", "rows": [{"x": 1}]}))
    assert results_page.main(["--results", str(res), "--out", str(out), "--check"]) == 1  # stale now
    (res / "broken.json").write_text("{not json")
    with pytest.raises(ValueError, match="broken.json"):
        results_page.page_body(res)


def test_the_committed_results_page_is_current_and_linked_from_a_short_readme():
    assert results_page.main(["--check"]) == 0, "run: python benchmarks/results_page.py"
    readme = (ROOT / "README.md").read_text()
    assert "(docs/RESULTS.md)" in readme
    assert len(readme.splitlines()) <= 450
    assert "## Status" not in readme  # the status diary lives in git history, not the guide
