"""Atomic file writes: a reader sees the old file or the new one, never half of one.

Every writer in vertiplan (maps, datasets, checkpoints, training state, caches) goes through
:func:`atomic_path`, so a process killed mid-write leaves nothing half-written behind.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterable, Iterator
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


# What an existing file must look like to be replaced without --force: a recording over a recording,
# a bag over a bag, records over records. Anything else (notes.txt, the input bag, a CSV where an
# .rrd goes) is refused, so a typo never destroys a file of another kind.
OUTPUT_KINDS: dict[str, tuple[str, tuple[bytes, ...]]] = {
    "rrd": ("rerun recording (.rrd)", (b"RRF",)),
    "bag": ("ROS bag", (b"#ROSBAG V2.0", b"\x89MCAP", b"SQLite format 3\x00")),
    "csv": ("replay CSV", (b"k,t,stamp_ns,",)),
    "records": ("JSON-lines records file", (b"{",)),
    "json": ("JSON file", (b"{", b"[")),
}
"""kind -> (what it is, the byte prefixes a file of that kind starts with), for :func:`check_output`."""


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve() or (a.exists() and b.exists() and os.path.samefile(a, b))
    except OSError:
        return False


def _is_kind(path: Path, kind: str) -> bool:
    """True when the existing file ``path`` starts like a file of ``kind`` (or is empty)."""
    prefixes = OUTPUT_KINDS[kind][1]
    try:
        with open(path, "rb") as f:
            head = f.read(64).lstrip() if kind in ("records", "json") else f.read(64)
    except OSError:
        return False
    return not head or head.startswith(prefixes)


def check_output(
    path: str | Path,
    *,
    inputs: Iterable[str | Path | None] = (),
    force: bool = False,
    kind: str | None = None,
    what: str = "output",
) -> Path:
    """The one output rule of every command, checked before any work starts (ValueError, one line).

    ``path`` must be writable and not a directory (:func:`check_writable`; a missing folder is
    created), must not be one of ``inputs`` (the files the command reads, or its other outputs),
    and an existing file there must be of ``kind`` (a key of :data:`OUTPUT_KINDS`, recognised by its
    first bytes) unless ``force``: ``--csv run.bag`` or ``--out notes.txt`` is refused instead of
    destroying the file. The writer then writes atomically (:func:`atomic_path`). Returns the Path.
    """
    p = check_writable(path, what)
    for other in inputs:
        if other is not None and _same_file(p, Path(other)):
            raise ValueError(f"{what} {str(p)!r} is also an input or another output; give another file name")
    if kind is not None and p.is_file() and not force and not _is_kind(p, kind):
        raise ValueError(
            f"{what} {str(p)!r} exists and is not a {OUTPUT_KINDS[kind][0]}; "
            "choose another name or pass --force to replace it"
        )
    return p
