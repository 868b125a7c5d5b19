"""Simulated driving-data collection (the library behind `vertiplan collect`).

    vertiplan collect --out data/sim --minutes-rock 30 --minutes-flat 30 --workers 2 --seed 0

Like the VertiCoder paper's data: teleoperation-like driving (:class:`TeleopPolicy`) at 10 Hz, by
default 30 simulated minutes on rock testbeds and 30 on flat ground, in the MuJoCo
:class:`~vertiplan.sim.Simulator`. Episodes end on failure (rollover / stuck / off_map) or after
``episode_seconds`` and restart at a random flat-ish spot.

Determinism. Episodes form two streams, "rock" and "flat"; episode k of a stream is a pure function
of (seed, stream, k): its terrain is terrain ``j = k // episodes_per_terrain`` of that stream
(generator seed derived from (seed, stream, j)), its start pose, policy noise and simulator seed come
from ``numpy.random.SeedSequence([seed, stream, k])``. The files are ``ep_{2k + stream}.npz``
(stream 0 = rock, 1 = flat). A stream's dataset is the shortest prefix k = 0..K whose durations
add up to its minutes; episodes simulated past that cut-off (parallel workers run ahead) are
deleted. So the dataset is identical, byte for byte, for any number of workers and any scheduling.

Resuming. Each episode is written atomically (temporary file + ``os.replace``), ``meta.json`` says
``complete: false`` until the end. Rerunning the same command validates the episodes already there
(corrupt or truncated ones are re-collected), simulates only the missing ones and writes
``meta.json``; so a killed run continues where it stopped, without duplicates or lost episodes.
A finished dataset can be grown (rerun with more minutes: the existing episodes are the prefix of
the larger dataset), never silently shrunk.

Split. Test episodes are those driven on held-out terrains: per stream, about ``test_fraction`` of
the terrains used (at least one when a stream used two or more), chosen by a seeded hash. The test
split therefore measures generalisation to unseen terrain. Statistics come from the train split only.
"""

from __future__ import annotations

import ctypes
import json
import math
import multiprocessing
import re
import signal
import sys
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from vertiplan.checks import resolve_robot
from vertiplan.data.dataset import compute_stats
from vertiplan.data.format import (
    Episode,
    EpisodeError,
    episode_name,
    load_episode,
    new_meta,
    read_meta,
    reference_map,
    save_episode,
    write_meta,
)
from vertiplan.data.policy import TeleopConfig, TeleopPolicy, sample_start_pose
from vertiplan.executors import EXECUTORS, make_executor
from vertiplan.machine import installed_version
from vertiplan.sim import Simulator
from vertiplan.terrain import generate
from vertiplan.types import DT, RobotSpec

__all__ = ["CollectConfig", "collect", "collect_episode", "terrain_reference"]

KINDS = ("rock", "flat")
DEFAULT_PARAMS = {"rock": {}, "flat": {"length": 6.0, "width": 4.0}}
"""Generator params per stream: the paper's 3.1 x 1.3 m testbed at 1 cm; a 6 x 4 m flat floor."""
_EP_RE = re.compile(r"^ep_(\d{5,})\.npz$")


