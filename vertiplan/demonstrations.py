"""Demonstrations from the planners, and DAgger relabelling, as vertiplan datasets (BC training data).

    vertiplan collect --policy kinematic-mppi --successes-only --minutes-rock 20 --out data/demos

The teleop data (:mod:`vertiplan.data.collect`) wobbles towards random targets and pushes into rocks
it cannot climb: nothing good to copy. Here a planner pipeline drives the deployment task (cross a
rock testbed from one end to the other) closed loop in MuJoCo on *training* testbeds, and its runs --
by default only the successful ones -- are the dataset, in the ordinary window format.

Terrains: attempt ``k`` drives on rock testbed ``j = k // episodes_per_terrain`` with generator seed
:func:`demo_terrain_seed` (``DEMO_SEED_BASE + 10_000 * seed + j``): disjoint from the suite's
(1000-7029), the deployment testbeds (100-109) and the teleop data's (hash-derived;
tests/test_demonstrations.py asserts all three). Start and goal: (0.3, 0.65) -> (2.8, 0.65), y and
yaw jittered, half the attempts driven the other way (more terrain seen, same task).

BC goals. A demonstration stores, per step, the goal it was driving to in the robot's heading frame,
pulled in to ``reach`` m along its bearing (``bc_goals``; exactly what
:class:`vertiplan.planners.bc.BCPlanner` feeds the head at deployment), instead of the hindsight goal
~2 s ahead (which would leak the demonstrator's path into the input). The dataset's
``stats["goal_scale"]`` is set to ``reach / sqrt(2)`` per axis, so that a head trained on it deploys
with ``BCPlanner``'s default reach ``|goal_scale|`` = ``reach``.

DAgger (:func:`collect_dagger`): the BC policy drives; at every state it visits the demonstrator
plans too, and its first action is the label (``bc_actions``); ``actions`` stay the executed ones (the
history the model sees). With ``beta`` > 0 the demonstrator's action is executed instead with that
probability. All DAgger episodes are kept (the states before a failure are the point).

Exploration (``action_noise`` sigma > 0; ``vertiplan collect --action-noise``): the executed action is
the policy's first action plus N(0, sigma^2) per channel, clipped to [-1, 1] (the episode records what
was executed). On-policy data for system identification (issue 21) then covers the neighbourhood of
the planner's own actions, not only the actions themselves (Ross & Bagnell 2012).

Determinism and resuming: attempt ``k`` is a pure function of (config, k); every attempt's outcome is
appended to ``attempts.jsonl`` and its episode written atomically (``episodes/ep_{k:05d}.npz``);
rerunning the same command skips the attempts already made. ``meta.json`` is written at the end.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vertiplan.bench_suite import append_record, read_records
from vertiplan.data.dataset import compute_stats, write_dataset
from vertiplan.data.format import (
    Episode,
    episode_name,
    load_episode,
    new_meta,
    read_meta,
    reference_map,
    save_episode,
    write_meta,
)
from vertiplan.files import atomic_write_text
from vertiplan.planners import make_planner
from vertiplan.planners.pipelines import check_planner_name, pipeline_spec
from vertiplan.sim import Simulator, run_episode
from vertiplan.terrain import GENERATORS
from vertiplan.types import DT, Goal, Plan, RobotSpec, State

__all__ = [
    "DEMO_SEED_BASE",
    "DEMO_REACH",
    "DEMO_SETTINGS",
    "planner_settings",
    "DemoConfig",
    "demo_terrain_seed",
    "attempt_task",
    "pulled_goals",
    "collect_demos",
    "collect_dagger",
    "check_policies",
    "check_compatible",
    "merge_datasets",
]

DEMO_SEED_BASE = 500_000
"""Rock-testbed seeds of demonstrations start here (far from the suite's, the deployment's)."""
DEMO_REACH = 1.0
"""Goal distance cap of demonstration BC goals, m (what BCPlanner deploys with on these heads)."""
_STREAM = {"demo": 11, "dagger": 12}
DEMO_SETTINGS: dict[str, Any] = {"K": 256, "H": 20}
"""The demonstrator's MPPI budget unless ``settings`` says otherwise: what every MPPI pipeline
defaulted to when the shipped demonstrations and on-policy rounds were collected (models/weights/
TRAIN.sh), pinned so that they reproduce; lockstep collection need not fit a real-time budget."""


@dataclass
class DemoConfig:
    """What defines a demonstration (or DAgger) dataset; see the module docstring."""

    pipeline: str = "kinematic-mppi"
    seed: int = 0
    minutes: float = 20.0
    max_time: float = 30.0
    episodes_per_terrain: int = 2
    test_fraction: float = 0.1
    reach: float = DEMO_REACH
    successes_only: bool = True
    terrain_params: dict[str, Any] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)
    """The demonstrator's planner keywords (MPPI K, H, ...); empty: :data:`DEMO_SETTINGS` for an MPPI
    demonstrator (:func:`planner_settings`)."""
    mode: str = "demo"
    generator: str = "rock_testbed"
    """Terrain generator (:data:`vertiplan.terrain.GENERATORS`); off the rock testbed the task runs
    along x from 0.3 m inside one end of the map to 0.3 m inside the other, at mid-width."""
    bc: str = ""
    """DAgger only: the BC policy -- a pipeline name ("verticoder-bc", "e2e-bc") or "PIPELINE=STEM"
    with a checkpoint stem of its model (a trained run's OUT/model)."""
    beta: float = 0.0
    action_noise: float = 0.0
    """Std of the Gaussian noise added to every executed action (throttle, steering), then clipped."""

    def __post_init__(self) -> None:
        check_planner_name(self.pipeline)
        if isinstance(self.seed, bool) or int(self.seed) != self.seed or not 0 <= self.seed < 40_000:
            raise ValueError(f"seed must be an integer in [0, 40000), got {self.seed!r}")
        for name in ("minutes", "max_time", "reach"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {getattr(self, name)!r}")
        if int(self.episodes_per_terrain) != self.episodes_per_terrain or self.episodes_per_terrain < 1:
            raise ValueError(
                f"episodes_per_terrain must be a positive integer, got {self.episodes_per_terrain}"
            )
        if not 0.0 <= float(self.test_fraction) < 1.0:
            raise ValueError(f"test_fraction must be in [0, 1), got {self.test_fraction}")
        if self.mode not in _STREAM:
            raise ValueError(f"mode must be one of {sorted(_STREAM)}, got {self.mode!r}")
        if self.mode == "dagger":
            if not self.bc:
                raise ValueError("DAgger needs the BC policy (bc='verticoder-bc' or 'PIPELINE=STEM')")
            if self.bc.split("=", 1)[0] not in ("verticoder-bc", "e2e-bc"):
                raise ValueError(f"bc must name verticoder-bc or e2e-bc, got {self.bc!r}")
        if not 0.0 <= float(self.beta) <= 1.0:
            raise ValueError(f"beta must be in [0, 1], got {self.beta}")
        if not (math.isfinite(float(self.action_noise)) and 0.0 <= float(self.action_noise) <= 1.0):
            raise ValueError(f"action_noise must be a std in [0, 1], got {self.action_noise}")
        if self.generator not in GENERATORS:
            raise ValueError(f"unknown terrain generator {self.generator!r}; valid: {sorted(GENERATORS)}")


def planner_settings(cfg: DemoConfig) -> dict[str, Any]:
    """The demonstrator's ``make_planner`` keywords: ``cfg.settings``, else :data:`DEMO_SETTINGS` for
    an MPPI pipeline (none for the others)."""
    if cfg.settings:
        return dict(cfg.settings)
    return dict(DEMO_SETTINGS) if pipeline_spec(cfg.pipeline).takes_mppi_settings else {}


def demo_terrain_seed(cfg: DemoConfig, j: int) -> int:
    """Generator seed of demonstration terrain ``j`` (see the module docstring)."""
    if not 0 <= j < 10_000:
        raise ValueError(f"terrain index must be in [0, 10000), got {j}")
    return DEMO_SEED_BASE + 10_000 * int(cfg.seed) + int(j) + (5_000 if cfg.mode == "dagger" else 0)


def attempt_task(cfg: DemoConfig, k: int) -> tuple[dict[str, Any], tuple[float, float, float], Goal, int]:
    """(terrain reference, start (x, y, yaw), goal, sim seed) of attempt ``k``: pure in (cfg, k)."""
    j = k // cfg.episodes_per_terrain
    ref = {"generator": cfg.generator, "seed": demo_terrain_seed(cfg, j), "params": dict(cfg.terrain_params)}
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, _STREAM[cfg.mode], k]))
    (x0, x1), yc = (0.3, 2.8), 0.65  # the rock testbed's ends (3.1 x 1.3 m)
    if cfg.generator != "rock_testbed":
        bx0, bx1, by0, by1 = reference_map(ref).bounds  # cached: run_attempt drives on this map
        (x0, x1), yc = (bx0 + 0.3, bx1 - 0.3), 0.5 * (by0 + by1)
    y0, y1 = yc + rng.uniform(-0.25, 0.25), yc + rng.uniform(-0.3, 0.3)
    yaw = rng.uniform(-0.3, 0.3)
    if k % 2 == 1:  # the other way across
        x0, x1, yaw = x1, x0, math.pi + yaw
    return (
        ref,
        (x0, float(y0), float(math.remainder(yaw, 2 * math.pi))),
        Goal(x1, float(y1)),
        int(rng.integers(2**31)),
    )


