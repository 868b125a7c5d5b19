"""Run the benchmark scripts (the library behind `vertiplan bench`) in the repository's benchmarks/ folder.

    vertiplan bench --list               # the available benchmarks, one line each
    vertiplan bench --quick              # all of them, quick settings (what `make bench` runs)
    vertiplan bench planning sim         # the named ones, full settings
    vertiplan bench planning --quick --args "--sections throughput"   # extra options for the script(s)
    vertiplan bench closed-loop --quick --workers 2   # closed-loop suite, its own options (--help)

Each benchmark is ``benchmarks/<name>.py`` (files starting with ``_`` are helpers); it is run as its own
process with this Python (``--quick`` passed on when given) from the repository root, and writes its
results to benchmarks/results/. benchmarks/ lives in the source checkout next to the vertiplan package,
so `vertiplan bench` needs a clone of the repository (it is not part of the installed wheel).
"""

from __future__ import annotations

import ast
import subprocess
import sys
import time
from pathlib import Path

import vertiplan


class BenchmarkNotFound(ValueError):
    """A requested benchmark does not exist (the message lists the available ones)."""


def benchmarks_dir() -> Path:
    """The repository's benchmarks/ folder (next to the vertiplan package). ValueError when absent."""
    d = Path(vertiplan.__file__).resolve().parent.parent / "benchmarks"
    if not d.is_dir():
        raise ValueError(
            f"no benchmarks/ folder at {d}: `vertiplan bench` runs the scripts of a source checkout "
            "(git clone the repository and `pip install -e .` it)"
        )
    return d


NOT_BENCHMARKS = frozenset({"results_page"})
"""Scripts in benchmarks/ that measure nothing (results_page builds docs/RESULTS.md from the results)."""


def available(root: Path | None = None) -> dict[str, Path]:
    """name -> script path of every benchmark (``benchmarks/<name>.py``, not starting with ``_``, not
    one of :data:`NOT_BENCHMARKS`)."""
    root = benchmarks_dir() if root is None else Path(root)
    return {
        p.stem: p
        for p in sorted(root.glob("*.py"))
        if not p.stem.startswith("_") and p.stem not in NOT_BENCHMARKS
    }


def describe(path: Path) -> str:
    """First line of a script's module docstring (read without importing it)."""
    try:
        doc = ast.get_docstring(ast.parse(path.read_text()))
    except (SyntaxError, OSError, UnicodeDecodeError):
        doc = None
    return doc.strip().splitlines()[0] if doc else ""


def resolve(names: list[str], root: Path | None = None) -> dict[str, Path]:
    """The scripts for ``names`` (all when empty), in the given order; BenchmarkNotFound if any is unknown."""
    avail = available(root)
    if not avail:
        raise BenchmarkNotFound(f"no benchmark scripts in {benchmarks_dir() if root is None else root}")
    if not names:
        return avail
    unknown = [n for n in names if n.removesuffix(".py") not in avail]
    if unknown:
        raise BenchmarkNotFound(
            f"unknown benchmark(s) {', '.join(repr(n) for n in unknown)}; available: {', '.join(avail)}"
        )
    return {n.removesuffix(".py"): avail[n.removesuffix(".py")] for n in names}


def run_benchmarks(
    names: list[str], quick: bool = False, root: Path | None = None, extra: list[str] | None = None
) -> dict[str, int]:
    """Run the named benchmarks (all when empty), one process each, from the folder above ``root``
    (the repository); ``--quick`` and then ``extra`` are passed on. Returns name -> exit status."""
    scripts = resolve(names, root)
    status = {}
    for name, script in scripts.items():
        cmd = [sys.executable, str(script)] + (["--quick"] if quick else []) + list(extra or [])
        print(f"== bench {name}: {' '.join(cmd[1:])}", flush=True)
        t0 = time.perf_counter()
        rc = subprocess.run(cmd, cwd=script.parent.parent).returncode
        status[name] = rc
        verdict = "ok" if rc == 0 else f"FAILED (exit {rc})"
        print(f"== bench {name}: {verdict} in {time.perf_counter() - t0:.0f} s")
    return status


PASS_THROUGH = {"closed-loop": "closed_loop"}
"""``vertiplan bench <name> [options]`` for benchmarks with their own options: argv goes to the script."""


def run_pass_through(name: str, argv: list[str]) -> int:
    """Run ``benchmarks/<PASS_THROUGH[name]>.py`` with ``argv`` (its own options); its exit status.
    It runs in the caller's working directory, so relative paths in ``argv`` are the user's (the
    script finds the repository from its own path). Ctrl-C: the script shuts down and exits 130."""
    script = benchmarks_dir() / f"{PASS_THROUGH[name]}.py"
    try:
        return subprocess.run([sys.executable, str(script), *argv]).returncode
    except KeyboardInterrupt:  # the child got the same Ctrl-C (one process group) and reports it
        return 130
