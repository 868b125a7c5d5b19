"""`vertiplan collect`: simulated driving data (or an imported VertiEncoder/TAL pickle) as a dataset."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

# Lazy imports on purpose (the CLI only): library modules are imported inside the functions that
# use them, so `vertiplan --help` and argument errors answer without loading torch, MuJoCo or OMPL.


def _json_dict(text: str) -> dict[str, Any]:
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not JSON: {exc}") from None
    if not isinstance(d, dict):
        raise argparse.ArgumentTypeError("must be a JSON object, e.g. '{\"resolution\": 0.02}'")
    return d


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "collect",
        help="simulate teleoperation-like driving and write a training dataset",
        description=(
            "Simulate teleoperation-like driving on rock testbeds and flat ground (MuJoCo) and write "
            "a vertiplan dataset (meta.json + episodes/ep_XXXXX.npz). Rerun the same command to "
            "resume a killed run. With --import-vertiencoder, convert a VertiEncoder/TAL pickle instead."
        ),
    )
    p.add_argument("--out", required=True, help="dataset folder (created; an unfinished one is resumed)")
    p.add_argument("--minutes-rock", type=float, default=30.0, help="simulated minutes on rock testbeds")
    p.add_argument("--minutes-flat", type=float, default=30.0, help="simulated minutes on flat ground")
    p.add_argument("--workers", type=int, default=2, help="parallel simulator processes (or Ray tasks)")
    p.add_argument(
        "--executor",
        choices=("process", "ray"),
        default="process",
        help="where episodes run: a local process pool, or Ray tasks (the `ray` extra)",
    )
    p.add_argument(
        "--ray-address", default=None, help="Ray cluster to join (with --executor ray; default: a local one)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--test-fraction", type=float, default=0.1, help="fraction of terrains held out for test")
    p.add_argument("--episode-seconds", type=float, default=30.0, help="maximum episode length, s")
    p.add_argument("--episodes-per-terrain", type=int, default=2)
    p.add_argument(
        "--rock-generator",
        default="rock_testbed",
        help="terrain generator of the rock stream (e.g. slope_course: ramps and side slopes)",
    )
    p.add_argument("--rock-params", type=_json_dict, default=None, help="JSON params for the rock generator")
    p.add_argument("--flat-params", type=_json_dict, default=None, help="JSON params for the flat generator")
    p.add_argument("--friction-jitter", type=float, default=0.0, help="per-episode relative friction jitter")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    b = p.add_argument_group("branched MuJoCo rollouts (--branched; vertiplan.data.branched)")
    b.add_argument(
        "--branched",
        action="store_true",
        help="collect MPPI's own samples at visited states, rolled out by MuJoCo (planner-ranking data)",
    )
    b.add_argument("--states", type=int, default=80, help="states to keep")
    b.add_argument("--K", type=int, default=32, help="samples per state")
    b.add_argument("--H", type=int, default=15, help="horizon, control steps")
    b.add_argument("--C", type=int, default=10, help="continuation steps after the horizon")
    b.add_argument("--continuation", choices=("hold", "stop"), default="hold")
    b.add_argument("--split", choices=("train", "heldout"), default="train", help="terrain seed range")
    b.add_argument("--stride", type=int, default=5, help="control steps between kept states")
    b.add_argument("--per-episode", type=int, default=8, help="most states kept per episode")
    p.add_argument("--import-vertiencoder", metavar="PKL", default=None, help="convert this pickle instead")
    p.add_argument("--trust", action="store_true", help="allow unpickling --import-vertiencoder (runs code!)")
    d = p.add_argument_group("planner demonstrations (vertiplan.demonstrations)")
    d.add_argument(
        "--policy",
        metavar="PIPELINE",
        default=None,
        help="drive the rock-testbed crossing with this planner pipeline instead of teleop "
        "(--minutes-rock kept minutes, --episode-seconds the time limit per crossing); with "
        "--branched: the MPPI pipeline that drives and samples (default kinematic-mppi)",
    )
    d.add_argument(
        "--successes-only", action="store_true", help="with --policy: keep only crossings that reach the goal"
    )
    d.add_argument(
        "--dagger-bc",
        metavar="BC",
        default=None,
        help="with --policy: a DAgger round, BC policy BC (verticoder-bc, e2e-bc or "
        "PIPELINE=CHECKPOINT_STEM) drives and --policy labels every state it visits",
    )
    d.add_argument(
        "--beta", type=float, default=0.0, help="DAgger: probability of executing the demonstrator's action"
    )
    d.add_argument(
        "--action-noise",
        type=float,
        default=0.0,
        help="with --policy: std of the Gaussian exploration noise added to every executed action",
    )


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except ValueError as exc:  # bad input: one clear line, not a traceback
        print(f"vertiplan collect: error: {exc}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    from vertiplan.data.collect import collect

    if args.branched:
        if args.successes_only or args.dagger_bc:
            raise ValueError("--branched excludes --successes-only and --dagger-bc (demonstrations)")
        return _run_branched(args)
    if args.policy is not None or args.successes_only or args.dagger_bc:
        return _run_demos(args)
    if args.import_vertiencoder:
        from vertiplan.data.importers import import_vertiencoder

        summary = import_vertiencoder(
            args.import_vertiencoder,
            args.out,
            trust=args.trust,
            test_fraction=args.test_fraction,
            seed=args.seed,
        )
        print(json.dumps(summary, indent=1))
        return 0
    summary = collect(
        args.out,
        minutes_rock=args.minutes_rock,
        minutes_flat=args.minutes_flat,
        workers=args.workers,
        seed=args.seed,
        test_fraction=args.test_fraction,
        episode_seconds=args.episode_seconds,
        episodes_per_terrain=args.episodes_per_terrain,
        rock_params=args.rock_params,
        flat_params=args.flat_params,
        rock_generator=args.rock_generator,
        friction_jitter=args.friction_jitter,
        progress=not args.no_progress,
        executor=args.executor,
        ray_address=args.ray_address,
    )
    print(
        f"collected {summary['episodes']} episodes ({summary['train_episodes']} train / "
        f"{summary['test_episodes']} test; {summary['minutes']['rock']:.1f} min rock, "
        f"{summary['minutes']['flat']:.1f} min flat; {summary['reused']} reused) in "
        f"{summary['wall_s']:.1f} s -> {summary['out']}"
    )
    print("endings: " + ", ".join(f"{k} {v}" for k, v in sorted(summary["failures"].items())))
    return 0


def _run_demos(args: argparse.Namespace) -> int:
    from vertiplan.demonstrations import DemoConfig, collect_demos

    if args.policy is None:
        raise ValueError("--successes-only and --dagger-bc need --policy PIPELINE (the demonstrator)")
    if args.import_vertiencoder:
        raise ValueError("--policy and --import-vertiencoder exclude each other")
    cfg = DemoConfig(
        pipeline=args.policy,
        seed=args.seed,
        minutes=args.minutes_rock,
        max_time=args.episode_seconds,
        episodes_per_terrain=args.episodes_per_terrain,
        test_fraction=args.test_fraction,
        successes_only=bool(args.successes_only),
        terrain_params=dict(args.rock_params or {}),
        generator=args.rock_generator,
        mode="dagger" if args.dagger_bc else "demo",
        bc=args.dagger_bc or "",
        beta=args.beta,
        action_noise=args.action_noise,
    )
    s = collect_demos(args.out, cfg, progress=not args.no_progress)
    print(
        f"{s['kept']} episodes kept of {s['attempts']} attempts ({s['successes']} reached the goal; "
        f"{s['minutes']:.1f} min; {s['train_episodes']} train / {s['test_episodes']} test) "
        f"in {s['wall_s']:.1f} s, "
        f"{s['cpu_s']:.0f} CPU s -> {s['out']}"
    )
    print("endings: " + ", ".join(f"{k} {v}" for k, v in sorted(s["outcomes"].items())))
    return 0


def _run_branched(args: argparse.Namespace) -> int:
    from vertiplan.branched_collect import collect_branched
    from vertiplan.data.branched import BranchedConfig

    cfg = BranchedConfig(
        split=args.split,
        seed=args.seed,
        states=args.states,
        policy=args.policy or "kinematic-mppi",
        K=args.K,
        H=args.H,
        C=args.C,
        continuation=args.continuation,
        stride=args.stride,
        per_episode=args.per_episode,
    )
    s = collect_branched(
        args.out,
        cfg,
        workers=args.workers,
        progress=not args.no_progress,
        executor=args.executor,
        ray_address=args.ray_address,
    )
    print(
        f"collected {s['states']} branched states ({s['episodes']} episodes, {s['reused']} reused; "
        + ", ".join(f"{k} {v}" for k, v in s["categories"].items())
        + f") = {s['sample_steps']} MuJoCo sample-steps, {s['cpu_s']:.1f} CPU s, "
        + f"{s['wall_s']:.1f} s -> {s['out']}"
    )
    print("sample endings: " + ", ".join(f"{k} {v}" for k, v in s["failures"].items()))
    return 0