def pulled_goals(poses: np.ndarray, goal: Goal, reach: float) -> np.ndarray:
    """(T, 2) robot-frame goal at each of poses[:-1], pulled in to ``reach`` (as BCPlanner does)."""
    p = np.asarray(poses, dtype=np.float64)[:-1]
    dx, dy = goal.x - p[:, 0], goal.y - p[:, 1]
    c, s = np.cos(p[:, 5]), np.sin(p[:, 5])
    g = np.stack([c * dx + s * dy, -s * dx + c * dy], -1)
    d = np.linalg.norm(g, axis=1, keepdims=True)
    return (g * np.minimum(1.0, reach / np.maximum(d, 1e-9))).astype(np.float32)


def _bc_planner(spec: str, m: Any, seed: int) -> Any:
    name, _, stem = spec.partition("=")
    return make_planner(name, map=m, seed=seed, **({"checkpoint": stem} if stem else {}))


class _Dagger:
    """Planner protocol: the BC policy acts, the demonstrator labels every state it is shown."""

    def __init__(self, bc: Any, expert: Any, beta: float, rng: np.random.Generator) -> None:
        self.bc, self.expert, self.beta, self.rng = bc, expert, beta, rng
        self.name = f"dagger({bc.name}<-{expert.name})"
        self.labels: list[np.ndarray] = []

    def set_map(self, m: Any) -> None:
        self.bc.set_map(m)
        self.expert.set_map(m)

    def reset(self, seed: int | None = None) -> None:
        self.bc.reset(seed=seed)
        self.expert.reset(seed=seed)
        self.labels = []

    def plan(self, state: State, goal: Goal) -> Plan:
        e = self.expert.plan(state, goal)
        self.labels.append(np.clip(np.asarray(e.actions[0], dtype=np.float64), -1.0, 1.0))
        if self.beta > 0 and self.rng.random() < self.beta:
            return e
        return self.bc.plan(state, goal)


