"""Branched MuJoCo rollouts: MPPI's own samples at states planners visit, rolled out by the simulator.

    vertiplan collect --branched --policy kinematic-mppi --states 80 --K 32 --H 15 --C 10 \\
        --split train --out data/branched_train --seed 0

What a dataset holds. Closed-loop episodes are driven by an MPPI pipeline (``policy``) on generated
terrain (:data:`TERRAIN_KINDS`: rock testbeds with corridor rocks of 0.08-0.30 m, boulder fields,
ramps). Every ``stride`` control steps the visited :class:`~vertiplan.State` (its ``sim_state`` is the
MuJoCo physics state) is kept, and at it ``K`` action sequences are drawn exactly as the planner's
optimiser draws them -- :meth:`vertiplan.planners.mppi.MPPI.sample_noise` around its nominal plan ``U``
after the real solve there, clamped to [-1, 1], sample 0 the nominal itself -- and rolled out by
:meth:`vertiplan.sim.Simulator.rollout` over the horizon ``H`` plus a continuation of ``C`` steps
(the last action held, or stop), so what happens just after the horizon is labelled too: rollover,
stuck, off_map (:func:`failure_labels`, the simulator's own rules applied to the rolled-out poses).

Each state is labelled "moving_rocks" (chassis speed >= :data:`MOVING_SPEED` and local roughness >=
:data:`ROUGH_RELIEF`) or "rest_flat" (everything else), with its terrain kind.

Seeds. Terrain generator seeds live in two disjoint ranges, ``SPLITS["train"]`` and
``SPLITS["heldout"]`` (:func:`terrain_seed`), both far from the closed-loop suites' (< 10 000) and,
checked by a test, from the seeds `vertiplan collect` derives for the model training data. Episode
``i`` of a dataset is a pure function of (seed, split, i, settings): the same command gives the same
dataset, byte for byte, for any number of workers.

Files. ``<out>/meta.json`` (settings, ``mujoco`` version, robot, seeds, ``complete``) and one
``episodes/ep_XXXXX.npz`` per episode (all its kept states), each written atomically. A dataset is
the shortest prefix of episodes holding ``states`` states (its last episode cut there when loading);
rerunning the same command resumes a killed run (valid episode files are kept, missing ones are
simulated, none twice). Collection (it drives a planner, so it lives in the app layer) is
:func:`vertiplan.branched_collect.collect_branched`. :func:`load_branched` refuses a dataset
simulated with another MuJoCo version, or a mix of versions, with an error naming both.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vertiplan.checks import resolve_robot
from vertiplan.frames import LocalFrame
from vertiplan.machine import installed_version
from vertiplan.navigation import cost_context
from vertiplan.planning import MPPISettings
from vertiplan.terrain import generate
from vertiplan.terrain.grid import fill_unknown
from vertiplan.types import (
    DT,
    ROLLOVER_ANGLE,
    STUCK_DISTANCE,
    STUCK_THROTTLE,
    STUCK_WINDOW,
    ElevationMap,
    Goal,
    RobotSpec,
    State,
)

__all__ = [
    "FAILURES",
    "SPLITS",
    "TERRAIN_KINDS",
    "BranchedConfig",
    "BranchedDataset",
    "BranchedState",
    "failure_labels",
    "load_branched",
    "terrain_seed",
]

FORMAT = "vertiplan-branched"
FORMAT_VERSION = 1
SPLITS = {"train": 900_000, "heldout": 950_000}
"""First terrain generator seed of each split; a split's seeds are ``base + 1000 * seed + i``."""
SEEDS_PER_RUN = 1000
"""Episodes (terrains) one dataset seed may use: seed s of a split owns the seeds
``[base + 1000 s, base + 1000 (s + 1))``."""
MAX_SEED = 49
"""Largest dataset seed: 50 x 1000 seeds per split keep train [900 000, 950 000) and held-out
[950 000, 1 000 000) apart."""
TERRAIN_KINDS = {"rock": 0.7, "boulders": 0.15, "slopes": 0.15}
"""Terrain mix of the episodes (probability of each kind): mostly rock testbeds, as in the suite."""
CORRIDOR_HEIGHTS = (0.08, 0.15, 0.20, 0.30)
"""Rock testbed corridor rock heights (m), the suite's rock levels."""
MAX_TIME = {"rock": 20.0, "boulders": 30.0, "slopes": 25.0}
"""Simulated seconds an episode may drive (it usually stops earlier, once its states are kept)."""
FAILURES = ("none", "rollover", "stuck", "off_map")
"""Failure codes of :func:`failure_labels` (index = code)."""
MOVING_SPEED = 0.1
"""m/s: a state at or above it is moving."""
ROUGH_RELIEF = 0.03
"""m: largest deviation from the best-fit plane within ``ROUGH_RADIUS`` of the robot at or above which
the ground under it is rocky (a smooth slope is not rough)."""
ROUGH_RADIUS = 0.25
CATEGORIES = ("rest_flat", "moving_rocks")


