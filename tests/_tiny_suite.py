"""A tiny closed-loop suite on flat ground (fast episodes), shared by the suite and bench CLI tests."""

from __future__ import annotations

from pathlib import Path

from vertiplan import bench_suite as bs


def tiny_suite(tmp_path: Path, n: int = 3) -> Path:
    """n short tasks on 2 x 1.2 m flat ground at 2 cm (fast episodes)."""
    tasks = [
        bs.Task(
            id=f"flat/{i:02d}",
            level="flat",
            generator="flat",
            params={"length": 2.4, "width": 1.2},
            seed=i,
            start=(0.4, 0.6, 0.0),
            goal=(1.2 + 0.2 * i, 0.6 + 0.1 * i),
            max_time=4.0,
        )
        for i in range(n)
    ]
    path = tmp_path / "suite.json"
    bs.save_suite(bs.Suite("test-v0", ["flat"], tasks), path)
    return path