class _Explore:
    """Planner protocol: ``planner``'s plan with N(0, sigma^2) added to its first (executed) action."""

    def __init__(self, planner: Any, sigma: float, rng: np.random.Generator) -> None:
        self.planner, self.sigma, self.rng = planner, sigma, rng
        self.name = f"explore({planner.name}, {sigma:g})"

    @property
    def labels(self) -> list[np.ndarray]:  # DAgger's labels, when the wrapped planner has them
        return self.planner.labels

    def set_map(self, m: Any) -> None:
        self.planner.set_map(m)

    def reset(self, seed: int | None = None) -> None:
        self.planner.reset(seed=seed)

    def plan(self, state: State, goal: Goal) -> Plan:
        p = self.planner.plan(state, goal)
        a = np.array(p.actions, dtype=np.float64)
        a[0] = np.clip(a[0] + self.rng.normal(0.0, self.sigma, size=2), -1.0, 1.0)
        p.actions = a  # in place: a plan's cost may be scored only when first read
        return p


def check_policies(cfg: DemoConfig) -> None:
    """Build the demonstrator (and, for DAgger, the BC policy) once on attempt 0's terrain, so that a
    policy that cannot load is refused before anything is written. ValueError naming the policy."""
    ref, _, _, sim_seed = attempt_task(cfg, 0)
    m = reference_map(ref)
    sim = Simulator(m, seed=sim_seed, n_threads=1)
    try:
        make_planner(cfg.pipeline, map=m, sim=sim, **planner_settings(cfg))
    except (OSError, ValueError) as e:  # missing / corrupt weights, bad settings
        raise ValueError(f"cannot load the policy {cfg.pipeline!r}: {e}") from e
    if cfg.mode == "dagger":
        try:
            _bc_planner(cfg.bc, m, cfg.seed)
        except (OSError, ValueError) as e:
            raise ValueError(f"cannot load the BC policy {cfg.bc!r}: {e}") from e


