"""Bad input gets a clear error, never a silent wrong answer (issue 13): maps, map files, map queries
far from 0, physics states, saves, the `map` and `collect` CLIs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

import vertiplan as vp
from vertiplan.cli import main
from vertiplan.io import MapFormatError, load_map, save_map
from vertiplan.terrain import extract_patches, height_at, inside, known_at, slope_at, surface_normal

H = np.zeros((10, 8))


# --- ElevationMap ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(heights=H, resolution=None), "resolution must be a finite positive number, got None"),
        (dict(heights=H, resolution="abc"), "resolution must be a finite positive number"),
        (dict(heights=H + 1j, resolution=0.1), "heights must be real numbers, got complex"),
        (dict(heights=[["a", "b"], ["c", "d"]], resolution=0.1), "heights must be numbers"),
        (dict(heights=H, resolution=0.1, layers={"v": H + 2j}), "layer 'v' must be real numbers"),
        (dict(heights=H, resolution=0.1, layers={"v": np.full(H.shape, np.inf)}), "layer 'v' contains"),
        (dict(heights=H, resolution=0.1, layers={"v": np.full(H.shape, 1e39)}), "layer 'v' contains"),
        (dict(heights=H, resolution=1e308), "range overflows"),
        (dict(heights=H, resolution=0.1, origin=(1e38, 0.0)), "too far from 0 for resolution 0.1"),
        (dict(heights=H, resolution=0.1, origin=None), "origin must be two finite numbers"),
        (dict(heights=H, resolution=0.1, origin=("a", "b")), "origin must be two finite numbers"),
        (dict(heights=H, resolution=0.1, layers=[1, 2]), "layers must be a mapping"),
        (dict(heights=np.full(H.shape, 1e39), resolution=0.1), "beyond float32"),
    ],
)
def test_elevation_map_refuses(kwargs, message):
    with pytest.raises(ValueError, match=message):
        vp.ElevationMap(**kwargs)


def test_elevation_map_layers_are_private_read_only_copies():
    layer = np.zeros(H.shape, np.float32)
    m = vp.ElevationMap(H, 0.1, layers={"variance": layer})
    layer[0, 0] = 5.0  # the caller edits its own array afterwards
    assert m.layers["variance"][0, 0] == 0.0
    with pytest.raises(ValueError):
        m.layers["variance"][0, 0] = 1.0


def test_utm_sized_origins_are_accepted():
    m = vp.ElevationMap(H, 0.01, origin=(5e5, 4e6))
    assert m.bounds[0] == 5e5 and math.isfinite(m.bounds[3])


# --- .npz loading ------------------------------------------------------------------------------


def _write_npz(path: Path, **over) -> Path:
    arrays = dict(
        heights=np.zeros((4, 5), np.float32),
        resolution=np.float64(0.1),
        origin=np.zeros(2),
        frame_id=np.asarray("map"),
        format_version=np.int64(1),
    )
    arrays.update(over)
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize(
    "over, message",
    [
        (dict(format_version=np.asarray("x")), "format_version must be a positive integer"),
        (dict(format_version=np.asarray([1, 2])), "format_version must be a positive integer"),
        (dict(format_version=np.float64(1.5)), "format_version must be a positive integer"),
        (dict(resolution=np.asarray([0.1, 0.2])), "resolution must be one number"),
        (dict(resolution=np.asarray("0.1")), "resolution must be one number"),
        (dict(origin=np.asarray(["a", "b"])), "origin must be numbers"),
        (dict(frame_id=np.asarray([1, 2])), "frame_id must be one string"),
        (dict(heights=np.zeros((4, 5), np.complex64)), "non-numeric dtype"),
    ],
)
def test_npz_with_bad_fields_is_a_map_format_error_naming_the_file(tmp_path, over, message):
    path = _write_npz(tmp_path / "bad.npz", **over)
    with pytest.raises(MapFormatError, match=message) as e:
        load_map(path)
    assert "bad.npz" in str(e.value)


# --- map queries far from 0 --------------------------------------------------------------------

SLOPE = (0.3, -0.2)  # dh/dx, dh/dy of a plane


def _plane(origin):
    nx, ny, res = 40, 30, 0.05
    cx = (np.arange(nx) + 0.5) * res
    cy = (np.arange(ny) + 0.5) * res
    h = SLOPE[0] * cx[:, None] + SLOPE[1] * cy[None, :]
    return vp.ElevationMap(h, res, origin=origin)


@pytest.mark.parametrize("origin", [(5e5, 4e6), (-3e7, 2e8), (1e9, -1e9)])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_map_queries_do_not_depend_on_where_the_map_sits(origin, dtype):
    ref, far = _plane((0.0, 0.0)), _plane(origin)
    # points on the map, written in each map's frame (exact in float32 at these origins only for
    # float64 input; float32 input is rounded like any float32 coordinate there)
    local = np.array([[0.52, 0.41], [1.0, 0.75], [0.1, 1.4], [1.9, 0.05]])
    want_n = surface_normal(ref, local)
    want_n_exact = np.array([-SLOPE[0], -SLOPE[1], 1.0]) / math.sqrt(1 + SLOPE[0] ** 2 + SLOPE[1] ** 2)
    np.testing.assert_allclose(want_n, np.broadcast_to(want_n_exact, want_n.shape), atol=1e-6)
    pts = torch.tensor(local + np.asarray(origin), dtype=torch.float64).to(dtype)
    back = pts.double().numpy() - np.asarray(origin)  # where the (rounded) points really are
    n = surface_normal(far, pts).double().numpy()
    assert np.isfinite(n).all()
    np.testing.assert_allclose(n, np.broadcast_to(want_n_exact, n.shape), atol=1e-5)
    np.testing.assert_allclose(
        height_at(far, pts).double().numpy(),
        height_at(ref, back),
        atol=1e-5 if dtype == torch.float32 else 1e-9,
    )
    np.testing.assert_allclose(slope_at(far, pts).double().numpy(), slope_at(ref, back), atol=1e-5)
    assert torch.equal(inside(far, pts), torch.as_tensor(inside(ref, back)))
    assert torch.equal(known_at(far, pts), torch.as_tensor(known_at(ref, back)))


def test_patches_far_from_zero_equal_patches_at_zero():
    m = vp.terrain.generate("rock_testbed", seed=3)
    far = m.replace(origin=(5e5, 4e6))
    poses = np.array([[0.7, 0.65, 0.1, 0.0, 0.0, 0.3], [2.1, 0.4, 0.05, 0.0, 0.0, -1.2]])
    shifted = poses + np.array([5e5, 4e6, 0, 0, 0, 0])
    p0, v0 = extract_patches(m, poses)
    p1, v1 = extract_patches(far, shifted)
    assert torch.equal(v0, v1)
    np.testing.assert_allclose(p1.numpy(), p0.numpy(), atol=1e-5)


# --- oracle rollout from a bad physics state ---------------------------------------------------


@pytest.fixture(scope="module")
def sim():
    m = vp.ElevationMap(np.zeros((100, 80)), 0.02)
    s = vp.sim.Simulator(m, seed=0)
    s.reset((1.0, 0.8, 0.0))
    return s


@pytest.mark.parametrize("value, message", [(np.nan, "non-finite"), (1e30, "beyond MuJoCo's limit")])
def test_oracle_rollout_refuses_a_bad_physics_state(sim, value, message):
    s = sim.get_physics_state()
    bad = s.copy()
    bad[3] = value  # a qpos entry (index 0 is time)
    actions = np.zeros((2, 3, 2))
    with pytest.raises(ValueError, match=message):
        sim.rollout(actions, physics_state=bad)
    with pytest.raises(ValueError, match=message):
        sim.set_physics_state(bad)
    # the good state still rolls out: finite poses next to where the robot stands
    poses = sim.rollout(actions, physics_state=s)
    assert np.isfinite(poses).all() and np.hypot(poses[0, -1, 0] - 1.0, poses[0, -1, 1] - 0.8) < 0.05


# --- saves, `map generate`, `collect` ----------------------------------------------------------


@pytest.mark.parametrize("target", ["/proc/vp_map.npz", "/proc/self/none/m.npz"])
def test_failed_save_names_the_target(target):
    m = vp.ElevationMap(H, 0.1)
    with pytest.raises(OSError) as e:
        save_map(m, target)
    assert repr(target) in str(e.value) and ".vp_save" not in str(e.value)


def test_map_cli_failed_save_is_one_line(capsys):
    assert main(["map", "generate", "flat", "/proc/vp_gen.npz"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "/proc/vp_gen.npz" in err


@pytest.mark.parametrize(
    "flag, value, message", [("--noise", "-1", "noise_std"), ("--holes", "-0.5", "hole_fraction")]
)
def test_map_generate_refuses_negative_artifacts(tmp_path, capsys, flag, value, message):
    out = tmp_path / "m.npz"
    assert main(["map", "generate", "flat", str(out), flag, value]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err
    assert not out.exists()