def terrain_seed(split: str, seed: int, i: int) -> int:
    """Generator seed of episode ``i`` of a ``split`` dataset collected with ``seed``."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {sorted(SPLITS)}, got {split!r}")
    if not 0 <= int(seed) <= MAX_SEED:
        raise ValueError(f"seed must be in [0, {MAX_SEED}] (each owns a block of terrain seeds), got {seed}")
    if not 0 <= int(i) < SEEDS_PER_RUN:
        raise ValueError(f"episode index must be in [0, {SEEDS_PER_RUN}), got {i}")
    return SPLITS[split] + SEEDS_PER_RUN * int(seed) + int(i)


@dataclass
class BranchedConfig:
    """Everything that defines a branched dataset (module docstring).

    Attributes:
        split: "train" or "heldout" (which terrain seed range). seed: dataset seed in [0, MAX_SEED].
        states: how many states the dataset holds. policy: the MPPI pipeline that drives and samples.
        K, H: samples per state and horizon (control steps of 0.1 s), the policy's MPPI budget.
        C: continuation steps rolled out after the horizon. continuation: "hold" (the last action
            repeated) or "stop" (zeros).
        stride: control steps between kept states. per_episode: most states kept per episode.
        robot: the robot (RobotSpec dict).
    """

    split: str = "train"
    seed: int = 0
    states: int = 80
    policy: str = "kinematic-mppi"
    K: int = 32
    H: int = 15
    C: int = 10
    continuation: str = "hold"
    stride: int = 5
    per_episode: int = 8
    robot: dict[str, float] = field(default_factory=lambda: RobotSpec.v4w().to_dict())

    def __post_init__(self) -> None:
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {sorted(SPLITS)}, got {self.split!r}")
        for name, lo in (("seed", 0), ("states", 1), ("K", 2), ("H", 1), ("C", 0), ("stride", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or int(v) < lo:
                raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
            setattr(self, name, int(v))
        if self.seed > MAX_SEED:
            raise ValueError(f"seed must be in [0, {MAX_SEED}], got {self.seed}")
        if int(self.per_episode) != self.per_episode or self.per_episode < 1:
            raise ValueError(f"per_episode must be a positive integer, got {self.per_episode!r}")
        self.per_episode = int(self.per_episode)
        if self.continuation not in ("hold", "stop"):
            raise ValueError(f"continuation must be 'hold' or 'stop', got {self.continuation!r}")
        RobotSpec.from_dict(self.robot)

    def content(self) -> dict[str, Any]:
        """The settings that define each episode's contents (not how many states)."""
        d = json.loads(json.dumps(asdict(self)))
        d.pop("states")
        return d


