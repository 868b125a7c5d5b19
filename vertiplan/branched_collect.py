"""Collecting branched MuJoCo rollouts (the library behind `vertiplan collect --branched`).

The dataset, its labels, seeds and loading are core (:mod:`vertiplan.data.branched`, which documents
the format); collecting drives an MPPI pipeline, so it sits above the planners, here.

    from vertiplan.branched_collect import collect_branched
    from vertiplan.data.branched import BranchedConfig
    collect_branched("data/branched_train", BranchedConfig(split="train", states=80), workers=2)
"""

from __future__ import annotations

import ctypes
import json
import math
import multiprocessing
import signal
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from vertiplan.data.branched import (
    CATEGORIES,
    FAILURES,
    FORMAT,
    FORMAT_VERSION,
    SEEDS_PER_RUN,
    SPLITS,
    BranchedConfig,
    categorize,
    check_version,
    episode_path,
    episode_terrain,
    failure_labels,
    load_branched,
    local_roughness,
    map_digest,
    read_episode,
    terrain_map,
    terrain_seed,
)
from vertiplan.executors import make_executor
from vertiplan.files import atomic_path, atomic_write_text
from vertiplan.machine import installed_version
from vertiplan.models import DEFAULTS, weights_stem
from vertiplan.models.checkpoint import file_sha256
from vertiplan.planners.pipelines import MPPI_PIPELINES, check_planner_name, make_planner, pipeline_spec
from vertiplan.sim import Simulator
from vertiplan.types import DT, Goal, RobotSpec, State

__all__ = ["branch_actions", "collect_branched", "collect_branched_episode"]


def branch_actions(planner: Any, seed: int, C: int, continuation: str) -> tuple[np.ndarray, np.ndarray]:
    """K sequences drawn as ``planner``'s MPPI draws them, around its nominal plan after a solve.

    Uses the optimiser's own :meth:`~vertiplan.planners.mppi.MPPI.sample_noise` (same sigma, smoothing,
    K, H) with a generator seeded by ``seed`` swapped in, so the planner's own random stream -- and the
    episode it drives -- is untouched. Returns (U (H, 2) the nominal, actions (K, H + C, 2)): sample 0
    is the nominal (``include_nominal``), all clamped to [-1, 1], then ``C`` continuation steps.
    """
    opt = planner.optimizer
    U = opt.U.detach().clone().float().cpu()
    own = opt.generator
    gen = torch.Generator(device=opt.device)
    gen.manual_seed(int(seed))
    try:
        opt.generator = gen
        eps = opt.sample_noise().float().cpu()
    finally:
        opt.generator = own
    if opt.settings.include_nominal:
        eps[0] = 0.0
    V = (U + eps).clamp(-1.0, 1.0).double().numpy()
    if C:
        tail = V[:, -1:] if continuation == "hold" else np.zeros_like(V[:, -1:])
        V = np.concatenate([V, np.repeat(tail, C, 1)], 1)
    return U.double().numpy(), np.clip(V, -1.0, 1.0)


_ROW_KEYS = (
    "U", "actions", "poses", "failure", "fail_step", "state_pose", "state_poses", "state_actions",
    "state_velocity", "sim_state", "state_time", "step", "speed", "roughness", "category",
)  # fmt: skip
"""The per-state arrays of an episode file (leading dimension: its kept states)."""


def _branch_at(
    sim: Any, planner: Any, state: State, t: int, cfg: BranchedConfig, seed: int
) -> dict[str, Any]:
    """Branch at ``state`` (step ``t``): draw the samples, roll them out in MuJoCo, label them."""
    U, V = branch_actions(planner, seed, cfg.C, cfg.continuation)
    P = sim.rollout(V, state.sim_state)
    code, fstep = failure_labels(P, V, state.poses, state.actions, sim.map.bounds, sim.robot)
    speed = float(np.hypot(*state.velocity[:2]))
    rough = local_roughness(sim.map, state.pose[:2])
    return {
        "U": U, "actions": V, "poses": P, "failure": code, "fail_step": fstep,
        "state_pose": state.pose, "state_poses": state.poses, "state_actions": state.actions,
        "state_velocity": state.velocity, "sim_state": state.sim_state, "state_time": state.time,
        "step": t, "speed": speed, "roughness": rough, "category": categorize(speed, rough),
    }  # fmt: skip


