"""Calibrate the traversability map against the simulator: precision / recall of "hard".

On rock testbeds (the default one and the hard variant with ``corridor_max_height`` 0.2) the MuJoCo
robot is placed at sampled cells and headings where it can stand (low terrain cost under and just
behind the footprint, as a roadmap edge starts on a passable milestone; half of them drawn where the
map scores the segment ahead >= 0.5, half at any heading, so both classes are represented) and
drives a short straight primitive:
throttle 0.6 for 1.5 s. Ground truth "hard" = it rolled over / left the map / ended past 45 deg of
roll or pitch, or covered less than 35 % of the distance the command asks on flat ground (stalled).

Prediction: the largest hardness score (``hard_weights`` . (rollover, high_centre, steep_face), each
term at its MPPI weight) of the traversability map along the primitive's intended segment
(``PRIMITIVE_LENGTH`` m ahead, heading = the primitive's). For each candidate ``hard_cost`` threshold
it reports precision and recall of "hard", F1 and F2 (recall weighted twice); the threshold with the
best F1 is the pick, which ``vertiplan.traversability.DEFAULT_HARD_COST`` should hold. (F2 picks the
lowest threshold on rock beds, which marks nearly the whole bed hard and leaves the planner no path.)

Both settings are scored on the same placements, in one run: ``before`` (every term at weight 1 in
the hardness score: the previous default) and ``after`` (``DEFAULT_HARD_WEIGHTS``), both with
``DEFAULT_INFLATE``; plus ``after, inflate 4 cm`` for the certified runs (more soft paths, but the
IKD tracker stalled on a wall corner with it).

Certified runs (``--certified``, default on): the suite's certificates
(``benchmarks/suites/closed_loop_v1.certs.jsonl``: primitive actions MuJoCo drove to the goal) on the
rock testbeds with a corridor of 0.15 / 0.2 / 0.3 m rocks are replayed in the simulator; every pose
of those runs is one the robot held, so a hard prediction there is a false "hard". Per setting: the
share of certified poses the grid calls hard, and on how many of those testbeds the global planner
finds a path of soft cells from the task's start to its goal.

    .venv/bin/python benchmarks/traversability.py            # ~3 min (240 placements + 11 replays)
    .venv/bin/python benchmarks/traversability.py --quick    # ~1 min

Writes benchmarks/results/traversability.json, .md and .png.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import vertiplan as vp  # noqa: E402
from benchmarks._common import write_results  # noqa: E402
from vertiplan.sim import Simulator  # noqa: E402
from vertiplan.traversability import (  # noqa: E402
    DEFAULT_HARD_COST,
    DEFAULT_HARD_WEIGHTS,
    DEFAULT_INFLATE,
    traversability_map,
)

SETTINGS = {
    "before": {"hard_weights": (1.0, 1.0, 1.0), "inflate": DEFAULT_INFLATE},
    "after": {"hard_weights": DEFAULT_HARD_WEIGHTS, "inflate": DEFAULT_INFLATE},
}
CERT_EXTRA = {"after, inflate 4 cm": {"hard_weights": DEFAULT_HARD_WEIGHTS, "inflate": 0.04}}
CERT_LEVELS = ("rock_h0.15", "rock_h0.20", "rock_h0.30")

THROTTLE = 0.6
STEPS = 15
PRIMITIVE_LENGTH = 0.45
"""m ahead the prediction looks: about what the primitive covers (0.6 m/s x 1.5 s, minus the
acceleration lag, ~0.7 m on flat ground) scaled back to where a stall shows up first."""
STALL_FRACTION = 0.35
START_COST = 0.25
"""Placements start where the terrain cost of the footprint (and 10 cm behind it) is below this."""
TILT_DEG = 45.0
THRESHOLDS = (0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 4.0, 6.0)


def _terrain_cost(tm, pts: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    ix, iy, on = tm.cell(pts)
    k = tm.yaw_index(yaw)
    t = (
        tm.terms["rollover"][k, ix, iy]
        + tm.terms["high_centre"][k, ix, iy]
        + tm.terms["steep_face"][k, ix, iy]
    )
    return np.where(on, t, 1e3)


def predicted_score(tm, x: float, y: float, yaw: float, n: int = 12, weights=(1.0, 1.0, 1.0)) -> float:
    """Largest hardness score (``weights`` . terms) along the primitive's segment (module docstring)."""
    s = np.linspace(0.0, PRIMITIVE_LENGTH, n)
    pts = np.stack([x + s * math.cos(yaw), y + s * math.sin(yaw)], -1)
    ix, iy, on = tm.cell(pts)
    k = tm.yaw_index(np.full(n, yaw))
    wr, wh, ws = weights
    t = wr * tm.terms["rollover"][k, ix, iy] + wh * tm.terms["high_centre"][k, ix, iy]
    t = t + ws * tm.terms["steep_face"][k, ix, iy]
    return float(np.where(on, t, 1e3).max())


