"""``vertiplan train STAGE --data DIR --out DIR [options]``: train one model stage on a dataset folder
(:func:`vertiplan.models.stages.train_from_folder`); ``vertiplan train export --runs DIR --weights
DIR``: export trained runs as the shipped default weights (:func:`vertiplan.models.export.export_weights`).

Multi-process training: ``torchrun --nproc_per_node N -m vertiplan.cli.train STAGE ...`` (the same
arguments).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

# Lazy imports on purpose (the CLI only): library modules are imported inside the functions that
# use them, so `vertiplan --help` and argument errors answer without loading torch, MuJoCo or OMPL.

EXPORT = "export"


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``vertiplan train``."""
    from vertiplan.models.recipes import STAGES

    p = subparsers.add_parser(
        "train",
        help=f"train one model stage ({', '.join(STAGES)})",
        description="Train one model stage on a dataset folder; resumes when --out holds a checkpoint. "
        "Multi-process: torchrun --nproc_per_node N -m vertiplan.cli.train STAGE ... "
        f"'vertiplan train {EXPORT} --runs RUNS --weights models/weights' exports trained runs as the "
        "shipped weights.",
    )
    add_arguments(p)
    p.set_defaults(_train_parser=p)
    return p


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``vertiplan train`` options (their dests are :class:`TrainOptions` field names); the stage
    choices and which stages load an earlier checkpoint come from the recipe table
    (:data:`vertiplan.models.recipes.STAGES`)."""
    from vertiplan.models.recipes import (
        E2E_TASKS,
        MAX_HORIZON,
        MULTISTEP_KINDS,
        ORDERINGS,
        STAGES,
        stages_needing,
    )

    p.add_argument("stage", choices=[*sorted(STAGES), EXPORT], help=f"which model to train (or '{EXPORT}')")
    p.add_argument("--data", help="dataset folder (vertiplan collect); required to train")
    p.add_argument("--out", help="output folder: model.safetensors/json + training state; required to train")
    p.add_argument("--epochs", type=int, help="epochs (default: per stage, see vertiplan.models.recipes)")
    p.add_argument("--batch-size", type=int, help="global batch size (split across DDP processes)")
    p.add_argument("--lr", type=float, help="peak AdamW learning rate")
    p.add_argument("--weight-decay", type=float, help="AdamW weight decay (matrices only)")
    p.add_argument("--warmup-frac", type=float, help="fraction of steps of linear warm-up")
    p.add_argument("--grad-clip", type=float, help="gradient-norm clip (default 1.0)")
    p.add_argument("--seed", type=int, default=0, help="seed of initialisation, data order, masking")
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--frozen", dest="finetune", action="store_false", help="heads: freeze VertiCoder (default)"
    )
    g.add_argument(
        "--finetune",
        dest="finetune",
        action="store_true",
        help="heads, verticoder-latent: fine-tune VertiCoder too",
    )
    p.set_defaults(finetune=False)
    p.add_argument(
        "--swae",
        help=f"{', '.join(stages_needing('swae'))}: trained SWAE checkpoint (stem or .safetensors path)",
    )
    p.add_argument(
        "--backbone", help=f"{', '.join(stages_needing('backbone'))}: trained VertiCoder checkpoint"
    )
    p.add_argument("--init", help="start from this checkpoint's weights (same architecture)")
    p.add_argument("--task", choices=E2E_TASKS, default="fkd", help="e2e: which task (default fkd)")
    p.add_argument("--depth", type=int, help="e2e: ResNet depth 18|34|50")
    p.add_argument("--width", type=int, help="e2e: ResNet width (64 = paper, 16 = shipped slim)")
    p.add_argument("--mask-ratio", type=float, help="verticoder: fraction of masked tokens (0.75)")
    p.add_argument("--ordering", choices=ORDERINGS, help="verticoder: token order")
    p.add_argument("--arch", help="extra architecture options as a JSON object, e.g. '{\"d_model\": 64}'")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    p.add_argument("--amp", default="auto", choices=("auto", "bf16", "off"), help="bf16 autocast")
    p.add_argument("--max-steps", type=int, help="cap on the total optimiser steps")
    p.add_argument("--max-windows", type=int, help="train on a seeded random subset of this many windows")
    p.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument("--threads", type=int, help="torch CPU threads (1 is fastest on a busy machine)")
    p.add_argument(
        "--horizon",
        type=int,
        help=f"verticoder-latent (default {STAGES['verticoder-latent'].horizon}), "
        f"{' / '.join(MULTISTEP_KINDS)} (default: the 1-step loss): "
        f"train on the N-step unrolled pose error (1-{MAX_HORIZON}), e.g. a fine-tune with --init",
    )
    p.add_argument(
        "--branched",
        nargs="+",
        help="verticoder-latent, and e2e / tal / wmvct with --horizon: branched-rollout folders "
        "(vertiplan collect --branched, train split) whose MPPI samples join the training windows",
    )
    p.add_argument("--cache-dir", help="frozen heads: cache the backbone's ctx here (shared by stages)")
    p.add_argument("--save-every", type=int, default=0, help="also checkpoint every N steps")
    p.add_argument(
        "--resume",
        action="store_true",
        help="require a checkpoint in --out to continue from (without it, one is used when present)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    e = p.add_argument_group(f"{EXPORT} (vertiplan train {EXPORT})")
    e.add_argument("--runs", help="training runs folder (benchmarks/models.py layout)")
    e.add_argument("--weights", help="destination, normally models/weights")
    e.add_argument("--fkd", default="fkd_finetune", help="which FKD run ships as 'verticoder'")


def options_from_args(args: argparse.Namespace):
    """The :class:`~vertiplan.models.recipes.TrainOptions` of parsed ``vertiplan train`` arguments."""
    from vertiplan.models.recipes import TrainOptions

    names = {f.name for f in dataclasses.fields(TrainOptions)} - {"progress"}
    return TrainOptions(**{k: getattr(args, k) for k in names}, progress=not args.no_progress)


def _require(args: argparse.Namespace, names: tuple[str, ...]) -> None:
    missing = [f"--{n}" for n in names if getattr(args, n) is None]
    if missing:
        what = "export" if args.stage == EXPORT else "train"
        args._train_parser.error(f"to {what}, the following arguments are required: {', '.join(missing)}")


def _export(args: argparse.Namespace) -> int:
    from vertiplan.models.export import export_weights

    _require(args, ("runs", "weights"))
    try:
        sizes = export_weights(args.runs, args.weights, args.fkd)
    except (ValueError, OSError) as e:  # a missing runs folder or run, an unwritable --weights
        print(f"vertiplan train: error: {e}", file=sys.stderr)
        return 2
    for k, v in sizes.items():
        print(f"{v / 1e6:8.3f} MB  {k}")
    print(f"{sum(sizes.values()) / 1e6:8.3f} MB  total")
    return 0


def run(args: argparse.Namespace) -> int:
    """Run ``vertiplan train``: train ``args.stage`` on ``--data`` into ``--out`` (or export)."""
    if args.stage == EXPORT:
        return _export(args)
    import torch

    from vertiplan.models.stages import stage_id, train_from_folder

    _require(args, ("data", "out"))
    t0 = time.perf_counter()
    try:
        if args.device not in (None, "auto"):
            from vertiplan.machine import check_device

            check_device(args.device)
        options = options_from_args(args)
        res = train_from_folder(args.stage, args.data, args.out, options)
    except (ValueError, OSError) as e:  # bad input (missing data, a device this machine lacks, ...)
        print(f"vertiplan train: error: {e}", file=sys.stderr)
        return 2
    dist = torch.distributed
    if dist.is_available() and dist.is_initialized() and dist.get_rank() != 0:
        return 0  # only rank 0 reports
    losses = ", ".join(f"{v:.4g}" for v in res.epoch_losses[-3:])
    print(
        f"{stage_id(args.stage, options)}: {res.steps} steps, amp {res.amp}, "
        f"{time.perf_counter() - t0:.1f} s; "
        f"last epoch losses {losses}; checkpoint {Path(args.out) / 'model'}.safetensors",
        file=sys.stderr,
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m vertiplan.cli.train STAGE ...`` (the entry point for torchrun)."""
    import torch.distributed as dist

    parser = argparse.ArgumentParser(prog="python -m vertiplan.cli.train")
    sub = parser.add_subparsers(dest="command")
    add_parser(sub).prog = parser.prog  # its messages name this entry point
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(["train", *argv])
    try:
        return run(args)
    finally:
        if dist.is_available() and dist.is_initialized():
            dist.destroy_process_group()


if __name__ == "__main__":
    sys.exit(main())