def _pack(rows: dict[str, list[Any]], cfg: BranchedConfig, n_phys: int) -> dict[str, np.ndarray]:
    """The kept states' rows as arrays (float32 for the bulky ones; MuJoCo's state stays float64)."""
    f32 = {"U", "actions", "poses", "state_velocity"}
    out = {}
    for k, v in rows.items():
        if k == "category":
            out[k] = np.asarray(v, dtype="<U16")
        elif k in ("failure", "fail_step", "step"):
            out[k] = np.asarray(v, dtype=np.int16)
        else:
            out[k] = np.asarray(v, dtype=np.float32 if k in f32 else np.float64)
    if not rows["step"]:  # keep the shapes, so a state-less episode still loads and concatenates
        T = cfg.H + cfg.C
        out.update(
            U=np.zeros((0, cfg.H, 2), np.float32),
            actions=np.zeros((0, cfg.K, T, 2), np.float32),
            poses=np.zeros((0, cfg.K, T, 6), np.float32),
            failure=np.zeros((0, cfg.K), np.int16),
            fail_step=np.zeros((0, cfg.K), np.int16),
            state_pose=np.zeros((0, 6)),
            state_poses=np.zeros((0, 20, 6)),
            state_actions=np.zeros((0, 20, 2)),
            state_velocity=np.zeros((0, 6), np.float32),
            sim_state=np.zeros((0, n_phys)),
        )
    return out


def collect_branched_episode(cfg: BranchedConfig, i: int) -> dict[str, np.ndarray]:
    """Drive episode ``i`` and branch at its kept states -> the arrays of its .npz file.

    A pure function of (cfg, i) (module docstring). ValueError if the policy cannot be built here
    (e.g. missing weights) or is not an MPPI pipeline."""
    ref = episode_terrain(cfg, i)
    m = terrain_map(ref)
    robot = RobotSpec.from_dict(cfg.robot)
    ss = np.random.SeedSequence([cfg.seed, list(SPLITS).index(cfg.split), 78, i])
    planner_seed, branch_seed = (int(s.generate_state(1)[0] & 0x7FFFFFFF) for s in ss.spawn(2))
    planner = make_planner(cfg.policy, map=m, seed=planner_seed, K=cfg.K, H=cfg.H)
    if not hasattr(planner, "optimizer"):
        raise ValueError(f"policy {cfg.policy!r} is not an MPPI pipeline (no optimiser to sample from)")
    sim = Simulator(m, robot=robot, seed=0, n_threads=1)
    goal = Goal(x=ref["goal"][0], y=ref["goal"][1])
    rows: dict[str, list[Any]] = {k: [] for k in _ROW_KEYS}
    failure, plan_s, roll_s = "none", 0.0, 0.0
    state = sim.reset(tuple(ref["start"]))
    if sim.failure is None:
        planner.reset(seed=planner_seed)
        n_steps = int(round(ref["max_time"] / DT))
        for t in range(n_steps):
            t0 = time.perf_counter()
            with torch.inference_mode():
                plan = planner.plan(state, goal)
            plan_s += time.perf_counter() - t0
            if t % cfg.stride == 0:
                t0 = time.perf_counter()
                for k, v in _branch_at(sim, planner, state, t, cfg, branch_seed + t).items():
                    rows[k].append(v)
                roll_s += time.perf_counter() - t0
                if len(rows["step"]) >= cfg.per_episode:
                    break
            state = sim.step(np.clip(plan.actions[0], -1.0, 1.0))
            if sim.failure is not None:
                failure = sim.failure
                break
            if math.hypot(state.pose[0] - goal.x, state.pose[1] - goal.y) <= goal.tolerance:
                failure = "goal"
                break
    else:
        failure = f"reset_{sim.failure}"
    out = _pack(rows, cfg, sim.get_physics_state().size)
    info = {
        "episode": i,
        "terrain": ref,
        "map_digest": map_digest(m),
        "ending": failure,
        "mujoco": installed_version("mujoco"),
        "config": cfg.content(),
        "costs": {t.name: float(t.weight) for t in planner.costs.terms},  # what the policy optimised
        "planner_seed": planner_seed,
        "branch_seed": branch_seed,
        "plan_s": round(plan_s, 4),
        "rollout_s": round(roll_s, 4),
    }
    out["info"] = np.asarray(json.dumps(info, sort_keys=True))
    return out


def _init_worker() -> None:
    torch.set_num_threads(1)
    if sys.platform.startswith("linux"):  # die with the parent (see vertiplan.data.collect)
        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM))
        except (OSError, AttributeError):
            pass