def run_attempt(cfg: DemoConfig, k: int) -> tuple[dict[str, Any], Any]:
    """Drive attempt ``k``; returns (its record, its Episode or None when not kept)."""
    ref, start, goal, sim_seed = attempt_task(cfg, k)
    m = reference_map(ref)
    sim = Simulator(m, seed=sim_seed, n_threads=1)
    expert = make_planner(cfg.pipeline, map=m, seed=cfg.seed, sim=sim, **planner_settings(cfg))
    planner: Any = expert
    if cfg.mode == "dagger":
        rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 99, k]))
        planner = _Dagger(_bc_planner(cfg.bc, m, cfg.seed), expert, float(cfg.beta), rng)
    if cfg.action_noise > 0:
        rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 98, k]))
        planner = _Explore(planner, float(cfg.action_noise), rng)
    t0 = time.process_time()
    sim.reset(start)
    if sim.failure is not None:  # e.g. set down on a side slope past its tipping angle: nothing to drive
        rec = {"key": str(k), "attempt": k, "terrain": ref, "start": list(start), "goal": [goal.x, goal.y],
               "success": False, "reason": sim.failure, "steps": 0, "cpu_s": 0.0, "kept": False}  # fmt: skip
        return rec, None
    res = run_episode(sim, planner, goal, max_time=cfg.max_time, seed=cfg.seed + k)
    rec = {
        "key": str(k),
        "attempt": k,
        "terrain": ref,
        "start": list(start),
        "goal": [goal.x, goal.y],
        "success": bool(res.success),
        "reason": res.reason,
        "steps": int(len(res.actions)),
        "cpu_s": round(time.process_time() - t0, 2),
    }
    keep = len(res.actions) >= 1 and (cfg.mode == "dagger" or res.success or not cfg.successes_only)
    rec["kept"] = bool(keep)
    if not keep:
        return rec, None
    labels = None
    if cfg.mode == "dagger":
        labels = np.asarray(planner.labels[: len(res.actions)], dtype=np.float32)
    ep = Episode(
        poses=np.asarray(res.poses, dtype=np.float64),
        actions=np.clip(np.asarray(res.actions, dtype=np.float32), -1.0, 1.0),
        failure=res.reason if res.reason in ("rollover", "stuck", "off_map") else "none",
        terrain=ref,
        kind="rock",
        starts_at_rest=True,
        info={
            "attempt": k,
            "pipeline": cfg.pipeline,
            "mode": cfg.mode,
            "bc": cfg.bc,
            "reason": res.reason,
            "start": list(start),
            "goal": [goal.x, goal.y],
            "seed": cfg.seed,
        },  # fmt: skip
        bc_goals=pulled_goals(res.poses, goal, cfg.reach),
        bc_actions=labels,
    )
    return rec, ep


