"""Planning-aware model metric: how every model ranks the samples MPPI draws, against MuJoCo.

The ``ranking`` section of ``benchmarks/models.py`` (issue 21 item 1)::

    .venv/bin/python benchmarks/models.py --sections ranking --branched data/branched_heldout

The held-out sets (terrain seeds 950000+ / 951000+, disjoint from training and the suite)::

    vertiplan collect --branched --policy kinematic-mppi --states 60 --K 64 --H 15 --C 10 --stride 5 \
        --per-episode 8 --split heldout --seed 0 --out data/branched_heldout
    vertiplan collect --branched --policy kinematic-mppi --states 120 --K 32 --H 15 --C 10 --stride 5 \
        --per-episode 8 --split heldout --seed 1 --out data/branched_heldout_s1

(their digests depend on the planner's costs and on the CPU's feature set: the kinematic planner picks
the visited states; the results name the digest they were measured on).

On a held-out branched dataset (:mod:`vertiplan.data.branched`: the K sequences kinematic MPPI drew
at states it visited, rolled out by MuJoCo), every model rolls out the SAME samples from the same
state over the horizon H MPPI sees, and per model and state category (``moving_rocks`` / ``rest_flat``
/ ``all``) we report, as means over states:

- Spearman / Kendall rank correlation with MuJoCo of (a) the total MPPI cost (the shared
  ``CostFunction(default_costs())`` on the model's poses vs on MuJoCo's, the context an MPPI solve
  builds), (b) progress toward the goal (straight-line distance gained by the end of the horizon),
  (c) max tilt (max over the horizon of max(|roll|, |pitch|));
- top-8 overlap: the share of MuJoCo's 8 cheapest samples among the model's 8 cheapest;
- MPPI-update agreement: cosine and magnitude ratio of the MPPI update (softmax(-cost / lambda)
  weighted mean of the clamped perturbations, control term included, lambda =
  ``MPPISettings().temperature``) under the model's costs vs under MuJoCo's;
- precision / recall (pooled over samples) of rollover and stuck predicted from the model's H-step
  rollout by the simulator's own rules (:func:`vertiplan.data.branched.failure_labels`) against
  MuJoCo's labels over the horizon and the continuation (what happens just after what MPPI sees);
  ``rollover_tilt45_*``: rollover predicted by a looser threshold, max tilt > 45 deg.

A state whose MuJoCo values are all equal (e.g. every sample at rest) has no ranking: it is left out
of that correlation's mean (``n_states`` counts the states used for the cost correlation).
Writes ``benchmarks/results/models_ranking.{json,md}``.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vertiplan.costs import CostFunction, default_costs
from vertiplan.data.branched import (
    CATEGORIES,
    BranchedDataset,
    failure_labels,
    load_branched,
    mppi_weights,
    scoring,
)
from vertiplan.planning import MPPISettings

MODELS = ("verticoder", "verticoder-latent", "tal", "wmvct", "e2e", "kinematic")
TOP = 8
TILT_ALARM_DEG = 45.0
"""A looser rollover prediction: the model's max tilt over the horizon beyond this (deg)."""
BASELINE = {
    "note": "issue 21, previous session, smooth random sequences, moving inside rocks",
    "progress_spearman": (0.55, 0.69),
    "tilt_spearman": {"tal": -0.09, "verticoder-latent": 0.31, "e2e": 0.40},
    "top8_overlap": (0.25, 0.46),
}


