"""`vertiplan bench`: run the benchmark scripts in the repository's benchmarks/ folder.

See :mod:`vertiplan.bench` for what a benchmark is and where its results go.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from typing import Any

# Lazy imports on purpose (the CLI only): library modules are imported inside the functions that
# use them, so `vertiplan --help` and argument errors answer without loading torch, MuJoCo or OMPL.


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``vertiplan bench``."""
    p = subparsers.add_parser(
        "bench",
        help="run the benchmarks (benchmarks/*.py); results go to benchmarks/results/",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("names", nargs="*", metavar="NAME", help="benchmarks to run (default: all)")
    p.add_argument("--quick", action="store_true", help="quick settings (passes --quick to each script)")
    p.add_argument("--list", action="store_true", help="list the available benchmarks and exit")
    p.add_argument(
        "--args", default="", metavar="'OPTS'", help="extra options passed to each script (quoted)"
    )
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``vertiplan bench``; 2 on an unknown name (nothing is run), 1 if a benchmark failed."""
    from vertiplan.bench import available, describe, resolve, run_benchmarks

    try:
        if args.list:
            for name, path in available().items():
                print(f"{name:12s} {describe(path)}")
            return 0
        scripts = resolve(list(args.names))
        extra = shlex.split(args.args)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    status = run_benchmarks(list(scripts), quick=args.quick, extra=extra)
    failed = [n for n, rc in status.items() if rc != 0]
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0
