"""Geometry against its forward model: projection, fisheye, back-projection round trips."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sewerdrone import geometry as g

K = g.intrinsics_matrix(285.0, 286.0, 319.5, 241.0)
D = np.array([-0.012, 0.047, -0.043, 0.011])  # an OV7251-like equidistant calibration

finite = st.floats(-5, 5, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False)


def _pose(x, y, z, yaw, pitch_down):
    T_map_base = g.make_transform(g.rot_z(yaw), (x, y, z))
    return T_map_base @ g.camera_mount_transform((0.08, 0.0, 0.02), pitch_down)


def test_quaternion_round_trip_and_convention():
    R = g.rot_z(0.3) @ g.rot_y(-0.2) @ g.rot_x(0.1)
    q = g.matrix_to_quat_wxyz(R)
    assert q[0] >= 0
    np.testing.assert_allclose(g.quat_wxyz_to_matrix(q), R, atol=1e-12)
    # wxyz: a 90° yaw is (cos 45°, 0, 0, sin 45°)
    np.testing.assert_allclose(g.matrix_to_quat_wxyz(g.rot_z(math.pi / 2)), [math.sqrt(0.5), 0, 0, math.sqrt(0.5)])
    assert g.yaw_from_quat_wxyz(g.matrix_to_quat_wxyz(g.rot_z(1.2))) == pytest.approx(1.2)


@settings(deadline=None)
@given(x=finite, y=finite, z=finite, yaw=angle, roll=angle, pitch=st.floats(-1.5, 1.5))
def test_transform_inverse(x, y, z, yaw, roll, pitch):
    T = g.make_transform(g.rot_z(yaw) @ g.rot_y(pitch) @ g.rot_x(roll), (x, y, z))
    np.testing.assert_allclose(g.invert_transform(T) @ T, np.eye(4), atol=1e-9)
    p = np.array([0.3, -1.0, 2.0])
    np.testing.assert_allclose(g.transform_points(g.invert_transform(T), g.transform_points(T, p)), p, atol=1e-9)


def test_optical_frame_convention():
    # A camera pitched 90° down looks along -z of map with its image "up" (-y optical) pointing forward.
    T = g.camera_mount_transform((0, 0, 0), math.pi / 2)
    np.testing.assert_allclose(T[:3, 2], [0, 0, -1], atol=1e-12)  # optical z → map down
    np.testing.assert_allclose(T[:3, 1], [-1, 0, 0], atol=1e-12)  # optical y (down in image) → backward
    np.testing.assert_allclose(T[:3, 0], [0, -1, 0], atol=1e-12)  # optical x (right in image) → right of FLU


@settings(deadline=None)
@given(u=st.floats(5, 635), v=st.floats(5, 475))
def test_fisheye_distort_undistort_round_trip(u, v):
    xy_d = np.array([[(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]]])
    xy = g.undistort_normalized(xy_d, D)
    np.testing.assert_allclose(g.distort_normalized(xy, D), xy_d, atol=1e-9)


def test_fisheye_matches_opencv():
    rng = np.random.default_rng(0)
    P = np.column_stack((rng.uniform(-1, 1, 50), rng.uniform(-1, 1, 50), rng.uniform(0.5, 3, 50)))
    uv, ok = g.project_points(P, K, D)
    uv_cv, _ = cv2.fisheye.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)
    assert ok.all()
    np.testing.assert_allclose(uv, uv_cv.reshape(-1, 2), atol=1e-6)
    und = g.undistort_pixels(uv, K, D)
    und_cv = cv2.fisheye.undistortPoints(uv.reshape(-1, 1, 2), K, D, P=K).reshape(-1, 2)
    np.testing.assert_allclose(und, und_cv, atol=1e-4)


def test_rectify_maps_are_inverse_of_render_maps():
    K_pin = g.intrinsics_matrix(200.0, 200.0, 320.0, 240.0)
    mx, my = g.fisheye_rectify_maps(K, D, (640, 480), K_pin)
    # the rectified pixel (u, v) samples the fisheye pixel that projects the same ray
    for u, v in [(320, 240), (100, 80), (600, 400)]:
        fu, fv = mx[v, u], my[v, u]
        ray = np.array([(u - 320.0) / 200.0, (v - 240.0) / 200.0, 1.0])
        uv, _ = g.project_points(ray[None], K, D)
        np.testing.assert_allclose([fu, fv], uv[0], atol=0.05)
    rx, ry = g.fisheye_render_maps(K, D, (640, 480), K_pin)
    fu, fv = 100.0, 300.0
    pu, pv = rx[300, 100], ry[300, 100]
    uv, _ = g.project_points(np.array([[(pu - 320.0) / 200.0, (pv - 240.0) / 200.0, 1.0]]), K, D)
    np.testing.assert_allclose(uv[0], [fu, fv], atol=1e-3)


@settings(max_examples=300, deadline=None)  # no per-example deadline: CI machines are loaded
@given(
    x=finite, y=finite, z=st.floats(0.5, 10), yaw=angle, pitch=st.floats(0.3, 1.5),
    px=st.floats(-8, 8), py=st.floats(-8, 8), plane=st.floats(-6, 0.2),
)
def test_back_project_round_trip(x, y, z, yaw, pitch, px, py, plane):
    """Forward-project a map point on the plane, back-project its pixel: the point comes back < 1e-6 m."""
    T = _pose(x, y, z, yaw, pitch)
    p_map = np.array([x + px, y + py, plane])
    p_opt = g.transform_points(g.invert_transform(T), p_map)
    if p_opt[2] <= 0.05:
        return  # behind the camera: covered by test_back_project_reasons
    uv, _ = g.project_points(p_opt[None], K)
    hit = g.back_project(uv[0], K, T, plane)
    assert hit, hit.reason
    assert np.linalg.norm(hit.point_map_m - p_map) < 1e-6
    assert hit.range_m == pytest.approx(np.linalg.norm(p_opt), rel=1e-9)


@settings(max_examples=200, deadline=None)
@given(x=finite, y=finite, z=st.floats(0.5, 5), yaw=angle, px=st.floats(-2, 2), py=st.floats(-2, 2))
def test_back_project_fisheye_pixel(x, y, z, yaw, px, py):
    T = _pose(x, y, z, yaw, math.pi / 4)
    p_map = np.array([x + 1.5 + px, y + py, 0.0])
    p_map[:2] = g.transform_points(g.make_transform(g.rot_z(yaw), (x, y, 0)), np.array([1.5 + px, py, 0.0]))[:2]
    p_opt = g.transform_points(g.invert_transform(T), p_map)
    if p_opt[2] <= 0.05:
        return
    uv, _ = g.project_points(p_opt[None], K, D)
    hit = g.back_project(uv[0], K, T, 0.0, D=D)
    assert hit, hit.reason
    assert np.linalg.norm(hit.point_map_m - p_map) < 1e-6


def test_back_project_reasons():
    T_level = g.make_transform(t=(0, 0, 2)) @ g.camera_mount_transform((0, 0, 0), 0.0)
    hit = g.back_project((K[0, 2], K[1, 2]), K, T_level, 0.0)  # optical axis horizontal
    assert not hit and "parallel" in hit.reason and np.isnan(hit.point_map_m).all()
    T_up = g.make_transform(t=(0, 0, 2)) @ g.camera_mount_transform((0, 0, 0), -math.pi / 4)
    hit = g.back_project((K[0, 2], K[1, 2]), K, T_up, 0.0)  # looking up at the sky
    assert not hit and "behind" in hit.reason
    with pytest.raises(ValueError, match="uv_px"):
        g.back_project((1.0, 2.0, 3.0), K, T_up, 0.0)
    with pytest.raises(ValueError, match="T_map_optical"):
        g.back_project((1.0, 2.0), K, np.eye(3), 0.0)
    with pytest.raises(ValueError, match="K"):
        g.back_project((1.0, 2.0), np.eye(2), T_up, 0.0)


def test_thesis_example_geometry():
    """A camera 2 m up, tilted 45°: the principal point lands 2 m ahead (plus the mount offset)."""
    T = g.make_transform(t=(0, 0, 2.0)) @ g.camera_mount_transform((0.0, 0.0, 0.0), math.pi / 4)
    hit = g.back_project((K[0, 2], K[1, 2]), K, T, 0.0)
    np.testing.assert_allclose(hit.point_map_m, [2.0, 0.0, 0.0], atol=1e-9)
    assert hit.range_m == pytest.approx(2 * math.sqrt(2))


def test_pose_buffer_interpolates():
    from onboard.pose_buffer import PoseBuffer

    buf = PoseBuffer(maxlen=3)
    assert not buf.at(0) and "no vehicle pose" in buf.at(0).reason
    q = g.matrix_to_quat_wxyz(g.rot_z(0.0))
    buf.add(0, (0, 0, 0), q)
    buf.add(100, (1, 0, 2), g.matrix_to_quat_wxyz(g.rot_z(0.2)))
    got = buf.at(50)
    np.testing.assert_allclose(got.T_map_base[:3, 3], [0.5, 0, 1])
    assert g.yaw_from_quat_wxyz(g.matrix_to_quat_wxyz(got.T_map_base[:3, :3])) == pytest.approx(0.1, abs=1e-3)
    assert not buf.at(10**9) and "older" in buf.at(10**9).reason
