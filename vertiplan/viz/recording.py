"""Recording streams: an explicit (never the global) rerun stream writing an .rrd and/or a live viewer."""

from __future__ import annotations

import uuid
from pathlib import Path

import rerun as rr

from vertiplan.files import check_writable
from vertiplan.viz.layout import default_blueprint

__all__ = ["check_rrd_path", "new_recording"]


def check_rrd_path(path: str | Path) -> Path:
    """``path`` as a Path when an .rrd can be written there (ValueError otherwise)."""
    path = Path(path)
    if path.suffix != ".rrd":
        raise ValueError(f"rerun recordings are .rrd files, got {str(path)!r}")
    if not path.parent.exists():
        raise ValueError(f"folder {str(path.parent)!r} for the recording does not exist")
    check_writable(path, "recording")  # a directory or an unwritable place: say so before rerun does
    return path


def new_recording(
    path: str | Path | None = None,
    *,
    spawn: bool = False,
    recording_id: str | None = None,
    application_id: str = "vertiplan",
    blueprint: bool = True,
) -> rr.RecordingStream:
    """An explicit (non-global) recording stream writing to ``path`` (.rrd) and/or a spawned viewer.

    Args:
        path: .rrd file to write (its folder must exist); None with ``spawn=False`` raises ValueError.
        spawn: also start the rerun viewer and stream to it live.
        recording_id: rerun recording id (default a random UUID); same id = same recording in a viewer.
        blueprint: send :func:`default_blueprint` now (False: the caller sends its own layout later,
            e.g. :class:`RerunLogger` once it knows the route, so the file holds one layout).
    """
    if path is None and not spawn:
        raise ValueError("new_recording needs a path to write an .rrd to, or spawn=True for a live viewer")
    if path is not None:
        path = check_rrd_path(path)
    # headless: batch rows into few large chunks (per-chunk overhead dominates small per-step logs);
    # live: the default low-latency batching so the viewer updates every step
    batcher = None if spawn else rr.ChunkBatcherConfig(flush_tick=5.0, flush_num_bytes=8 << 20)
    rec = rr.RecordingStream(
        application_id, recording_id=recording_id or str(uuid.uuid4()), batcher_config=batcher
    )
    rec.set_log_time_enabled(False)  # no wall-clock column: deterministic, smaller files
    if spawn:
        # start the viewer without connecting, then send to it and (optionally) the file at once
        rec.spawn(connect=False)
        sinks = [rr.GrpcSink()] + ([rr.FileSink(str(path))] if path is not None else [])
        rec.set_sinks(*sinks, default_blueprint=default_blueprint() if blueprint else None)
    else:
        rec.save(str(path), default_blueprint=default_blueprint() if blueprint else None)
    return rec
