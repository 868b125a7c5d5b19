"""The README's one-page Python example (the public API) runs as written."""

import os
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _api_example() -> str:
    text = README.read_text()
    section = text.split("## Python API in one page", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_readme_api_example_runs(tmp_path, capsys):
    code = _api_example()
    assert 'make_planner("verticoder-mppi"' in code and "run_episode" in code
    # The one change: a shorter episode limit, so a regression cannot stall the suite for minutes.
    assert "max_time=60.0" in code
    code = code.replace("max_time=60.0", "max_time=8.0")
    cwd = os.getcwd()
    os.chdir(tmp_path)  # the example writes recorded.bag and map.npz into the working directory
    try:
        scope: dict = {}
        exec(compile(code, str(README), "exec"), scope)
    finally:
        os.chdir(cwd)
    assert (tmp_path / "recorded.bag").is_file() and (tmp_path / "map.npz").is_file()
    assert scope["patches"].shape == (8, 40, 40)
    assert tuple(scope["poses"].shape) == (16, 10, 6)
    result = scope["result"]
    assert result.reason in ("goal", "rollover", "stuck", "off_map", "timeout")
    assert result.poses.shape[1] == 6 and len(result.plan_seconds) > 0
    out = capsys.readouterr().out
    assert result.reason in out and result.summary() in out
