"""vertiplan: plan robot motion over rocks, ledges and boulders (demo, collect, train, replan, bench, map).

Each subcommand is a module (``vertiplan.cli.<name>``) with ``add_parser(subparsers)`` and
``run(args) -> int``, thin over the library function that does the work.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from vertiplan import __version__

# Lazy imports on purpose (the CLI only): library modules are imported inside the functions that
# use them, so `vertiplan --help` and argument errors answer without loading torch, MuJoCo or OMPL.

# subcommand -> module that provides add_parser(subparsers) and run(args) -> int
COMMANDS = {
    "map": "vertiplan.cli.map",
    "train": "vertiplan.cli.train",
    "collect": "vertiplan.cli.collect",
    "demo": "vertiplan.cli.demo",
    "replan": "vertiplan.cli.replan",
    "bench": "vertiplan.cli.bench",
}


def _bench_pass_through() -> tuple[str, ...]:
    return ("closed-loop",)  # vertiplan.bench.PASS_THROUGH (not imported: keeps `vertiplan map` fast)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["bench"] and len(argv) > 1 and argv[1] in _bench_pass_through():
        from vertiplan.bench import run_pass_through

        return run_pass_through(argv[1], argv[2:])
    parser = argparse.ArgumentParser(prog="vertiplan", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"vertiplan {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    # Import only the module of the command asked for: the others pull in torch, MuJoCo or OMPL,
    # and `vertiplan map info` should start in well under a second.
    chosen = next((a for a in argv if not a.startswith("-")), None)
    module = None
    for name, modname in COMMANDS.items():
        if name == chosen:
            module = importlib.import_module(modname)
            module.add_parser(sub)
        else:
            sub.add_parser(name, help=f"(see `vertiplan {name} --help`)", add_help=False)
    args = parser.parse_args(argv)
    if module is None:  # e.g. an option-only argv; argparse has already reported what is missing
        parser.error(f"unknown command {args.command!r}")
    return int(module.run(args) or 0)