def _job(cfg_dict: dict[str, Any], i: int) -> tuple[int, dict[str, np.ndarray], float]:
    t0 = time.process_time()
    arrays = collect_branched_episode(BranchedConfig(**cfg_dict), i)
    return i, arrays, time.process_time() - t0


def _save(path: Path, arrays: dict[str, np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)


def policy_weights(policy: str) -> str | None:
    """sha256 of the shipped weights the MPPI pipeline ``policy`` drives with (None: a model without
    weights, e.g. kinematic). The same pipeline name with other weights drives other episodes."""
    model = pipeline_spec(policy).dynamics
    if model not in DEFAULTS:
        return None
    stem = weights_stem(model)
    return file_sha256(stem.with_name(stem.name + ".safetensors"))


def _new_meta(cfg: BranchedConfig) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "simulator": {"mujoco": installed_version("mujoco"), "physics_dt": 0.002},
        "config": asdict(cfg),
        "content": cfg.content(),
        "policy_weights": policy_weights(cfg.policy),
        "terrain_seed_range": [terrain_seed(cfg.split, cfg.seed, 0), terrain_seed(cfg.split, cfg.seed, 999)],
        "complete": False,
    }


def _check_meta(out: Path, cfg: BranchedConfig) -> None:
    meta_path = out / "meta.json"
    if not meta_path.exists():
        if (out / "episodes").exists() and any((out / "episodes").glob("ep_*.npz")):
            raise ValueError(f"{out} has episode files but no meta.json: not a branched dataset folder")
        return
    meta = json.loads(meta_path.read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(f"{out} holds a {meta.get('format')!r} dataset, not a branched one")
    check_version(meta["simulator"].get("mujoco"), str(out))
    if meta.get("content") != cfg.content():
        raise ValueError(
            f"{out} was collected with other settings ({meta.get('content')}); use a new --out "
            "or the same settings to resume"
        )
    # folders from before the weights were recorded have no key: nothing to compare them with
    if "policy_weights" in meta and meta["policy_weights"] != policy_weights(cfg.policy):
        raise ValueError(
            f"{out} was driven by {cfg.policy} with other weights (sha256 {meta['policy_weights']}); "
            "a resume would mix two policies in one dataset: use a new --out"
        )


def _scan_existing(out: Path, cfg: BranchedConfig) -> tuple[dict[int, int], dict[int, float]]:
    """Episodes already in ``out`` -> ({index: states}, {index: CPU s}); corrupt or truncated files
    (a killed write) are removed to be simulated again; another MuJoCo version is refused."""
    done: dict[int, int] = {}
    cpu: dict[int, float] = {}
    for p in sorted((out / "episodes").glob("ep_*.npz")) if (out / "episodes").exists() else []:
        try:
            d = read_episode(p)
            ok = d["info"]["config"] == cfg.content() and d["info"]["episode"] == int(p.stem[3:])
        except Exception:  # noqa: BLE001 - a truncated or corrupt file: simulate it again
            ok = False
        if ok:
            check_version(d["info"].get("mujoco"), str(p))  # never mix versions in one folder
            done[int(p.stem[3:])] = int(d["step"].shape[0])
            cpu[int(p.stem[3:])] = float(d["info"].get("cpu_s", 0.0))
        else:
            p.unlink()
    return done, cpu


def _prefix(done: dict[int, int], states: int) -> tuple[int, int | None]:
    """(states in the prefix of finished episodes 0, 1, ..., index of its last episode once the
    prefix holds ``states``, else None)."""
    n, i = 0, 0
    while i in done:
        n += done[i]
        if n >= states:
            return n, i
        i += 1
    return n, None


def _run_jobs(
    out: Path,
    cfg: BranchedConfig,
    done: dict[int, int],
    cpu: dict[int, float],
    ex: Any,
    workers: int,
    bar: Any,
) -> None:
    """Keep ``workers`` episodes in flight on ``ex`` until the finished prefix holds ``cfg.states``
    states; save each episode (atomically) as it comes back, updating ``done`` / ``cpu``."""
    inflight: list[tuple[Any, int]] = []  # (handle, episode); inline handles are not hashable
    cfg_dict = asdict(cfg)
    nxt = 0
    while True:
        n, last = _prefix(done, cfg.states)
        bar.n = min(n, cfg.states)
        bar.refresh()
        if last is not None:
            break
        # optimistic: stop submitting once done + running episodes could fill the dataset
        guess = sum(done.values()) + cfg.per_episode * len(inflight)
        while len(inflight) < workers and guess < cfg.states:
            while nxt in done or any(nxt == j for _, j in inflight):
                nxt += 1
            if nxt >= SEEDS_PER_RUN:
                break
            inflight.append((ex.submit(_job, cfg_dict, nxt), nxt))
            guess += cfg.per_episode
        if not inflight:
            if nxt >= SEEDS_PER_RUN:
                raise ValueError(f"{SEEDS_PER_RUN} episodes gave fewer than {cfg.states} states")
            continue
        finished, _ = ex.wait([h for h, _ in inflight])
        for h in finished:
            i = next(j for hh, j in inflight if hh is h)
            inflight = [(hh, j) for hh, j in inflight if hh is not h]
            _, arrays, cpu_s = ex.result(h)
            info = json.loads(str(arrays["info"]))
            info["cpu_s"] = round(cpu_s, 3)
            arrays["info"] = np.asarray(json.dumps(info, sort_keys=True))
            _save(episode_path(out, i), arrays)
            done[i], cpu[i] = int(arrays["step"].shape[0]), cpu_s
    ex.cancel([h for h, _ in inflight])


def _check_policy(cfg: BranchedConfig) -> None:
    """ValueError unless ``cfg.policy`` is a local MPPI pipeline that can be built here (its weights
    load): one clear error now, not one per worker later."""
    check_planner_name(cfg.policy)
    if cfg.policy not in MPPI_PIPELINES or cfg.policy.startswith("ompl-") or cfg.policy == "oracle-mppi":
        raise ValueError(f"policy must be a local MPPI pipeline (e.g. kinematic-mppi), got {cfg.policy!r}")
    if not hasattr(make_planner(cfg.policy, K=cfg.K, H=cfg.H), "optimizer"):
        raise ValueError(f"policy {cfg.policy!r} is not an MPPI pipeline (no optimiser to sample from)")


def collect_branched(
    out: str | Path,
    cfg: BranchedConfig,
    workers: int = 1,
    *,
    progress: bool = True,
    executor: str = "process",
    ray_address: str | None = None,
) -> dict[str, Any]:
    """Collect (or resume) the branched dataset ``cfg`` into ``out`` (module docstring).

    Runs episodes on ``executor`` (:mod:`vertiplan.executors`) with ``workers`` processes, a progress
    bar over states on stderr. Returns a summary: states, episodes, categories, failures, CPU seconds.
    """
    _check_policy(cfg)
    out = Path(out)
    _check_meta(out, cfg)
    out.mkdir(parents=True, exist_ok=True)
    meta = _new_meta(cfg)
    if not (out / "meta.json").exists():
        atomic_write_text(out / "meta.json", json.dumps(meta, indent=1) + "\n")
    elif "policy_weights" not in json.loads((out / "meta.json").read_text()):
        meta.pop("policy_weights")  # an older folder: which weights drove it is not known
    done, cpu = _scan_existing(out, cfg)
    reused = len(done)

    bar = tqdm(
        total=cfg.states, unit="state", desc=f"branched {cfg.split}", disable=not progress, file=sys.stderr
    )
    t_wall = time.perf_counter()
    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    try:
        with make_executor(
            executor, workers, ray_address=ray_address, start_method=method, initializer=_init_worker
        ) as ex:
            _run_jobs(out, cfg, done, cpu, ex, workers, bar)
    finally:
        bar.close()
    last = _prefix(done, cfg.states)[1]
    assert last is not None
    for i in [j for j in done if j > last]:  # run ahead past the prefix: not part of the dataset
        episode_path(out, i).unlink(missing_ok=True)
        done.pop(i)
    meta.update(
        complete=True,
        episodes=last + 1,
        states=cfg.states,
        cpu_s=round(sum(cpu[i] for i in range(last + 1)), 2),
    )
    atomic_write_text(out / "meta.json", json.dumps(meta, indent=1) + "\n")
    ds = load_branched(out)
    return {
        "out": str(out),
        "states": len(ds),
        "episodes": last + 1,
        "reused": reused,
        "categories": {c: int((ds.category == c).sum()) for c in CATEGORIES},
        "failures": {f: int((ds.failure == k).sum()) for k, f in enumerate(FAILURES)},
        "sample_steps": int(len(ds) * cfg.K * (cfg.H + cfg.C)),
        "cpu_s": meta["cpu_s"],
        "wall_s": round(time.perf_counter() - t_wall, 2),
    }
