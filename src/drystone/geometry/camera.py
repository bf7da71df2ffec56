"""The pinhole camera shared by the simulated cabin camera and the perception pipeline.

Frames follow the OpenCV convention: the camera frame has x to the right of the image, y down
and z along the optical axis; pixel (u, v) = (column, row), with the centre of the top-left pixel
at (0.5, 0.5) so that pixel ``(row, col)`` covers u in [col, col + 1). ``T_world_camera`` maps
camera coordinates to world coordinates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drystone.errors import InputError
from drystone.geometry.transforms import (
    check_transform,
    invert_transform,
    transform_points,
)


@dataclass(frozen=True, kw_only=True)
class CameraIntrinsics:
    """Pinhole intrinsics (pixels); no lens distortion (images are assumed rectified)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        if self.width < 1 or self.height < 1:
            raise InputError(f"image size must be positive, got {self.width} x {self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise InputError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")

    @classmethod
    def from_fov(cls, width: int, height: int, horizontal_fov_deg: float) -> CameraIntrinsics:
        """Square pixels, principal point at the image centre."""
        if not 0.0 < horizontal_fov_deg < 180.0:
            raise InputError(f"horizontal_fov_deg must be in (0, 180), got {horizontal_fov_deg}")
        f = 0.5 * width / math.tan(math.radians(horizontal_fov_deg) / 2.0)
        return cls(width=width, height=height, fx=f, fy=f, cx=width / 2.0, cy=height / 2.0)

    def scaled(self, factor: float) -> CameraIntrinsics:
        """The same camera at ``factor`` times the resolution (for down-sampled images)."""
        if not factor > 0:
            raise InputError(f"factor must be positive, got {factor}")
        return CameraIntrinsics(width=max(1, round(self.width * factor)), height=max(1, round(self.height * factor)),
                                fx=self.fx * factor, fy=self.fy * factor, cx=self.cx * factor, cy=self.cy * factor)

    @property
    def matrix(self) -> np.ndarray:
        """The (3, 3) camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """``T_world_camera`` of a camera at ``eye`` whose optical axis points at ``target``, image
    "up" as close to ``up`` as possible."""
    eye = np.asarray(eye, dtype=float)
    z = np.asarray(target, dtype=float) - eye
    if np.linalg.norm(z) < 1e-9:
        raise InputError("eye and target coincide")
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=float))
    if np.linalg.norm(x) < 1e-9:
        raise InputError("the optical axis is parallel to up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def project(intrinsics: CameraIntrinsics, T_world_camera: np.ndarray, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) as (u, v) and depth along the optical axis (N,) of world points.
    Points behind the camera get depth <= 0 (their pixel coordinates are meaningless)."""
    points_camera = transform_points(invert_transform(check_transform(T_world_camera, name="T_world_camera")),
                                     np.asarray(points_world, dtype=float).reshape(-1, 3))
    depth = points_camera[:, 2]
    safe = np.where(np.abs(depth) < 1e-12, 1e-12, depth)
    uv = np.column_stack([intrinsics.fx * points_camera[:, 0] / safe + intrinsics.cx,
                          intrinsics.fy * points_camera[:, 1] / safe + intrinsics.cy])
    return uv, depth


def pixel_indices(intrinsics: CameraIntrinsics, uv: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(row, col) of projected points and a mask of those in front of the camera and inside the image."""
    col = np.floor(uv[:, 0]).astype(np.int64)
    row = np.floor(uv[:, 1]).astype(np.int64)
    inside = (depth > 0) & (col >= 0) & (col < intrinsics.width) & (row >= 0) & (row < intrinsics.height)
    return np.where(inside, row, 0), np.where(inside, col, 0), inside


def pixel_rays(intrinsics: CameraIntrinsics, T_world_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-frame ray origin (3,) and unit directions (H * W, 3), row-major, through pixel centres."""
    T = check_transform(T_world_camera, name="T_world_camera")
    cols, rows = np.meshgrid(np.arange(intrinsics.width) + 0.5, np.arange(intrinsics.height) + 0.5)
    directions_camera = np.column_stack([(cols.ravel() - intrinsics.cx) / intrinsics.fx,
                                         (rows.ravel() - intrinsics.cy) / intrinsics.fy,
                                         np.ones(cols.size)])
    directions = directions_camera @ T[:3, :3].T
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return T[:3, 3].copy(), directions
