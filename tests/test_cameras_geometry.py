"""Tests of stdloc.cameras and stdloc.geometry: the shared camera conventions.

Conventions under test: OpenCV axes (x right, y down, z forward), world-to-camera ``w2c``,
pixel centres at +0.5, ``K`` bound to a resolution, ``(w, x, y, z)`` quaternions.
Rotations used as *ground truth* are built with an independent Rodrigues formula below, so
the quaternion code is never checked against itself.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from stdloc.cameras import Camera, intrinsics_matrix, scaled_size
from stdloc.geometry import (
    lift_depth_map,
    lift_pixels,
    look_at,
    pixel_centers,
    pose_errors,
    project_points,
    quat_to_rotmat,
    rotmat_to_quat,
    transform_points,
)

FAST = settings(max_examples=50, deadline=None)

# ----------------------------------------------------------------------------- helpers


def rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    """Active rotation by ``angle`` radians about ``axis`` (right-hand rule). # [3, 3]"""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    Kx = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle) * Kx + (1.0 - math.cos(angle)) * (Kx @ Kx)


def make_w2c(R: np.ndarray, center: np.ndarray) -> np.ndarray:
    """w2c [4, 4] of a camera with world-to-camera rotation ``R`` and centre ``center``."""
    w2c = np.eye(4)
    w2c[:3, :3] = R
    w2c[:3, 3] = -R @ np.asarray(center, dtype=np.float64)
    return w2c


unit = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
quats = st.tuples(unit, unit, unit, unit).map(np.array).filter(
    lambda q: np.linalg.norm(q) > 0.1)
vec3 = st.tuples(unit, unit, unit).map(np.array)
axes = vec3.filter(lambda v: np.linalg.norm(v) > 0.1)
centers = vec3.map(lambda v: 5.0 * v)


@st.composite
def poses(draw: st.DrawFn) -> np.ndarray:
    """A random w2c [4, 4] (rotation from a random quaternion, centre in [-5, 5]^3)."""
    R = quat_to_rotmat(draw(quats))
    return make_w2c(R, draw(centers))


@st.composite
def cameras(draw: st.DrawFn) -> Camera:
    """A random pinhole camera with a random pose."""
    width = draw(st.integers(16, 2000))
    height = draw(st.integers(16, 2000))
    fx = draw(st.floats(30.0, 3000.0))
    fy = fx * draw(st.floats(0.8, 1.25))
    cx = draw(st.floats(0.2, 0.8)) * width
    cy = draw(st.floats(0.2, 0.8)) * height
    return Camera.from_params(fx, fy, cx, cy, width, height, draw(poses()))


@st.composite
def pixels_and_depths(draw: st.DrawFn, cam: Camera, n: int = 16) -> tuple[np.ndarray, ...]:
    """``n`` continuous pixel positions inside the image and positive depths."""
    fr = st.floats(0.0, 1.0)
    u = np.array(draw(st.lists(fr, min_size=n, max_size=n))) * cam.width
    v = np.array(draw(st.lists(fr, min_size=n, max_size=n))) * cam.height
    z = np.array(draw(st.lists(st.floats(0.05, 100.0), min_size=n, max_size=n)))
    return np.stack([u, v], -1), z


# ------------------------------------------------------------------ project / lift


@FAST
@given(data=st.data(), cam=cameras())
def test_lift_then_project_roundtrip_numpy(data: st.DataObject, cam: Camera) -> None:
    uv, z = data.draw(pixels_and_depths(cam))
    pts = lift_pixels(uv, z, cam.K, cam.w2c)
    assert isinstance(pts, np.ndarray) and pts.shape == (16, 3) and pts.dtype == np.float64
    # the lifted points are at camera depth z (not ray length)
    cam_pts = pts @ cam.R.T + cam.t
    np.testing.assert_allclose(cam_pts[:, 2], z, rtol=1e-9, atol=1e-9)
    uv2, z2 = project_points(pts, cam.K, cam.w2c)
    assert uv2.dtype == np.float64 and z2.dtype == np.float64
    np.testing.assert_allclose(uv2, uv, rtol=0, atol=1e-7)
    np.testing.assert_allclose(z2, z, rtol=1e-9, atol=1e-9)


