"""Shared helpers for benchmark scripts: timing and writing results (JSON + markdown table + PNG).

    from benchmarks._common import write_results, time_call
    stats = time_call(fn, repeats=10)            # {"wall_s": median, "cpu_s": median, ...}
    write_results("patches", rows, "Patch extraction", plot=lambda ax, rows: ax.bar(...))

Results go to ``benchmarks/results/<name>.{json,md,png}`` unless ``out_dir`` is given.
"""

from __future__ import annotations

import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from vertiplan.files import atomic_path, atomic_write_text
from vertiplan.machine import cpu_info, library_versions

RESULTS_DIR = Path(__file__).resolve().parent / "results"

__all__ = [
    "RESULTS_DIR",
    "episode_columns",
    "log",
    "machine_info",
    "machine_line",
    "time_call",
    "markdown_table",
    "write_results",
]


def log(msg: str) -> None:
    """Progress line on stderr (flushed at once), keeping stdout for a script's results."""
    print(msg, file=sys.stderr, flush=True)


def episode_columns(result: Any) -> dict[str, Any]:
    """The columns a closed-loop benchmark row reports for one :class:`vertiplan.sim.EpisodeResult`:
    outcome, simulated seconds, final x (m), mean |roll| and |pitch| (rad)."""
    return {
        "success": bool(result.success),
        "reason": result.reason,
        "time_s": float(result.time),
        "final_x_m": float(result.poses[-1][0]),
        "mean_abs_roll_rad": float(result.mean_abs_roll),
        "mean_abs_pitch_rad": float(result.mean_abs_pitch),
    }


def machine_info() -> dict[str, Any]:
    """Platform facts worth keeping next to a timing (and the load, since the CPU may be shared)."""
    cpu = cpu_info()
    info: dict[str, Any] = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "processor": cpu["model"],
        "cpu_count": cpu["cores"],
        "cpu_flags": cpu["flags"],
        "versions": library_versions(),
        "time_utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }
    try:
        info["load_average_1min"] = round(os.getloadavg()[0], 2)
    except OSError:
        pass
    try:
        import torch

        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
        info["cuda"] = torch.cuda.get_device_name() if torch.cuda.is_available() else None
    except ImportError:
        pass
    return info


def machine_line(machine: dict[str, Any]) -> str:
    """One line naming the CPU, its matmul-relevant flags and the critical library versions."""
    flags = ",".join(f for f, on in machine.get("cpu_flags", {}).items() if on) or "none"
    versions = " ".join(f"{k} {v}" for k, v in machine.get("versions", {}).items() if v)
    return (
        f"Machine: {machine.get('processor')}, {machine.get('cpu_count')} CPUs (flags: {flags}), {versions}, "
        f"torch threads {machine.get('torch_threads', '-')}, load {machine.get('load_average_1min', '-')}, "
        f"{machine['time_utc']}"
    )


def time_call(
    fn: Callable[[], Any], repeats: int = 10, warmup: int = 1, sync: Callable[[], None] | None = None
) -> dict[str, float]:
    """Run ``fn`` ``warmup`` + ``repeats`` times; medians and minima of wall and process-CPU seconds.

    ``sync`` (e.g. ``torch.cuda.synchronize``) is called before each clock read, for async devices.
    CPU time sums all threads of this process; on a shared machine it is the steadier figure."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    for _ in range(warmup):
        fn()
    if sync:
        sync()
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        if sync:
            sync()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    wall.sort()
    cpu.sort()
    return {
        "wall_s": wall[len(wall) // 2],
        "wall_min_s": wall[0],
        "cpu_s": cpu[len(cpu) // 2],
        "repeats": repeats,
    }


def _fmt(v: Any) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        if v != 0 and (abs(v) >= 1e5 or abs(v) < 1e-3):
            return f"{v:.3g}"
        return f"{v:.4g}"
    return str(v).replace("|", "\\|")


def markdown_table(rows: Sequence[dict[str, Any]]) -> str:
    """Rows of dicts -> a markdown table; columns in order of first appearance."""
    cols: list[str] = []
    for r in rows:
        cols.extend(k for k in r if k not in cols)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(_fmt(r.get(c, "")) for c in cols) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def write_results(
    name: str,
    rows: list[dict[str, Any]],
    title: str,
    plot: Callable[[Any, list[dict[str, Any]]], None] | None = None,
    *,
    meta: dict[str, Any] | None = None,
    notes: str = "",
    out_dir: str | Path | None = None,
) -> dict[str, Path]:
    """Write ``<name>.json`` (title, machine info, meta, rows), ``<name>.md`` (title, notes, table)
    and, when ``plot`` is given, ``<name>.png`` drawn by ``plot(ax, rows)`` on a matplotlib Axes
    (Agg backend). Returns the written paths by kind ("json", "md", "png")."""
    if not name or any(c in name for c in "/\\"):
        raise ValueError(f"benchmark name must be a plain file stem, got {name!r}")
    out = Path(out_dir) if out_dir is not None else RESULTS_DIR
    out.mkdir(parents=True, exist_ok=True)
    machine = machine_info()
    payload = {"name": name, "title": title, "machine": machine, "meta": meta or {}, "rows": rows}
    paths = {"json": out / f"{name}.json", "md": out / f"{name}.md"}
    # atomic: an interrupted report never leaves half a file over the previous one
    atomic_write_text(paths["json"], json.dumps(payload, indent=2, default=str) + "\n")
    md = [f"# {title}", ""]
    if notes:
        md += [notes.strip(), ""]
    md += [markdown_table(rows)]
    md += [machine_line(machine) + f"; command: `{' '.join([Path(sys.argv[0]).name, *sys.argv[1:]])}`", ""]
    atomic_write_text(paths["md"], "\n".join(md))
    if plot is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
        try:
            plot(ax, rows)
            ax.set_title(title)
            fig.tight_layout()
            paths["png"] = out / f"{name}.png"
            with atomic_path(paths["png"], keep_suffix=True) as tmp:
                fig.savefig(tmp)
        finally:
            plt.close(fig)
    return paths
