"""The training-recipe table (vertiplan.models.recipes.STAGES) is what the stage code and the CLI read."""

from __future__ import annotations

import argparse

import pytest

from vertiplan.cli.train import EXPORT, add_arguments
from vertiplan.models.recipes import (
    DATA,
    MULTISTEP_KINDS,
    STAGES,
    TrainOptions,
    stage_defaults,
    stage_id,
    stages_needing,
)
from vertiplan.models.registry import BUILDERS
from vertiplan.models.stage_data import DATASETS


def test_every_recipe_has_its_model_and_data():
    for name, spec in STAGES.items():
        assert spec.name == name and spec.data in DATA
        assert set(spec.needs) <= {"swae", "backbone"}
        if spec.loop == "stage":  # built by the factory, its data prepared by the 1-step loop
            assert name in BUILDERS and spec.data in DATASETS, name
        else:
            assert spec.loop == "latent" and spec.data == "unrolled"
    assert set(BUILDERS) == {n for n, s in STAGES.items() if s.loop == "stage"}
    assert MULTISTEP_KINDS == ("e2e", "tal", "wmvct")


def test_cli_stage_choices_are_the_recipes():
    p = argparse.ArgumentParser()
    add_arguments(p)
    (stage,) = [a for a in p._actions if a.dest == "stage"]
    assert list(stage.choices) == [*sorted(STAGES), EXPORT]
    assert stages_needing("swae") == ["verticoder"]


@pytest.mark.parametrize(
    ("stage", "opts", "want"),
    [
        ("swae", {}, {"epochs": 8, "batch_size": 256, "lr": 1e-3, "horizon": None}),
        ("verticoder-latent", {}, {"epochs": 12, "lr": 2e-3, "horizon": 20}),
        ("verticoder-latent", {"finetune": True}, {"epochs": 10, "lr": 1e-3, "batch_size": 128}),
        ("fkd", {"finetune": True, "lr": 3e-4}, {"epochs": 10, "lr": 3e-4, "grad_clip": 1.0}),
    ],
)
def test_defaults_come_from_the_recipe_unless_given(stage, opts, want):
    got = stage_defaults(stage, TrainOptions(**opts))
    assert {k: got[k] for k in want} == want


def test_stage_id_names_the_variant():
    assert stage_id("e2e", TrainOptions(task="bc")) == "e2e-bc"
    assert stage_id("ikd", TrainOptions(finetune=True)) == "ikd-finetune"
    assert stage_id("pr", TrainOptions()) == "pr-frozen"
    assert stage_id("tal", TrainOptions()) == "tal"
