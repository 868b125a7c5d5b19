"""A failure-probability head on the latent VertiCoder, against thresholds on its predicted angles.

    nice -n 10 .venv/bin/python benchmarks/failure_head.py \\
        --train data/branched_train data/branched_train_s1 data/branched_train_s2 \\
        --heldout data/branched_heldout data/branched_heldout_s1 --seed 0

Issue 21 item 3. The latent VertiCoder ranks MPPI's samples by tilt badly inside the rocks (max-tilt
Spearman ~0.21, rollover recall 0 by the simulator's rule on its predicted angles). Here the
question is whether a small head that reads what the model computes anyway -- the context token ctx
(once per plan) and the latent cell's hidden states h_1..h_H along each sample -- predicts
P(rollover within H + C) better than the model's angles do.

Data: branched datasets (:mod:`vertiplan.data.branched`): at states kinematic MPPI visited, its K
samples rolled out by MuJoCo over H + C steps; the label of a sample is MuJoCo's first failure being
a rollover (code 1) within H + C, the label the ranking benchmark uses (a sample that left the map
first is a negative). Stuck has ~4 positives in all training data: no stuck head.

Features per (state, sample), from ``LatentDynamics.rollout_latent`` on the H actions MPPI sees
(what a cost term has at plan time): ``ctx_actions`` = ctx (128), the actions (H x 2), the state's
roll / pitch / speed; ``full`` = those plus the hidden states' mean and last (2 x 256) and the
predicted per-step |roll|, |pitch| and worst tilt share z. Heads: L2 logistic regression, or an
MLP (one hidden layer of 64, dropout), both an ensemble of 3 seeds, plain BCE (no class weight, so the
probability stays calibrated: it replaces a probability in the cost). Configuration (features x head
x weight decay) chosen by 5-fold cross-validation over TRAINING episodes (grouped: states of one
episode never straddle folds), by average precision; the chosen one is refit on all training states
and evaluated ONCE on the held-out sets.

Risk scores compared on held-out states: ``head``; (a) ``threshold``: the simulator's rollover rule
(:func:`vertiplan.data.branched.failure_labels`) on the model's predicted poses (0 / 1); (b)
``tip_risk_model``: the v2 rollover term's ``TIP_RISK`` of the model's worst predicted tilt; (b')
``tilt_model``: that worst tilt share itself (no ties below 16 deg); (c) ``tip_risk_mujoco``:
``TIP_RISK`` of MuJoCo's own worst tilt over H (an upper reference: the truth's angles).

Metrics: pooled ROC-AUC and average precision over samples; per-state Spearman of the risk vs the
outcome (over states whose samples do not all share one outcome; a risk constant over such a state
counts as 0, no ranking); and the planning metric: the v2 total cost of the model's poses with the
rollover term's price (20 s x probability) taken from the risk, against MuJoCo's v2 cost (as in
``benchmarks/ranking.py``) and against MuJoCo's REALISED cost (its rollover price 20 s x the
H + C outcome): mean per-state cost Spearman and top-8 overlap. The past-60-deg infeasibility of
the rollover term stays as it is. 95 % CIs from 1000 bootstrap resamples of STATES (samples of a
state are correlated), also for the paired difference head - (b).

Decision rule (fixed before the held-out run): the head is worth a model piece when, on held-out
``all`` states, the bootstrap CI of head - (b) excludes 0 upwards for BOTH average precision and the
per-state risk Spearman, and the realised-cost top-8 overlap does not get worse (CI of the
difference not wholly below 0). Writes ``benchmarks/results/failure_head.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.stats import rankdata, spearmanr
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks._common import write_results  # noqa: E402
from vertiplan.costs import CostFunction, TipRiskCost, default_costs  # noqa: E402
from vertiplan.costs.base import INFEASIBLE_COST  # noqa: E402
from vertiplan.data.branched import CATEGORIES, failure_labels, load_branched, scoring  # noqa: E402
from vertiplan.models import load_dynamics  # noqa: E402

ROLLOVER = 1
TOP = 8
FOLDS = 5
ENSEMBLE = 3
STEPS = 300
BOOT = 1000
FEATURE_SETS = ("ctx_actions", "full")
GRID = [
    {"features": f, "head": h, "weight_decay": wd}
    for f in FEATURE_SETS
    for h in ("logistic", "mlp")
    for wd in (1e-3, 1e-2)
]
"""The configurations cross-validated on training states (8)."""
SCORES = ("head", "threshold", "tip_risk_model", "tilt_model", "tip_risk_mujoco")


# ------------------------------------------------------------------------------------ features
def state_record(b: Any, dyn: Any, costs: CostFunction, tip: TipRiskCost, robot: Any) -> dict[str, Any]:
    """Everything one state contributes: features (K, F) of both sets, the label y (K,) bool, the
    baseline risks, and the cost parts the planning metric recombines (v2 costs, seconds)."""
    sc = scoring(b, robot)
    H = b.U.shape[0]  # the horizon MPPI sees; the continuation is only in the labels
    acts = sc.actions[:, :H]
    poses, ctx, hid = dyn.rollout_latent(sc.state, acts, sc.map)
    p = poses.double().numpy()
    mj = sc.local(b.poses)[:, :H]
    z_m, z_j = _tilt_share(p, tip), _tilt_share(mj, tip)
    code, _ = failure_labels(p, b.actions[:, :H], sc.state.poses, sc.state.actions, sc.map.bounds)
    K = p.shape[0]
    st = sc.state
    state_f = np.array([st.pose[3], st.pose[4], float(np.hypot(*np.asarray(st.velocity)[:2]))])
    base = np.concatenate(
        [np.broadcast_to(ctx.numpy(), (K, ctx.shape[0])), acts.reshape(K, -1).numpy(),
         np.broadcast_to(state_f, (K, 3))], 1,
    )  # fmt: skip
    pred = np.concatenate([np.abs(p[..., 3]), np.abs(p[..., 4]), z_m[:, None]], 1)
    full = np.concatenate([base, hid.mean(1).numpy(), hid[:, -1].numpy(), pred], 1)
    with torch.inference_mode():
        cm = costs(poses, acts, sc.ctx)
        cj = costs(torch.as_tensor(mj, dtype=torch.float32), acts, sc.ctx)
    return {
        "features": {"ctx_actions": base.astype(np.float32), "full": full.astype(np.float32)},
        "y": b.failure == ROLLOVER,
        "category": b.category,
        "episode": (b.terrain["seed"], b.episode),
        "threshold": (code == ROLLOVER).astype(np.float64),
        "tilt_model": z_m,
        "tip_risk_model": tip.probability(torch.as_tensor(z_m)).numpy(),
        "tip_risk_mujoco": tip.probability(torch.as_tensor(z_j)).numpy(),
        "model_cost": _without_rollover(cm),
        "mujoco_cost": cj.total.double().numpy(),
        "mujoco_cost_wo": _without_rollover(cj)[0],
        "weight": float(next(t.weight for t in costs.terms if t.name == "rollover")),
    }


def _tilt_share(poses: np.ndarray, tip: TipRiskCost) -> np.ndarray:
    """(K,) worst tilt share z over the horizon, as :class:`TipRiskCost` computes it."""
    return np.maximum(np.abs(poses[..., 3]) / tip.tip[0], np.abs(poses[..., 4]) / tip.tip[1]).max(-1)


def _without_rollover(res: Any) -> tuple[np.ndarray, np.ndarray]:
    """(total without the rollover term's price, the rollover term's infeasibility penalty), (K,) s:
    the price is what a risk score replaces; the past-60-deg rejection stays."""
    bad = res.reasons.get("rollover")
    pen = INFEASIBLE_COST * bad.double().numpy() if bad is not None else np.zeros(res.total.shape[0])
    rest = (res.total.double() - res.terms["rollover"].double()).numpy()
    return rest, pen


def extract(paths: list[str], dyn: Any, model: str, cache: Path | None = None) -> list[dict[str, Any]]:
    """:func:`state_record` of every state of the branched datasets ``paths`` (each loaded on its own:
    their K may differ). With ``cache`` (a folder) the records of a dataset are kept in
    ``<cache>/<model>_<dataset digest>.npz`` and read back from there on the next run."""
    costs, tip = CostFunction(default_costs()), TipRiskCost()
    out = []
    for path in paths:
        ds = load_branched(path)
        f = cache / f"{model}_{ds.digest}.npz" if cache is not None else None
        if f is not None and f.is_file():
            recs = load_records(f)
        else:
            recs = [state_record(ds[i], dyn, costs, tip, ds.robot) for i in range(len(ds))]
            if f is not None:
                save_records(f, recs)
        for r in recs:
            r["dataset"] = path
        out.extend(recs)
        print(f"  {path}: {len(ds)} states", file=sys.stderr)
    return out


def save_records(path: Path, recs: list[dict[str, Any]]) -> None:
    """Records as one npz (no pickle): key ``<i>/<field>[/<sub>]``, tuples as arrays."""
    flat: dict[str, np.ndarray] = {}
    for i, r in enumerate(recs):
        for k, v in r.items():
            if isinstance(v, dict):
                flat.update({f"{i}/{k}/{n}": np.asarray(a) for n, a in v.items()})
            elif isinstance(v, tuple) and k == "model_cost":
                flat[f"{i}/{k}/rest"], flat[f"{i}/{k}/pen"] = v
            else:
                flat[f"{i}/{k}"] = np.asarray(v)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **flat)


def load_records(path: Path) -> list[dict[str, Any]]:
    """The records :func:`save_records` wrote."""
    recs: dict[int, dict[str, Any]] = {}
    with np.load(path, allow_pickle=False) as z:
        for key in z.files:
            i, k, *sub = key.split("/")
            r = recs.setdefault(int(i), {})
            if sub:
                r.setdefault(k, {})[sub[0]] = z[key]
            else:
                r[k] = z[key]
    out = []
    for i in sorted(recs):
        r = recs[i]
        r["model_cost"] = (r["model_cost"]["rest"], r["model_cost"]["pen"])
        r["category"], r["weight"] = str(r["category"]), float(r["weight"])
        r["episode"] = tuple(int(v) for v in r["episode"])
        out.append(r)
    return out


# ------------------------------------------------------------------------------------ heads
class Head(nn.Module):
    """Standardised features (B, F) -> rollover logit (B,): logistic (``hidden`` = 0) or one hidden
    layer MLP with dropout. ``mean`` / ``std`` (F,) buffers: the training features' statistics."""

    def __init__(self, n_in: int, hidden: int = 0, dropout: float = 0.2) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(n_in))
        self.register_buffer("std", torch.ones(n_in))
        if hidden:
            self.net = nn.Sequential(
                nn.Linear(n_in, hidden), nn.ReLU(), nn.Dropout(dropout), nn.Linear(hidden, 1)
            )
        else:
            self.net = nn.Sequential(nn.Linear(n_in, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net((x - self.mean) / self.std)[:, 0]


def fit_head(X: np.ndarray, y: np.ndarray, cfg: dict[str, Any], seed: int, steps: int = STEPS) -> Head:
    """One head trained full-batch (Adam, lr 1e-2, ``steps`` steps) on BCE + ``weight_decay`` x the
    squared norm of the weight matrices (not the biases), features X (N, F) float32, labels y (N,)
    bool; seeded (``torch.manual_seed(seed)``), so the same data and seed give the same head."""
    torch.manual_seed(seed)
    Xt, yt = torch.as_tensor(X), torch.as_tensor(y, dtype=torch.float32)
    head = Head(X.shape[1], hidden=64 if cfg["head"] == "mlp" else 0)
    head.mean.copy_(Xt.mean(0))
    head.std.copy_(Xt.std(0).clamp_min(1e-3))  # ctx / hidden units that never vary stay finite
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    mats = [p for p in head.parameters() if p.ndim == 2]
    # start at the base rate with a zero output layer (the logistic optimum's start: no random
    # weight on ~700 features to unlearn); the first steps then learn ranking, not the class balance
    with torch.no_grad():
        rate = float(yt.mean().clamp(1e-3, 1 - 1e-3))
        head.net[-1].weight.zero_()
        head.net[-1].bias.fill_(math.log(rate / (1 - rate)))
    loss_fn = nn.BCEWithLogitsLoss()
    head.train()
    for _ in range(steps):
        opt.zero_grad()
        loss = loss_fn(head(Xt), yt) + cfg["weight_decay"] * sum((m * m).sum() for m in mats)
        loss.backward()
        opt.step()
    return head.eval()


def predict(heads: list[Head], X: np.ndarray) -> np.ndarray:
    """(N,) mean probability of an ensemble of heads."""
    with torch.inference_mode():
        return np.mean([torch.sigmoid(h(torch.as_tensor(X))).double().numpy() for h in heads], 0)


def fit_ensemble(recs: list[dict[str, Any]], cfg: dict[str, Any], seed: int, n: int = ENSEMBLE) -> list[Head]:
    """``n`` heads (seeds ``100 seed + e``) on the samples of states ``recs``."""
    X = np.concatenate([r["features"][cfg["features"]] for r in recs])
    y = np.concatenate([r["y"] for r in recs])
    return [fit_head(X, y, cfg, seed * 100 + e) for e in range(n)]


def cross_validate(recs: list[dict[str, Any]], seed: int) -> list[dict[str, Any]]:
    """Grouped K-fold over training episodes: per configuration of :data:`GRID`, the pooled AUC /
    average precision and mean per-state Spearman of the out-of-fold predictions."""
    eps = sorted({r["episode"] for r in recs})
    perm = np.random.default_rng(seed).permutation(len(eps))
    fold_of = {eps[j]: int(n % FOLDS) for n, j in enumerate(perm)}
    rows = []
    for cfg in GRID:
        oof = [None] * len(recs)
        for f in range(FOLDS):
            tr = [r for r in recs if fold_of[r["episode"]] != f]
            heads = fit_ensemble(tr, cfg, seed, n=1)  # one head per fold: CV ranks configurations
            for i, r in enumerate(recs):
                if fold_of[r["episode"]] == f:
                    oof[i] = predict(heads, r["features"][cfg["features"]])
        y = np.concatenate([r["y"] for r in recs])
        s = np.concatenate(oof)
        sp = np.array([_state_spearman(o, r["y"]) for o, r in zip(oof, recs)], dtype=np.float64)
        rows.append({**cfg, "cv_auc": auc(s, y), "cv_ap": average_precision(s, y),
                     "cv_state_spearman": float(np.nanmean(sp))})  # fmt: skip
        print(f"  cv {cfg}: AP {rows[-1]['cv_ap']:.3f} AUC {rows[-1]['cv_auc']:.3f}", file=sys.stderr)
    return rows


# ------------------------------------------------------------------------------------ metrics
def auc(s: np.ndarray, y: np.ndarray) -> float:
    """ROC-AUC (Mann-Whitney with average ranks: ties count half); NaN with one class only."""
    n1 = int(y.sum())
    n0 = y.size - n1
    if n1 == 0 or n0 == 0:
        return math.nan
    r = rankdata(s)
    return float((r[y].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def average_precision(s: np.ndarray, y: np.ndarray) -> float:
    """Average precision, sum over distinct thresholds of (recall step) x precision (tied scores
    enter together, so a 0 / 1 score is not credited an order it does not have)."""
    if not y.any():
        return math.nan
    order = np.argsort(-s, kind="stable")
    s, y = s[order], y[order]
    last = np.r_[np.flatnonzero(np.diff(s) != 0), s.size - 1]  # end of each tie group
    tp = np.cumsum(y)[last]
    prec = tp / (last + 1)
    rec = tp / y.sum()
    return float(np.sum(np.diff(np.r_[0.0, rec]) * prec))


def _state_spearman(s: np.ndarray, y: np.ndarray) -> float:
    """Spearman of a risk vs the 0 / 1 outcome at one state; NaN when the outcome is constant
    (nothing to rank), 0 when the risk is (no ranking given)."""
    if y.all() or not y.any():
        return math.nan
    if np.ptp(s) <= 1e-12:
        return 0.0
    return float(spearmanr(s, y).statistic)


def _cost_rank(cost: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(Spearman, top-8 overlap) of a model cost vs a truth cost at one state."""
    sp = (
        float(spearmanr(cost, truth).statistic)
        if np.ptp(cost) > 1e-12 and np.ptp(truth) > 1e-12
        else math.nan
    )
    n = min(TOP, cost.size)
    top = set(np.argsort(cost, kind="stable")[:n]) & set(np.argsort(truth, kind="stable")[:n])
    return sp, len(top) / n


def per_state(rec: dict[str, Any], risks: dict[str, np.ndarray]) -> dict[str, float]:
    """Per-state metrics of every risk score: risk Spearman vs the outcome, and cost Spearman /
    top-8 overlap of the v2 cost with that risk as the rollover price, vs MuJoCo's v2 cost and vs
    its realised cost."""
    w, (rest, pen) = rec["weight"], rec["model_cost"]
    realised = rec["mujoco_cost_wo"] + w * rec["y"]
    out: dict[str, float] = {}
    for name, r in risks.items():
        out[f"{name}/risk_spearman"] = _state_spearman(r, rec["y"])
        if name == "tilt_model":  # a tilt share, not a probability: no price in seconds
            continue
        cost = rest + w * np.clip(r, 0.0, 1.0) + pen
        for truth, tag in ((rec["mujoco_cost"], "v2"), (realised, "realised")):
            out[f"{name}/cost_spearman_{tag}"], out[f"{name}/top8_{tag}"] = _cost_rank(cost, truth)
    return out


def pooled(
    recs: list[dict[str, Any]], risks: list[dict[str, np.ndarray]], idx: np.ndarray
) -> dict[str, float]:
    """Pooled AUC / AP over the samples of states ``idx`` (with repeats, a bootstrap resample)."""
    y = np.concatenate([recs[i]["y"] for i in idx])
    out = {}
    for name in risks[0]:
        s = np.concatenate([risks[i][name] for i in idx])
        out[f"{name}/auc"], out[f"{name}/ap"] = auc(s, y), average_precision(s, y)
    return out


def summarise(
    recs: list[dict[str, Any]], risks: list[dict[str, np.ndarray]], idx: np.ndarray, seed: int
) -> dict[str, tuple[float, float, float]]:
    """metric -> (value, CI low, CI high) over states ``idx``: 95 % percentile bootstrap over states,
    also for ``<metric>/diff_vs_tip_risk_model`` (head - (b), paired on the same resamples)."""
    ps = [per_state(recs[i], risks[i]) for i in idx]
    keys = list(ps[0])
    M = np.array([[p[k] for k in keys] for p in ps], dtype=np.float64)  # (S, metrics)

    def stats(sel: np.ndarray) -> dict[str, float]:
        d = dict(zip(keys, np.nanmean(M[sel], 0)))
        d.update(pooled(recs, risks, idx[sel]))
        for k in [k for k in d if k.startswith("head/")]:
            d[k.replace("head/", "diff/")] = d[k] - d[k.replace("head/", "tip_risk_model/")]
        return d

    point = stats(np.arange(idx.size))
    rng = np.random.default_rng(seed)
    boots = [stats(rng.integers(0, idx.size, idx.size)) for _ in range(BOOT)]
    out = {}
    for k, v in point.items():
        b = np.array([d[k] for d in boots], dtype=np.float64)
        b = b[np.isfinite(b)]
        lo, hi = np.percentile(b, [2.5, 97.5]) if b.size else (math.nan, math.nan)
        out[k] = (float(v), float(lo), float(hi))
    return out


def calibration(
    recs: list[dict[str, Any]], risks: list[dict[str, np.ndarray]]
) -> dict[str, dict[str, float]]:
    """Per probability score (descriptive, no CI): mean risk vs the observed rollover rate, log-loss
    (risk clipped to [1e-4, 1 - 1e-4]) and the mean within-state standard deviation of the price it
    puts in the cost (rollover weight x risk, s): how much the term moves a state's ranking."""
    y = np.concatenate([r["y"] for r in recs])
    out = {}
    for name in risks[0]:
        if name == "tilt_model":
            continue
        s = np.clip(np.concatenate([r[name] for r in risks]), 1e-4, 1 - 1e-4)
        spread = np.mean([rec["weight"] * np.std(np.clip(r[name], 0, 1)) for rec, r in zip(recs, risks)])
        out[name] = {
            "mean_risk": float(s.mean()),
            "rollover_rate": float(y.mean()),
            "log_loss": float(-(y * np.log(s) + (~y) * np.log(1 - s)).mean()),
            "price_std_within_state_s": float(spread),
        }
    return out


# ------------------------------------------------------------------------------------ report
def rows_of(summary: dict[str, dict[str, tuple[float, float, float]]]) -> list[dict[str, Any]]:
    """One row per (category, score): every metric as 'value [lo, hi]'."""
    rows = []
    for cat, s in summary.items():
        for name in (*SCORES, "diff"):
            row: dict[str, Any] = {"category": cat, "score": name}
            for k, (v, lo, hi) in s.items():
                if k.startswith(name + "/"):
                    row[k.split("/", 1)[1]] = f"{v:.3f} [{lo:.3f}, {hi:.3f}]"
            rows.append(row)
    return rows


def decide(s: dict[str, tuple[float, float, float]]) -> tuple[bool, str]:
    """The pre-registered decision rule (module docstring) on the held-out ``all`` summary."""
    ap_up, sp_up = s["diff/ap"][1] > 0, s["diff/risk_spearman"][1] > 0
    top_ok = s["diff/top8_realised"][2] >= 0
    ok = ap_up and sp_up and top_ok
    why = (
        f"head - TIP_RISK(model tilt): AP {_fmt(s['diff/ap'])}, per-state risk Spearman "
        f"{_fmt(s['diff/risk_spearman'])}, realised-cost top-8 {_fmt(s['diff/top8_realised'])}"
    )
    return ok, why


def _fmt(t: tuple[float, float, float]) -> str:
    return f"{t[0]:+.3f} [{t[1]:+.3f}, {t[2]:+.3f}]"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--train", nargs="+", required=True, help="branched datasets of TRAINING terrains")
    ap.add_argument("--heldout", nargs="+", required=True, help="branched datasets of held-out terrains")
    ap.add_argument("--model", default="verticoder-latent")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out-dir", default=None)
    ap.add_argument("--cache", default=None, help="folder caching the extracted features per dataset")
    ap.add_argument("--cv-only", action="store_true", help="stop after cross-validation (no held-out)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    dyn = load_dynamics(args.model)
    cache = Path(args.cache) if args.cache else None
    _check_splits(args.train, "train")
    train = extract(args.train, dyn, args.model, cache)
    cv = cross_validate(train, args.seed)
    best = max(cv, key=lambda r: r["cv_ap"])
    cfg = {k: best[k] for k in ("features", "head", "weight_decay")}
    print(f"chosen by CV: {cfg}", file=sys.stderr)
    if args.cv_only:
        return {"cv": cv, "chosen": cfg}
    _check_splits(args.heldout, "heldout")
    heads = fit_ensemble(train, cfg, args.seed)
    held = extract(args.heldout, dyn, args.model, cache)
    risks = [{"head": predict(heads, r["features"][cfg["features"]]), **{k: r[k] for k in SCORES[1:]}}
             for r in held]  # fmt: skip
    summary = {}
    for cat in ("all", *CATEGORIES):
        idx = np.array([i for i, r in enumerate(held) if cat == "all" or r["category"] == cat])
        summary[cat] = summarise(held, risks, idx, args.seed)
    ok, why = decide(summary["all"])
    calib = calibration(held, risks)
    return _write(args, train, held, cv, cfg, summary, ok, why, calib, time.perf_counter() - t0)


def _check_splits(paths: list[str], split: str) -> None:
    """ValueError when a dataset is not of ``split`` (never train on held-out terrains)."""
    for p in paths:
        got = json.loads((Path(p) / "meta.json").read_text())["config"]["split"]
        if got != split:
            raise ValueError(f"{p} is a {got!r} dataset; --{split} takes {split!r} datasets only")


def _counts(recs: list[dict[str, Any]]) -> dict[str, int]:
    y = [r["y"] for r in recs]
    return {
        "states": len(recs),
        "samples": int(sum(v.size for v in y)),
        "rollovers": int(sum(v.sum() for v in y)),
        "states_with_rollover": int(sum(bool(v.any()) for v in y)),
    }


def _write(args, train, held, cv, cfg, summary, ok, why, calib, wall) -> dict[str, Any]:
    """Write the results (JSON + markdown) and print the decision."""
    meta = {
        "train": args.train, "heldout": args.heldout, "model": args.model, "seed": args.seed,
        "train_counts": _counts(train), "heldout_counts": _counts(held),
        "heldout_categories": {c: sum(r["category"] == c for r in held) for c in CATEGORIES},
        "cv": cv, "chosen": cfg, "ensemble": ENSEMBLE, "folds": FOLDS, "bootstrap": BOOT,
        "summary": {c: {k: list(v) for k, v in s.items()} for c, s in summary.items()},
        "decision": {"head_ranks_better": ok, "why": why}, "calibration": calib, "wall_s": round(wall, 1),
    }  # fmt: skip
    tc, hc = meta["train_counts"], meta["heldout_counts"]
    verdict = "the head ranks better" if ok else "the head does NOT clearly rank better"
    notes = (
        f"Latent VertiCoder failure head (issue 21 item 3). Trained on {tc['states']} training-terrain "
        f"states ({tc['samples']} samples, {tc['rollovers']} rollovers within H + C); chosen by grouped "
        f"5-fold CV on them: {cfg}. Evaluated once on {hc['states']} held-out states ({hc['samples']} "
        f"samples, {hc['rollovers']} rollovers). Scores: head; threshold = the simulator's rollover rule "
        "on the model's predicted poses; tip_risk_model = v2 TIP_RISK of the model's worst predicted "
        "tilt; tilt_model = that tilt share itself (risk ranking only: it is no probability, so no cost "
        "rows); tip_risk_mujoco = TIP_RISK of MuJoCo's tilt over H (upper reference); diff = head - "
        "tip_risk_model (paired). auc / ap pooled over samples; risk_spearman per state vs the H + C "
        "outcome; cost_spearman / top8: the v2 cost with that risk as the rollover price vs MuJoCo's v2 "
        "cost (`_v2`) or its realised cost (rollover priced by the outcome, `_realised`). Value [95 % CI, "
        f"bootstrap over states]. Decision: {verdict} ({why}). Calibration on held-out (mean risk / "
        "observed rate / log-loss / within-state std of the price, s): "
        + "; ".join(
            f"{k} {v['mean_risk']:.3f} / {v['rollover_rate']:.3f} / {v['log_loss']:.3f} / "
            f"{v['price_std_within_state_s']:.2f}"
            for k, v in calib.items()
        )
        + "."
    )
    paths = write_results("failure_head", rows_of(summary), "Failure-probability head vs predicted-angle "
                          "thresholds (held-out)", meta=meta, notes=notes, out_dir=args.out_dir)  # fmt: skip
    print(Path(paths["md"]).read_text())
    return {"paths": paths, "summary": summary, "decision": ok, "chosen": cfg}


if __name__ == "__main__":
    main()
