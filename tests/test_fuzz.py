"""Property-based robustness suite (issue 13): whatever comes in, the answer is a clear error
(ValueError and its subclasses MapFormatError / CheckpointError) or a finite, in-range result.

Bounded: few examples per property, no deadline (the machine is shared), derandomised so a failure
reproduces; the whole module runs in ~20 s on 2 shared cores."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import hypothesis.extra.numpy as hnp
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import vertiplan as vp
from vertiplan.io import MapFormatError, load_map, save_map
from vertiplan.models.checkpoint import CheckpointError
from vertiplan.models.stages import load_trained

pytestmark = pytest.mark.usefixtures("one_thread")
FUZZ = settings(
    max_examples=25,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
WEIGHTS = Path(__file__).resolve().parents[1] / "models" / "weights"

any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
coords = st.one_of(
    st.floats(-5.0, 5.0), st.floats(-1e7, 1e7), st.sampled_from([math.nan, math.inf, -math.inf, 1e39, -1e300])
)


# --- ElevationMap ------------------------------------------------------------------------------


@FUZZ
@given(
    heights=hnp.arrays(
        dtype=st.sampled_from([np.float64, np.float32, np.int16, np.complex64, np.bool_]),
        shape=hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=6),
    ),
    resolution=st.one_of(any_float, st.none(), st.just("0.1")),
    origin=st.one_of(st.tuples(any_float, any_float), st.tuples(any_float), st.none()),
)
def test_elevation_map_construction(heights, resolution, origin):
    try:
        m = vp.ElevationMap(heights, resolution=resolution, origin=origin)
    except ValueError:
        return
    nx, ny = m.shape
    assert nx >= 2 and ny >= 2 and m.heights.dtype == np.float32
    assert not np.isinf(m.heights).any() and not np.isnan(m.heights).all()
    assert m.resolution > 0 and all(math.isfinite(b) for b in m.bounds)
    assert m.bounds[1] > m.bounds[0] and m.bounds[3] > m.bounds[2]


# --- load_map on mutated files -----------------------------------------------------------------


@pytest.fixture(scope="module")
def map_files(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzzmaps")
    m = vp.ElevationMap(
        np.random.default_rng(0).random((12, 9)) * 0.2,
        0.05,
        origin=(1.0, -2.0),
        layers={"var": np.ones((12, 9))},
    )
    return {suffix: save_map(m, root / f"map{suffix}").read_bytes() for suffix in (".npz", ".bag")}


@FUZZ
@given(
    suffix=st.sampled_from([".npz", ".bag"]),
    mutation=st.sampled_from(["truncate", "flip", "zero_run"]),
    where=st.floats(0.0, 1.0),
    bit=st.integers(0, 7),
)
def test_load_map_on_mutated_files(map_files, tmp_path, suffix, mutation, where, bit):
    data = bytearray(map_files[suffix])
    i = min(len(data) - 1, int(where * len(data)))
    if mutation == "truncate":
        data = data[:i]
    elif mutation == "flip":
        data[i] ^= 1 << bit
    else:
        data[i : i + 64] = bytes(min(64, len(data) - i))
    path = tmp_path / f"mutated{suffix}"
    path.write_bytes(bytes(data))
    try:
        m = load_map(path)
    except ValueError:  # MapFormatError is a ValueError
        return
    assert np.isfinite(m.resolution) and not np.isinf(m.heights).any()


@FUZZ
@given(
    keys=st.lists(
        st.sampled_from(["heights", "resolution", "origin", "frame_id", "format_version", "layer:v"]),
        unique=True,
    ),
    values=st.lists(
        st.one_of(
            hnp.arrays(np.float64, hnp.array_shapes(min_dims=0, max_dims=2, max_side=5)),
            st.text(max_size=3).map(np.asarray),
            st.integers(-3, 3).map(np.asarray),
        ),
        min_size=6,
        max_size=6,
    ),
)
def test_load_map_on_npz_with_wrong_keys_and_values(tmp_path, keys, values):
    path = tmp_path / "keys.npz"
    np.savez(path, **{k: v for k, v in zip(keys, values)})
    try:
        m = load_map(path)
    except MapFormatError:
        return
    assert m.shape[0] >= 2 and np.isfinite(m.resolution)


# --- extract_patches on arbitrary poses --------------------------------------------------------


@pytest.fixture(scope="module")
def small_map():
    return vp.terrain.generate("rock_testbed", seed=1, resolution=0.04)


@FUZZ
@given(poses=hnp.arrays(np.float64, st.tuples(st.integers(0, 4), st.just(6)), elements=coords))
def test_extract_patches_on_arbitrary_poses(small_map, poses):
    try:
        patches, valid = vp.terrain.extract_patches(small_map, poses)
    except ValueError:
        assert not np.isfinite(poses).all()
        return
    assert patches.shape == (len(poses), 40, 40) and valid.shape == (len(poses),)
    assert bool(torch.isfinite(patches).all()) and bool((patches.abs() <= 1.0).all())


# --- plan() of the fast pipelines --------------------------------------------------------------


@FUZZ
@given(
    name=st.sampled_from(["kinematic-mppi", "pure-pursuit"]),
    heights=hnp.arrays(
        np.float64,
        st.tuples(st.integers(2, 12), st.integers(2, 12)),
        elements=st.one_of(st.floats(-0.5, 0.5), st.just(math.nan)),
    ),
    resolution=st.floats(0.01, 0.5),
    origin=st.tuples(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6)),
    pose=st.tuples(*[st.floats(-1.2, 1.2)] * 2, st.floats(-1, 1), *[st.floats(-4, 4)] * 3),
    goal=st.tuples(st.floats(-2, 2), st.floats(-2, 2), st.floats(0.01, 1.0)),
    K=st.integers(2, 24),
    H=st.integers(1, 12),
    sigma=st.tuples(st.floats(1e-30, 10.0), st.floats(1e-30, 10.0)),
    temperature=st.floats(1e-45, 1e3),
)
def test_plan_of_fast_pipelines(name, heights, resolution, origin, pose, goal, K, H, sigma, temperature):
    try:
        m = vp.ElevationMap(heights, resolution=resolution, origin=origin)
    except ValueError:
        return
    x0, _, y0, _ = m.bounds
    state = vp.State.at_rest([x0 + pose[0], y0 + pose[1], *pose[2:]])
    g = vp.Goal(x0 + goal[0], y0 + goal[1], tolerance=goal[2])
    kw = {} if name == "pure-pursuit" else dict(K=K, H=H, sigma=sigma, temperature=temperature)
    try:
        planner = vp.planners.make_planner(name, map=m, seed=0, **kw)
    except ValueError:
        return
    for _ in range(2):
        plan = planner.plan(state, g)
        assert np.isfinite(plan.actions).all() and np.abs(plan.actions).max() <= 1.0
        assert np.isfinite(plan.poses).all() and math.isfinite(plan.cost)
        if plan.info.infeasible:
            assert plan.info.reason


# --- checkpoint JSON mutations -----------------------------------------------------------------


def _leaves(x, path=()):
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(x, list) and x and not isinstance(x[0], (dict, list)):
        yield path, x
        for i, v in enumerate(x):
            yield (*path, i), v
    else:
        yield path, x


@pytest.fixture(scope="module")
def tal_config():
    cfg = json.loads((WEIGHTS / "tal.json").read_text())
    leaves = [p for p, _ in _leaves(cfg) if p[0] not in ("tensors", "weights_sha256", "train", "params")]
    return cfg, leaves


json_values = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-10, 300),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=4),
    st.lists(st.integers(-2, 64), max_size=4),
    st.just({}),
)


@FUZZ
@given(index=st.integers(0, 10_000), value=json_values)
def test_checkpoint_json_mutations(tal_config, tmp_path, index, value):
    cfg, leaves = tal_config
    path = leaves[index % len(leaves)]
    mutated = json.loads(json.dumps(cfg))
    node = mutated
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    stem = tmp_path / "tal"
    shutil.copy(WEIGHTS / "tal.safetensors", stem.with_suffix(".safetensors"))
    stem.with_suffix(".json").write_text(json.dumps(mutated))
    try:
        module = load_trained(stem)
    except CheckpointError as e:
        assert "tal.json" in str(e) or "tal.safetensors" in str(e)
        return
    except ValueError as e:  # the loader's own kind check (load_trained) names the file too
        assert "tal" in str(e)
        return
    for t in module.state_dict().values():
        assert not t.is_floating_point() or bool(torch.isfinite(t).all())