def certified_runs(levels=CERT_LEVELS) -> list[dict]:
    """Replay the suite's certificates on ``levels``: per task its world and seen map, start, goal and
    the poses (T + 1, 6) of the certified run."""
    from vertiplan.bench_suite import build_task, decode_actions, load_certificates, load_suite

    root = Path(__file__).resolve().parent / "suites"
    suite = load_suite(root / "closed_loop_v1.json").by_id()
    certs = load_certificates(root / "closed_loop_v1.certs.jsonl")
    runs = []
    for tid in sorted(certs):
        c = certs[tid]
        if not c.get("certified") or tid.split("/")[0] not in levels:
            continue
        world, seen, start, goal = build_task(suite[tid])
        sim = Simulator(world, seed=0, n_threads=1)
        s = sim.reset(start)
        poses = [s.pose.copy()]
        for act in decode_actions(c["actions"]):
            s = sim.step(act)
            poses.append(s.pose.copy())
        runs.append({"task": tid, "seen": seen, "start": start, "goal": goal, "poses": np.array(poses)})
    return runs


def score_certified(runs: list[dict], setting: str, kw: dict) -> dict:
    """Share of certified poses the grid (with settings ``kw``) calls hard; soft paths found."""
    from vertiplan.planners.global_planner import GlobalPlanner, NoPathError

    shares, soft = [], 0
    for r in runs:
        tm = traversability_map(r["seen"], **kw)
        ix, iy, _ = tm.cell(r["poses"][:, :2])
        shares.append(float(tm.hard[tm.yaw_index(r["poses"][:, 5]), ix, iy].mean()))
        try:
            GlobalPlanner(r["seen"], traversability=tm, seed=0).solve(r["start"], r["goal"])
            soft += 1
        except NoPathError:
            pass
    return {
        "part": "certified",
        "setting": setting,
        "hard_weights": str(tuple(kw["hard_weights"])),
        "inflate": kw["inflate"],
        "certified_poses_hard": round(float(np.mean(shares)), 3),
        "soft_paths": f"{soft}/{len(runs)}",
        "tasks": ", ".join(r["task"] for r in runs),
    }


def drive(sim: Simulator, x: float, y: float, yaw: float) -> tuple[bool, dict]:
    """Place, drive the primitive, -> (hard?, details)."""
    s = sim.reset((x, y, yaw))
    p0 = s.pose.copy()
    tilt = max(abs(s.pose[3]), abs(s.pose[4]))
    for _ in range(STEPS if sim.failure is None else 0):
        s = sim.step(np.array([THROTTLE, 0.0]))
        tilt = max(tilt, abs(s.pose[3]), abs(s.pose[4]))
        if sim.failure is not None:
            break
    moved = float(np.hypot(*(s.pose[:2] - p0[:2])))
    expected = 0.7 * THROTTLE * sim.robot.max_speed * STEPS * vp.DT  # ~30 % lost to acceleration
    stalled = moved < STALL_FRACTION * expected
    hard = sim.failure is not None or stalled or tilt > math.radians(TILT_DEG)
    details = {
        "moved": moved,
        "failure": sim.failure,
        "tilt_deg": math.degrees(tilt),
        "stalled": bool(stalled),
    }
    return bool(hard), details


