"""The report: success with Wilson intervals, failure mix, exact McNemar pairs, winners, markdown."""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np

from vertiplan.bench.suite import FAILURES


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score 95 % interval of a binomial proportion k / n ((0, 1) when n = 0)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, c - h), min(1.0, c + h)


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value from the discordant counts b (A only) and c (B only)."""
    n = b + c
    if n == 0:
        return 1.0
    # import time: scipy.stats adds 0.6 s to `import vertiplan.bench_suite` (every benchmark's import)
    from scipy.stats import binom  # lazy: import time, only this test needs it

    return float(min(1.0, 2.0 * binom.cdf(min(b, c), n, 0.5)))


def row_name(r: dict[str, Any]) -> str:
    """The row a record belongs to: "pipeline config latency", e.g. "tal-mppi K32-H10 lockstep"."""
    lat = r["latency"] if r["latency"] == "lockstep" else f"real x{r['speedup']:g}"
    return f"{r['pipeline']} {r['config']} {lat}".replace("  ", " ").strip()


def on_common_tasks(records: list[dict[str, Any]], rows: Iterable[str]) -> list[dict[str, Any]]:
    """The records of ``rows`` on the (task, seed) episodes that every one of those rows ran."""
    rows = set(rows)
    mine = [r for r in records if row_name(r) in rows]
    have: dict[tuple, set[str]] = {}
    for r in mine:
        have.setdefault((r["task"], r["seed"]), set()).add(row_name(r))
    return [r for r in mine if have[(r["task"], r["seed"])] == rows]


def summarize(records: list[dict[str, Any]], certified: set[str] | None = None) -> dict[str, Any]:
    """Per (level, row) metrics and paired comparisons on certified tasks.

    A row is (pipeline, config, latency, speedup). ``certified``: task ids counted (None = all);
    records of other tasks are summarised apart under "uncertified".
    """

    row_of = row_name
    counted = [r for r in records if certified is None or r["task"] in certified]
    apart = [r for r in records if certified is not None and r["task"] not in certified]
    table: dict[str, dict[str, dict]] = {}
    for r in counted:
        table.setdefault(r["level"], {}).setdefault(row_of(r), []).append(r)  # type: ignore[arg-type]
    out: dict[str, Any] = {"levels": {}, "paired": {}, "uncertified_episodes": len(apart)}
    for level, rows in table.items():
        lv = {name: _row_metrics(rs) for name, rs in rows.items()}
        out["levels"][level] = lv
        pairs = _paired(rows)
        out["paired"][level] = pairs
        out.setdefault("winner", {})[level] = _winner(lv, pairs)
        # among the rows that ran the most tasks of this level (rows run on a subset left out)
        nmax = max(m["n"] for m in lv.values())
        full = {k: m for k, m in lv.items() if m["n"] == nmax}
        fpairs = {k: p for k, p in pairs.items() if all(x in full for x in k.split(" vs "))}
        out.setdefault("winner_most_tasks", {})[level] = {
            "n": nmax,
            "rows": sorted(full),
            "winner": _winner(full, fpairs),
        }
    # pooled over every level: each row against each other on the tasks both ran
    pooled: dict[str, list] = {}
    for r in counted:
        pooled.setdefault(row_of(r), []).append(r)
    out["paired_pooled"] = _paired(pooled)
    out["pooled"] = {name: _row_metrics(rs) for name, rs in sorted(pooled.items())}
    return out


def _row_metrics(rs: list[dict[str, Any]]) -> dict[str, Any]:
    """Success (Wilson 95 %), failure mix, Verti-Bench metrics on successes, plan time, CPU of episodes.

    Plan p50 / p95 are over every plan call of the episodes when they recorded ``plan_ms`` (else the
    median of the episodes' p50 and the 95th percentile of their p95)."""
    n = len(rs)
    k = sum(r["success"] for r in rs)
    lo, hi = wilson(k, n)
    succ = [r for r in rs if r["success"]]

    def mean(f: str) -> float | None:
        return float(np.mean([r[f] for r in succ])) if succ else None

    if all("plan_ms" in r for r in rs) and any(r["plan_ms"] for r in rs):
        calls = np.concatenate([np.asarray(r["plan_ms"], dtype=np.float64) for r in rs])
        p50, p95 = float(np.percentile(calls, 50)), float(np.percentile(calls, 95))
    else:
        p50 = float(np.median([r["plan_p50_ms"] for r in rs]))
        p95 = float(np.percentile([r["plan_p95_ms"] for r in rs], 95))
    return {
        "n": n,
        "success": k,
        "rate": k / n if n else 0.0,
        "wilson95": [lo, hi],
        "failures": {f: sum(r["reason"] == f for r in rs) for f in FAILURES},
        "time_s": mean("time"),
        "path_m": mean("path_length"),
        "mean_abs_roll_deg": _deg(mean("mean_abs_roll")),
        "var_abs_roll_deg2": _deg2(mean("var_abs_roll")),
        "max_abs_roll_deg": _deg(mean("max_abs_roll")),
        "mean_abs_pitch_deg": _deg(mean("mean_abs_pitch")),
        "var_abs_pitch_deg2": _deg2(mean("var_abs_pitch")),
        "max_abs_pitch_deg": _deg(mean("max_abs_pitch")),
        "plan_p50_ms": p50,
        "plan_p95_ms": p95,
        "cpu_s_mean": float(np.mean([r["cpu_s"] for r in rs])) if all("cpu_s" in r for r in rs) else None,
    }


def _paired(rows: dict[str, list[dict]]) -> dict[str, dict]:
    """Exact McNemar for every pair of rows on their common (task, seed) episodes."""
    names = sorted(rows)
    by = {nm: {(r["task"], r["seed"]): r["success"] for r in rows[nm]} for nm in names}
    pairs = {}
    for i, a in enumerate(names):
        for bname in names[i + 1 :]:
            common = sorted(set(by[a]) & set(by[bname]))
            a_only = sum(by[a][t] and not by[bname][t] for t in common)
            b_only = sum(by[bname][t] and not by[a][t] for t in common)
            pairs[f"{a} vs {bname}"] = {
                "n": len(common),
                "a_only": a_only,
                "b_only": b_only,
                "p_mcnemar": mcnemar_exact(a_only, b_only),
            }
    return pairs


def _winner(lv: dict[str, dict], pairs: dict[str, dict], alpha: float = 0.05) -> str:
    """The row with the highest success rate if it beats every other row with p < alpha, else 'none'."""
    if not lv:
        return "none"
    best = max(lv, key=lambda k: lv[k]["rate"])
    for name, p in pairs.items():
        a, b = name.split(" vs ")
        if best not in (a, b):
            continue
        wins = p["a_only"] > p["b_only"] if best == a else p["b_only"] > p["a_only"]
        if not wins or p["p_mcnemar"] >= alpha:
            return "none distinguishable"
    return best


def _deg(x: float | None) -> float | None:
    return None if x is None else math.degrees(x)


def _deg2(x: float | None) -> float | None:
    return None if x is None else math.degrees(1.0) ** 2 * x


def pivot_markdown(summary: dict[str, Any], levels: list[str]) -> str:
    """Compact table: one row per pipeline row, one column per level, cells "k/n (lo-hi)"."""
    levels = [lv for lv in levels if lv in summary["levels"]]
    names = sorted({n for lv in summary["levels"].values() for n in lv})
    out = ["| pipeline | " + " | ".join(levels) + " |", "|---" * (len(levels) + 1) + "|"]
    for n in names:
        cells = []
        for lv in levels:
            m = summary["levels"][lv].get(n)
            cells.append(
                ""
                if m is None
                else f"{m['success']}/{m['n']} ({m['wilson95'][0]:.2f}-{m['wilson95'][1]:.2f})"
            )
        out.append(f"| {n} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def pooled_markdown(summary: dict[str, Any]) -> str:
    """One line per row over every level: success with interval, failure mix, time, roll / pitch,
    plan p50 / p95 (all plan calls) and CPU seconds per episode."""

    def f(x: float | None, d: int = 1) -> str:
        return "-" if x is None else f"{x:.{d}f}"

    out = [
        "| row | success | 95% CI | rollover/stuck/off_map/timeout | time s | mean/max abs roll deg "
        "| mean/max abs pitch deg | plan p50/p95 ms | CPU s/episode |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in sorted(summary.get("pooled", {}).items(), key=lambda kv: -kv[1]["rate"]):
        fm = m["failures"]
        out.append(
            f"| {name} | {m['success']}/{m['n']} | {m['wilson95'][0]:.2f}-{m['wilson95'][1]:.2f} "
            f"| {fm['rollover']}/{fm['stuck']}/{fm['off_map']}/{fm['timeout']} | {f(m['time_s'])} "
            f"| {f(m['mean_abs_roll_deg'])}/{f(m['max_abs_roll_deg'])} "
            f"| {f(m['mean_abs_pitch_deg'])}/{f(m['max_abs_pitch_deg'])} "
            f"| {m['plan_p50_ms']:.0f}/{m['plan_p95_ms']:.0f} | {f(m.get('cpu_s_mean'))} |"
        )
    return "\n".join(out) + "\n"


def markdown(summary: dict[str, Any]) -> str:
    """pipeline x level table: success k/n with Wilson interval, failure mix, time, roll/pitch."""
    lines = [
        "| level | pipeline | success | 95% CI | rollover/stuck/off_map/timeout | time s | path m "
        "| mean/max abs roll deg | mean/max abs pitch deg | plan p50/p95 ms | CPU s/episode |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def f(x: float | None, d: int = 1) -> str:
        return "-" if x is None else f"{x:.{d}f}"

    for level, lv in summary["levels"].items():
        for name, m in sorted(lv.items()):
            fm = m["failures"]
            lines.append(
                f"| {level} | {name} | {m['success']}/{m['n']} "
                f"| {m['wilson95'][0]:.2f}-{m['wilson95'][1]:.2f} "
                f"| {fm['rollover']}/{fm['stuck']}/{fm['off_map']}/{fm['timeout']} | {f(m['time_s'])} "
                f"| {f(m['path_m'], 2)} | {f(m['mean_abs_roll_deg'])}/{f(m['max_abs_roll_deg'])} "
                f"| {f(m['mean_abs_pitch_deg'])}/{f(m['max_abs_pitch_deg'])} "
                f"| {m['plan_p50_ms']:.0f}/{m['plan_p95_ms']:.0f} | {f(m.get('cpu_s_mean'))} |"
            )
    lines += ["", "Paired comparisons (same task and seed; exact McNemar p on discordant successes):", ""]
    lines += ["| level | A vs B | n | A only | B only | p |", "|---|---|---|---|---|---|"]
    for level, pairs in summary["paired"].items():
        for name, p in pairs.items():
            lines.append(
                f"| {level} | {name} | {p['n']} | {p['a_only']} | {p['b_only']} | {p['p_mcnemar']:.3f} |"
            )
    lines += ["", "Pooled over all levels (pairs with p < 0.2 only):", ""]
    lines += ["| A vs B | n | A only | B only | p |", "|---|---|---|---|---|"]
    for name, p in sorted(summary.get("paired_pooled", {}).items(), key=lambda kv: kv[1]["p_mcnemar"]):
        if p["p_mcnemar"] < 0.2:
            lines.append(f"| {name} | {p['n']} | {p['a_only']} | {p['b_only']} | {p['p_mcnemar']:.4f} |")
    lines += ["", "Winner per level (best success rate AND p < 0.05 against every other row):", ""]
    for level, w in summary.get("winner", {}).items():
        lines.append(f"- {level}: {w}")
    most = summary.get("winner_most_tasks", {})
    if most:
        lines += ["", "Winner per level among the rows that ran the most tasks of it (same test):", ""]
        for level, w in most.items():
            lines.append(f"- {level} ({w['n']} tasks; {len(w['rows'])} rows): {w['winner']}")
    return "\n".join(lines) + "\n"