@FAST
@given(cam=cameras(), pts_cam=st.lists(
    st.tuples(unit, unit, st.floats(0.1, 50.0)), min_size=1, max_size=20))
def test_project_then_lift_roundtrip_torch(cam: Camera, pts_cam: list) -> None:
    # points in front of the camera: built in camera space, moved to the world with c2w
    pc = np.array(pts_cam, dtype=np.float64)
    pc[:, :2] *= pc[:, 2:3]  # keep them inside a +-45 degree cone
    world = pc @ cam.c2w[:3, :3].T + cam.c2w[:3, 3]
    world_t = torch.from_numpy(world)
    for K, w2c in [(cam.K, cam.w2c), (torch.from_numpy(cam.K), torch.from_numpy(cam.w2c))]:
        uv, z = project_points(world_t, K, w2c)
        assert isinstance(uv, torch.Tensor) and isinstance(z, torch.Tensor)
        assert uv.dtype == torch.float64 and z.dtype == torch.float64
        assert uv.shape == (len(pc), 2) and z.shape == (len(pc),)
        torch.testing.assert_close(z, torch.from_numpy(pc[:, 2]), rtol=1e-9, atol=1e-9)
        back = lift_pixels(uv, z, K, w2c)
        assert isinstance(back, torch.Tensor) and back.dtype == torch.float64
        torch.testing.assert_close(back, world_t, rtol=0, atol=1e-8)
        # same numbers as the numpy path
        uv_np, z_np = project_points(world, cam.K, cam.w2c)
        np.testing.assert_allclose(uv.numpy(), uv_np, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(z.numpy(), z_np, rtol=1e-12, atol=1e-12)


def test_project_points_known_values() -> None:
    # identity pose: uv = f * (x / z) + c exactly
    K = intrinsics_matrix(100.0, 200.0, 32.0, 24.0)
    pts = np.array([[0.0, 0.0, 2.0], [1.0, -1.0, 4.0], [-2.0, 0.5, 1.0]])
    uv, z = project_points(pts, K, np.eye(4))
    np.testing.assert_allclose(uv, [[32.0, 24.0], [57.0, -26.0], [-168.0, 124.0]])
    np.testing.assert_allclose(z, [2.0, 4.0, 1.0])
    # a translated camera: w2c maps world -> camera, so a camera at world (0, 0, -3)
    # sees the world origin at depth 3 on its optical axis
    uv, z = project_points(np.zeros((1, 3)), K, make_w2c(np.eye(3), [0.0, 0.0, -3.0]))
    np.testing.assert_allclose(uv, [[32.0, 24.0]])
    np.testing.assert_allclose(z, [3.0])
    # OpenCV axes: +x world (camera right) goes to larger u, +y (down) to larger v
    uv, _ = project_points(np.array([[1.0, 0.0, 5.0], [0.0, 1.0, 5.0]]), K, np.eye(4))
    assert uv[0, 0] > 32.0 and uv[1, 1] > 24.0


def test_project_points_float32_keeps_dtype() -> None:
    pts = np.array([[0.1, 0.2, 3.0]], dtype=np.float32)
    uv, z = project_points(pts, intrinsics_matrix(50, 50, 10, 10), np.eye(4))
    assert uv.dtype == np.float32 and z.dtype == np.float32
    uv_t, _ = project_points(torch.from_numpy(pts), intrinsics_matrix(50, 50, 10, 10), np.eye(4))
    assert uv_t.dtype == torch.float32
    np.testing.assert_allclose(uv_t.numpy(), uv, rtol=1e-6)


@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_integer_inputs_do_not_truncate_intrinsics(kind: str) -> None:
    # K and w2c are cast to the dtype of the points / pixels: integer inputs must not turn
    # fx = 10.5 into 10 or the +0.5 pixel centres into integers
    K = intrinsics_matrix(10.5, 10.5, 2.25, 2.25)
    w2c = make_w2c(np.eye(3), [0.0, 0.0, -0.5])
    conv = (lambda a: torch.as_tensor(a)) if kind == "torch" else np.asarray
    uv, z = project_points(conv(np.array([[1, 2, 3]])), K, w2c)
    np.testing.assert_allclose(np.asarray(uv), [[10.5 / 3.5 + 2.25, 21.0 / 3.5 + 2.25]])
    np.testing.assert_allclose(np.asarray(z), [3.5])
    depth_i = conv(np.full((3, 4), 2))
    pts = lift_depth_map(depth_i, K, w2c)
    ref = lift_depth_map(conv(np.full((3, 4), 2.0)), K, w2c)
    np.testing.assert_allclose(np.asarray(pts), np.asarray(ref), atol=1e-12)
    back = lift_pixels(conv(np.array([[5, 7]])), conv(np.array([4])), K, w2c)
    np.testing.assert_allclose(np.asarray(back),
                               [[(5 - 2.25) * 4 / 10.5, (7 - 2.25) * 4 / 10.5, 3.5]])
    np.testing.assert_array_equal(np.asarray(pixel_centers(2, 1, conv(np.zeros(1, int)))),
                                  [[[0.5, 0.5], [1.5, 0.5]]])


@FAST
@given(w2c=poses(), pts=st.lists(vec3, min_size=1, max_size=8))
def test_transform_points_matches_homogeneous(w2c: np.ndarray, pts: list) -> None:
    P = np.array(pts)
    hom = (w2c @ np.concatenate([P, np.ones((len(P), 1))], 1).T).T[:, :3]
    np.testing.assert_allclose(transform_points(P, w2c), hom, atol=1e-12)
    out_t = transform_points(torch.from_numpy(P), w2c)
    np.testing.assert_allclose(out_t.numpy(), hom, atol=1e-12)


# ---------------------------------------------------------------------- rescaling


@FAST
@given(cam=cameras(), new_w=st.integers(8, 3000), new_h=st.integers(8, 3000),
       pts_cam=st.lists(st.tuples(unit, unit, st.floats(0.1, 50.0)), min_size=1, max_size=10))
def test_rescaled_projection_is_pure_scaling(
        cam: Camera, new_w: int, new_h: int, pts_cam: list) -> None:
    pc = np.array(pts_cam)
    world = pc @ cam.c2w[:3, :3].T + cam.c2w[:3, 3]
    small = cam.rescaled(new_w, new_h)
    assert (small.width, small.height) == (new_w, new_h)
    np.testing.assert_array_equal(small.w2c, cam.w2c)
    sx, sy = new_w / cam.width, new_h / cam.height
    uv, z = project_points(world, cam.K, cam.w2c)
    uv_s, z_s = project_points(world, small.K, small.w2c)
    np.testing.assert_allclose(uv_s, uv * [sx, sy], rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose(z_s, z, rtol=1e-12)
    np.testing.assert_allclose([small.fx, small.fy, small.cx, small.cy],
                               [cam.fx * sx, cam.fy * sy, cam.cx * sx, cam.cy * sy], rtol=1e-12)
    np.testing.assert_array_equal(small.K[2], [0.0, 0.0, 1.0])
    # there and back again
    back = small.rescaled(cam.width, cam.height)
    np.testing.assert_allclose(back.K, cam.K, rtol=1e-12, atol=1e-9)
    assert (back.width, back.height) == (cam.width, cam.height)
    # the original is untouched (rescaled must copy K)
    assert cam.K is not small.K


def test_rescaled_keeps_image_corners_and_pixel_centres() -> None:
    cam = Camera.from_params(100.0, 100.0, 32.0, 24.0, 64, 48)
    half = cam.rescaled(32, 24)
    # the image corner (0, 0) and (W, H) stay corners: no half-pixel shift
    ray_origin = lift_pixels(np.array([[0.0, 0.0], [64.0, 48.0]]), np.ones(2), cam.K, cam.w2c)
    uv_half, _ = project_points(ray_origin, half.K, half.w2c)
    np.testing.assert_allclose(uv_half, [[0.0, 0.0], [32.0, 24.0]], atol=1e-12)
    # averaging the centres of each 2x2 block of the full image gives the half-size centres
    full = pixel_centers(64, 48, np.zeros(1))
    block_mean = full.reshape(24, 2, 32, 2, 2).mean(axis=(1, 3))
    np.testing.assert_allclose(block_mean * 0.5, pixel_centers(32, 24, np.zeros(1)))


@FAST
@given(width=st.integers(1, 4000), height=st.integers(1, 4000), edge=st.integers(1, 4000))
def test_with_longest_edge_size_and_aspect(width: int, height: int, edge: int) -> None:
    cam = Camera.from_params(500.0, 500.0, width / 2, height / 2, width, height)
    out = cam.with_longest_edge(edge)
    assert (out.width, out.height) == scaled_size(width, height, edge)
    assert max(out.width, out.height) == edge
    scale = edge / max(width, height)
    # each side is the rounded scaled side (at least one pixel)
    assert abs(out.width - width * scale) <= 0.5 + 1e-9 or out.width == 1
    assert abs(out.height - height * scale) <= 0.5 + 1e-9 or out.height == 1
    # K follows the actual (rounded) size, per axis
    np.testing.assert_allclose(out.fx, 500.0 * out.width / width, rtol=1e-12)
    np.testing.assert_allclose(out.fy, 500.0 * out.height / height, rtol=1e-12)
    np.testing.assert_allclose(out.cx, out.width / 2, rtol=1e-12)
    np.testing.assert_allclose(out.cy, out.height / 2, rtol=1e-12)


def test_scaled_size_examples_and_errors() -> None:
    assert scaled_size(640, 480, 320) == (320, 240)
    assert scaled_size(480, 640, 320) == (240, 320)
    assert scaled_size(1000, 1000, 7) == (7, 7)
    assert scaled_size(3000, 2, 100) == (100, 1)  # never rounds a side to zero
    for bad in (0, -5):
        with pytest.raises(ValueError, match="longest_edge"):
            scaled_size(640, 480, bad)


# ---------------------------------------------------------------- depth maps / pixels


@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_pixel_centers_at_half(kind: str) -> None:
    like = np.zeros(1) if kind == "numpy" else torch.zeros(1, dtype=torch.float64)
    pc = pixel_centers(5, 3, like)
    assert tuple(pc.shape) == (3, 5, 2)
    pc = np.asarray(pc)
    np.testing.assert_array_equal(pc[0, 0], [0.5, 0.5])
    np.testing.assert_array_equal(pc[0, 1], [1.5, 0.5])  # x varies along the width axis
    np.testing.assert_array_equal(pc[1, 0], [0.5, 1.5])  # y along the height axis
    np.testing.assert_array_equal(pc[2, 4], [4.5, 2.5])
    assert pc.dtype == np.float64
    pc32 = pixel_centers(5, 3, torch.zeros(1) if kind == "torch" else np.zeros(1, np.float32))
    assert str(pc32.dtype).endswith("float32")


@FAST
@given(w2c=poses(), d=st.floats(0.1, 50.0), data=st.data())
def test_lift_depth_map_fronto_parallel_plane(w2c: np.ndarray, d: float,
                                              data: st.DataObject) -> None:
    W, H = data.draw(st.integers(1, 12)), data.draw(st.integers(1, 12))
    cam = Camera.from_params(20.0, 25.0, W / 2, H / 2, W, H, w2c)
    for depth in (np.full((H, W), d), torch.full((H, W), d, dtype=torch.float64)):
        pts = lift_depth_map(depth, cam.K, cam.w2c)
        assert tuple(pts.shape) == (H, W, 3)
        assert type(pts) is type(depth)
        pts = np.asarray(pts).reshape(-1, 3)
        cam_pts = pts @ cam.R.T + cam.t
        np.testing.assert_allclose(cam_pts[:, 2], d, rtol=1e-10)
        # each point is on the ray through its pixel centre
        uv, _ = project_points(pts, cam.K, cam.w2c)
        np.testing.assert_allclose(uv, pixel_centers(W, H, np.zeros(1)).reshape(-1, 2),
                                   atol=1e-8)


@FAST
@given(w2c=poses(), d=st.floats(0.5, 20.0), tilt_axis=axes,
       tilt=st.floats(0.0, math.radians(50.0)), data=st.data())
def test_lift_depth_map_tilted_plane(w2c: np.ndarray, d: float, tilt_axis: np.ndarray,
                                     tilt: float, data: st.DataObject) -> None:
    W, H = data.draw(st.integers(2, 16)), data.draw(st.integers(2, 16))
    f = 2.0 * max(W, H)  # narrow field of view: every ray hits the plane in front
    cam = Camera.from_params(f, f, W / 2, H / 2, W, H, w2c)
    # plane in camera space: through (0, 0, d), normal = tilted optical axis
    n_cam = rodrigues(tilt_axis, tilt) @ np.array([0.0, 0.0, 1.0])
    assume(n_cam[2] > 0.5)
    # analytic depth: ray r = K^-1 [u, v, 1] (z = 1), point z * r, n.(z r) = n.(0, 0, d)
    uv = pixel_centers(W, H, np.zeros(1))
    rays = np.concatenate([(uv - [cam.cx, cam.cy]) / [cam.fx, cam.fy], np.ones((H, W, 1))], -1)
    depth = (n_cam[2] * d) / (rays @ n_cam)
    assert (depth > 0).all()
    # the same plane in world coordinates: n_w . X = c
    n_w = cam.R.T @ n_cam
    c = float(n_w @ (cam.c2w[:3, :3] @ [0.0, 0.0, d] + cam.c2w[:3, 3]))
    for dm in (depth, torch.from_numpy(depth)):
        pts = np.asarray(lift_depth_map(dm, cam.K, cam.w2c)).reshape(-1, 3)
        np.testing.assert_allclose(pts @ n_w, c, rtol=1e-9, atol=1e-9)
        _, z = project_points(pts, cam.K, cam.w2c)
        np.testing.assert_allclose(z, depth.reshape(-1), rtol=1e-10)


def test_lift_depth_map_matches_lift_pixels_row_major() -> None:
    rng = np.random.default_rng(0)
    depth = rng.uniform(1.0, 3.0, size=(4, 6))
    K = intrinsics_matrix(10.0, 12.0, 3.0, 2.0)
    w2c = make_w2c(rodrigues([1.0, 2.0, 3.0], 0.7), [0.3, -0.2, 1.0])
    pts = lift_depth_map(depth, K, w2c)
    v, u = 2, 5
    ref = lift_pixels(np.array([[u + 0.5, v + 0.5]]), depth[v, u:u + 1], K, w2c)
    np.testing.assert_allclose(pts[v, u], ref[0], atol=1e-12)


# ------------------------------------------------------------------------ rotations


def test_quat_to_rotmat_known_rotations() -> None:
    s = math.sqrt(0.5)
    # 90 degrees about +z maps x to y (active rotation, right-hand rule)
    Rz = quat_to_rotmat(np.array([s, 0.0, 0.0, s]))
    assert Rz.shape == (3, 3)
    np.testing.assert_allclose(Rz @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(Rz, rodrigues([0, 0, 1], math.pi / 2), atol=1e-12)
    # 90 degrees about +x maps y to z; about +y maps z to x
    np.testing.assert_allclose(quat_to_rotmat(np.array([s, s, 0.0, 0.0])) @ [0, 1, 0],
                               [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(quat_to_rotmat(np.array([s, 0.0, s, 0.0])) @ [0, 0, 1],
                               [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(quat_to_rotmat(np.array([1.0, 0, 0, 0])), np.eye(3))
    # inverse direction: w2c quaternion of the identity
    np.testing.assert_allclose(rotmat_to_quat(np.eye(3)), [1.0, 0.0, 0.0, 0.0])


@FAST
@given(axis=axes, angle=st.floats(0.0, math.pi))
def test_quat_matches_axis_angle(axis: np.ndarray, angle: float) -> None:
    a = axis / np.linalg.norm(axis)
    q = np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * a])
    R = rodrigues(a, angle)
    np.testing.assert_allclose(quat_to_rotmat(q), R, atol=1e-12)
    q2 = rotmat_to_quat(R)
    assert q2[0] >= 0
    # q is canonical already (w = cos(angle/2) >= 0), up to sign when w == 0
    assert min(np.abs(q2 - q).max(), np.abs(q2 + q).max()) < 1e-9
    if q[0] > 1e-6:
        np.testing.assert_allclose(q2, q, atol=1e-9)


@FAST
@given(q=quats, scale=st.floats(0.1, 10.0))
def test_quat_roundtrip_and_properties(q: np.ndarray, scale: float) -> None:
    R = quat_to_rotmat(q)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(R) - 1.0) < 1e-12
    # normalised inside; q and -q are the same rotation
    np.testing.assert_allclose(quat_to_rotmat(scale * q), R, atol=1e-12)
    np.testing.assert_allclose(quat_to_rotmat(-q), R, atol=1e-12)
    q2 = rotmat_to_quat(R)
    assert q2.shape == (4,) and q2[0] >= 0
    np.testing.assert_allclose(np.linalg.norm(q2), 1.0, atol=1e-12)
    qn = q / np.linalg.norm(q)
    canonical = qn if qn[0] >= 0 else -qn
    if abs(qn[0]) > 1e-6:
        np.testing.assert_allclose(q2, canonical, atol=1e-9)
    else:
        assert min(np.abs(q2 - qn).max(), np.abs(q2 + qn).max()) < 1e-9
    np.testing.assert_allclose(quat_to_rotmat(q2), R, atol=1e-12)
    # torch agrees with numpy
    Rt = quat_to_rotmat(torch.from_numpy(scale * q))
    assert isinstance(Rt, torch.Tensor) and Rt.dtype == torch.float64
    np.testing.assert_allclose(Rt.numpy(), R, atol=1e-12)


@pytest.mark.parametrize("R", [
    rodrigues([1, 0, 0], math.pi), rodrigues([0, 1, 0], math.pi), rodrigues([0, 0, 1], math.pi),
    rodrigues([1, 1, 0], math.pi), rodrigues([0.2, -0.3, 1.0], math.pi - 1e-3),
    rodrigues([1, -2, 0.5], 2.5), rodrigues([0, 1, 1], 0.5 * math.pi),
    np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0]),
], ids=["pi-x", "pi-y", "pi-z", "pi-xy", "near-pi", "2.5rad", "90deg", "diag-x", "diag-y",
        "diag-z"])
def test_rotmat_to_quat_all_branches(R: np.ndarray) -> None:
    q = rotmat_to_quat(R)
    assert q[0] >= 0
    np.testing.assert_allclose(np.linalg.norm(q), 1.0, atol=1e-12)
    np.testing.assert_allclose(quat_to_rotmat(q), R, atol=1e-9)


def test_quat_to_rotmat_batched() -> None:
    rng = np.random.default_rng(1)
    q = rng.normal(size=(2, 5, 4))
    R = quat_to_rotmat(q)
    assert R.shape == (2, 5, 3, 3)
    np.testing.assert_allclose(R[1, 3], quat_to_rotmat(q[1, 3]), atol=1e-14)
    Rt = quat_to_rotmat(torch.from_numpy(q))
    assert tuple(Rt.shape) == (2, 5, 3, 3)
    np.testing.assert_allclose(Rt.numpy(), R, atol=1e-12)
    np.testing.assert_allclose(np.einsum("...ij,...kj->...ik", R, R),
                               np.broadcast_to(np.eye(3), R.shape), atol=1e-12)


# ---------------------------------------------------------------------- pose errors


@FAST
@given(w2c=poses())
def test_pose_errors_zero_for_identical(w2c: np.ndarray) -> None:
    rot, trans = pose_errors(w2c, w2c.copy())
    assert isinstance(rot, float) and isinstance(trans, float)
    assert rot < 1e-5  # arccos near 1 costs ~sqrt(eps) radians, far below any threshold
    assert trans < 1e-9


@FAST
@given(w2c=poses(), axis=axes, theta=st.floats(0.5, 179.0), shift=vec3)
def test_pose_errors_known_perturbation(w2c: np.ndarray, axis: np.ndarray, theta: float,
                                        shift: np.ndarray) -> None:
    R_est = w2c[:3, :3]
    C_est = -R_est.T @ w2c[:3, 3]
    R_delta = rodrigues(axis, math.radians(theta))
    for R_gt in (R_delta @ R_est, R_est @ R_delta):  # perturbed in the camera or world frame
        gt = make_w2c(R_gt, C_est + shift)
        rot, trans = pose_errors(w2c, gt)
        assert rot == pytest.approx(theta, abs=1e-6)
        assert trans == pytest.approx(float(np.linalg.norm(shift)), abs=1e-9)
        # symmetric
        rot2, trans2 = pose_errors(gt, w2c)
        assert rot2 == pytest.approx(rot, abs=1e-7)
        assert trans2 == pytest.approx(trans, abs=1e-12)
        # [3, 4] poses are accepted too
        assert pose_errors(w2c[:3], gt[:3]) == pytest.approx((rot, trans))


def test_pose_errors_uses_camera_centres_not_t() -> None:
    C = np.array([1.0, 2.0, 3.0])
    est = make_w2c(np.eye(3), C)
    gt = make_w2c(rodrigues([0, 1, 0], math.radians(30.0)), C)
    # same centre, different rotation: the t vectors differ a lot, the centres do not
    assert np.linalg.norm(est[:3, 3] - gt[:3, 3]) > 1.0
    rot, trans = pose_errors(est, gt)
    assert rot == pytest.approx(30.0, abs=1e-9)
    assert trans == pytest.approx(0.0, abs=1e-12)
    # same t, different rotation: the centres differ although the t vectors are equal
    t = np.array([0.0, 0.0, 4.0])
    a, b = np.eye(4), np.eye(4)
    a[:3, 3] = t
    b[:3, :3] = rodrigues([0, 1, 0], math.pi / 2)
    b[:3, 3] = t
    _, trans = pose_errors(a, b)
    expected = np.linalg.norm(-a[:3, :3].T @ t + b[:3, :3].T @ t)
    assert trans == pytest.approx(expected) and trans == pytest.approx(4.0 * math.sqrt(2.0))


def test_pose_errors_180_degrees() -> None:
    rot, _ = pose_errors(np.eye(4), make_w2c(rodrigues([0, 0, 1], math.pi), np.zeros(3)))
    assert rot == pytest.approx(180.0, abs=1e-5)


# --------------------------------------------------------------------------- look_at


@FAST
@given(eye=centers, target=centers, up=axes, cam=cameras())
def test_look_at_properties(eye: np.ndarray, target: np.ndarray, up: np.ndarray,
                            cam: Camera) -> None:
    view = target - eye
    assume(np.linalg.norm(view) > 0.1)
    u, vd = up / np.linalg.norm(up), view / np.linalg.norm(view)
    assume(np.linalg.norm(np.cross(u, vd)) > 1e-2)  # not parallel
    w2c = look_at(eye, target, up)
    R = w2c[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(R) - 1.0) < 1e-12
    np.testing.assert_array_equal(w2c[3], [0.0, 0.0, 0.0, 1.0])
    cam = cam.with_pose(w2c)  # must validate as a proper camera
    np.testing.assert_allclose(cam.center, eye, atol=1e-12)
    # the target projects to the principal point, in front of the camera
    uv, z = project_points(target[None], cam.K, cam.w2c)
    np.testing.assert_allclose(uv[0], [cam.cx, cam.cy], atol=1e-7)
    assert z[0] == pytest.approx(np.linalg.norm(view), rel=1e-12)
    # image up (-y) points towards world up; image x is horizontal (no roll)
    img_up_world = -R[1]
    assert img_up_world @ u > 0
    assert abs(R[0] @ u) < 1e-12
    # -y is the component of up orthogonal to the viewing direction
    perp = u - (u @ vd) * vd
    np.testing.assert_allclose(img_up_world, perp / np.linalg.norm(perp), atol=1e-9)
    # a point above the target (along world up) appears higher in the image (smaller v)
    uv_up, _ = project_points((target + 0.01 * perp)[None], cam.K, cam.w2c)
    assert uv_up[0, 1] < cam.cy


def test_look_at_known_pose() -> None:
    # camera at the origin looking along world +x with z up: right = -y, down = -z
    w2c = look_at([0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(w2c[:3, :3], [[0, -1, 0], [0, 0, -1], [1, 0, 0]], atol=1e-12)


@pytest.mark.parametrize("up", [(0.0, 0.0, 1.0), (0.0, 0.0, -3.0)])
def test_look_at_parallel_up_raises(up: tuple) -> None:
    with pytest.raises(ValueError, match="parallel"):
        look_at([0.0, 0.0, 0.0], [0.0, 0.0, 5.0], up)


# ----------------------------------------------------------------- Camera validation


def _good() -> dict:
    return dict(K=intrinsics_matrix(100.0, 100.0, 32.0, 24.0), w2c=np.eye(4), width=64,
                height=48)


@pytest.mark.parametrize(("field", "value", "match"), [
    ("K", np.eye(4), r"Camera\.K .*shape"),
    ("K", np.ones(3), r"Camera\.K .*shape"),
    ("w2c", np.eye(3), r"Camera\.w2c .*shape"),
    ("K", np.diag([0.0, 100.0, 1.0]), r"focal.*fx=0"),
    ("K", np.diag([100.0, -5.0, 1.0]), r"focal.*fy=-5"),
    ("K", np.full((3, 3), np.nan), r"Camera\.K .*finite"),
    ("w2c", np.diag([1.0, 1.0, np.inf, 1.0]), r"Camera\.w2c must be finite"),
    ("w2c", np.diag([2.0, 2.0, 2.0, 1.0]), r"w2c rotation.*rotation"),
    ("w2c", np.diag([1.0, 1.0, -1.0, 1.0]), r"w2c rotation.*proper rotation"),
    ("w2c", np.array([[1.0, 0.1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
     r"w2c rotation"),
    ("w2c", np.array([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]),
     r"w2c last row"),
    ("w2c", np.diag([1.0, 1.0, 1.0, 2.0]), r"w2c last row"),
    ("width", 0, r"size must be positive.*0x48"),
    ("height", -2, r"size must be positive.*64x-2"),
])
def test_camera_validation_errors(field: str, value: object, match: str) -> None:
    kwargs = _good()
    kwargs[field] = value
    with pytest.raises(ValueError, match=match):
        Camera(**kwargs)


def test_camera_accepts_good_input_and_normalises_types() -> None:
    cam = Camera(K=[[100, 0, 32], [0, 100, 24], [0, 0, 1]], w2c=np.eye(4, dtype=np.float32),
                 width=np.int64(64), height=48.0)
    assert cam.K.dtype == np.float64 and cam.w2c.dtype == np.float64
    assert type(cam.width) is int and type(cam.height) is int
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (100.0, 100.0, 32.0, 24.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cam.width = 10  # type: ignore[misc]
    # a tiny numerical drift from orthonormality is tolerated
    w2c = np.eye(4)
    w2c[:3, :3] = rodrigues([1, 2, 3], 0.4) * (1.0 + 1e-7)
    Camera(_good()["K"], w2c, 64, 48)
    # with_pose validates the new pose
    with pytest.raises(ValueError, match="rotation"):
        cam.with_pose(np.diag([1.0, 1.0, -1.0, 1.0]))
    # the camera owns copies: mutating the caller's arrays later must not change it
    K, w2c = intrinsics_matrix(100.0, 100.0, 32.0, 24.0), np.eye(4)
    owned = Camera(K, w2c, 64, 48)
    K[0, 0] = -1.0
    w2c[:3, 3] = 7.0
    assert owned.fx == 100.0
    np.testing.assert_array_equal(owned.w2c, np.eye(4))
    # from_params defaults to the identity pose
    np.testing.assert_array_equal(Camera.from_params(1, 2, 3, 4, 5, 6).w2c, np.eye(4))


def test_check_image_size() -> None:
    cam = Camera.from_params(100.0, 100.0, 32.0, 24.0, 64, 48)
    cam.check_image_size(64, 48)  # no error
    with pytest.raises(ValueError, match=r"depth map is 48x64 pixels.*belong to 64x48"):
        cam.check_image_size(48, 64, what="depth map")
    with pytest.raises(ValueError, match=r"image is 128x96.*64x48.*rescaled"):
        cam.check_image_size(128, 96)


@FAST
@given(cam=cameras())
def test_c2w_center_and_repr(cam: Camera) -> None:
    np.testing.assert_allclose(cam.c2w @ cam.w2c, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(cam.c2w, np.linalg.inv(cam.w2c), atol=1e-10)
    np.testing.assert_allclose(cam.center, -cam.R.T @ cam.t, atol=1e-15)
    np.testing.assert_allclose(cam.center, cam.c2w[:3, 3], atol=1e-15)
    # the centre maps to the camera-space origin
    np.testing.assert_allclose(transform_points(cam.center[None], cam.w2c), np.zeros((1, 3)),
                               atol=1e-12)
    np.testing.assert_array_equal(cam.R, cam.w2c[:3, :3])
    np.testing.assert_array_equal(cam.t, cam.w2c[:3, 3])
    assert repr(cam).startswith(f"Camera({cam.width}x{cam.height}, ")
