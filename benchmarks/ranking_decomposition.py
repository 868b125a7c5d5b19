"""Where is the ranking lost: in the path or in the attitude? Hybrids of MuJoCo's and the map's poses.

    .venv/bin/python benchmarks/ranking_decomposition.py --branched data/branched_heldout \\
        data/branched_heldout_s1

The ranking metric (benchmarks/ranking.py) scores a model by how it orders MPPI's K samples at a state
the way MuJoCo does. Every learned model ranks about like map kinematics inside the rocks
(ranking_within_state.md). A model's poses are a path (x, y, yaw) and an attitude on it (z, roll,
pitch); here the "models" are hybrids, scored with the same costs on the same states:

- ``mujoco``: MuJoCo's own poses (must score 1.0: checks the harness);
- ``mujoco path + map attitude``: MuJoCo's x, y, yaw, the chassis set on the map under its four wheels
  (:func:`vertiplan.terrain.attitude.attitude_xy`, as the kinematic model does) -- what the map's
  geometry gives with a perfect path;
- ``map path + mujoco attitude``: the kinematic model's x, y, yaw with MuJoCo's z, roll, pitch -- what a
  perfect attitude gives on the kinematic path;
- ``kinematic``: the kinematic model itself (both parts from the map), the reference.

Writes ``benchmarks/results/ranking_decomposition.{json,md}`` (rows as benchmarks/ranking.py's).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._common import write_results  # noqa: E402
from benchmarks.ranking import _mujoco, aggregate, held_out_parser, per_state_rows, state_metrics  # noqa: E402
from vertiplan.costs import CostFunction, default_costs  # noqa: E402
from vertiplan.data.branched import load_branched, scoring  # noqa: E402
from vertiplan.models.kinematic import KinematicDynamics  # noqa: E402
from vertiplan.terrain import MapGrid  # noqa: E402
from vertiplan.terrain.attitude import attitude_from_heights, attitude_xy  # noqa: E402
from vertiplan.terrain.grid import bilinear_local, local_xy  # noqa: E402

HYBRIDS = (
    "mujoco",
    "mujoco path + map attitude",
    "mujoco path + wheel-envelope attitude",
    "map path + mujoco attitude",
    "kinematic",
)


def wheel_envelope_attitude(
    grid: MapGrid, x: torch.Tensor, y: torch.Tensor, yaw: torch.Tensor, robot: Any, rest_height: float,
    n_along: int = 9, n_across: int = 3,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:  # fmt: skip
    """:func:`attitude_xy` with each wheel resting on the terrain's highest point under its tyre
    instead of the point below its axle: contact height = max over the tyre's footprint (along
    +-r, across +-width/2) of h(p) + sqrt(r^2 - d^2) - r, d the offset along the heading (the
    circle's lift over a bump ahead or behind)."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    r, hw = robot.wheel_radius, 0.5 * robot.wheel_width
    along = torch.linspace(-r, r, n_along, dtype=x.dtype)
    across = torch.linspace(-hw, hw, n_across, dtype=x.dtype)
    lift = torch.sqrt((r * r - along * along).clamp_min(0.0)) - r  # (n_along,)
    hl, ht = 0.5 * robot.wheelbase, 0.5 * robot.track
    heights = []
    for bx, by in ((hl, ht), (hl, -ht), (-hl, ht), (-hl, -ht)):
        da = (bx + along)[:, None]  # (n_along, 1) body-frame offsets of the samples
        dc = (by + across)[None, :]  # (1, n_across)
        ex = (c[..., None, None] * da - s[..., None, None] * dc) + x[..., None, None]
        ey = (s[..., None, None] * da + c[..., None, None] * dc) + y[..., None, None]
        h, _ = bilinear_local(grid, *local_xy(grid, ex.contiguous(), ey.contiguous()))
        heights.append((h + lift[:, None]).flatten(-2).amax(-1))
    return attitude_from_heights(torch.stack(heights), robot, rest_height)


def hybrid_poses(mj: np.ndarray, kin: np.ndarray, grid: MapGrid, robot: Any, rest_height: float) -> dict:
    """name -> (K, H, 6) local poses of every :data:`HYBRIDS` entry from MuJoCo's ``mj`` and the
    kinematic model's ``kin`` poses (K, H, 6; x y z roll pitch yaw) on ``grid`` (the local map)."""
    x, y, yaw = (torch.as_tensor(mj[..., i], dtype=torch.float32) for i in (0, 1, 5))
    z, roll, pitch = attitude_xy(grid, x, y, yaw, robot, rest_height)
    on_map = torch.stack([x, y, z, roll, pitch, yaw], -1).double().numpy()
    z, roll, pitch = wheel_envelope_attitude(grid, x, y, yaw, robot, rest_height)
    on_env = torch.stack([x, y, z, roll, pitch, yaw], -1).double().numpy()
    kin_mj = kin.copy()
    kin_mj[..., 2:5] = mj[..., 2:5]
    return dict(zip(HYBRIDS, (mj, on_map, on_env, kin_mj, kin)))


def evaluate(ds: Any, max_states: int | None, seed: int) -> list[dict[str, Any]]:
    """Per-state metrics of every hybrid (the same states as benchmarks/ranking.py picks)."""
    from tqdm import tqdm

    costs, H = CostFunction(default_costs()), ds.H
    kinematic = KinematicDynamics(robot=ds.robot)
    order = np.random.default_rng(seed).permutation(len(ds))
    per_state = []
    for i in tqdm(sorted(order[: max_states or len(ds)].tolist()), desc="hybrids", unit="state"):
        b = ds[i]
        sc = scoring(b, ds.robot)
        mj = _mujoco(costs, sc, b, H)
        with torch.inference_mode():
            kin = kinematic.rollout(sc.state, sc.actions[:, :H], sc.map).double().numpy()
        poses = hybrid_poses(sc.local(b.poses)[:, :H], kin, MapGrid.from_map(sc.map), ds.robot,
                             kinematic.rest_height)  # fmt: skip
        models = {n: state_metrics(costs, sc, b, p, mj, H) for n, p in poses.items()}
        per_state.append(
            {"index": i, "category": b.category, "kind": b.terrain["kind"], "mj": mj, "models": models}
        )
    return per_state


def main(argv: list[str] | None = None) -> None:
    a = held_out_parser(__doc__.splitlines()[0]).parse_args(argv)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    sets = [load_branched([p]) for p in a.branched]  # one at a time: their K may differ
    per_state = [s for ds in sets for s in evaluate(ds, a.max_states, a.seed)]
    rows = aggregate(per_state, list(HYBRIDS))
    meta = {
        "datasets": a.branched,
        "dataset_digest": [ds.digest for ds in sets],
        "K": [ds.K for ds in sets],
        "H": sets[0].H,
        "states": len(per_state),
        "seed": a.seed,
        "wall_s": round(time.perf_counter() - t0, 1),
        "per_state": per_state_rows(per_state, HYBRIDS),
    }
    notes = (
        f"Hybrid poses scored as models: MuJoCo's path with the map's attitude, the kinematic path with "
        f"MuJoCo's attitude; {len(per_state)} states of {meta['dataset_digest']}, K={meta['K']}, "
        f"H={meta['H']}, the shared v2 costs. `mujoco` must be 1.0."
    )
    write_results("ranking_decomposition", rows, "Ranking decomposition: path vs attitude", meta=meta,
                  notes=notes, out_dir=a.out_dir)  # fmt: skip


if __name__ == "__main__":
    main()
