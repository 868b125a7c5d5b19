"""`vertiplan map {info,convert,generate,list}`: inspect, convert and generate elevation maps."""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path
from typing import Any

from vertiplan.io import (
    BAG_SUFFIXES,
    DEFAULT_TOPIC,
    bag_topics,
    describe_map,
    is_gridmap_type,
    load_map,
    save_map,
)
from vertiplan.types import ElevationMap

# Lazy imports on purpose (the CLI only): library modules are imported inside the functions that
# use them, so `vertiplan --help` and argument errors answer without loading torch, MuJoCo or OMPL.


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``vertiplan map {info,convert,generate,list}``."""
    p = subparsers.add_parser("map", help="inspect, convert and generate elevation maps")
    sub = p.add_subparsers(dest="map_command", required=True)

    def source_args(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--topic", default=None, help="bag topic with grid_map_msgs/GridMap")
        sp.add_argument("--layer", default="elevation", help="layer used as heights (default elevation)")
        sp.add_argument("--index", type=int, default=-1, help="which message of the topic (-1 = last)")
        sp.add_argument("--resolution", type=float, default=None, help="cell size in m (.npy input)")
        sp.add_argument("--origin", type=float, nargs=2, default=(0.0, 0.0), metavar=("X", "Y"))

    info = sub.add_parser("info", help="print size, resolution, height range, unknown fraction")
    info.add_argument("path")
    source_args(info)

    conv = sub.add_parser("convert", help="convert between .npz, .npy (input), .bag, .db3, .mcap")
    conv.add_argument("input")
    conv.add_argument("output")
    source_args(conv)
    conv.add_argument("--out-topic", default=DEFAULT_TOPIC, help="topic written to a bag output")
    conv.add_argument("--force", action="store_true", help="replace OUTPUT if it exists")

    gen = sub.add_parser("generate", help="generate a terrain (see `vertiplan map list`) and save it")
    gen.add_argument("name")
    gen.add_argument("output")
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--param", action="append", default=[], metavar="K=V", help="generator parameter")
    gen.add_argument("--holes", type=float, default=0.0, help="add sensor-like NaN holes (fraction)")
    gen.add_argument("--noise", type=float, default=0.0, help="add Gaussian height noise (std, m)")
    gen.add_argument("--force", action="store_true", help="replace OUTPUT if it exists")

    sub.add_parser("list", help="list terrain generators and their parameters")
    return p


def _parse_params(items: list[str]) -> dict[str, Any]:
    params: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--param expects K=V, got {item!r}")
        try:
            params[key.strip()] = ast.literal_eval(value.strip())
        except (ValueError, SyntaxError):
            params[key.strip()] = value.strip()
    return params


def _load_from_args(path: str, args: argparse.Namespace) -> ElevationMap:
    return load_map(
        path,
        topic=args.topic,
        layer=args.layer,
        index=args.index,
        resolution=args.resolution,
        origin=tuple(args.origin),
    )


def run(args: argparse.Namespace) -> int:
    """Run a ``vertiplan map`` subcommand; returns the exit status (2 on bad input)."""
    try:
        if args.map_command == "info":
            m = _load_from_args(args.path, args)
            print(f"map:        {args.path}")
            p = Path(args.path)
            if p.is_dir() or p.suffix.lower() in BAG_SUFFIXES:
                for t, (ty, n) in bag_topics(p).items():
                    mark = "  <- GridMap" if is_gridmap_type(ty) else ""
                    print(f"topic:      {t} [{ty}] {n} message(s){mark}")
            print(describe_map(m))
        elif args.map_command == "convert":
            if Path(args.output).exists() and not args.force:
                raise FileExistsError(f"{args.output!r} exists; pass --force to replace it")
            m = _load_from_args(args.input, args)
            out = save_map(m, args.output, topic=args.out_topic)
            print(f"wrote {out}: {m!r}")
        elif args.map_command == "generate":
            from vertiplan.terrain.generators import add_sensor_artifacts, generate

            if Path(args.output).exists() and not args.force:
                raise FileExistsError(f"{args.output!r} exists; pass --force to replace it")
            m = generate(args.name, seed=args.seed, **_parse_params(args.param))
            if args.holes != 0 or args.noise != 0:  # a negative value is refused there, not skipped
                m = add_sensor_artifacts(m, seed=args.seed, hole_fraction=args.holes, noise_std=args.noise)
            out = save_map(m, args.output)
            print(f"wrote {out}: {m!r}")
        elif args.map_command == "list":
            from vertiplan.terrain.generators import describe_generators

            print(describe_generators())
        else:  # argparse enforces the choices; kept for direct callers
            raise ValueError(f"unknown map command {args.map_command!r}")
    except (ValueError, OSError) as err:  # OSError: FileNotFoundError, FileExistsError, failed saves
        print(f"vertiplan map: error: {err}", file=sys.stderr)
        return 2
    return 0
