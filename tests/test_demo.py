"""`vertiplan demo` end to end (tiny budget, real simulator and planner); `vertiplan bench` list/errors."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import rerun.chunk as rrc
import torch

import vertiplan.models
from vertiplan.bench import available, describe
from vertiplan.cli import main
from vertiplan.demo import demo_endpoints, run_demo

torch.set_num_threads(1)

# lockstep: one plan per control step, so the step counts below are exact whatever the machine's load
TINY = ["--planner", "kinematic-mppi", "--K", "32", "--H", "10", "--max-time", "3", "--no-progress"]
TINY += ["--latency", "lockstep"]


def _entities(path: Path) -> dict[str, int]:
    """entity path -> number of rows, read with rerun's RrdReader."""
    counts: dict[str, int] = {}
    for chunk in rrc.RrdReader(path).stream().to_chunks():
        counts[chunk.entity_path] = counts.get(chunk.entity_path, 0) + chunk.num_rows
    return counts


def test_demo_cli_writes_summary_and_recording(tmp_path, capsys):
    out = tmp_path / "demo.rrd"
    assert main(["demo", *TINY, "--seed", "0", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    for key in ["success:", "time:", "rollover/stuck:", "mean |roll|:", "mean |pitch|:", "plan time:"]:
        assert key in text, text
    assert "kinematic-mppi (K=32, H=10)" in text
    assert f"open it with:  rerun {out}" in text
    sim_t = float(re.search(r"time:\s+([\d.]+) s simulated", text).group(1))
    steps = int(re.search(r"over (\d+) steps", text).group(1))
    reason = re.search(r"\(reason: (\w+)\)", text).group(1)
    assert reason in ("goal", "timeout", "rollover", "stuck", "off_map")
    assert 0 < sim_t <= 3.0 + 1e-9 and steps == round(sim_t / 0.1)
    assert out.exists() and 0 < out.stat().st_size < 3e6
    counts = _entities(out)
    for name in ["map", "robot", "rollouts", "plan", "goal", "path"]:
        assert f"/world/{name}" in counts, sorted(counts)
    assert counts["/world/robot"] == steps + 1  # one pose per step + the final pose
    assert counts["/world/rollouts"] == steps and counts["/metrics/ess"] == steps


def test_demo_same_seed_same_episode_and_endpoints():
    kw = dict(seed=1, out=None, max_time=1.5, K=16, H=8, latency="lockstep")
    a = run_demo("kinematic-mppi", progress=True, **kw)
    b = run_demo("kinematic-mppi", progress=False, **kw)
    np.testing.assert_array_equal(a.poses, b.poses)
    np.testing.assert_allclose(a.poses[0, [0, 1, 5]], [0.3, 0.65, 0.0], atol=0.03)  # reset at one end
    assert (a.goal.x, a.goal.y) == pytest.approx((2.8, 0.65)) and a.info["K"] == 16 and a.info["H"] == 8
    assert a.poses[-1, 0] > a.poses[0, 0] + 0.2  # it drove towards the goal


def test_demo_bad_input_gives_clear_errors(tmp_path, capsys):
    assert main(["demo", *TINY, "--out", str(tmp_path / "x.txt")]) == 2
    assert ".rrd" in capsys.readouterr().err
    assert main(["demo", "--planner", "nope", "--K", "8", "--no-rrd", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "unknown planner 'nope'" in err and "kinematic-mppi" in err
    assert main(["demo", *TINY, "--terrain", "moon", "--no-rrd"]) == 2
    assert "rock_testbed" in capsys.readouterr().err
    with pytest.raises(ValueError, match="too short"):
        demo_endpoints(type("M", (), {"bounds": (0.0, 0.8, 0.0, 1.0)})())


def test_demo_verticoder_weights_missing_error_or_runs(tmp_path, capsys):
    weights = Path(vertiplan.models.__file__).parent / "weights" / "verticoder-latent.safetensors"
    out = tmp_path / "v.rrd"
    args = ["demo", "--K", "8", "--H", "4", "--max-time", "0.3", "--no-progress", "--out", str(out)]
    rc = main(args)  # the default planner is verticoder-latent-mppi, in real time
    cap = capsys.readouterr()
    if weights.exists():
        assert rc == 0 and "verticoder-latent-mppi (K=8, H=4)" in cap.out and out.exists()
        assert "latency real" in cap.out and "plan rate:" in cap.out
    else:
        assert rc == 2 and not out.exists()
        assert "verticoder" in cap.err and "--planner kinematic-mppi" in cap.err


def test_bench_lists_and_rejects_unknown(capsys):
    names = available()
    assert {"planning", "sim", "patches"} <= set(names) and not any(n.startswith("_") for n in names)
    assert describe(names["planning"]).startswith("Planning benchmarks")
    assert main(["bench", "--list"]) == 0
    listed = capsys.readouterr().out
    assert all(re.search(rf"^{n}\s", listed, re.M) for n in names)
    assert main(["bench", "planning", "no_such_bench"]) == 2
    err = capsys.readouterr().err
    assert "'no_such_bench'" in err and "available: " in err and "planning" in err


def test_demo_learned_pipeline_from_a_checkpoint(tmp_path, capsys):
    """The verticoder-mppi demo path end to end with a (random, tiny) VertiCoder FKD checkpoint."""
    from vertiplan.models.checkpoint import save_checkpoint
    from vertiplan.models.heads import FKD
    from vertiplan.models.swae import SWAEConfig
    from vertiplan.models.verticoder import VertiCoder, VertiCoderConfig

    torch.manual_seed(0)
    cfg = VertiCoderConfig(d_model=32, n_layers=1, n_heads=2, d_ff=64, swae=SWAEConfig(latent_dim=32))
    save_checkpoint(tmp_path / "fkd", FKD(VertiCoder(cfg)))
    out = tmp_path / "vc.rrd"
    argv = [
        "demo",
        "--planner",
        "verticoder-mppi",
        "--weights",
        str(tmp_path / "fkd"),
        "--K",
        "8",
        "--H",
        "4",
    ]
    argv += ["--max-time", "0.5", "--no-progress", "--out", str(out), "--latency", "lockstep"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "verticoder-mppi (K=8, H=4)" in text and "over 5 steps" in text and out.exists()
    assert _entities(out)["/world/rollouts"] == 5
    assert main([*argv[:2], "kinematic-mppi", *argv[3:]]) == 2
    assert "--weights is for the learned pipelines" in capsys.readouterr().err
    assert main([*argv[:4], str(tmp_path / "nope"), *argv[5:]]) == 2
    assert "nope.safetensors does not exist" in capsys.readouterr().err


def test_bench_runs_scripts_from_the_repo_root_with_quick_and_args(tmp_path, capsys):
    from vertiplan.bench import run_benchmarks

    root = tmp_path / "benchmarks"
    root.mkdir()
    script = "import os, sys, pathlib\n"
    script += 'pathlib.Path("ran_{0}.txt").write_text(os.getcwd() + " " + " ".join(sys.argv[1:]))\n'
    (root / "alpha.py").write_text(script.format("alpha"))
    (root / "beta.py").write_text(script.format("beta") + "sys.exit(3)\n")
    (root / "_helper.py").write_text("raise SystemExit('helpers are not benchmarks')\n")
    assert list(available(root)) == ["alpha", "beta"]
    status = run_benchmarks(["beta", "alpha"], quick=True, root=root, extra=["--sections", "x y"])
    assert status == {"beta": 3, "alpha": 0}
    assert (tmp_path / "ran_alpha.txt").read_text() == f"{tmp_path} --quick --sections x y"
    assert "== bench beta: FAILED (exit 3)" in capsys.readouterr().out
    with pytest.raises(ValueError, match="available: alpha, beta"):
        run_benchmarks(["gamma"], root=root)


def test_demo_defaults_to_the_latent_pipeline_in_real_time():
    from vertiplan.demo import DEFAULT_LATENCY, DEFAULT_PLANNER, demo_budget

    assert (DEFAULT_PLANNER, DEFAULT_LATENCY) == ("verticoder-latent-mppi", "real")
    assert demo_budget(DEFAULT_PLANNER) == {"K": 48, "H": 20}
    r = run_demo("kinematic-mppi", seed=0, out=None, max_time=1.0, K=16, H=8, progress=False)
    assert r.info["latency"] == "real" and len(r.info["steps_per_plan"]) == len(r.plan_seconds)
    assert int(r.info["steps_per_plan"].sum()) >= len(r.actions)  # the last plan may be cut short


def test_plan_rate_line_against_the_10hz_control_rate():
    from vertiplan.demo import plan_rate_line

    fast = plan_rate_line([0.05, 0.05], "real", [1, 1])
    assert "20.0 Hz vs the 10 Hz control rate (fast enough; 2 of 2 plans ready" in fast
    assert "latency real" in fast
    slow = plan_rate_line([2.3], "lockstep")
    assert "0.4 Hz" in slow and "23.0x too slow" in slow and "latency lockstep" in slow
    assert plan_rate_line([]) == "plan rate:     - (no plans)"
