"""Closed-loop model diagnostic: each pipeline's own model's 1 s prediction error along the
trajectories it actually drove (issue 12 item 2), computed after the run from the recorded episodes.

    .venv/bin/python benchmarks/closed_loop_diagnostic.py --records runs/full_v2.jsonl --stride 10

For every recorded episode of a pipeline with a forward model, at every ``stride``-th step k (with at
least 10 recorded steps after it), the model gets the state at k (pose and the 20-step history of
poses and actions, exactly as the simulator handed it to the planner) and the 10 actions the robot
then executed, on the map the planner saw, and predicts 10 steps (1 s). The error is against what the
simulator did: xy position error (m) and yaw / roll / pitch error (deg) at the 10th step (also on the
"moving" predictions alone, those where the robot really drove >= 0.1 m in that second). Per pipeline
the errors are split by episode outcome (success / failure): a failure whose model error is no larger
than on successes points at the costs or the budget, a larger one at the model.

Models: kinematic-mppi and ompl-kinematic-mppi the planar kinematic model; the learned ``*-mppi``
pipelines (and their ``ompl-`` variants) their shipped model; pure-pursuit the planar constant-
curvature arc it plans with. oracle-mppi (the simulator itself), ompl-nmpc, ompl-ikd and verticoder-bc
(no forward model in their loop) are left out. Per-episode results are cached in ``--cache``
(JSON lines, resumable); the report goes to benchmarks/results/closed_loop_diagnostic.{json,md,png}.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks._common import write_results  # noqa: E402
from vertiplan import bench_suite as bs  # noqa: E402

HERE = Path(__file__).resolve().parent
HORIZON = 10
"""Prediction steps (1 s at 0.1 s)."""
MOVING = 0.1
"""A prediction counts as "moving" when the robot really drove >= this (m) in that second: a robot
stalled in front of a rock is easy to predict, so failures' errors are also given on moving steps."""
MODEL_OF = {
    "kinematic-mppi": "kinematic-mppi",
    "ompl-kinematic-mppi": "kinematic-mppi",
    "verticoder-mppi": "verticoder-mppi",
    "ompl-verticoder-mppi": "verticoder-mppi",
    "verticoder-latent-mppi": "verticoder-latent-mppi",
    "ompl-verticoder-latent-mppi": "verticoder-latent-mppi",
    "tal-mppi": "tal-mppi",
    "ompl-tal-mppi": "tal-mppi",
    "wmvct-mppi": "wmvct-mppi",
    "ompl-wmvct-mppi": "wmvct-mppi",
    "e2e-mppi": "e2e-mppi",
    "ompl-e2e-mppi": "e2e-mppi",
    "pure-pursuit": "pure-pursuit",
}
"""Pipeline -> the forward model it plans with (by the local pipeline's name)."""


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def state_at(poses: np.ndarray, actions: np.ndarray, k: int, history: int):
    """The State the simulator handed the planner at step k: poses[k-history+1 .. k] and the actions
    that led to them (actions[j - 1] for pose j), padded at the start as ``State.at_rest`` does."""
    from vertiplan.types import State

    idx = np.arange(k - history + 1, k + 1)
    p = poses[np.clip(idx, 0, None)]
    a = np.where((idx >= 1)[:, None], actions[np.clip(idx - 1, 0, None)], 0.0)
    return State(pose=poses[k].copy(), poses=p, actions=a, time=k * 0.1, velocity=None)


class Predictor:
    """``predict(state, actions (H, 2), map) -> poses (H, 6)`` for one pipeline's model."""

    def __init__(self, model: str) -> None:
        self.model = model
        if model == "pure-pursuit":
            from vertiplan.types import RobotSpec

            self.robot = RobotSpec()
            self.dyn = None
        else:
            from vertiplan.planners.pipelines import _dynamics

            self.dyn = _dynamics(model, "cpu", None, None)

    def predict(self, state, actions: np.ndarray, m) -> np.ndarray:
        if self.dyn is None:
            from vertiplan.planners.pure_pursuit import arc_poses

            return arc_poses(state.pose, actions, self.robot)
        import torch

        a = torch.as_tensor(actions, dtype=torch.float32)[None]
        return self.dyn.rollout(state, a, m)[0].detach().cpu().numpy().astype(np.float64)


def diagnose(rec: dict, task: bs.Task, pred: Predictor, stride: int) -> dict:
    """Errors at 1 s along one recorded episode (see the module docstring)."""
    from vertiplan.types import HISTORY

    poses = np.asarray(rec["poses"], dtype=np.float64)
    acts = np.asarray(rec["actions"], dtype=np.float64)
    _, seen, _, _ = bs.build_task(task)
    pos, yaw, roll, pitch, disp = [], [], [], [], []
    for k in range(0, len(acts) - HORIZON + 1, stride):
        st = state_at(poses, acts, k, HISTORY)
        p = pred.predict(st, acts[k : k + HORIZON], seen)
        true = poses[k + HORIZON]
        pos.append(float(np.hypot(*(p[-1, :2] - true[:2]))))
        disp.append(float(np.hypot(*(true[:2] - poses[k, :2]))))
        d = np.degrees(np.abs(_wrap(p[-1, 3:6] - true[3:6])))
        roll.append(float(d[0]))
        pitch.append(float(d[1]))
        yaw.append(float(d[2]))
    return {
        "key": rec["key"],
        "pipeline": rec["pipeline"],
        "config": rec["config"],
        "latency": rec["latency"],
        "level": rec["level"],
        "success": rec["success"],
        "reason": rec["reason"],
        "model": pred.model,
        "n": len(pos),
        "pos_m": pos,
        "yaw_deg": yaw,
        "roll_deg": roll,
        "pitch_deg": pitch,
        "disp_m": disp,
    }