@dataclass
class CollectConfig:
    """Everything that defines a simulated dataset (see the module docstring)."""

    seed: int = 0
    minutes_rock: float = 30.0
    minutes_flat: float = 30.0
    episode_seconds: float = 30.0
    episodes_per_terrain: int = 2
    test_fraction: float = 0.1
    rock_generator: str = "rock_testbed"
    rock_params: dict[str, Any] = field(default_factory=lambda: dict(DEFAULT_PARAMS["rock"]))
    flat_generator: str = "flat"
    flat_params: dict[str, Any] = field(default_factory=lambda: dict(DEFAULT_PARAMS["flat"]))
    friction_jitter: float = 0.0
    robot: dict[str, float] = field(default_factory=lambda: RobotSpec.v4w().to_dict())
    policy: dict[str, Any] = field(default_factory=lambda: TeleopConfig().to_dict())

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or int(self.seed) != self.seed or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        self.seed = int(self.seed)
        for name in ("minutes_rock", "minutes_flat"):
            v = float(getattr(self, name))
            if not math.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {v}")
            setattr(self, name, v)
        if self.minutes_rock + self.minutes_flat <= 0:
            raise ValueError("nothing to collect: minutes_rock and minutes_flat are both 0")
        self.episode_seconds = float(self.episode_seconds)
        if not math.isfinite(self.episode_seconds) or self.episode_seconds < 2 * DT:
            raise ValueError(f"episode_seconds must be at least {2 * DT} s, got {self.episode_seconds}")
        if int(self.episodes_per_terrain) != self.episodes_per_terrain or self.episodes_per_terrain < 1:
            raise ValueError(
                f"episodes_per_terrain must be a positive integer, got {self.episodes_per_terrain}"
            )
        self.episodes_per_terrain = int(self.episodes_per_terrain)
        self.test_fraction = float(self.test_fraction)
        if not 0.0 <= self.test_fraction < 1.0:
            raise ValueError(f"test_fraction must be in [0, 1), got {self.test_fraction}")
        if not 0.0 <= float(self.friction_jitter) < 1.0:
            raise ValueError(f"friction_jitter must be in [0, 1), got {self.friction_jitter}")
        for name in ("rock_params", "flat_params"):
            if not isinstance(getattr(self, name), dict):
                raise ValueError(f"{name} must be a dict of generator parameters")
        RobotSpec.from_dict(self.robot)  # validates
        TeleopConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in self.policy.items()})

    def minutes(self, kind: str) -> float:
        return self.minutes_rock if kind == "rock" else self.minutes_flat

    def generator(self, kind: str) -> tuple[str, dict[str, Any]]:
        if kind == "rock":
            return self.rock_generator, self.rock_params
        return self.flat_generator, self.flat_params

    def content(self) -> dict[str, Any]:
        """The settings that define each episode's contents (not how many, not the split)."""
        d = json.loads(json.dumps(asdict(self)))
        for k in ("minutes_rock", "minutes_flat", "test_fraction"):
            d.pop(k)
        return d


def _derived_seed(*words: int) -> int:
    return int(np.random.SeedSequence([int(w) for w in words]).generate_state(1)[0] & 0x7FFFFFFF)


def terrain_reference(cfg: CollectConfig, kind: str, j: int) -> dict[str, Any]:
    """Terrain reference of terrain ``j`` of stream ``kind`` (what episodes store)."""
    name, params = cfg.generator(kind)
    return {
        "generator": name,
        "seed": _derived_seed(cfg.seed, KINDS.index(kind), 1_000_003, j),
        "params": params,
    }


def collect_episode(cfg: CollectConfig, kind: str, k: int) -> Episode:
    """Simulate episode ``k`` of stream ``kind`` ("rock" | "flat"): a pure function of (cfg, kind, k)."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    kind_id = KINDS.index(kind)
    j = k // cfg.episodes_per_terrain
    ref = terrain_reference(cfg, kind, j)
    m = reference_map(ref)
    robot = RobotSpec.from_dict(cfg.robot)
    ss = np.random.SeedSequence([cfg.seed, kind_id, k])
    rng_start, rng_policy, rng_sim = (np.random.default_rng(s) for s in ss.spawn(3))
    sim = Simulator(m, robot=robot, seed=int(rng_sim.integers(2**31)), friction_jitter=cfg.friction_jitter)
    policy_cfg = TeleopConfig(**{k_: tuple(v) if isinstance(v, list) else v for k_, v in cfg.policy.items()})
    state, start = None, None
    for _ in range(10):  # a spot the robot cannot stand on (rare): try another one
        start = sample_start_pose(m, rng_start, robot)
        try:
            state = sim.reset(start)
        except ValueError:
            continue
        if sim.failure is None:
            break
    if state is None or sim.failure is not None:
        raise RuntimeError(f"no valid start pose found on terrain {ref}")
    policy = TeleopPolicy(m, rng_policy, policy_cfg)
    policy.reset(state)
    n_steps = int(round(cfg.episode_seconds / DT))
    poses, actions, vels = [state.pose], [], [state.velocity]
    for _ in range(n_steps):
        a = policy.act(state)
        state = sim.step(a)
        actions.append(a)
        poses.append(state.pose)
        vels.append(state.velocity)
        if sim.failure is not None:
            break
    return Episode(
        poses=np.asarray(poses),
        actions=np.asarray(actions, dtype=np.float32),
        failure=sim.failure or "none",
        terrain=ref,
        kind=kind,
        starts_at_rest=True,
        info={
            "index": 2 * k + kind_id,
            "stream_index": k,
            "terrain_index": j,
            "seed": cfg.seed,
            "start": start,
        },
        velocities=np.asarray(vels, dtype=np.float32),
    )


def _init_worker() -> None:
    torch.set_num_threads(1)
    if sys.platform.startswith("linux"):
        # Die with the parent: a killed `vertiplan collect` must not leave workers behind (an
        # episode they were writing is only a temporary file, removed on resume).
        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass


def _job(cfg_dict: dict[str, Any], kind: str, k: int) -> tuple[str, int, Episode, float]:
    """Worker (any executor): simulate one episode; returns (kind, k, episode, wall s). The caller
    writes it, so a Ray worker on another machine never needs the dataset's file system."""
    t0 = time.perf_counter()
    ep = collect_episode(CollectConfig(**cfg_dict), kind, k)
    return kind, k, ep, time.perf_counter() - t0


