"""`vertiplan train`: the CLI trains a stage on a dataset folder, resumes on a rerun, maps every
option onto the library's TrainOptions, and names what is missing."""

from __future__ import annotations

import pytest
import torch
from test_data import synthetic_episode

from vertiplan.cli import main
from vertiplan.data import write_dataset
from vertiplan.models.registry import TrainOptions, load_trained

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli_train") / "ds"
    eps = [synthetic_episode(60, 0), synthetic_episode(45, 1), synthetic_episode(40, 2)]
    write_dataset(root, eps, ["train", "train", "test"])
    return root


def test_train_writes_a_checkpoint_and_a_rerun_resumes(dataset, tmp_path, capsys):
    out = tmp_path / "wmvct"
    argv = [
        "train",
        "wmvct",
        "--data",
        str(dataset),
        "--out",
        str(out),
        "--epochs",
        "2",
        "--batch-size",
        "16",
    ]
    argv += ["--amp", "off", "--device", "cpu", "--no-progress", "--seed", "3", "--threads", "1"]
    assert main(argv) == 0
    assert "wmvct: 12 steps" in capsys.readouterr().err  # 105 windows // 16 = 6 steps x 2 epochs
    model = load_trained(out / "model")
    cfg = model.checkpoint_config
    assert cfg["stage"] == "wmvct" and cfg["train"]["batch_size"] == 16 and cfg["train"]["seed"] == 3
    before = {k: v.clone() for k, v in model.state_dict().items()}
    assert main([*argv, "--resume"]) == 0  # a finished run: nothing more to do, same weights
    after = load_trained(out / "model").state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_every_cli_option_is_a_train_option():
    import argparse

    from vertiplan.cli.train import add_parser, options_from_args

    sub = argparse.ArgumentParser().add_subparsers(dest="command")
    add_parser(sub)
    line = "train fkd --data d --out o --epochs 3 --batch-size 8 --lr 0.1 --weight-decay 0.2 "
    line += "--warmup-frac 0.3 --grad-clip 0.5 --seed 7 --finetune --swae s --backbone b --init i --task bc "
    line += "--depth 34 --width 8 --mask-ratio 0.9 --ordering interleaved --arch {} --device cpu --amp bf16 "
    line += "--max-steps 9 --max-windows 99 --workers 2 --threads 1 --cache-dir c --save-every 4 --resume "
    line += "--no-progress"
    args = sub._name_parser_map["train"].parse_args(line.split()[1:])
    got = options_from_args(args)
    want = TrainOptions(
        epochs=3, batch_size=8, lr=0.1, weight_decay=0.2, warmup_frac=0.3, grad_clip=0.5, seed=7,
        finetune=True, swae="s", backbone="b", init="i", task="bc", depth=34, width=8, mask_ratio=0.9,
        ordering="interleaved", arch="{}", device="cpu", amp="bf16", max_steps=9, max_windows=99,
        workers=2, threads=1, cache_dir="c", save_every=4, resume=True, progress=False,
    )  # fmt: skip
    assert got == want
    assert options_from_args(sub._name_parser_map["train"].parse_args(["swae"])) == TrainOptions()


def test_missing_arguments_are_named(capsys):
    with pytest.raises(SystemExit) as e:
        main(["train", "swae", "--out", "x"])
    assert e.value.code == 2 and "--data" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["train", "export", "--weights", "w"])
    assert e.value.code == 2 and "--runs" in capsys.readouterr().err