def _finish(
    out: Path, cfg: DemoConfig, records: list[dict[str, Any]], source: dict[str, Any]
) -> dict[str, Any]:
    """Write meta.json over the kept episodes: splits by terrain, train-only stats, goal_scale."""
    kept = [r for r in records if r["kept"]]
    terrains = sorted({r["terrain"]["seed"] for r in kept})
    n_test = (
        0 if len(terrains) < 2 or cfg.test_fraction <= 0 else max(1, round(cfg.test_fraction * len(terrains)))
    )
    order = sorted(terrains, key=lambda s: (np.random.SeedSequence([cfg.seed, 3, s]).generate_state(1)[0], s))
    test = set(order[:n_test])
    eps, meta_recs = {}, []
    for r in kept:
        name = episode_name(r["attempt"])
        split = "test" if r["terrain"]["seed"] in test else "train"
        failure = r["reason"] if r["reason"] in ("rollover", "stuck", "off_map") else "none"
        meta_recs.append({"name": name, "kind": "rock", "steps": r["steps"], "failure": failure,
                          "terrain": r["terrain"], "split": split, "reason": r["reason"]})  # fmt: skip
        if split == "train":
            eps[name] = load_episode(out / "episodes" / f"{name}.npz")
    meta = new_meta(RobotSpec.v4w().to_dict(), source)
    stats = compute_stats(eps.values()) if eps else {}
    if stats:
        stats["goal_scale"] = np.full(2, cfg.reach / math.sqrt(2.0))  # |goal_scale| = reach (docstring)
    meta.update(
        episodes=meta_recs,
        splits={s: [r["name"] for r in meta_recs if r["split"] == s] for s in ("train", "test")},
        stats=stats,
        complete=True,
    )
    write_meta(out, meta)
    return meta


def _check_out(out: Path, cfg: DemoConfig) -> None:
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")
    cfg_path = out / "demo_config.json"
    if cfg_path.exists():
        old = json.loads(cfg_path.read_text())
        old.pop("minutes", None)
        old.setdefault("generator", "rock_testbed")  # made before the option existed
        old.setdefault("action_noise", 0.0)  # likewise
        now = {k: v for k, v in json.loads(json.dumps(asdict(cfg))).items() if k != "minutes"}
        if old != now:
            diff = sorted(k for k in now if old.get(k) != now[k])
            raise ValueError(
                f"{out} holds demonstrations made with other settings ({', '.join(diff)} differ)"
            )
    elif out.exists() and any(out.iterdir()):
        raise ValueError(f"--out {out} is not empty and holds no demonstrations")


