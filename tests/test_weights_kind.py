"""Weights by kind (issue 13): a checkpoint's own arch.kind decides which model it is, never its file
name; a user-trained ``RUN/model`` checkpoint is usable; a kind that does not fit the pipeline is a
clear error."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

import vertiplan as vp
from vertiplan.cli import main
from vertiplan.planners.pipelines import learned_dynamics

pytestmark = pytest.mark.usefixtures("one_thread")
WEIGHTS = Path(__file__).resolve().parents[1] / "models" / "weights"


def _as_run(tmp_path: Path, name: str) -> Path:
    """The shipped ``name`` checkpoint saved as ``vertiplan train ... --out RUN`` saves it."""
    run = tmp_path / "RUN"
    run.mkdir(exist_ok=True)
    for ext in (".json", ".safetensors"):
        shutil.copy(WEIGHTS / f"{name}{ext}", run / f"model{ext}")
    return run / "model"


@pytest.mark.parametrize(
    "pipeline, stem, message",
    [
        ("tal-mppi", "wmvct", "arch.kind 'wmvct', but the 'tal' model needs 'tal'; it is a 'wmvct' model"),
        ("e2e-mppi", "tal", "arch.kind 'tal', but the 'e2e' model needs 'e2e'"),
        ("wmvct-mppi", "e2e", "arch.kind 'e2e', but the 'wmvct' model needs 'wmvct'"),
        ("verticoder-mppi", "verticoder_ikd", "arch.kind 'ikd', but the 'verticoder' model needs 'fkd'"),
        ("tal-mppi", "verticoder", "arch.kind 'fkd'"),
    ],
)
def test_weights_of_another_kind_are_refused(pipeline, stem, message):
    with pytest.raises(ValueError, match=message):
        learned_dynamics(pipeline, WEIGHTS / stem)


@pytest.mark.parametrize("name", ["tal", "wmvct", "e2e"])
def test_user_trained_run_model_checkpoint_is_usable(tmp_path, name):
    dyn = learned_dynamics(f"{name}-mppi", _as_run(tmp_path, name))
    assert dyn.name == name
    m = vp.terrain.generate("rock_testbed", seed=3)
    planner = vp.planners.make_planner(f"{name}-mppi", map=m, dynamics=dyn, K=8, H=5)
    plan = planner.plan(vp.State.at_rest([0.3, 0.65, 0.1, 0, 0, 0]), vp.Goal(2.8, 0.65))
    assert np.isfinite(plan.actions).all() and plan.info.dynamics == name


def test_replan_cli_weights_of_another_kind_is_one_line(tmp_path, capsys):
    path = tmp_path / "m.npz"
    vp.save_map(vp.terrain.generate("rock_testbed", seed=3), path)
    args = ["replan", str(path), "--start", "0.3", "0.65", "0", "--goal", "2.8", "0.65", "--no-rrd"]
    args += ["--steps", "1", "--K", "8", "--quiet", "--planner", "tal-mppi"]
    assert main([*args, "--weights", str(WEIGHTS / "wmvct")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "'wmvct' model" in err
    assert main([*args, "--weights", str(_as_run(tmp_path, "tal"))]) == 0
