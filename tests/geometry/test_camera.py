"""The pinhole camera: projection and pixel rays are inverses, and look_at frames a target."""

import numpy as np
import pytest

from drystone.errors import InputError
from drystone.geometry.camera import (
    CameraIntrinsics,
    look_at,
    pixel_indices,
    pixel_rays,
    project,
)


def test_pixel_rays_project_back_to_their_own_pixels():
    K = CameraIntrinsics.from_fov(40, 30, 65.0)
    T = look_at(np.array([1.0, -4.0, 2.5]), np.array([0.3, 0.2, 0.0]))
    origin, directions = pixel_rays(K, T)
    uv, depth = project(K, T, origin + 2.0 * directions)
    row, col, inside = pixel_indices(K, uv, depth)
    assert inside.all()
    np.testing.assert_array_equal(row * K.width + col, np.arange(K.width * K.height))


def test_look_at_puts_the_target_at_the_principal_point_with_up_up():
    K = CameraIntrinsics.from_fov(64, 48, 60.0)
    target = np.array([0.0, 0.0, 0.0])
    T = look_at(np.array([0.0, -5.0, 2.0]), target)
    uv, depth = project(K, T, np.array([target, [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
    np.testing.assert_allclose(uv[0], [K.cx, K.cy], atol=1e-9)
    assert depth[0] == pytest.approx(np.hypot(5.0, 2.0))
    assert uv[1, 0] > K.cx  # world +x is to the right seen from -y
    assert uv[2, 1] < K.cy  # world up is up in the image (rows grow downwards)


def test_focal_length_from_field_of_view():
    K = CameraIntrinsics.from_fov(640, 480, 90.0)
    assert K.fx == pytest.approx(320.0)
    half = K.scaled(0.5)
    assert (half.width, half.height, half.fx, half.cx) == (320, 240, pytest.approx(160.0), pytest.approx(160.0))


def test_points_behind_the_camera_are_not_inside():
    K = CameraIntrinsics.from_fov(32, 24, 60.0)
    T = look_at(np.zeros(3), np.array([0.0, 1.0, 0.0]))
    uv, depth = project(K, T, np.array([[0.0, -1.0, 0.0]]))
    assert not pixel_indices(K, uv, depth)[2][0]


def test_bad_intrinsics_are_rejected():
    with pytest.raises(InputError):
        CameraIntrinsics(width=0, height=10, fx=1.0, fy=1.0, cx=0.0, cy=0.0)
    with pytest.raises(InputError):
        CameraIntrinsics.from_fov(10, 10, 180.0)