def collect_demos(
    out: str | Path,
    cfg: DemoConfig | None = None,
    *,
    progress: bool = True,
    max_attempts: int | None = None,
    **kw: Any,
) -> dict[str, Any]:
    """Drive attempts 0, 1, ... until the kept episodes add up to ``cfg.minutes`` (or
    ``max_attempts``), resuming the attempts already made in ``out``; write the dataset.

    ``cfg`` or its fields as keywords. Returns a summary (attempts, kept, successes, minutes, CPU s)."""
    torch.set_num_threads(1)  # small models: more threads only contend (the suite's runner does the same)
    cfg = cfg or DemoConfig(**kw)
    out = Path(out)
    _check_out(out, cfg)
    check_policies(cfg)
    (out / "episodes").mkdir(parents=True, exist_ok=True)

    atomic_write_text(out / "demo_config.json", json.dumps(asdict(cfg), sort_keys=True, indent=1) + "\n")
    log_path = out / "attempts.jsonl"
    done = {int(r["key"]): r for r in read_records(log_path)}
    for k, r in list(done.items()):  # a kept episode whose file is missing is driven again
        if r["kept"] and not (out / "episodes" / f"{episode_name(k)}.npz").exists():
            del done[k]
    budget = int(round(cfg.minutes * 60.0 / DT))
    limit = max_attempts if max_attempts is not None else 100_000
    t0 = time.perf_counter()
    k = 0
    records: list[dict[str, Any]] = []
    while k < limit and sum(r["steps"] for r in records if r["kept"]) < budget:
        r = done.get(k)
        if r is None:
            r, ep = run_attempt(cfg, k)
            if ep is not None:
                save_episode(out / "episodes" / f"{episode_name(k)}.npz", ep)
            append_record(log_path, r)
            if progress:
                kept_min = (
                    sum(x["steps"] for x in records if x["kept"]) * DT / 60 + r["steps"] * DT / 60 * r["kept"]
                )
                print(f"[demos] attempt {k}: {r['reason']} {r['steps'] * DT:.1f} s (cpu {r['cpu_s']} s); "
                      f"kept {kept_min:.2f}/{cfg.minutes:g} min", file=sys.stderr, flush=True)  # fmt: skip
        records.append(r)
        k += 1
    source = {"type": "demonstrations", "config": asdict(cfg)}
    meta = _finish(out, cfg, records, source)
    kept = [r for r in records if r["kept"]]
    return {
        "out": str(out),
        "attempts": len(records),
        "successes": sum(r["success"] for r in records),
        "kept": len(kept),
        "minutes": sum(r["steps"] for r in kept) * DT / 60.0,
        "outcomes": {
            s: sum(r["reason"] == s for r in records) for s in sorted({r["reason"] for r in records})
        },
        "cpu_s": round(sum(r["cpu_s"] for r in records), 1),
        "train_episodes": len(meta["splits"]["train"]),
        "test_episodes": len(meta["splits"]["test"]),
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def collect_dagger(out: str | Path, bc: str, **kw: Any) -> dict[str, Any]:
    """One DAgger round: :func:`collect_demos` with ``mode="dagger"`` and the BC policy ``bc``."""
    return collect_demos(out, DemoConfig(mode="dagger", bc=bc, **kw))


def check_compatible(metas: dict[Path, dict[str, Any]]) -> None:
    """ValueError unless the datasets (folder -> meta.json) share the robot and the control step and
    were simulated by one MuJoCo version (a dataset that was not simulated, e.g. imported robot logs,
    has no MuJoCo version and mixes with any)."""
    for key, what in (("robot", "robot"), ("dt", "control step")):
        seen = {str(p): m.get(key) for p, m in metas.items()}
        if len({json.dumps(v, sort_keys=True) for v in seen.values()}) > 1:
            raise ValueError(f"cannot merge datasets of different {what}s: {seen}")
    mj = {str(p): m.get("versions", {}).get("mujoco") for p, m in metas.items()}
    if len({v for v in mj.values() if v is not None}) > 1:
        raise ValueError(f"cannot merge datasets simulated by different mujoco versions: {mj}")


def merge_datasets(out: str | Path, sources: list[str | Path], reach: float = DEMO_REACH) -> dict[str, Any]:
    """One dataset of the episodes of ``sources`` (demonstrations, DAgger rounds), their splits kept,
    train-only stats and the demonstrations' ``goal_scale``. Returns its meta."""
    metas = {Path(src): read_meta(src) for src in sources}
    check_compatible(metas)
    eps, splits, recs = [], [], []
    for src, meta in metas.items():
        for split in ("train", "test"):
            for name in meta["splits"][split]:
                eps.append(load_episode(src / "episodes" / f"{name}.npz"))
                splits.append(split)
                recs.append({"source": str(src), "source_name": name})
    if not eps:
        raise ValueError(f"no episodes in {[str(s) for s in sources]}")
    out = Path(out)
    if (out / "meta.json").exists():
        raise ValueError(f"{out} already holds a dataset: choose another --out")
    meta = write_dataset(
        out, eps, splits, source={"type": "merged", "sources": [str(s) for s in sources]}, records=recs
    )
    if meta["stats"]:
        meta["stats"]["goal_scale"] = np.full(2, reach / math.sqrt(2.0))
        write_meta(out, meta)
    return meta
