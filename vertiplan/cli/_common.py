"""Options and checks shared by the planning commands (demo, replan)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

# Lazy imports on purpose (the CLI only): library modules are imported inside the functions that
# use them, so `vertiplan --help` and argument errors answer without loading torch, MuJoCo or OMPL.


def add_threads_option(p: argparse.ArgumentParser) -> None:
    """``--threads N`` (torch CPU threads, default 1) of the planning commands (demo, replan)."""
    p.add_argument(
        "--threads", type=int, default=1, help="torch CPU threads (default 1: fastest for these batch sizes)"
    )


def set_threads(threads: int) -> bool:
    """``torch.set_num_threads(threads)`` for a planning command; False, after an error line on stderr,
    when ``threads`` < 1 (the command then returns 2)."""
    if threads < 1:
        print(f"error: --threads must be >= 1, got {threads}", file=sys.stderr)
        return False
    import torch

    torch.set_num_threads(threads)
    return True


def weights_dynamics(planner: str, stem: str | Path | None, device: str) -> Any:
    """The Dynamics for ``--weights STEM`` of a learned pipeline (None when no ``--weights``);
    ValueError naming the learned pipelines when ``planner`` has no learned model."""
    if stem is None:
        return None
    from vertiplan.planners.pipelines import LEARNED_PIPELINES, learned_dynamics

    if planner not in LEARNED_PIPELINES:
        raise ValueError(f"--weights is for the learned pipelines ({', '.join(LEARNED_PIPELINES)})")
    return learned_dynamics(planner, stem, device)


def add_force_option(p: argparse.ArgumentParser) -> None:
    """``--force``: replace an existing output file that is not of the output's kind."""
    p.add_argument(
        "--force",
        action="store_true",
        help="replace an existing output file even when it is not of the output's kind (e.g. not an .rrd)",
    )


def check_run_options(
    device: str,
    out: str | Path | None,
    *,
    outputs: dict[str, tuple[str | Path | None, str]] | None = None,
    inputs: tuple[str | Path | None, ...] = (),
    force: bool = False,
) -> None:
    """ValueError (one line for the CLI) for a ``--device`` this machine does not have and any output
    that breaks the output rule (:func:`vertiplan.files.check_output`: a directory, ``/proc``, no
    permission, an input or another output, an existing file of another kind without ``--force``);
    checked before any work starts. ``out`` is the ``--out`` recording (.rrd); ``outputs`` maps
    other options to (path or None, kind)."""
    from vertiplan.files import check_output
    from vertiplan.machine import check_device

    check_device(device)
    named = [(w, p, k) for w, (p, k) in {"--out": (out, "rrd"), **(outputs or {})}.items() if p is not None]
    for i, (what, path, kind) in enumerate(named):
        others = [*inputs, *(p for j, (_, p, _) in enumerate(named) if j != i)]
        check_output(path, inputs=others, force=force, kind=kind, what=what)
