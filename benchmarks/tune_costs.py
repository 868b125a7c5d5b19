"""Offline cost tuning with the oracle as the model (issue 19 item 3), on training terrains only.

    .venv/bin/python benchmarks/tune_costs.py --train data/branched_train \\
        --heldout data/branched_heldout --trials 300 --seed 0

The rollouts are fixed: at each state of a TRAIN branched dataset (:mod:`vertiplan.data.branched`)
the MuJoCo rollouts of the K samples MPPI drew are what the oracle model predicts. A candidate
weight set w scores them with ``CostFunction(default_costs(**w))`` (the context an MPPI solve
builds), and the objective is the outcome of MPPI's choice under those costs as MuJoCo says it went,
continuation included:

    value_k  = failure_penalty * [rollover / stuck / off_map in the horizon or the continuation]
               + cost_to_go(pose at the end, or just before the failure) / ref_speed   (seconds)
    regret_k = value_k - min_j value_j
    objective = mean over states of  sum_k softmax(-(cost_k + control_k) / lambda) * regret_k

(``cost_to_go`` is the route-aware :func:`vertiplan.traversability.cost_to_go` on the map's
traversability grid; lambda, the control term and sigma are ``MPPISettings()``'s.) Also reported: the
top-1 regret (the cheapest sample's regret) and the Spearman correlation of cost and value.

Search: each term of ``default_costs()`` (read at run time: the term set may change) gets a log2
multiplier in [-log2(range), log2(range)] around its default weight (default range 8: x1/8 .. x8),
searched by optuna's TPESampler(seed) (the ``tune`` extra), or ``--sampler random`` (a seeded
uniform search, no extra needed). Trial 0 is the default weights. A trial is cost evaluation only:
the terms' unweighted values are computed once per state, and a weight set is a matrix product
(checked against the full CostFunction at the start). The search fits the train states except a
seeded quarter of the train terrains (``--val-fraction``), on which the best trial is chosen; the
objective on held-out states is reported for the default and the chosen weights. Writes
``benchmarks/results/cost_tuning.{json,md}`` (best weights, trial history, dataset digests, seeds).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch  # noqa: E402

from benchmarks._common import log, write_results  # noqa: E402
from vertiplan.costs import INFEASIBLE_COST, CostFunction, default_costs  # noqa: E402
from vertiplan.data.branched import BranchedDataset, load_branched, mppi_weights, scoring  # noqa: E402
from vertiplan.planning import MPPISettings  # noqa: E402
from vertiplan.types import DT  # noqa: E402

FAILURE_PENALTY = 20.0
"""Seconds a failure costs (an episode lost is worth far more than the 2.5 s rolled out)."""


def default_weights() -> dict[str, float]:
    """Term name -> default weight, read from ``default_costs()`` now (not hard-coded)."""
    return {t.name: float(t.weight) for t in default_costs()}


class StateTable:
    """One state, precomputed: per-term unweighted costs ``raw`` (T, K) on MuJoCo's rollouts, the
    weight-independent infeasibility penalty ``fixed`` (K,), the clamped perturbations and nominal
    (for MPPI's control term), the true ``value`` (K,) in seconds, the state's category."""

    def __init__(self, b: Any, robot: Any, names: list[str], penalty: float, ref_speed: float) -> None:
        sc = scoring(b, robot)
        H = b.U.shape[0]
        poses = torch.as_tensor(sc.local(b.poses)[:, :H], dtype=torch.float32)
        unit = CostFunction(default_costs(**{n: 1.0 for n in names}))
        with torch.inference_mode():
            res = unit(poses, sc.actions[:, :H], sc.ctx)
        bad = {n: res.reasons.get(n, torch.zeros_like(res.infeasible)).double().numpy() for n in names}
        self.raw = np.stack([res.terms[n].double().numpy() - INFEASIBLE_COST * bad[n] for n in names])
        self.fixed = INFEASIBLE_COST * (
            sum(bad.values()) + res.reasons.get("non_finite", 0 * res.infeasible).double().numpy()
        )
        self.eps_c = b.actions[:, :H] - b.U[None]
        self.U = b.U
        self.value = true_value(b, penalty, ref_speed)
        self.regret = self.value - self.value.min()
        self.category = b.category
        self.terrain_seed = int(b.terrain["seed"])  # one terrain = one episode: the validation unit
        self._check = (sc, poses, b)

    def total(self, w: np.ndarray) -> np.ndarray:
        """(K,) total cost under the weight vector ``w`` (T,) (the CostFunction's sum, term by term)."""
        return w @ self.raw + self.fixed

    def verify(self, names: list[str], w: np.ndarray) -> float:
        """Largest relative difference between :meth:`total` and the full CostFunction at ``w``."""
        sc, poses, b = self._check
        full = CostFunction(default_costs(**dict(zip(names, map(float, w)))))
        with torch.inference_mode():
            ref = full(poses, sc.actions[: poses.shape[0], : poses.shape[1]], sc.ctx).total.double().numpy()
        return float(np.max(np.abs(ref - self.total(w)) / (1.0 + np.abs(ref))))


_CTG: dict[tuple[str, float, float], tuple[Any, np.ndarray]] = {}


def true_value(b: Any, penalty: float, ref_speed: float) -> np.ndarray:
    """(K,) seconds: failure penalty + route-aware cost-to-go / ref_speed from where the sample ended
    (the pose before its failure, if any) -- what MuJoCo says each sample led to; a sample at the goal
    before any failure: (step at the goal - T) * DT (<= 0, earlier is better)."""
    from vertiplan.data.branched import map_digest
    from vertiplan.traversability import cost_to_go, traversability_map

    key = (map_digest(b.map), b.goal.x, b.goal.y)
    if key not in _CTG:
        if len(_CTG) > 32:
            _CTG.clear()
        tm = traversability_map(b.map)
        _CTG[key] = (tm, cost_to_go(tm, (b.goal.x, b.goal.y)))
    tm, ctg = _CTG[key]
    T = b.poses.shape[1]
    failed = b.failure != 0
    last = np.where(failed, np.maximum(b.fail_step - 2, -1), T - 1)  # index of the pose before failure
    xy = np.where(
        (last >= 0)[:, None], b.poses[np.arange(len(last)), np.maximum(last, 0), :2], b.state.pose[:2]
    )
    i, j, on = tm.cell(xy)
    i, j = np.clip(np.asarray(i), 0, ctg.shape[0] - 1), np.clip(np.asarray(j), 0, ctg.shape[1] - 1)
    c = np.where(np.asarray(on), ctg[i, j], ctg.max())
    value = penalty * failed + c / ref_speed
    # reaching the goal first is success, whatever follows (driving on past a goal near the map's end
    # and off it is no failure of the task): the time it got there relative to the rollout's end (<= 0)
    d = np.hypot(b.poses[..., 0] - b.goal.x, b.poses[..., 1] - b.goal.y)
    hit = d <= b.goal.tolerance
    g = np.where(hit.any(1), hit.argmax(1) + 1, T + 1)  # 1-based first step at the goal
    first = (g <= T) & (~failed | (g < b.fail_step))
    return np.where(first, (g - T) * DT, value)


def evaluate(tables: list[StateTable], w: np.ndarray, settings: MPPISettings) -> dict[str, float]:
    """Objective (mean MPPI-weighted regret, s), top-1 regret (s), mean Spearman(cost, value) of ``w``."""
    from scipy.stats import spearmanr

    obj, top1, rho = [], [], []
    for t in tables:
        c = t.total(w)
        wts = mppi_weights(c, t.eps_c, t.U, settings)
        obj.append(float(wts @ t.regret))
        top1.append(float(t.regret[int(np.argmin(c))]))
        if np.ptp(c) > 1e-12 and np.ptp(t.value) > 1e-12:
            rho.append(float(spearmanr(c, t.value).statistic))
    return {
        "objective_s": float(np.mean(obj)) if obj else math.nan,
        "top1_regret_s": float(np.mean(top1)) if top1 else math.nan,
        "spearman": float(np.mean(rho)) if rho else math.nan,
    }


def build_tables(ds: BranchedDataset, names: list[str], penalty: float, ref_speed: float) -> list[StateTable]:
    return [StateTable(ds[i], ds.robot, names, penalty, ref_speed) for i in range(len(ds))]


def tune(
    train: list[StateTable],
    names: list[str],
    defaults: np.ndarray,
    *,
    trials: int,
    seed: int,
    sampler: str,
    weight_range: float,
    settings: MPPISettings,
    val: list[StateTable] | None = None,
) -> list[dict[str, Any]]:
    """The trial history: [{trial, multipliers (log2), weights, objective_s, ...}], trial 0 = defaults.
    The sampler minimises the objective on ``train``; with ``val`` each trial's objective on those
    states is recorded too (``val_objective_s``), for choosing among trials without fitting to it."""
    span = math.log2(weight_range)
    tunable = [k for k, n in enumerate(names) if defaults[k] > 0]  # x multiplier on 0 stays 0
    history: list[dict[str, Any]] = []

    def record(logm: np.ndarray) -> float:
        w = defaults * np.exp2(logm)
        r = evaluate(train, w, settings)
        v = {f"val_{k}": x for k, x in evaluate(val, w, settings).items()} if val else {}
        history.append(
            {
                "trial": len(history),
                "log2_multipliers": {names[k]: round(float(logm[k]), 5) for k in tunable},
                "weights": {n: float(v) for n, v in zip(names, w)},
                **r,
                **v,
            }
        )
        return r["objective_s"]

    if sampler == "tpe":
        try:
            import optuna
        except ImportError as e:
            raise ValueError(
                "--sampler tpe needs optuna: pip install 'vertiplan[tune]' (or --sampler random)"
            ) from e
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        study = optuna.create_study(direction="minimize", sampler=optuna.samplers.TPESampler(seed=seed))
        study.enqueue_trial({names[k]: 0.0 for k in tunable})

        def objective(trial: Any) -> float:
            logm = np.zeros(len(names))
            for k in tunable:
                logm[k] = trial.suggest_float(names[k], -span, span)
            return record(logm)

        study.optimize(objective, n_trials=trials, show_progress_bar=False)
    elif sampler == "random":
        rng = np.random.default_rng(seed)
        record(np.zeros(len(names)))
        for _ in range(trials - 1):
            logm = np.zeros(len(names))
            logm[tunable] = rng.uniform(-span, span, len(tunable))
            record(logm)
    else:
        raise ValueError(f"sampler must be 'tpe' or 'random', got {sampler!r}")
    return history


def run(
    train_paths: list[Path],
    heldout_paths: list[Path] | None,
    *,
    trials: int = 300,
    seed: int = 0,
    sampler: str = "tpe",
    weight_range: float = 8.0,
    penalty: float = FAILURE_PENALTY,
    ref_speed: float | None = None,
    out_dir: Path | None = None,
    val_fraction: float = 0.25,
) -> dict[str, Any]:
    """Tune on ``train_paths``, report on ``heldout_paths``; write cost_tuning.{json,md}.

    ``val_fraction`` of the train terrains (seeded, whole episodes) are kept out of the search: the
    best trial is the one with the lowest objective on them (the search fits the rest), so the
    chosen weights are not simply the ones that fit the search states best. 0 = choose on the fit."""
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    if not weight_range > 1.0:
        raise ValueError(f"weight range must be > 1 (a multiplier span x1/r .. xr), got {weight_range}")
    torch.manual_seed(seed)
    t0 = time.perf_counter()
    ds_train = load_branched(train_paths)
    splits = {m["config"]["split"] for m in ds_train.meta}
    if splits != {"train"}:
        raise ValueError(f"tune on training terrains only: {train_paths} hold split(s) {sorted(splits)}")
    # each held-out folder loaded on its own: their K may differ (the objective is per state)
    held_ds = [load_branched(p) for p in heldout_paths or []]
    for p, d in zip(heldout_paths or [], held_ds):
        if {m["config"]["split"] for m in d.meta} != {"heldout"}:
            raise ValueError(f"--heldout {p} is not a held-out split")
    defaults_d = default_weights()
    names = list(defaults_d)
    defaults = np.array([defaults_d[n] for n in names])
    v_ref = float(ref_speed if ref_speed is not None else 0.5 * ds_train.robot.max_speed)
    settings = MPPISettings()
    log(f"tables: {len(ds_train)} train states, {sum(map(len, held_ds))} held-out")
    train = build_tables(ds_train, names, penalty, v_ref)
    held_parts = [build_tables(d, names, penalty, v_ref) for d in held_ds]
    held = [t for part in held_parts for t in part]
    rng = np.random.default_rng(seed)
    check = max(t.verify(names, defaults * np.exp2(rng.uniform(-3, 3, len(names)))) for t in train[:3])
    if check > 1e-4:  # a term that is not weight * clamp(raw) (a new kind of term): refuse, loudly
        raise ValueError(f"the cost set is not linear in its weights (relative difference {check:.2g})")
    t_tables = time.perf_counter() - t0
    t1 = time.perf_counter()
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val fraction must be in [0, 1), got {val_fraction}")
    terrains = sorted({t.terrain_seed for t in train})
    n_val = int(round(val_fraction * len(terrains)))
    if val_fraction > 0 and len(terrains) >= 2:
        n_val = min(max(n_val, 1), len(terrains) - 1)
    else:
        n_val = 0
    val_set = set(np.random.default_rng([seed, 1]).permutation(terrains)[:n_val].tolist())
    fit = [t for t in train if t.terrain_seed not in val_set]
    val = [t for t in train if t.terrain_seed in val_set]
    history = tune(
        fit, names, defaults, trials=trials, seed=seed, sampler=sampler, weight_range=weight_range,
        settings=settings, val=val,
    )  # fmt: skip
    t_search = time.perf_counter() - t1
    key = "val_objective_s" if val else "objective_s"
    best = min(history, key=lambda h: h[key])
    w_best = np.array([best["weights"][n] for n in names])
    rows = []
    for label, w in (("default", defaults), ("best", w_best)):
        groups = [("train", train), ("train_fit", fit), ("train_val", val), ("heldout", held)]
        if len(held_parts) > 1:
            groups += [(f"heldout:{Path(p).name}", part) for p, part in zip(heldout_paths, held_parts)]
        for split, tabs in groups:
            if not tabs:
                continue
            for cat in ("all", "moving_rocks", "rest_flat"):
                sub = [t for t in tabs if cat == "all" or t.category == cat]
                if sub:
                    rows.append({"weights": label, "split": split, "category": cat, "states": len(sub),
                                 **evaluate(sub, w, settings)})  # fmt: skip
    meta = {
        "best_weights": best["weights"],
        "default_weights": defaults_d,
        "best_trial": best["trial"],
        "chosen_by": key,
        "val_fraction": val_fraction,
        "val_terrain_seeds": sorted(val_set),
        "fit_states": len(fit),
        "val_states": len(val),
        "trials": trials,
        "sampler": sampler,
        "seed": seed,
        "optuna": _version("optuna") if sampler == "tpe" else None,
        "weight_range": weight_range,
        "failure_penalty_s": penalty,
        "ref_speed_m_s": v_ref,
        "temperature": settings.temperature,
        "train": {"datasets": [str(p) for p in train_paths], "digest": ds_train.digest, "states": len(train),
                  "seeds": [m["terrain_seed_range"] for m in ds_train.meta]},
        "heldout": [
            {"dataset": str(p), "digest": d.digest, "states": len(d), "K": d.K,
             "seeds": [m["terrain_seed_range"] for m in d.meta]}
            for p, d in zip(heldout_paths or [], held_ds)
        ],
        "simulator": ds_train.meta[0]["simulator"],
        "seconds": {"tables": round(t_tables, 1), "search": round(t_search, 1),
                    "per_trial_ms": round(1000 * t_search / trials, 2)},
        "history": history,
    }  # fmt: skip
    notes = (
        "Cost weights tuned with MuJoCo as the model on the train branched states (K samples MPPI drew, "
        "rolled out over H + C). objective_s = mean over states of the MPPI-weighted regret (s) of the "
        f"true value (failure penalty {penalty:g} s + route cost-to-go / {v_ref:g} m/s); top1_regret_s "
        "= regret of the cheapest sample; spearman = mean rank correlation of cost and value. "
        f"Search: {sampler}, {trials} trials, seed {seed}, "
        f"multipliers x1/{weight_range:g}..x{weight_range:g}."
        f"\n\nBest weights (trial {best['trial']}): "
        + ", ".join(f"{n} {best['weights'][n]:.4g} (default {defaults_d[n]:g})" for n in names)
    )
    paths = write_results("cost_tuning", rows, "Offline cost tuning (oracle model)", meta=meta, notes=notes,
                          out_dir=out_dir)  # fmt: skip
    return {"paths": paths, "rows": rows, "best": best, "meta": meta}


def _version(pkg: str) -> str | None:
    from vertiplan.machine import installed_version

    return installed_version(pkg)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--train", type=Path, nargs="+", required=True, help="TRAIN branched dataset folder(s)")
    p.add_argument(
        "--heldout", type=Path, nargs="+", help="held-out branched dataset folder(s) (report only)"
    )
    p.add_argument("--trials", type=int, default=300)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sampler", choices=("tpe", "random"), default="tpe")
    p.add_argument("--range", type=float, default=8.0, help="multiplier span around each default: x1/r..xr")
    p.add_argument("--failure-penalty", type=float, default=FAILURE_PENALTY, help="seconds per failure")
    p.add_argument(
        "--ref-speed", type=float, help="m/s turning cost-to-go into seconds (default max_speed/2)"
    )
    p.add_argument(
        "--val-fraction",
        type=float,
        default=0.25,
        help="train terrains kept out of the search to choose the best",
    )
    p.add_argument("--out", type=Path, help="results folder (default benchmarks/results)")
    a = p.parse_args(argv)
    try:
        r = run(
            a.train, a.heldout, trials=a.trials, seed=a.seed, sampler=a.sampler, weight_range=a.range,
            penalty=a.failure_penalty, ref_speed=a.ref_speed, out_dir=a.out, val_fraction=a.val_fraction,
        )  # fmt: skip
    except ValueError as e:
        print(f"tune_costs.py: error: {e}", file=sys.stderr)
        return 2
    best = r["best"]
    print("best weights: " + ", ".join(f"{k}={v:.4g}" for k, v in best["weights"].items()))
    for row in r["rows"]:
        if row["category"] == "all":
            print(
                f"{row['weights']:>7} {row['split']:>9} ({row['states']} states): "
                f"objective {row['objective_s']:.3f} s, "
                f"top-1 regret {row['top1_regret_s']:.3f} s, spearman {row['spearman']:.3f}"
            )
    print(f"-> {r['paths']['json']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