class _Plan:
    """Which episodes exist / are running / are needed, per stream."""

    def __init__(self, cfg: CollectConfig) -> None:
        self.cfg = cfg
        self.done: dict[str, dict[int, tuple[int, str]]] = {k: {} for k in KINDS}
        self.running: dict[str, set[int]] = {k: set() for k in KINDS}

    def budget(self, kind: str) -> int:
        """Steps needed in stream ``kind``."""
        return int(round(self.cfg.minutes(kind) * 60.0 / DT))

    def cutoff(self, kind: str) -> int | None:
        """Last k of the shortest complete prefix covering the budget, or None if not covered yet."""
        need, total, k = self.budget(kind), 0, 0
        if need <= 0:
            return -1
        while k in self.done[kind]:
            total += self.done[kind][k][0]
            if total >= need:
                return k
            k += 1
        return None

    def covered_steps(self, kind: str) -> int:
        return min(self.budget(kind), sum(s for s, _ in self.done[kind].values()))

    def next_job(self) -> tuple[str, int] | None:
        best = None
        for kind in KINDS:
            if self.cutoff(kind) is not None:
                continue
            done, running = self.done[kind], self.running[kind]
            k = 0
            while k in done or k in running:
                k += 1
            gap = bool(done) and k < max(done)
            lengths = [s for s, _ in done.values()]
            est = float(np.mean(lengths)) if lengths else self.cfg.episode_seconds / DT
            committed = sum(lengths) + len(running) * est
            if gap or not running or committed < self.budget(kind):
                i = 2 * k + KINDS.index(kind)
                if best is None or i < best[0]:
                    best = (i, kind, k)
        return None if best is None else (best[1], best[2])

    def finished(self) -> bool:
        return all(self.cutoff(k) is not None for k in KINDS)


def _choose_test_terrains(cfg: CollectConfig, kind: str, terrains: list[int]) -> set[int]:
    n = len(terrains)
    if cfg.test_fraction <= 0 or n < 2:
        return set()
    n_test = min(n - 1, max(1, int(round(cfg.test_fraction * n))))
    order = sorted(terrains, key=lambda j: (_derived_seed(cfg.seed, KINDS.index(kind), 2_000_003, j), j))
    return set(order[:n_test])


def _warn_on_version_change(out: Path, meta: dict) -> None:
    """Resuming a dataset made with another MuJoCo mixes two physics in one dataset: say so."""
    made = meta.get("versions", {}).get("mujoco")
    now = installed_version("mujoco")
    if made != now:
        warnings.warn(
            f"{out} was collected with mujoco {made or 'of an unrecorded version'}, this is mujoco {now}: "
            "resumed episodes come from other physics (use another --out for a clean dataset)",
            stacklevel=3,
        )