def held_out_parser(description: str) -> argparse.ArgumentParser:
    """The command line of a script scored on held-out branched states (benchmarks/ranking_ceiling.py,
    ranking_decomposition.py): ``--branched`` folders, ``--max-states``, ``--seed``, ``--out-dir``."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--branched", nargs="+", required=True, help="held-out branched dataset folder(s)")
    ap.add_argument("--max-states", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out-dir", default=None)
    return ap


def load_models(names: Sequence[str], device: str = "cpu") -> dict[str, Any]:
    """name -> Dynamics: shipped weights (``vp.models.load_default``), ``kinematic`` the non-learned
    :class:`~vertiplan.models.kinematic.KinematicDynamics`; ``LABEL=STEM`` a checkpoint (e.g. a
    training run's ``RUN/model``) of the model kind LABEL starts with (``verticoder-latent-b=...``).
    A model that cannot load is a ValueError."""
    import vertiplan as vp
    from vertiplan.models.kinematic import KinematicDynamics

    out = {}
    for n in names:
        label, _, stem = n.partition("=")
        if label == "kinematic":
            out[label] = KinematicDynamics(device=device)
            continue
        kinds = [k for k in vp.models.list_defaults() if label == k or (stem and label.startswith(k))]
        if not kinds:
            raise ValueError(
                f"model {label!r} is none of {vp.models.list_defaults()} (nor LABEL=STEM of one)"
            )
        try:
            out[label] = vp.models.load_dynamics(max(kinds, key=len), stem or None, device=device)
        except (FileNotFoundError, OSError, ValueError) as e:
            raise ValueError(f"model {n!r} cannot be loaded: {e}") from e
    return out


def _rank(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(Spearman, Kendall tau-b) of a and b; NaN when either is constant (no ranking)."""
    from scipy.stats import kendalltau, spearmanr

    if np.ptp(a) <= 1e-12 or np.ptp(b) <= 1e-12:
        return math.nan, math.nan
    return float(spearmanr(a, b).statistic), float(kendalltau(a, b).statistic)


def _quantities(poses: np.ndarray, goal_xy: np.ndarray, pose0: np.ndarray) -> dict[str, np.ndarray]:
    """Per-sample progress (m toward the goal by the horizon's end) and max tilt (rad), poses (K, H, 6)."""
    d0 = float(np.hypot(*(pose0[:2] - goal_xy)))
    dH = np.hypot(*(poses[:, -1, :2] - goal_xy).T)
    tilt = np.nanmax(np.maximum(np.abs(poses[..., 3]), np.abs(poses[..., 4])), 1)
    return {"progress": np.nan_to_num(d0 - dH, nan=-1e3), "tilt": np.nan_to_num(tilt, nan=10.0)}


def per_state_rows(per_state: list[dict[str, Any]], names: Sequence[str]) -> list[dict[str, Any]]:
    """What a results file keeps of each state: index, category, terrain kind and every model's
    :data:`METRICS` (what benchmarks/ranking_paired.py pairs)."""
    return [
        {
            "index": r["index"],
            "category": r["category"],
            "kind": r["kind"],
            **{n: {k: r["models"][n][k] for k in METRICS} for n in names},
        }
        for r in per_state
    ]


def state_metrics(
    costs: CostFunction, sc: Any, b: Any, model_poses: np.ndarray, mj: dict[str, Any], H: int
) -> dict[str, Any]:
    """Every metric of one model at one state. ``model_poses`` (K, H, 6) local frame; ``mj`` MuJoCo's
    precomputed cost, quantities, update and labels at this state."""
    acts = sc.actions[:, :H]
    with torch.inference_mode():
        cost = costs(torch.as_tensor(model_poses, dtype=torch.float32), acts, sc.ctx).total.double().numpy()
    q = _quantities(model_poses, mj["goal_xy"], sc.state.pose)
    out: dict[str, Any] = {}
    out["cost_spearman"], out["cost_kendall"] = _rank(cost, mj["cost"])
    out["progress_spearman"], out["progress_kendall"] = _rank(q["progress"], mj["progress"])
    out["tilt_spearman"], out["tilt_kendall"] = _rank(q["tilt"], mj["tilt"])
    n = min(TOP, cost.shape[0])  # top-8 of K >= 8; all of a smaller K (tests)
    top_m = set(np.argsort(cost, kind="stable")[:n])
    top_j = set(np.argsort(mj["cost"], kind="stable")[:n])
    out["top8_overlap"] = len(top_m & top_j) / n
    w = mppi_weights(cost, mj["eps_c"], b.U)
    du = (w[:, None, None] * mj["eps_c"]).sum(0).ravel()
    dj = mj["update"]
    nm, nj = float(np.linalg.norm(du)), float(np.linalg.norm(dj))
    out["update_cosine"] = float(du @ dj / (nm * nj)) if nm > 1e-12 and nj > 1e-12 else math.nan
    out["update_ratio"] = nm / nj if nj > 1e-12 else math.nan
    code, _ = failure_labels(model_poses, b.actions[:, :H], sc.state.poses, sc.state.actions, sc.map.bounds)
    out["pred"] = code
    # a looser threshold too: a model that under-predicts tilt may still see the danger coming
    out["pred_tilt45"] = q["tilt"] > math.radians(TILT_ALARM_DEG)
    return out


def _mujoco(costs: CostFunction, sc: Any, b: Any, H: int) -> dict[str, Any]:
    mj_local = sc.local(b.poses)
    with torch.inference_mode():
        cost = costs(torch.as_tensor(mj_local[:, :H], dtype=torch.float32), sc.actions[:, :H], sc.ctx)
    cost = cost.total.double().numpy()
    goal_xy = np.array([sc.goal.x, sc.goal.y])
    eps_c = b.actions[:, :H] - b.U[None]
    w = mppi_weights(cost, eps_c, b.U)
    code_h, _ = failure_labels(
        mj_local[:, :H], b.actions[:, :H], sc.state.poses, sc.state.actions, sc.map.bounds
    )
    return {
        "cost": cost,
        "goal_xy": goal_xy,
        "eps_c": eps_c,
        "update": (w[:, None, None] * eps_c).sum(0).ravel(),
        "labels": b.failure,  # horizon + continuation
        "labels_h": code_h,
        **_quantities(mj_local[:, :H], goal_xy, sc.state.pose),
    }


def evaluate(
    ds: BranchedDataset,
    models: dict[str, Any],
    *,
    max_states: int | None = None,
    seed: int = 0,
    progress: bool = True,
) -> dict[str, Any]:
    """Per-state metrics of every model on ``ds`` (the first ``max_states`` of a seeded permutation,
    all by default) -> {"rows": aggregated rows, "per_state": ..., "seconds": per model}."""
    import sys

    from tqdm import tqdm

    costs = CostFunction(default_costs())
    H = ds.H
    order = np.random.default_rng(seed).permutation(len(ds))
    idx = sorted(order[: max_states or len(ds)].tolist())
    per_state: list[dict[str, Any]] = []
    seconds = {n: 0.0 for n in models}
    for i in tqdm(idx, desc="ranking", unit="state", disable=not progress, file=sys.stderr):
        b = ds[i]
        sc = scoring(b, ds.robot)
        mj = _mujoco(costs, sc, b, H)
        rec: dict[str, Any] = {
            "index": i,
            "category": b.category,
            "kind": b.terrain["kind"],
            "mj": mj,
            "models": {},
        }
        for name, dyn in models.items():
            t0 = time.perf_counter()
            with torch.inference_mode():
                p = dyn.rollout(sc.state, sc.actions[:, :H].to(dyn.device), sc.map)
            seconds[name] += time.perf_counter() - t0
            rec["models"][name] = state_metrics(costs, sc, b, p.double().cpu().numpy(), mj, H)
        per_state.append(rec)
    return {"rows": aggregate(per_state, list(models)), "per_state": per_state, "seconds": seconds}


METRICS = (
    "cost_spearman",
    "cost_kendall",
    "progress_spearman",
    "progress_kendall",
    "tilt_spearman",
    "tilt_kendall",
    "top8_overlap",
    "update_cosine",
    "update_ratio",
)


def _pr(pred: np.ndarray, true: np.ndarray) -> tuple[float, float, int]:
    tp = int((pred & true).sum())
    p, t = int(pred.sum()), int(true.sum())
    return (tp / p if p else math.nan), (tp / t if t else math.nan), t


def aggregate(per_state: list[dict[str, Any]], names: list[str]) -> list[dict[str, Any]]:
    """Rows (model x category): means over states of each metric (NaN states left out), median
    update ratio, pooled precision / recall of rollover (code 1) and stuck (code 2)."""
    rows = []
    for cat in (*CATEGORIES, "all"):
        recs = [r for r in per_state if cat == "all" or r["category"] == cat]
        if not recs:
            continue
        for n in names:
            row: dict[str, Any] = {"model": n, "category": cat, "n_states": 0}
            for k in METRICS:
                v = np.array([r["models"][n][k] for r in recs], dtype=np.float64)
                ok = np.isfinite(v)
                row[k] = (
                    float(np.median(v[ok]) if k == "update_ratio" else v[ok].mean()) if ok.any() else math.nan
                )
                if k == "cost_spearman":
                    row["n_states"] = int(ok.sum())
            pred = np.concatenate([r["models"][n]["pred"] for r in recs])
            for code, lab in ((1, "rollover"), (2, "stuck")):
                for key, suffix in (("labels", ""), ("labels_h", "_h")):
                    true = np.concatenate([r["mj"][key] for r in recs]) == code
                    pr, rc, npos = _pr(pred == code, true)
                    row[f"{lab}{suffix}_precision"], row[f"{lab}{suffix}_recall"] = pr, rc
                    row[f"{lab}{suffix}_n"] = npos
            alarm = np.concatenate([r["models"][n]["pred_tilt45"] for r in recs])
            true = np.concatenate([r["mj"]["labels"] for r in recs]) == 1
            row["rollover_tilt45_precision"], row["rollover_tilt45_recall"], _ = _pr(alarm, true)
            rows.append(row)
    return rows


def run_ranking(
    paths: Sequence[str | Path],
    names: Sequence[str] = MODELS,
    *,
    out_dir: str | Path | None = None,
    max_states: int | None = None,
    seed: int = 0,
    device: str = "cpu",
    progress: bool = True,
) -> dict[str, Any]:
    """Load the held-out branched dataset(s) ``paths``, evaluate ``names``, write
    ``models_ranking.{json,md}`` (:func:`benchmarks._common.write_results`). Returns the paths and rows."""
    from benchmarks._common import write_results

    ds = load_branched(list(paths))
    splits = {m["config"]["split"] for m in ds.meta}
    models = load_models(names, device)
    t0 = time.perf_counter()
    res = evaluate(ds, models, max_states=max_states, seed=seed, progress=progress)
    cats = {c: int(sum(r["category"] == c for r in res["per_state"])) for c in CATEGORIES}
    meta = {
        "datasets": [str(p) for p in paths],
        "dataset_digest": ds.digest,
        "splits": sorted(splits),
        "simulator": ds.meta[0]["simulator"],
        "K": ds.K,
        "H": ds.H,
        "C": ds.C,
        "top": TOP,
        "states": len(res["per_state"]),
        "categories": cats,
        "policy": ds.meta[0]["config"]["policy"],
        "seed": seed,
        "temperature": MPPISettings().temperature,
        "rollout_seconds": {k: round(v, 2) for k, v in res["seconds"].items()},
        "wall_s": round(time.perf_counter() - t0, 1),
        "baseline": BASELINE,
        "per_state": per_state_rows(res["per_state"], models),
    }
    warn = "" if splits == {"heldout"} else f" WARNING: dataset split(s) {sorted(splits)}, not held-out."
    notes = (
        f"{len(res['per_state'])} states ({', '.join(f'{k} {v}' for k, v in cats.items())}) of the branched "
        f"dataset {ds.digest} (policy {meta['policy']}, K={ds.K} samples drawn as its MPPI draws them, "
        f"H={ds.H}, continuation C={ds.C}); MuJoCo {ds.meta[0]['simulator']['mujoco']} is the truth. "
        "Rank correlations and overlap: means over states; update_ratio: median. Precision / recall "
        "pooled over samples: model H-step prediction vs MuJoCo over H + C (`_h`: over H only); `_n` = "
        "MuJoCo positives. Issue 21's baseline (smooth random sequences, moving in rocks): progress "
        "Spearman 0.55-0.69, max tilt -0.09 (TAL) to 0.40 (E2E), latent 0.31, top-8 overlap 25-46 %." + warn
    )
    paths_out = write_results(
        "models_ranking", res["rows"], "Planning-aware model ranking vs MuJoCo", meta=meta, notes=notes,
        out_dir=out_dir,
    )  # fmt: skip
    return {"paths": paths_out, "rows": res["rows"], "meta": meta}