def sample_placements(tm, rng: np.random.Generator, n: int) -> list[tuple[float, float, float]]:
    """Starts on low-cost cells (``START_COST``); half with any heading, half where the segment ahead
    scores >= 0.5 (so both classes are represented)."""
    xs, ys = tm.centres()
    # every cell is a candidate; START_COST below decides (independent of hard_cost, so the samples do
    # not move when the default threshold does)
    idx = np.argwhere(np.ones(tm.shape, dtype=bool))
    out: list[tuple[float, float, float]] = []
    tries = 0
    while len(out) < n and tries < 200 * n:
        tries += 1
        i, j = idx[rng.integers(len(idx))]
        yaw = float(rng.uniform(-math.pi, math.pi))
        x, y = float(xs[i]), float(ys[j])
        x0, x1, y0, y1 = tm.bounds
        # the whole drive (up to ~0.9 m) stays on the map: leaving it is not what is calibrated
        ex, ey = x + 0.9 * math.cos(yaw), y + 0.9 * math.sin(yaw)
        if not (
            x0 + 0.26 < min(x, ex)
            and max(x, ex) < x1 - 0.26
            and y0 + 0.26 < min(y, ey)
            and max(y, ey) < y1 - 0.26
        ):
            continue
        # start where the robot can stand (as a planner's edge starts on a passable milestone):
        # the flat-ish footprint now and 10 cm behind
        back = np.array([[x, y], [x - 0.1 * math.cos(yaw), y - 0.1 * math.sin(yaw)]])
        if float(_terrain_cost(tm, back, np.full(2, yaw)).max()) > START_COST:
            continue
        if len(out) % 2 == 1 and predicted_score(tm, x, y, yaw) < 0.5:
            continue
        out.append((x, y, yaw))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="60 placements instead of 240")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--no-certified", dest="certified", action="store_false", help="skip the certified-run replays"
    )
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    n_per = 30 if a.quick else 60
    maps = [
        ("rock_testbed", dict(seed=3)),
        ("rock_testbed", dict(seed=5)),
        ("rock_testbed", dict(seed=7, corridor_max_height=0.2)),
        ("rock_testbed", dict(seed=11, corridor_max_height=0.2)),
    ]
    if a.quick:
        maps = maps[::2]
    rng = np.random.default_rng(a.seed)
    samples = []
    t0 = time.perf_counter()
    for name, kw in maps:
        m = vp.terrain.generate(name, **kw)
        tm = traversability_map(m)
        sim = Simulator(m, seed=0, n_threads=1)
        for x, y, yaw in sample_placements(tm, rng, n_per):
            hard, det = drive(sim, x, y, yaw)
            samples.append(
                {
                    "map": f"{name}{kw}",
                    "x": x,
                    "y": y,
                    "yaw": yaw,
                    "hard": hard,
                    "score": predicted_score(tm, x, y, yaw, weights=SETTINGS["before"]["hard_weights"]),
                    "score_after": predicted_score(tm, x, y, yaw, weights=SETTINGS["after"]["hard_weights"]),
                    **det,
                }
            )
    truth = np.array([s["hard"] for s in samples])
    rows = []
    for setting, key in (("before", "score"), ("after", "score_after")):
        score = np.array([s[key] for s in samples])
        rows += _threshold_rows(setting, score, truth)
    certified = []
    if a.certified:
        runs = certified_runs()
        certified = [score_certified(runs, name, kw) for name, kw in {**SETTINGS, **CERT_EXTRA}.items()]
        for r in certified:
            print(r)
    seconds = time.perf_counter() - t0
    after = [r for r in rows if r["setting"] == "after"]
    best = max(after, key=lambda r: (r["f1"], -r["hard_cost"]))
    for r in rows:
        r["pick"] = "<-" if r is best else ""
        r["default"] = "*" if r["hard_cost"] == DEFAULT_HARD_COST else ""

    def plot(ax, rows):
        for setting, ls in (("before", ":"), ("after", "-")):
            rs = [r for r in rows if r.get("setting") == setting and "precision" in r]
            ax.plot(
                [r["hard_cost"] for r in rs],
                [r["precision"] for r in rs],
                "o" + ls,
                label=f"precision ({setting})",
            )
            ax.plot(
                [r["hard_cost"] for r in rs], [r["recall"] for r in rs], "s" + ls, label=f"recall ({setting})"
            )
        ax.axvline(DEFAULT_HARD_COST, color="k", ls=":", label="default")
        ax.set_xlabel("hard_cost threshold")
        ax.set_ylabel("score")
        ax.legend(fontsize=7)

    b0 = next(r for r in rows if r["setting"] == "before" and r["hard_cost"] == DEFAULT_HARD_COST)
    a0 = next(r for r in rows if r["setting"] == "after" and r["hard_cost"] == DEFAULT_HARD_COST)
    cert = "; ".join(
        f"{r['setting']}: {r['certified_poses_hard']:.0%} of the certified poses hard, soft path on "
        f"{r['soft_paths']} certified testbeds"
        for r in certified
    )
    notes = (
        f"{len(samples)} placements on {len(maps)} rock testbeds; {int(truth.sum())} hard in the simulator "
        f"(rollover / off-map / tilt > {TILT_DEG:g} deg / moved < {STALL_FRACTION:.0%} of the expected "
        f"distance under throttle {THROTTLE} for {STEPS * vp.DT:g} s). Prediction: max hardness score "
        f"along {PRIMITIVE_LENGTH} m ahead >= hard_cost. At hard_cost {DEFAULT_HARD_COST}: before "
        f"(weights {SETTINGS['before']['hard_weights']}, inflate {SETTINGS['before']['inflate']} m) "
        f"precision {b0['precision']}, recall {b0['recall']}; after (weights "
        f"{SETTINGS['after']['hard_weights']}, inflate {SETTINGS['after']['inflate']} m) precision "
        f"{a0['precision']}, recall {a0['recall']}. Best F1 after: "
        f"hard_cost = {best['hard_cost']}. Certified runs ({', '.join(CERT_LEVELS)}): {cert or 'not run'}. "
        f"{seconds:.0f} s."
    )
    write_results(
        "traversability",
        rows + certified,
        "Traversability calibration against MuJoCo",
        plot,
        meta={"samples": samples, "maps": [f"{n}{k}" for n, k in maps], "pick": best["hard_cost"]},
        notes=notes,
        out_dir=a.out,
    )
    print(notes)
    for r in rows:
        print(r)
    return 0


def _threshold_rows(setting: str, score: np.ndarray, truth: np.ndarray) -> list[dict]:
    rows = []
    for th in THRESHOLDS:
        pred = score >= th
        tp = int((pred & truth).sum())
        fp = int((pred & ~truth).sum())
        fn = int((~pred & truth).sum())
        prec = tp / max(tp + fp, 1)
        rec = tp / max(tp + fn, 1)
        f1 = 2 * prec * rec / max(prec + rec, 1e-9)
        f2 = 5 * prec * rec / max(4 * prec + rec, 1e-9)
        rows.append(
            {
                "part": "placements",
                "setting": setting,
                "hard_cost": th,
                "precision": round(prec, 3),
                "recall": round(rec, 3),
                "f1": round(f1, 3),
                "f2": round(f2, 3),
                "tp": tp,
                "fp": fp,
                "fn": fn,
                "accuracy": round(float((pred == truth).mean()), 3),
            }
        )
    return rows


if __name__ == "__main__":
    raise SystemExit(main())
