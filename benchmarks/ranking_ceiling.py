"""How well can ANY model rank MPPI's samples? MuJoCo against itself from a slightly wrong state.

    .venv/bin/python benchmarks/ranking_ceiling.py --branched data/branched_heldout

The ranking metric (benchmarks/ranking.py) scores a model by how it orders K samples at a state the
way MuJoCo does. A learned model never has MuJoCo's exact state: it sees 2 s of poses, actions and
patches, not the contact forces, wheel spins or sub-millimetre settling of the chassis. Here the
"model" is MuJoCo itself, rolled out from the dataset state's physics state with the chassis free
joint perturbed by Gaussian noise (position ``sigma_p`` m on x, y, z; linear velocity ``sigma_v``
m/s; angular velocity ``sigma_w`` rad/s), everything else (terrain, wheels, solver warm start)
exact. Level ``exact`` (no noise) must score 1.0 everywhere: it checks the harness. The other
levels are what a perfect model gets with a state estimate that good: a ceiling for the metric's
targets, not a model to ship.

``--terrain``: the other half of what a model does not know exactly, the ground. MuJoCo from the
exact state on the map Gaussian-blurred by ``sigma`` m (:data:`TERRAIN_LEVELS`; the latent cell's
coarse patch samples every ~4 cm): how much terrain detail the ranking needs. The chassis is lifted
by the largest rise of the blurred map under its 0.6 m x 0.4 m neighbourhood, so no tyre starts
inside the ground (it drops a few mm instead).

Writes ``benchmarks/results/ranking_ceiling{,_terrain}.{json,md}`` (rows as benchmarks/ranking.py's).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.ranking import _mujoco, aggregate, held_out_parser, per_state_rows, state_metrics  # noqa: E402
from vertiplan.costs import CostFunction, default_costs  # noqa: E402
from vertiplan.data.branched import load_branched, scoring  # noqa: E402
from vertiplan.sim.simulator import STATE_SPEC, Simulator  # noqa: E402
from vertiplan.types import ElevationMap  # noqa: E402

LEVELS = {
    "exact": (0.0, 0.0, 0.0),
    "1mm": (0.001, 0.01, 0.02),
    "5mm": (0.005, 0.03, 0.05),
    "1cm": (0.01, 0.05, 0.1),
}
"""name -> (sigma_p m, sigma_v m/s, sigma_w rad/s) of the chassis free joint's noise."""

TERRAIN_LEVELS = {"exact": 0.0, "blur 1cm": 0.01, "blur 2cm": 0.02, "blur 4cm": 0.04}
"""name -> sigma (m) of the Gaussian blur of the map MuJoCo rolls out on."""


def blurred(m: ElevationMap, sigma: float) -> ElevationMap:
    """``m`` with its heights Gaussian-blurred by ``sigma`` m (edges extended); ``m`` when 0."""
    from scipy.ndimage import gaussian_filter

    if sigma == 0.0:
        return m
    if not np.isfinite(m.heights).all():
        raise ValueError("blurred: the map has unknown (NaN) cells")
    return dataclasses.replace(m, heights=gaussian_filter(m.heights, sigma / m.resolution, mode="nearest"))


def lifted(sim: Simulator, s: np.ndarray, exact: ElevationMap, blur: ElevationMap) -> np.ndarray:
    """``s`` with the chassis raised by the largest rise of ``blur`` over ``exact`` within 0.3 m x
    0.2 m of it (so no tyre starts inside the blurred ground)."""
    if blur is exact:
        return s
    d = mujoco.MjData(sim.model)
    mujoco.mj_setState(sim.model, d, s, STATE_SPEC)
    x, y = d.qpos[0:2]
    res, (ox, oy) = exact.resolution, exact.origin
    i0, i1 = (int(np.clip((v - ox) / res, 0, exact.heights.shape[0])) for v in (x - 0.3, x + 0.3))
    j0, j1 = (int(np.clip((v - oy) / res, 0, exact.heights.shape[1])) for v in (y - 0.2, y + 0.2))
    rise = blur.heights[i0 : i1 + 1, j0 : j1 + 1] - exact.heights[i0 : i1 + 1, j0 : j1 + 1]
    d.qpos[2] += max(0.0, float(rise.max())) if rise.size else 0.0
    out = np.empty_like(s)
    mujoco.mj_getState(sim.model, d, out, STATE_SPEC)
    return out


def perturbed(sim: Simulator, s: np.ndarray, sig: tuple[float, float, float], rng) -> np.ndarray:
    """``s`` (an mjSTATE_INTEGRATION vector) with the chassis free joint's position (qpos[0:3]) and
    velocity (qvel[0:6]) perturbed by N(0, sigma); the rest unchanged."""
    sp, sv, sw = sig
    if sp == sv == sw == 0.0:
        return s
    d = mujoco.MjData(sim.model)
    mujoco.mj_setState(sim.model, d, s, STATE_SPEC)
    d.qpos[0:3] += rng.normal(0.0, sp, 3)
    d.qvel[0:3] += rng.normal(0.0, sv, 3)
    d.qvel[3:6] += rng.normal(0.0, sw, 3)
    out = np.empty_like(s)
    mujoco.mj_getState(sim.model, d, out, STATE_SPEC)
    return out