# ------------------------------------------------------------------------------------ episodes
def episode_terrain(cfg: BranchedConfig, i: int) -> dict[str, Any]:
    """Episode ``i``'s terrain reference (generator, params, seed, kind) and start / goal."""
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, list(SPLITS).index(cfg.split), 77, i]))
    kinds = list(TERRAIN_KINDS)
    kind = kinds[int(rng.choice(len(kinds), p=list(TERRAIN_KINDS.values())))]
    seed = terrain_seed(cfg.split, cfg.seed, i)
    if kind == "rock":
        h = float(CORRIDOR_HEIGHTS[int(rng.integers(len(CORRIDOR_HEIGHTS)))])
        gen, params = "rock_testbed", {"corridor_max_height": h}
        start = (0.3, 0.65 + rng.uniform(-0.1, 0.1), rng.uniform(-0.2, 0.2))
        goal = (2.8, 0.65 + rng.uniform(-0.2, 0.2))
        label = f"rock_h{h:.2f}"
    elif kind == "boulders":  # the v2 suite's boulder density on a smaller field (cheaper steps)
        params = {"density": 0.3, "min_height": 0.12, "max_height": 0.35, "clear_radius": 0.4}
        gen, params = "boulder_field", {**params, "length": 6.0, "width": 3.0}
        start = (3.0, 1.5, 0.0)
        goal = (5.4, rng.uniform(0.9, 2.1))
        label = "boulders"
    else:
        deg = round(float(rng.uniform(20.0, 40.0)), 2)
        gen, params = "ramp", {"slope_deg": deg, "ramp_length": 1.2, "length": 4.0, "width": 3.0}
        start = (0.5, 1.5 + rng.uniform(-0.3, 0.3), 0.0)
        goal = (3.6, 1.5 + rng.uniform(-0.3, 0.3))
        label = f"ramp_{deg:.0f}deg"
    return {
        "generator": gen,
        "params": params,
        "seed": seed,
        "kind": kind,
        "label": label,
        "start": [round(float(v), 4) for v in start],
        "goal": [round(float(v), 4) for v in goal],
        "max_time": MAX_TIME[kind],
    }


_MAPS: dict[str, ElevationMap] = {}


def terrain_map(ref: dict[str, Any]) -> ElevationMap:
    """The map of a terrain reference (generated once per process, then cached)."""
    key = json.dumps({k: ref[k] for k in ("generator", "params", "seed")}, sort_keys=True)
    m = _MAPS.get(key)
    if m is None:
        if len(_MAPS) > 16:
            _MAPS.clear()
        m = _MAPS[key] = generate(ref["generator"], seed=int(ref["seed"]), **ref["params"])
    return m


def map_digest(m: ElevationMap) -> str:
    """Short SHA-256 of a map's heights, resolution and origin (detects a changed generator)."""
    h = hashlib.sha256(np.ascontiguousarray(m.heights, dtype=np.float32).tobytes())
    h.update(json.dumps([float(m.resolution), *map(float, m.origin)]).encode())
    return h.hexdigest()[:16]


def _filled(m: ElevationMap) -> np.ndarray:
    return fill_unknown(np.asarray(m.heights, dtype=np.float64))[0]


def local_roughness(m: ElevationMap, xy: np.ndarray, radius: float = ROUGH_RADIUS) -> float:
    """Largest |deviation| (m) of the map from its best-fit plane within ``radius`` m of ``xy``.

    A plane fit first, so a smooth ramp (large height range, no rocks) is not called rough."""
    h = _filled(m)
    r = m.resolution
    ix = (np.arange(h.shape[0]) + 0.5) * r + m.origin[0]
    iy = (np.arange(h.shape[1]) + 0.5) * r + m.origin[1]
    sx = (ix >= xy[0] - radius) & (ix <= xy[0] + radius)
    sy = (iy >= xy[1] - radius) & (iy <= xy[1] + radius)
    X, Y = np.meshgrid(ix[sx], iy[sy], indexing="ij")
    Z = h[np.ix_(sx, sy)]
    inside = (X - xy[0]) ** 2 + (Y - xy[1]) ** 2 <= radius**2
    if inside.sum() < 3:
        return 0.0
    A = np.stack([X[inside], Y[inside], np.ones(int(inside.sum()))], 1)
    z = Z[inside]
    coef, *_ = np.linalg.lstsq(A, z, rcond=None)
    return float(np.abs(z - A @ coef).max())


def categorize(speed: float, roughness: float) -> str:
    """ "moving_rocks" when moving (>= MOVING_SPEED m/s) over rough ground (>= ROUGH_RELIEF m)."""
    return "moving_rocks" if speed >= MOVING_SPEED and roughness >= ROUGH_RELIEF else "rest_flat"


