"""Planning in a local frame: offsets from the map origin, taken in float64 before anything is float32.

Real elevation maps arrive in UTM / odometry frames, with coordinates like (5e5, 4e6) m. float32 (what
every model and cost runs in) spaces such numbers 0.03-0.25 m apart, so a rollout computed there moves
in quarter-metre steps. A planner therefore shifts the map, the state and the goal by the map origin
(in float64), plans on the shifted copies, and shifts its answer back (in float64). Every dynamics
model is translation-invariant in x and y (it sees terrain relative to the robot), so the plan is the
same wherever the map sits.

    frame = LocalFrame.of_map(m)             # offset = m.origin
    local_map = frame.map(m)                 # same heights, origin (0, 0); cached per map
    plan_local = planner_core(frame.state(state), frame.goal(goal), local_map)
    poses_world = frame.poses_to_world(plan_local.poses)

A map whose origin is already (0, 0) gets the identity frame: the same objects come back.
"""

from __future__ import annotations

import dataclasses
import weakref
from dataclasses import dataclass

import numpy as np

from vertiplan.types import ElevationMap, Goal, State

__all__ = ["LocalFrame", "world_map", "QUANTUM"]

QUANTUM = 64.0
"""Frame offsets are multiples of this (m): a power of two, so offsets are exact, and a multiple of
TAL's 0.32 m snap. Local coordinates stay within 32 m + the map size, where float32 resolves ~4 um."""

# local map -> (a weak reference to) the world map it was made from; world map -> its local copy.
# Weak both ways, so a dropped map frees its copy and the copy's cached torch grids (a strong value in
# _WORLD_OF would close a cycle through the two dictionaries that no collector can break).
_WORLD_OF: weakref.WeakKeyDictionary[ElevationMap, weakref.ref[ElevationMap]] = weakref.WeakKeyDictionary()
_LOCAL_OF: weakref.WeakKeyDictionary[ElevationMap, ElevationMap] = weakref.WeakKeyDictionary()


def world_map(m: ElevationMap) -> ElevationMap:
    """The world map a local map (from :meth:`LocalFrame.map`) was made from; ``m`` itself otherwise."""
    ref = _WORLD_OF.get(m)
    world = ref() if ref is not None else None
    return m if world is None else world


@dataclass(frozen=True)
class LocalFrame:
    """A frame translated by ``offset`` (x, y) metres from the world: local = world - offset."""

    offset: tuple[float, float] = (0.0, 0.0)

    @classmethod
    def of_map(cls, m: ElevationMap) -> LocalFrame:
        """The frame at ``m``'s lower outer corner rounded to a multiple of :data:`QUANTUM` m: a map
        within 32 m of 0 keeps the world frame (plans exactly as before), and the frame stays aligned
        with world grids that models snap to (TAL's 0.32 m), so a moving map window (a replayed
        grid_map stream) gives the same inputs as the whole map."""
        return cls(tuple(float(round(o / QUANTUM) * QUANTUM) for o in m.origin))  # type: ignore[arg-type]

    @property
    def is_identity(self) -> bool:
        return self.offset == (0.0, 0.0)

    def map(self, m: ElevationMap) -> ElevationMap:
        """``m`` expressed in this frame (same heights and layers); one cached copy per map."""
        if self.is_identity:
            return m
        local = _LOCAL_OF.get(m)
        want = (m.origin[0] - self.offset[0], m.origin[1] - self.offset[1])
        if local is None or local.origin != want:
            local = m.replace(origin=want)
            _LOCAL_OF[m] = local
            _WORLD_OF[local] = weakref.ref(m)
        return local

    def state(self, s: State) -> State:
        """``s`` with its pose and pose history shifted into this frame (float64)."""
        if self.is_identity:
            return s
        off = np.array([*self.offset, 0.0, 0.0, 0.0, 0.0])
        return dataclasses.replace(s, pose=s.pose - off, poses=s.poses - off)

    def goal(self, g: Goal) -> Goal:
        """``g`` shifted into this frame."""
        if self.is_identity:
            return g
        return Goal(x=g.x - self.offset[0], y=g.y - self.offset[1], tolerance=g.tolerance)

    def poses_to_world(self, poses: np.ndarray) -> np.ndarray:
        """Local poses (..., 6) -> world poses (..., 6), float64."""
        p = np.array(poses, dtype=np.float64)
        if not self.is_identity:
            p[..., 0] += self.offset[0]
            p[..., 1] += self.offset[1]
        return p
