"""The records store: one JSON line per episode, appended atomically, read with a format check."""

from __future__ import annotations

import gzip
import json
import os
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

# The records store: one JSON object per line, appended with one write + fsync by one writer. Its
# format rules (tested in tests/test_records.py):
# - every line is a JSON object holding ``key`` (a string); anything else in the middle of the file,
#   a JSON list, a record without its key, is a ValueError naming the line (never guessed around);
# - the last line may be torn (a writer killed mid-line: it does not parse): it is skipped with a
#   warning, and cut by the next append_record; a complete last record without its final newline
#   (e.g. after an edit) is a record like any other, and the next append adds the newline first;
# - the same key twice (runs concatenated for --report-only) counts once: the first record is kept,
#   the others are dropped with a warning;
# - a ``.gz`` file (records kept with the results) is read the same way, never appended to.


class RecordsWarning(UserWarning):
    """A records file was read with something dropped: a torn last line or duplicate keys."""


def warn_records(message: str) -> None:
    """The records store's default warning: a :class:`RecordsWarning` (the caller's line)."""
    warnings.warn(message, RecordsWarning, stacklevel=3)


def read_records(
    path: str | Path,
    key: str = "key",
    *,
    unique: bool = True,
    warn: Callable[[str], None] | None = warn_records,
) -> list[dict[str, Any]]:
    """The records of a JSON-lines file in file order (absent file: []), format rules above.

    ``key``: the field every record must hold (a string). ``unique``: drop later records with a key
    already seen (False: keep all, e.g. certificates, where the latest per task wins). ``warn``:
    called with one line for what was dropped (default: a :class:`RecordsWarning`). A file that
    breaks the format is a ValueError naming it and the line."""
    path = Path(path)
    if not path.exists():
        return []
    if path.is_dir():
        raise ValueError(f"records file {str(path)!r} is a directory")
    data = path.read_bytes()
    if path.suffix == ".gz":
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError) as e:
            raise ValueError(f"{path}: not a readable gzip file ({e})") from None
    lines = data.split(b"\n")
    last = max((i for i, line in enumerate(lines) if line.strip()), default=-1)
    out: list[dict[str, Any]] = []
    seen: set[str] = set()
    dropped = 0
    for i, line in enumerate(lines[: last + 1]):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            if i == last:  # a torn tail: the next append_record cuts it
                if warn:
                    warn(f"{path}: ignoring an incomplete last line {i + 1} (a killed writer?)")
                break
            raise ValueError(f"{path}: corrupt record on line {i + 1} (not the last line)") from None
        if not isinstance(rec, dict):
            raise ValueError(
                f"{path}: line {i + 1} is a JSON {type(rec).__name__}, not a record (one JSON object a line)"
            )
        if not isinstance(rec.get(key), str):
            raise ValueError(f"{path}: the record on line {i + 1} has no {key!r} (not a records file?)")
        if unique and rec[key] in seen:
            dropped += 1
            continue
        seen.add(rec[key])
        out.append(rec)
    if dropped and warn:
        warn(f"{path}: {dropped} record(s) with a key already seen dropped (the first of each kept)")
    return out


def _tail_start(fd: int, size: int, chunk: int = 1 << 16) -> int:
    """Offset just after the last newline before the file's last non-empty line (0 if none)."""
    end = size
    while end > 0:  # skip trailing newlines / blanks
        os.lseek(fd, end - 1, os.SEEK_SET)
        if os.read(fd, 1) not in (b"\n", b"\r", b" ", b"\t"):
            break
        end -= 1
    pos = end
    while pos > 0:
        start = max(0, pos - chunk)
        os.lseek(fd, start, os.SEEK_SET)
        buf = os.read(fd, pos - start)
        nl = buf.rfind(b"\n")
        if nl >= 0:
            return start + nl + 1
        pos = start
    return 0


def append_record(
    path: str | Path, record: dict[str, Any], warn: Callable[[str], None] | None = warn_records
) -> None:
    """Append one JSON line with a single write + fsync. The last line first: a torn one (it does
    not parse) is cut (reported through ``warn``); a complete one without its newline gets it."""
    path = Path(path)
    if path.suffix == ".gz":  # appending would write plain lines after the compressed stream
        raise ValueError(f"records file {str(path)!r} is gzip-compressed: append to a plain .jsonl")
    path.parent.mkdir(parents=True, exist_ok=True)
    line = (json.dumps(record, sort_keys=True) + "\n").encode()
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        size = os.fstat(fd).st_size
        if size:
            start = _tail_start(fd, size)
            os.lseek(fd, start, os.SEEK_SET)
            tail = os.read(fd, size - start)
            try:
                json.loads(tail)
                if not tail.endswith(b"\n"):
                    os.write(fd, b"\n")  # a complete record: keep it, end its line
            except (json.JSONDecodeError, UnicodeDecodeError):
                if tail.strip():
                    os.ftruncate(fd, start)  # a writer was killed mid-line: drop the fragment
                    if warn:
                        warn(f"{path}: cut an incomplete last line ({len(tail)} bytes, a killed writer?)")
        os.write(fd, line)
        os.fsync(fd)
    finally:
        os.close(fd)