def _check_out_dir(out: Path, cfg: CollectConfig) -> None:
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")
    if not out.exists():
        return
    meta_path = out / "meta.json"
    if meta_path.exists():
        old = read_meta(out, require_complete=False)
        src = old.get("source", {})
        if src.get("type") != "sim":
            raise ValueError(f"{out} holds a dataset made by {src.get('type')!r}, not by `vertiplan collect`")
        old_content = {k: v for k, v in src.get("config", {}).items() if k in cfg.content()}
        if old_content != cfg.content():
            diff = sorted(k for k in cfg.content() if old_content.get(k) != cfg.content()[k])
            raise ValueError(
                f"{out} holds a collection made with other settings ({', '.join(diff)} differ); "
                "rerun with the same settings to resume it, or choose another --out"
            )
        old_tf = src.get("config", {}).get("test_fraction")
        if old_tf is not None and float(old_tf) != cfg.test_fraction:
            # the split is part of the dataset: resuming with another fraction would re-split it
            raise ValueError(
                f"{out} was collected with --test-fraction {old_tf}, not {cfg.test_fraction}: a "
                "different fraction would re-split the existing episodes; rerun with "
                f"--test-fraction {old_tf} or choose another --out"
            )
        _warn_on_version_change(out, old)
        if old.get("complete"):
            oc = src.get("config", {})
            for key in ("minutes_rock", "minutes_flat"):
                if getattr(cfg, key) < float(oc.get(key, 0.0)):
                    raise ValueError(
                        f"{out} already holds a finished dataset with {key} = {oc.get(key)}; it can grow "
                        f"but not shrink (asked {getattr(cfg, key)}); choose another --out for a smaller one"
                    )
        return
    others = [p.name for p in out.iterdir() if p.name != "episodes"]
    if others:
        raise ValueError(f"--out {out} is not empty and is not a vertiplan dataset (has {others[:5]})")


