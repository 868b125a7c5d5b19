"""Atomic file writes: a reader sees the old file or the new one, never half of one.

Every writer in vertiplan (maps, datasets, checkpoints, training state, caches) goes through
:func:`atomic_path`, so a process killed mid-write leaves nothing half-written behind.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path: str | Path, fsync: bool = True, keep_suffix: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on a clean exit it replaces ``path`` in one step.

    The temporary file lives in the same folder (``os.replace`` is atomic only within a file
    system) and is removed if the block raises. Errors name ``path``, not the temporary file.
    ``keep_suffix``: the temporary name ends in ``path``'s suffix too (for writers that pick the
    format by extension, e.g. rosbags).

        with atomic_path("model.safetensors") as tmp:
            save_file(tensors, str(tmp))
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}" + (path.suffix if keep_suffix else ""))
    try:
        yield tmp
        if fsync:
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        raise OSError(e.errno, f"cannot write {str(path)!r}: {e.strerror or e}") from e
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file + fsync + ``os.replace``)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def check_writable(path: str | Path, what: str = "output") -> Path:
    """``path`` as a Path if a file can be created there, else ValueError naming it and why.

    Catches the usual mistakes before a long run, instead of a library's traceback at the end: the
    path is a directory, its folder cannot be created, or nothing can be written in it (``/proc``,
    read-only mounts, no permission). Probes by creating and removing a temporary file beside it."""
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{what} {str(p)!r} is a directory; give a file name")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        probe = p.with_name(f".{p.name}.probe{os.getpid()}")
        with open(probe, "wb"):
            pass
        probe.unlink()
    except OSError as e:
        raise ValueError(f"{what} {str(p)!r} cannot be written: {e.strerror or e}") from None
    return p