def summarize(diags: list[dict]) -> list[dict]:
    """One row per (pipeline, config, latency, outcome): mean / median / p90 of the 1 s errors."""
    rows = []
    groups: dict[tuple, list[dict]] = {}
    for d in diags:
        if d["n"]:
            groups.setdefault((d["pipeline"], d["config"], d["latency"], d["success"]), []).append(d)
    for (pipe, cfg, lat, ok), ds in sorted(groups.items()):
        pos = np.concatenate([d["pos_m"] for d in ds])
        yaw = np.concatenate([d["yaw_deg"] for d in ds])
        moving = np.concatenate([d["disp_m"] for d in ds]) >= MOVING
        rp = np.maximum(
            np.concatenate([d["roll_deg"] for d in ds]), np.concatenate([d["pitch_deg"] for d in ds])
        )
        rows.append(
            {
                "pipeline": f"{pipe} {cfg} {lat}".replace("  ", " "),
                "model": ds[0]["model"],
                "outcome": "success" if ok else "failure",
                "episodes": len(ds),
                "predictions": int(pos.size),
                "pos_mean_m": round(float(pos.mean()), 3),
                "pos_median_m": round(float(np.median(pos)), 3),
                "pos_p90_m": round(float(np.percentile(pos, 90)), 3),
                "moving_share": round(float(moving.mean()), 2),
                "pos_moving_mean_m": round(float(pos[moving].mean()), 3) if moving.any() else None,
                "yaw_mean_deg": round(float(yaw.mean()), 1),
                "rollpitch_mean_deg": round(float(rp.mean()), 1),
                "rollpitch_p90_deg": round(float(np.percentile(rp, 90)), 1),
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--records", type=Path, required=True, help="episode records (JSON lines)")
    p.add_argument("--suite", type=Path, default=HERE / "suites" / "closed_loop_v2.json")
    p.add_argument(
        "--cache", type=Path, default=None, help="per-episode results (default <records>.diag.jsonl)"
    )
    p.add_argument("--stride", type=int, default=10, help="predict from every stride-th step")
    p.add_argument("--pipelines", default="", help="comma-separated subset (default: every one with a model)")
    p.add_argument("--results", type=Path, default=None, help="report folder (default benchmarks/results)")
    p.add_argument("--report-only", action="store_true")
    a = p.parse_args(argv)
    if a.stride < 1:
        raise SystemExit(f"error: --stride must be >= 1, got {a.stride}")
    import torch

    torch.set_num_threads(1)
    suite = bs.load_suite(a.suite)
    tasks = suite.by_id()
    cache = a.cache or a.records.with_suffix(".diag.jsonl")
    want = set(filter(None, a.pipelines.split(","))) or set(MODEL_OF)
    done = {d["key"] for d in bs.read_records(cache)}
    recs = [
        r
        for r in bs.read_records(a.records)
        if r["pipeline"] in want and r.get("actions") is not None and r["task"] in tasks
    ]
    t0 = time.time()
    if not a.report_only:
        preds: dict[str, Predictor] = {}
        todo = [r for r in recs if r["key"] not in done]
        print(f"diagnostic: {len(recs)} episodes, {len(todo)} to do", flush=True)
        for i, r in enumerate(todo):
            model = MODEL_OF[r["pipeline"]]
            if model not in preds:
                preds[model] = Predictor(model)
            d = diagnose(r, tasks[r["task"]], preds[model], a.stride)
            bs.append_record(cache, d)
            if (i + 1) % 50 == 0:
                print(f"[{i + 1}/{len(todo)}] {time.time() - t0:.0f} s", flush=True)
    keys = {r["key"] for r in recs}
    diags = [d for d in bs.read_records(cache) if d["key"] in keys]
    rows = summarize(diags)

    def plot(ax, rows):
        names = sorted({r["pipeline"] for r in rows})
        x = np.arange(len(names))
        for j, (oc, c) in enumerate((("success", "tab:green"), ("failure", "tab:red"))):
            v = [
                next((r["pos_mean_m"] for r in rows if r["pipeline"] == n and r["outcome"] == oc), math.nan)
                for n in names
            ]
            ax.bar(x + (j - 0.5) * 0.4, v, 0.4, color=c, label=oc)
        ax.set_xticks(x, names, rotation=30, fontsize=6, ha="right")
        ax.set_ylabel("1 s xy prediction error, mean (m)")
        ax.legend(fontsize=7)

    from vertiplan.machine import cpu_info

    write_results(
        "closed_loop_diagnostic",
        rows,
        "Closed loop: each pipeline's model, 1 s prediction error along its executed trajectories",
        plot,
        meta={
            "records": str(a.records),
            "stride": a.stride,
            "horizon_steps": HORIZON,
            "cpu": cpu_info(),
            "episodes": len(diags),
            "wall_s": round(time.time() - t0, 1),
        },
        out_dir=a.results,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
