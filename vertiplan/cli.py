"""The `vertiplan` command line. Each subcommand lives in the module that owns the feature and
registers itself here through ``add_parser(subparsers)`` + ``run(args)``."""

from __future__ import annotations

import argparse
import importlib
import sys

# subcommand -> module that provides add_parser(subparsers) and run(args) -> int
COMMANDS = {
    "map": "vertiplan.io",
    "train": "vertiplan.models.train",
    "collect": "vertiplan.data.collect",
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="vertiplan", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    modules = {}
    for name, modname in COMMANDS.items():
        mod = importlib.import_module(modname)
        mod.add_parser(sub)
        modules[name] = mod
    args = parser.parse_args(argv)
    return int(modules[args.command].run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