def _rotation(poses: np.ndarray) -> np.ndarray:
    """(..., 6) poses -> (..., 3, 3) rotation matrices, R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = poses[..., 3], poses[..., 4], poses[..., 5]
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    R = np.empty((*poses.shape[:-1], 3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 0, 2] = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
    R[..., 1, 0], R[..., 1, 1], R[..., 1, 2] = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
    R[..., 2, 0], R[..., 2, 1], R[..., 2, 2] = -sp, cp * sr, cp * cr
    return R


def failure_labels(
    poses: np.ndarray,
    actions: np.ndarray,
    hist_poses: np.ndarray,
    hist_actions: np.ndarray,
    bounds: tuple[float, float, float, float],
    robot: RobotSpec | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The simulator's failure rules applied to rolled-out poses (any model's, or MuJoCo's).

    Args:
        poses: (K, T, 6) poses at the end of each control step. actions: (K, T, 2) the commands.
        hist_poses: (Hh, 6), hist_actions: (Hh, 2) the state's history (``State.poses`` /
            ``State.actions``, oldest first; ``hist_poses[-1]`` is the current pose), so the 3 s
            stuck window can reach back before the rollout as the simulator's does.
        bounds: the map's (x_min, x_max, y_min, y_max), m.
    Returns:
        code (K,) int8 (index into :data:`FAILURES`) of the first failure, step (K,) int16: the
        1-based control step it happened at (0 = none). At one step the order is rollover, off_map,
        stuck, as in :class:`vertiplan.sim.Simulator` (which also calls a chassis 0.5 m below the
        terrain off_map; that fall-through check is left out here: it needs the collision terrain).
    """
    r = resolve_robot(robot)
    poses = np.asarray(poses, dtype=np.float64)
    actions = np.asarray(actions, dtype=np.float64)
    K, T, _ = poses.shape
    R = _rotation(poses)
    finite = np.isfinite(poses).all(-1)
    roll_bad = (np.abs(poses[..., 3]) > ROLLOVER_ANGLE) | (np.abs(poses[..., 4]) > ROLLOVER_ANGLE)
    roll_bad |= R[..., 2, 2] < 0.0
    hl, ht = 0.5 * r.wheelbase, 0.5 * r.track
    offs = np.array([[hl, ht, 0.0], [hl, -ht, 0.0], [-hl, ht, 0.0], [-hl, -ht, 0.0]])
    pts = np.concatenate(
        [poses[..., None, :2], poses[..., None, :2] + np.einsum("ktij,wj->ktwi", R, offs)[..., :2]], -2
    )
    x0, x1, y0, y1 = bounds
    on = (pts[..., 0] >= x0) & (pts[..., 0] <= x1) & (pts[..., 1] >= y0) & (pts[..., 1] <= y1)
    off = ~on.all(-1) | ~finite  # a non-finite pose counts as leaving the world (as in the simulator)
    # stuck: the last `window` commands all >= STUCK_THROTTLE and no point of the last window + 1
    # poses got STUCK_DISTANCE from the first of them
    window = int(round(STUCK_WINDOW / DT))
    Hh = hist_poses.shape[0]
    xy = np.concatenate([np.broadcast_to(hist_poses[None, :, :2], (K, Hh, 2)), poses[..., :2]], 1)
    thr = np.concatenate(
        [np.broadcast_to(np.abs(hist_actions[None, :, 0]), (K, Hh)), np.abs(actions[..., 0])], 1
    )
    stuck = np.zeros((K, T), dtype=bool)
    for t in range(T):
        j = Hh + t  # combined index of rollout step t + 1
        if j - window < 0:  # the window (``window`` commands, ``window`` + 1 poses) is not full yet
            continue
        cmd = (thr[:, j - window + 1 : j + 1] >= STUCK_THROTTLE).all(1)
        seg = xy[:, j - window : j + 1]
        moved = np.hypot(*(seg - seg[:, :1]).transpose(2, 0, 1)).max(1)
        stuck[:, t] = cmd & (moved < STUCK_DISTANCE)
    code = np.zeros(K, dtype=np.int8)
    step = np.zeros(K, dtype=np.int16)
    for t in range(T):
        fresh = code == 0
        for c, bad in ((1, roll_bad[:, t] & finite[:, t]), (3, off[:, t]), (2, stuck[:, t])):
            hit = fresh & bad
            code[hit], step[hit] = c, t + 1
            fresh &= ~hit
    return code, step


# ------------------------------------------------------------------------------------ collection
def episode_path(out: Path, i: int) -> Path:
    return out / "episodes" / f"ep_{i:05d}.npz"


