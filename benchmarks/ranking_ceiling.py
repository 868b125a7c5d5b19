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

Writes ``benchmarks/results/ranking_ceiling.{json,md}`` (rows as benchmarks/ranking.py's).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.ranking import METRICS, _mujoco, aggregate, held_out_parser, state_metrics  # noqa: E402
from vertiplan.costs import CostFunction, default_costs  # noqa: E402
from vertiplan.data.branched import load_branched, scoring  # noqa: E402
from vertiplan.sim.simulator import STATE_SPEC, Simulator  # noqa: E402

LEVELS = {
    "exact": (0.0, 0.0, 0.0),
    "1mm": (0.001, 0.01, 0.02),
    "5mm": (0.005, 0.03, 0.05),
    "1cm": (0.01, 0.05, 0.1),
}
"""name -> (sigma_p m, sigma_v m/s, sigma_w rad/s) of the chassis free joint's noise."""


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


def evaluate(ds, levels: dict[str, tuple[float, float, float]], max_states: int | None, seed: int):
    """Per-state metrics of every noise level (the same states as benchmarks/ranking.py picks)."""
    from tqdm import tqdm

    costs = CostFunction(default_costs())
    H = ds.H
    order = np.random.default_rng(seed).permutation(len(ds))
    idx = sorted(order[: max_states or len(ds)].tolist())
    rng = np.random.default_rng(seed)
    sims: dict[int, Simulator] = {}
    per_state = []
    for i in tqdm(idx, desc="ceiling", unit="state", file=sys.stderr):
        b = ds[i]
        sc = scoring(b, ds.robot)
        mj = _mujoco(costs, sc, b, H)
        sim = sims.get(id(b.map)) or Simulator(b.map, robot=ds.robot, seed=0, n_threads=1)
        sims = {id(b.map): sim}  # one terrain at a time: states come grouped by episode
        rec: dict[str, Any] = {"index": i, "category": b.category, "kind": b.terrain["kind"], "mj": mj}
        rec["models"] = {}
        for name, sig in levels.items():
            s = perturbed(sim, b.state.sim_state, sig, rng)
            P = sim.rollout(b.actions[:, :H], s)
            rec["models"][name] = state_metrics(costs, sc, b, sc.local(P), mj, H)
        per_state.append(rec)
    return per_state


def main(argv: list[str] | None = None) -> None:
    from benchmarks._common import write_results

    a = held_out_parser(__doc__.splitlines()[0]).parse_args(argv)
    torch.set_num_threads(1)
    ds = load_branched(a.branched)
    t0 = time.perf_counter()
    per_state = evaluate(ds, LEVELS, a.max_states, a.seed)
    rows = aggregate(per_state, list(LEVELS))
    for r in rows:
        r["level"] = r.pop("model")
        r["sigma_p_m"], r["sigma_v_mps"], r["sigma_w_radps"] = LEVELS[r["level"]]
    meta = {
        "datasets": a.branched,
        "dataset_digest": ds.digest,
        "K": ds.K,
        "H": ds.H,
        "states": len(per_state),
        "seed": a.seed,
        "levels": LEVELS,
        "wall_s": round(time.perf_counter() - t0, 1),
        "per_state": [
            {
                "index": r["index"],
                "category": r["category"],
                **{n: {k: r["models"][n][k] for k in METRICS} for n in LEVELS},
            }
            for r in per_state
        ],
    }
    notes = (
        "MuJoCo as the model, rolled out from the dataset state with the chassis free joint perturbed "
        "(sigma_p on position, sigma_v / sigma_w on linear / angular velocity); `exact` must be 1.0. "
        f"{len(per_state)} states of {ds.digest}, K={ds.K}, H={ds.H}; the same states and costs as "
        "models_ranking. A perfect model with a state estimate that good scores these numbers."
    )
    write_results("ranking_ceiling", rows, "Ranking ceiling: MuJoCo from a perturbed state", meta=meta,
                  notes=notes, out_dir=a.out_dir)  # fmt: skip


if __name__ == "__main__":
    main()