def _check_executor(workers: int, executor: str, ray_address: str | None) -> None:
    """ValueError for a bad worker count, executor name or a Ray address without Ray."""
    if int(workers) != workers or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers}")
    if executor not in EXECUTORS:
        raise ValueError(f"executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if ray_address and executor != "ray":
        raise ValueError("ray_address needs executor='ray'")


def _check_generators(cfg: CollectConfig) -> None:
    """Fail fast on bad generator names / params (the generator's ValueError names the problem)."""
    for kind in KINDS:
        if cfg.minutes(kind) > 0:
            ref = terrain_reference(cfg, kind, 0)
            generate(ref["generator"], seed=ref["seed"], **ref["params"])


def collect(
    out: str | Path,
    *,
    minutes_rock: float = 30.0,
    minutes_flat: float = 30.0,
    workers: int = 2,
    seed: int = 0,
    test_fraction: float = 0.1,
    episode_seconds: float = 30.0,
    episodes_per_terrain: int = 2,
    rock_params: dict[str, Any] | None = None,
    flat_params: dict[str, Any] | None = None,
    rock_generator: str = "rock_testbed",
    friction_jitter: float = 0.0,
    robot: RobotSpec | None = None,
    progress: bool = True,
    start_method: str | None = None,
    executor: str = "process",
    ray_address: str | None = None,
) -> dict[str, Any]:
    """Collect (or resume collecting) a simulated dataset into ``out``; see the module docstring.

    ``executor``: "process" (a local pool of ``workers`` processes; 1 = in this process) or "ray"
    (each episode a Ray task, ``workers`` of them in flight, on a local Ray instance or the cluster
    at ``ray_address``; :mod:`vertiplan.executors`, shared with the closed-loop suite). Episodes come
    back to this process, which alone writes ``out``; the dataset is the same for every executor.

    ``rock_generator``: the terrain generator of the "rock" stream (default the rock testbed; e.g.
    ``"slope_course"`` for a dataset of ramps and side slopes, with ``minutes_flat=0``).

    ``start_method``: multiprocessing start method of the workers (default "fork" where the
    platform has it: workers start instantly and need no ``if __name__ == "__main__"`` guard; they
    never touch torch, so forking a process that has used torch is safe; else "spawn").

    Returns a summary: episodes per split, simulated minutes per stream, failure counts, wall
    seconds, simulated seconds simulated in this call (``simulated_now``), and the number of
    episodes that were already there (``reused``).
    """
    _check_executor(workers, executor, ray_address)
    cfg = CollectConfig(
        seed=seed,
        minutes_rock=minutes_rock,
        minutes_flat=minutes_flat,
        episode_seconds=episode_seconds,
        episodes_per_terrain=episodes_per_terrain,
        test_fraction=test_fraction,
        rock_generator=rock_generator,
        rock_params=dict(DEFAULT_PARAMS["rock"] if rock_params is None else rock_params),
        flat_params=dict(DEFAULT_PARAMS["flat"] if flat_params is None else flat_params),
        friction_jitter=friction_jitter,
        robot=resolve_robot(robot).to_dict(),
    )
    out = Path(out)
    _check_out_dir(out, cfg)
    _check_generators(cfg)
    t_start = time.perf_counter()
    ep_dir = out / "episodes"
    ep_dir.mkdir(parents=True, exist_ok=True)
    source = {"type": "sim", "config": asdict(cfg), "kinds": list(KINDS)}
    meta = new_meta(cfg.robot, source)
    write_meta(out, meta)

    plan = _Plan(cfg)
    _scan_existing(ep_dir, cfg, plan)
    reused = sum(len(d) for d in plan.done.values())

    simulated_now = _simulate(
        out, cfg, plan, int(workers), start_method, progress, executor=executor, ray_address=ray_address
    )
    records, splits = _finish(out, cfg, plan, meta)
    summary = _summary(out, records, splits, reused, simulated_now, workers)
    summary["wall_s"] = time.perf_counter() - t_start
    return summary


def _finish(out: Path, cfg: CollectConfig, plan: _Plan, meta: dict[str, Any]) -> tuple[list, dict]:
    """Cut the streams to their budgets and write the complete ``meta.json`` (episodes, splits,
    train-only stats); returns (episode records, splits)."""
    ep_dir = out / "episodes"
    records = _cut_to_budget(ep_dir, cfg, plan)
    records.sort(key=lambda r: r["name"])
    splits = {s: [r["name"] for r in records if r["split"] == s] for s in ("train", "test")}
    train_eps = (load_episode(ep_dir / f"{n}.npz") for n in splits["train"])
    meta["episodes"] = records
    meta["splits"] = splits
    meta["stats"] = compute_stats(train_eps) if splits["train"] else {}
    meta["complete"] = True
    write_meta(out, meta)
    return records, splits


def _scan_existing(ep_dir: Path, cfg: CollectConfig, plan: _Plan) -> None:
    """Record the valid episodes already in ``ep_dir`` in ``plan.done``; delete leftovers, corrupt
    files and episodes of other settings (they are simulated again)."""
    for f in sorted(ep_dir.iterdir()):
        if ".tmp" in f.name:  # left by a killed writer; the episode will be simulated again
            f.unlink()
            continue
        mt = _EP_RE.match(f.name)
        if not mt:
            continue
        i = int(mt.group(1))
        kind, k = KINDS[i % 2], i // 2
        try:
            ep = load_episode(f)
        except EpisodeError as exc:
            warnings.warn(f"re-collecting {f.name}: {exc}", stacklevel=3)
            f.unlink()
            continue
        if ep.kind != kind or ep.info.get("stream_index") != k or ep.info.get("seed") != cfg.seed:
            warnings.warn(f"re-collecting {f.name}: it does not match these settings", stacklevel=3)
            f.unlink()
            continue
        plan.done[kind][k] = (ep.steps, ep.failure)


def _simulate(
    out: Path,
    cfg: CollectConfig,
    plan: _Plan,
    workers: int,
    start_method: str | None,
    progress: bool,
    executor: str = "process",
    ray_address: str | None = None,
) -> int:
    """Simulate what ``plan`` still needs (a progress bar over simulated minutes) on ``executor``
    (:mod:`vertiplan.executors`); returns the steps simulated."""
    total_min = cfg.minutes_rock + cfg.minutes_flat
    bar = tqdm(
        total=round(total_min, 3), unit="sim-min", desc="collect", disable=not progress, file=sys.stderr
    )

    def refresh() -> None:
        cov = sum(plan.covered_steps(k) for k in KINDS) * DT / 60.0
        bar.n = round(min(cov, total_min), 3)
        bar.refresh()

    refresh()
    method = start_method or ("fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn")
    try:
        with make_executor(
            executor, workers, ray_address=ray_address, start_method=method, initializer=_init_worker
        ) as ex:
            return _run_jobs(out, cfg, plan, ex, workers, refresh)
    finally:
        bar.close()


def _run_jobs(out: Path, cfg: CollectConfig, plan: _Plan, ex: Any, slots: int, refresh: Any) -> int:
    """Keep ``slots`` episodes in flight on ``ex``; save each (atomically) as it comes back."""
    simulated, cfg_dict = 0, asdict(cfg)
    inflight: list[tuple[Any, tuple[str, int]]] = []
    try:
        while True:
            while len(inflight) < slots and (job := plan.next_job()) is not None:
                inflight.append((ex.submit(_job, cfg_dict, *job), job))
                plan.running[job[0]].add(job[1])
            if not inflight:
                break
            finished, _ = ex.wait([h for h, _ in inflight])
            for h in finished:
                kind, k = next(j for hh, j in inflight if hh is h)
                inflight = [(hh, j) for hh, j in inflight if hh is not h]
                plan.running[kind].discard(k)
                _, _, ep, _ = ex.result(h)
                save_episode(out / "episodes" / f"{episode_name(2 * k + KINDS.index(kind))}.npz", ep)
                plan.done[kind][k] = (ep.steps, ep.failure)
                simulated += ep.steps
            refresh()
    except BaseException:
        ex.cancel([h for h, _ in inflight])
        raise
    return simulated


def _cut_to_budget(ep_dir: Path, cfg: CollectConfig, plan: _Plan) -> list[dict[str, Any]]:
    """Cut each stream at its budget and return the episode records (with their split).

    Episodes simulated past the cut-off are removed, so that the dataset does not depend on how many
    workers ran ahead."""
    records = []
    for kind in KINDS:
        cut = plan.cutoff(kind)
        assert cut is not None
        for k in sorted(plan.done[kind]):
            if k > cut:
                (ep_dir / f"{episode_name(2 * k + KINDS.index(kind))}.npz").unlink(missing_ok=True)
                del plan.done[kind][k]
        terrains = sorted({k // cfg.episodes_per_terrain for k in plan.done[kind]})
        test_t = _choose_test_terrains(cfg, kind, terrains)
        for k in sorted(plan.done[kind]):
            steps, failure = plan.done[kind][k]
            j = k // cfg.episodes_per_terrain
            records.append(
                {
                    "name": episode_name(2 * k + KINDS.index(kind)),
                    "kind": kind,
                    "stream_index": k,
                    "terrain_index": j,
                    "terrain": terrain_reference(cfg, kind, j),
                    "steps": steps,
                    "failure": failure,
                    "split": "test" if j in test_t else "train",
                }
            )
    return records


def _summary(
    out: Path,
    records: list[dict[str, Any]],
    splits: dict[str, list[str]],
    reused: int,
    simulated: int,
    workers: int,
) -> dict[str, Any]:
    failures: dict[str, int] = {}
    for r in records:
        failures[r["failure"]] = failures.get(r["failure"], 0) + 1
    return {
        "out": str(out),
        "episodes": len(records),
        "train_episodes": len(splits["train"]),
        "test_episodes": len(splits["test"]),
        "steps": int(sum(r["steps"] for r in records)),
        "minutes": {
            kind: sum(r["steps"] for r in records if r["kind"] == kind) * DT / 60.0 for kind in KINDS
        },
        "failures": failures,
        "reused": reused,
        "simulated_now_s": simulated * DT,
        "wall_s": 0.0,
        "workers": int(workers),
    }