def read_episode(path: Path) -> dict[str, Any]:
    with np.load(path, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    d["info"] = json.loads(str(d["info"]))
    return d


def check_version(version: str | None, what: str) -> None:
    here = installed_version("mujoco")
    if version != here:
        raise ValueError(
            f"{what} was simulated with mujoco {version}, this is mujoco {here}: rollouts of another "
            "simulator version are not ground truth here; re-collect it"
        )


# ------------------------------------------------------------------------------------ loading
@dataclass
class BranchedState:
    """One kept state: what a model or a cost function needs to score its samples.

    ``state`` the :class:`~vertiplan.State` (``sim_state`` included), ``map``, ``goal``; ``U`` (H, 2)
    the nominal plan; ``actions`` (K, H + C, 2); ``poses`` (K, H + C, 6) MuJoCo's rollouts (world
    frame); ``failure`` (K,) codes into :data:`FAILURES`, ``fail_step`` (K,) 1-based step (0 none);
    ``category``, ``terrain`` (reference dict with ``kind`` and ``label``), ``speed`` m/s,
    ``roughness`` m."""

    state: State
    map: ElevationMap
    goal: Goal
    U: np.ndarray
    actions: np.ndarray
    poses: np.ndarray
    failure: np.ndarray
    fail_step: np.ndarray
    category: str
    terrain: dict[str, Any]
    speed: float
    roughness: float
    episode: int
    step: int


class BranchedDataset:
    """The states of one or more branched datasets of the same simulator version and shapes.

    ``len(ds)``, ``ds[i]`` -> :class:`BranchedState`; ``ds.meta`` (list, one per folder);
    ``ds.H``, ``ds.C``, ``ds.K``; ``ds.category`` (N,) and ``ds.failure`` (N, K) arrays;
    ``ds.digest`` a SHA-256 over the files' contents (what a result was computed on)."""

    def __init__(self, parts: list[tuple[dict[str, Any], list[dict[str, Any]]]], digest: str) -> None:
        self.meta = [m for m, _ in parts]
        self._rows: list[tuple[dict[str, Any], int]] = []
        for _, eps in parts:
            for e in eps:
                self._rows.extend((e, j) for j in range(e["n"]))
        c = self.meta[0]["config"]
        self.K, self.H, self.C = int(c["K"]), int(c["H"]), int(c["C"])
        self.robot = RobotSpec.from_dict(c["robot"])
        self.digest = digest
        self.category = np.asarray([e["category"][j] for e, j in self._rows])
        self.failure = (
            np.stack([e["failure"][j] for e, j in self._rows]) if self._rows else np.zeros((0, self.K))
        )

    def __len__(self) -> int:
        return len(self._rows)

    def __getitem__(self, i: int) -> BranchedState:
        e, j = self._rows[i]
        ref = e["info"]["terrain"]
        m = terrain_map(ref)
        if map_digest(m) != e["info"]["map_digest"]:
            raise ValueError(
                f"terrain {ref['generator']} seed {ref['seed']} no longer generates the map this dataset "
                "was simulated on (the generator changed); re-collect it"
            )
        st = State(
            pose=e["state_pose"][j],
            poses=e["state_poses"][j],
            actions=e["state_actions"][j],
            time=float(e["state_time"][j]),
            velocity=e["state_velocity"][j].astype(np.float64),
            sim_state=e["sim_state"][j],
        )
        return BranchedState(
            state=st,
            map=m,
            goal=Goal(x=ref["goal"][0], y=ref["goal"][1]),
            U=e["U"][j].astype(np.float64),
            actions=e["actions"][j].astype(np.float64),
            poses=e["poses"][j].astype(np.float64),
            failure=e["failure"][j].astype(np.int64),
            fail_step=e["fail_step"][j].astype(np.int64),
            category=str(e["category"][j]),
            terrain=ref,
            speed=float(e["speed"][j]),
            roughness=float(e["roughness"][j]),
            episode=int(e["info"]["episode"]),
            step=int(e["step"][j]),
        )

    def __iter__(self):
        return (self[i] for i in range(len(self)))


def load_branched(paths: str | Path | list[str | Path]) -> BranchedDataset:
    """Load one or more complete branched dataset folders (the first ``states`` of each).

    ValueError: not a branched dataset, incomplete (resume it), simulated with another MuJoCo version
    than the installed one, a mix of versions, or folders with different K / H / C / continuation."""
    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    if not paths:
        raise ValueError("no branched dataset given")
    parts, h = [], hashlib.sha256()
    versions: dict[str, str] = {}
    shapes = set()
    for p in map(Path, paths):
        mp = p / "meta.json"
        if not mp.exists():
            raise ValueError(f"{p} is not a branched dataset (no meta.json)")
        meta = json.loads(mp.read_text())
        if meta.get("format") != FORMAT:
            raise ValueError(f"{p} holds a {meta.get('format')!r} dataset, not a branched one")
        if not meta.get("complete"):
            raise ValueError(f"{p} is incomplete: rerun its collect command to finish it")
        versions[str(p)] = meta["simulator"]["mujoco"]
        c = meta["config"]
        shapes.add((c["K"], c["H"], c["C"], c["continuation"]))
        eps, left = [], int(meta["states"])
        for i in range(int(meta["episodes"])):
            f = episode_path(p, i)
            if not f.exists():
                raise ValueError(f"{f} is missing: rerun the collect command to re-simulate it")
            d = read_episode(f)
            versions[str(f)] = d["info"].get("mujoco")
            d["n"] = min(left, int(d["step"].shape[0]))
            left -= d["n"]
            h.update(f.read_bytes())
            eps.append(d)
        parts.append((meta, eps))
    distinct = sorted({str(v) for v in versions.values()})
    if len(distinct) > 1:
        raise ValueError(
            "branched datasets from different simulator versions cannot be mixed: "
            + ", ".join(f"{k}: mujoco {v}" for k, v in versions.items() if k in map(str, paths))
            + f" (versions found: {', '.join(distinct)})"
        )
    check_version(distinct[0], ", ".join(map(str, paths)))
    if len(shapes) > 1:
        raise ValueError(
            f"branched datasets with different (K, H, C, continuation) cannot be mixed: {sorted(shapes)}"
        )
    return BranchedDataset(parts, h.hexdigest()[:16])


# ------------------------------------------------------------------------------------ scoring
@dataclass
class Scoring:
    """One state set up as an MPPI solve sees it: the planner's local frame (:mod:`vertiplan.frames`),
    the local map / state / goal, the :class:`~vertiplan.costs.CostContext` built as
    :class:`~vertiplan.planners.mppi.MPPIPlanner` builds it, and the actions as a (K, H + C, 2)
    float32 tensor. ``local(poses)`` shifts world poses (..., 6) into the frame."""

    map: ElevationMap
    state: State
    goal: Goal
    ctx: Any
    actions: Any
    offset: tuple[float, float]

    def local(self, poses: np.ndarray) -> np.ndarray:
        p = np.array(poses, dtype=np.float64)
        p[..., 0] -= self.offset[0]
        p[..., 1] -= self.offset[1]
        return p


def scoring(b: BranchedState, robot: RobotSpec | None = None) -> Scoring:
    """The :class:`Scoring` of a dataset state (costs on the planner's local map, as in a solve, with
    :func:`vertiplan.navigation.cost_context`)."""
    frame = LocalFrame.of_map(b.map)
    m, st, g = frame.map(b.map), frame.state(b.state), frame.goal(b.goal)
    # the route-aware navigation field the progress term measures along, as a planner's solve has it
    ctx = cost_context(m, g, st, resolve_robot(robot))
    acts = torch.as_tensor(b.actions, dtype=torch.float32)
    return Scoring(map=m, state=st, goal=g, ctx=ctx, actions=acts, offset=frame.offset)


def mppi_weights(cost: np.ndarray, eps_c: np.ndarray, U: np.ndarray, settings: Any = None) -> np.ndarray:
    """MPPI's sample weights (K,) for costs ``cost`` (K,): softmax(-(S + control) / lambda) with the
    importance-sampling term gamma * lambda * sum_h U_h^T Sigma^-1 eps_c (planners/mppi.py step 4);
    ``eps_c`` (K, H, 2) the clamped perturbations, ``U`` (H, 2) the nominal; ``settings`` an
    MPPISettings (default ``MPPISettings()``)."""
    s = settings or MPPISettings()
    lam = float(s.temperature)
    inv_var = 1.0 / np.asarray(s.sigma, dtype=np.float64) ** 2
    S = np.nan_to_num(np.asarray(cost, dtype=np.float64), nan=1e30, posinf=1e30, neginf=-1e30)
    total = S + s.control_cost * lam * (eps_c * (U * inv_var)).sum((1, 2))
    z = -(total - total.min()) / lam
    w = np.exp(z - z.max())
    return w / w.sum()
