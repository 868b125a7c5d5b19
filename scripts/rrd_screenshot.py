"""Screenshot of a recording as the viewer opens it, headless: the PNG for the README (docs/demo.png).

    .venv/bin/vertiplan demo --seed 0                      # writes demo.rrd
    .venv/bin/python scripts/rrd_screenshot.py demo.rrd docs/demo.png

Needs a Vulkan driver: a GPU's, or Mesa's software one, lavapipe (Debian: ``apt-get install
mesa-vulkan-drivers``). Spawns ``rerun --headless`` on a free port, opens the file, waits until it has
loaded (the viewer fetches a file's chunks as it needs them) and ``--wait`` seconds more (its playback
reaches the steps the recording opens on and loops there), then saves the screenshot, scaled to
``--width`` and quantised to 256 colours (a few hundred kB). It prints where the cursor sits
(timeline, time, the timeline's range) and any view's errors.

``rerun --headless --screenshot-to shot.png demo.rrd`` takes its shot 10 frames after start, before a
file of this size has loaded on a software renderer: only the static data is drawn then (the map, and
the robot at the origin, its pose not yet loaded), the cursor at step 0.
"""

from __future__ import annotations

import argparse
import socket
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import rerun as rr
from PIL import Image


def free_port() -> int:
    """A TCP port nobody listens on now (the viewer's gRPC server; 9876 may be another viewer's)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def loaded_state(viewer: rr.Viewer, timeout: float = 60.0) -> Any:
    """The viewer's state once nothing is loading and the recording's timelines are known."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        state = viewer.get_state()
        if not state.loading and state.recordings and state.recordings[0].timelines:
            return state
        time.sleep(0.5)
    raise TimeoutError(f"the viewer did not load the recording within {timeout:.0f} s")


def screenshot(rrd: Path, png: Path, size: str = "1280x720", width: int = 1600, wait: float = 5.0) -> None:
    """Write ``png``: the viewer (window ``size`` in points, 2 px a point) on ``rrd``, ``wait`` s after
    it loaded, ``width`` px wide."""
    rerun_bin = Path(sys.executable).with_name("rerun")  # the viewer of the SDK that wrote the file
    viewer = rr.Viewer.spawn(
        headless=True,
        port=free_port(),
        hide_welcome_screen=True,
        executable_path=str(rerun_bin),
        extra_args=["--renderer", "vulkan", "--window-size", size],
    )
    try:
        viewer.open(str(rrd.resolve()))
        loaded_state(viewer)
        time.sleep(wait)  # chunks fetched on demand, and the playback into the opening loop
        state = viewer.get_state()
        for rec in state.recordings:
            ranges = {t.name: (t.start, t.end) for t in rec.timelines}
            print(f"cursor: {rec.current_timeline} = {rec.current_time}, timelines {ranges}")
        for view in state.views:
            for report in view.reports:
                print(f"view {view.name!r}: {report.severity}: {report.summary}")
        with tempfile.TemporaryDirectory() as tmp:
            raw = Path(tmp) / "raw.png"
            viewer.save_screenshot(str(raw))
            img = Image.open(raw).convert("RGB")
    finally:
        viewer.quit()
    img = img.resize((width, round(img.height * width / img.width)), Image.Resampling.LANCZOS)
    small = img.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    small.save(png, optimize=True)
    print(f"wrote {png} ({img.width}x{img.height}, {png.stat().st_size / 1e3:.0f} kB)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("rrd", type=Path)
    ap.add_argument("png", type=Path)
    ap.add_argument("--size", default="1280x720", help="viewer window, points (default 1280x720)")
    ap.add_argument("--width", type=int, default=1600, help="PNG width in pixels (default 1600)")
    ap.add_argument("--wait", type=float, default=5.0, help="seconds after loading (default 5)")
    args = ap.parse_args(argv)
    screenshot(args.rrd, args.png, args.size, args.width, args.wait)
    return 0


if __name__ == "__main__":
    sys.exit(main())