def _per_state(ds, max_states: int | None, seed: int, desc: str, rollouts) -> list[dict[str, Any]]:
    """Per-state metrics of the poses ``rollouts(b, H)`` gives (name -> (K, H, 6) world poses) at each
    state ``b`` (the same states as benchmarks/ranking.py picks)."""
    from tqdm import tqdm

    costs = CostFunction(default_costs())
    H = ds.H
    order = np.random.default_rng(seed).permutation(len(ds))
    per_state = []
    for i in tqdm(sorted(order[: max_states or len(ds)].tolist()), desc=desc, unit="state", file=sys.stderr):
        b = ds[i]
        sc = scoring(b, ds.robot)
        mj = _mujoco(costs, sc, b, H)
        models = {n: state_metrics(costs, sc, b, sc.local(P), mj, H) for n, P in rollouts(b, H).items()}
        per_state.append(
            {"index": i, "category": b.category, "kind": b.terrain["kind"], "mj": mj, "models": models}
        )
    return per_state


def _per_terrain(make):
    """``sims(b)``: ``make(b)`` for ``b``'s terrain, built once per terrain (states come grouped by
    episode, so one terrain's simulators are kept at a time)."""
    cache: dict[str, Any] = {}

    def sims(b) -> Any:
        key = repr(b.terrain)
        if key not in cache:
            cache.clear()
            cache[key] = make(b)
        return cache[key]

    return sims


def evaluate(ds, levels: dict[str, tuple[float, float, float]], max_states: int | None, seed: int):
    """Per-state metrics of every noise level of the state."""
    rng = np.random.default_rng(seed)
    sims = _per_terrain(lambda b: Simulator(b.map, robot=ds.robot, seed=0, n_threads=1))

    def rollouts(b, H: int) -> dict[str, np.ndarray]:
        sim = sims(b)
        return {n: sim.rollout(b.actions[:, :H], perturbed(sim, b.state.sim_state, sig, rng))
                for n, sig in levels.items()}  # fmt: skip

    return _per_state(ds, max_states, seed, "ceiling", rollouts)


def evaluate_terrain(ds, levels: dict[str, float], max_states: int | None, seed: int):
    """Per-state metrics of MuJoCo from the exact state on every blurred map of ``levels``."""

    def make(b) -> dict[str, tuple[Simulator, ElevationMap]]:
        maps = {n: blurred(b.map, sigma) for n, sigma in levels.items()}
        return {n: (Simulator(m, robot=ds.robot, seed=0, n_threads=1), m) for n, m in maps.items()}

    sims = _per_terrain(make)

    def rollouts(b, H: int) -> dict[str, np.ndarray]:
        return {n: sim.rollout(b.actions[:, :H], lifted(sim, b.state.sim_state, b.map, m))
                for n, (sim, m) in sims(b).items()}  # fmt: skip

    return _per_state(ds, max_states, seed, "terrain ceiling", rollouts)


NOTES = {
    False: "MuJoCo as the model, rolled out from the dataset state with the chassis free joint perturbed "
    "(sigma_p on position, sigma_v / sigma_w on linear / angular velocity); `exact` must be 1.0. "
    "{n} states of {digest}, K={K}, H={H}; the same states and costs as models_ranking. A perfect "
    "model with a state estimate that good scores these numbers.",
    True: "MuJoCo as the model from the exact state, on the map Gaussian-blurred by sigma (the chassis "
    "lifted by the blurred map's largest rise around it); `exact` must be 1.0. {n} states of {digest}, "
    "K={K}, H={H}, the shared v2 costs. What a perfect dynamics model gets when it knows the ground "
    "only that well.",
}


def main(argv: list[str] | None = None) -> None:
    from benchmarks._common import write_results

    ap = held_out_parser(__doc__.splitlines()[0])
    ap.add_argument("--terrain", action="store_true", help="blur the map instead of perturbing the state")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    ds = load_branched(a.branched)
    t0 = time.perf_counter()
    levels: dict[str, Any] = TERRAIN_LEVELS if a.terrain else LEVELS
    per_state = (evaluate_terrain if a.terrain else evaluate)(ds, levels, a.max_states, a.seed)
    rows = aggregate(per_state, list(levels))
    for r in rows:
        r["level"] = r.pop("model")
        if a.terrain:
            r["blur_sigma_m"] = levels[r["level"]]
        else:
            r["sigma_p_m"], r["sigma_v_mps"], r["sigma_w_radps"] = levels[r["level"]]
    meta = {
        "datasets": a.branched,
        "dataset_digest": ds.digest,
        "K": ds.K,
        "H": ds.H,
        "states": len(per_state),
        "seed": a.seed,
        "levels": levels,
        "wall_s": round(time.perf_counter() - t0, 1),
        "per_state": per_state_rows(per_state, levels),
    }
    notes = NOTES[a.terrain].format(n=len(per_state), digest=ds.digest, K=ds.K, H=ds.H)
    stem, title = (
        ("ranking_ceiling_terrain", "Ranking ceiling: MuJoCo on a blurred map")
        if a.terrain
        else ("ranking_ceiling", "Ranking ceiling: MuJoCo from a perturbed state")
    )
    write_results(stem, rows, title, meta=meta, notes=notes, out_dir=a.out_dir)


if __name__ == "__main__":
    main()
