"""Signed distance fields sampled on regular grids, queried in batches with trilinear interpolation.

Mesh distance queries cost about a microsecond a point; grid lookups cost tens of nanoseconds
(ARCHITECTURE.md, performance design). A field is computed once (a stone's at digitization, the
scene's once per planning iteration) and then interpolated, value and gradient together.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, kw_only=True)
class DistanceField:
    """Signed distance on a regular grid: negative inside the surface, positive outside."""

    origin: np.ndarray
    """(3,) float64 position of grid node (0, 0, 0), metres, in the field's frame."""
    spacing_m: float
    """Distance between neighbouring nodes along every axis."""
    values: np.ndarray
    """(nx, ny, nz) float32 signed distance at the nodes, metres."""

    def __post_init__(self) -> None:
        origin = np.asarray(self.origin, dtype=float)
        if origin.shape != (3,):
            raise ValueError(f"origin must be (3,), got {origin.shape}")
        if not self.spacing_m > 0:
            raise ValueError(f"spacing_m must be positive, got {self.spacing_m}")
        values = np.asarray(self.values, dtype=np.float32)
        if values.ndim != 3 or min(values.shape) < 2:
            raise ValueError(f"values must be (nx, ny, nz) with every n >= 2, got {values.shape}")
        origin = origin.copy()
        values = values.copy()
        origin.flags.writeable = False
        values.flags.writeable = False
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "spacing_m", float(self.spacing_m))

    @property
    def shape(self) -> tuple[int, int, int]:
        """Number of nodes along x, y and z."""
        return tuple(int(n) for n in self.values.shape)  # type: ignore[return-value]

    @property
    def upper(self) -> np.ndarray:
        """(3,) position of the last grid node."""
        return self.origin + self.spacing_m * (np.array(self.shape) - 1)

    @functools.cached_property
    def box_corners(self) -> np.ndarray:
        """(8, 3) corners of the grid box, in the field's frame."""
        lower, upper = self.origin, self.upper
        return np.array([[x, y, z] for x in (lower[0], upper[0]) for y in (lower[1], upper[1]) for z in (lower[2], upper[2])])

    @functools.cached_property
    def border_min_m(self) -> float:
        """Smallest value on the grid's six border faces: outside the grid, :meth:`sample` is at
        least this plus the distance to the grid box."""
        v = self.values
        return float(min(v[0].min(), v[-1].min(), v[:, 0].min(), v[:, -1].min(), v[:, :, 0].min(), v[:, :, -1].min()))

    def sample(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance and its gradient at ``points``.

        points: (N, 3) metres, in the field's frame. Returns (N,) distances and (N, 3) gradients.
        Outside the grid the value is that of the nearest node on the grid's border plus the
        distance to the grid box: a lower bound of the true distance that stays continuous.
        """
        return sample_together((self,), points)[0]

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The record as plain arrays (for storage)."""
        return {"origin": self.origin, "spacing_m": np.array(self.spacing_m), "values": self.values}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> "DistanceField":
        """Inverse of `to_arrays`."""
        return cls(origin=arrays["origin"], spacing_m=float(arrays["spacing_m"]), values=arrays["values"])


def trilinear(values: np.ndarray, base: np.ndarray, sx, sy, t: np.ndarray, spacing) -> tuple[np.ndarray, np.ndarray]:
    """Value (N,) and gradient (N, 3) of the trilinear interpolant of flat grid ``values`` in the
    cells whose corner (0, 0, 0) is at flat index ``base`` (N,), with flat strides ``sx`` and ``sy``
    along x and y (scalars or (N,); 1 along z), at fractional offsets ``t`` (N, 3) in the cell, for
    cells of size ``spacing`` (a scalar or (N,)). Interpolates along x, then y, then z; the gradient
    is the derivative of the same polynomial.

    The corners' differences along x, and the differences of those along y, are taken in the
    grid's precision (float32 for a DistanceField), the rest in float64. Each difference shared
    by the value and the gradient is computed once, the offsets are taken as contiguous arrays
    (not strided columns of ``t``) and temporaries are reused in place: the same operations on
    the same operands as the plain formulas, so the same digits (the test oracle in
    tests/geometry/test_distance_field.py is the plain version). On the recorded calls of a
    registered batch (1.6 million points): 89 against 109 ms of CPU when freed memory stays with
    the process (as registration keeps it), no faster when it goes back to the system after each
    call (page faults on the fresh temporaries then cost more than the arithmetic: 154 ms)."""
    tx, ty, tz = t.T.copy()
    v = values
    i100 = base + sx
    i010 = base + sy
    i110 = i100 + sy
    c000, c100, c010, c110 = np.take(v, base), np.take(v, i100), np.take(v, i010), np.take(v, i110)
    i100 += 1
    i010 += 1
    i110 += 1
    c001, c101, c011, c111 = np.take(v, base + 1), np.take(v, i100), np.take(v, i010), np.take(v, i110)
    # Along x, in the grid's precision: c1yz - c0yz; then along y of those.
    x00, x10, x01, x11 = c100 - c000, c110 - c010, c101 - c001, c111 - c011
    y0, y1 = (x10 - x00).astype(np.float64), (x11 - x01).astype(np.float64)
    x00, x10, x01, x11 = (x.astype(np.float64) for x in (x00, x10, x01, x11))
    scratch = tx * x00
    c00 = c000.astype(np.float64)
    c00 += scratch
    c10 = c010.astype(np.float64)
    c10 += np.multiply(tx, x10, out=scratch)
    c01 = c001.astype(np.float64)
    c01 += np.multiply(tx, x01, out=scratch)
    c11 = c011.astype(np.float64)
    c11 += np.multiply(tx, x11, out=scratch)
    dy0 = np.subtract(c10, c00, out=c10)  # c10 - c00
    dy1 = np.subtract(c11, c01, out=c11)  # c11 - c01
    c0 = ty * dy0
    c0 += c00
    c1 = ty * dy1
    c1 += c01
    dz = np.subtract(c1, c0, out=c1)  # c1 - c0
    value = tz * dz
    value += c0
    dx0 = ty * y0
    dx0 += x00
    dx1 = ty * y1
    dx1 += x01
    gradient = np.empty((len(t), 3))
    dx1 -= dx0
    dx1 *= tz
    dx1 += dx0
    gradient[:, 0] = dx1
    dy1 -= dy0
    dy1 *= tz
    dy1 += dy0
    gradient[:, 1] = dy1
    gradient[:, 2] = dz
    gradient /= np.reshape(spacing, (-1, 1)) if np.ndim(spacing) else spacing
    return value, gradient


def sample_together(fields: Sequence[DistanceField], points: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """:meth:`DistanceField.sample` of several fields on one grid (same origin, spacing and
    shape) at the same points: the cell lookup and weights are computed once for all of them.

    Returns one ((N,) distances, (N, 3) gradients) pair per field, in order.
    """
    first = fields[0]
    for other in fields[1:]:
        if other.shape != first.shape or other.spacing_m != first.spacing_m or not np.array_equal(other.origin, first.origin):
            raise ValueError("fields must share one grid (origin, spacing and shape)")
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {points.shape}")
    nx, ny, nz = first.shape
    clamped = np.minimum(np.maximum(points, first.origin), first.upper)  # np.clip, without its overhead
    outside = points - clamped
    outside_distance = np.sqrt(np.einsum("ij,ij->i", outside, outside))
    far = outside_distance > 0

    u = (clamped - first.origin) / first.spacing_m
    i0 = np.minimum(np.floor(u).astype(np.int64), np.array([nx, ny, nz]) - 2)
    t = u - i0
    base = (i0[:, 0] * ny + i0[:, 1]) * nz + i0[:, 2]  # flat index of corner (0, 0, 0)
    sx, sy = ny * nz, nz
    results = []
    for field_ in fields:
        v = field_.values.reshape(-1)
        value, gradient = trilinear(v, base, sx, sy, t, field_.spacing_m)
        if far.any():
            value = value + outside_distance
            gradient[far] = outside[far] / outside_distance[far, None]
        results.append((value.astype(float, copy=False), gradient))
    return results


def distance_field_from_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    spacing_m: float | None = None,
    margin_m: float = 0.3,
    max_nodes_per_axis: int = 64,
) -> DistanceField:
    """Signed distance to a closed mesh on a grid covering its bounding box plus ``margin_m``.

    vertices: (V, 3) metres; faces: (F, 3). The spacing defaults to the coarsest that keeps every
    axis within ``max_nodes_per_axis`` nodes. Signs come from the fast winding number (libigl),
    which stays right for meshes with small defects.
    """
    import igl

    vertices = np.ascontiguousarray(vertices, dtype=float)
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) < 4:
        raise ValueError(f"vertices must be (V >= 4, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) < 4:
        raise ValueError(f"faces must be (F >= 4, 3), got {faces.shape}")
    if margin_m < 0:
        raise ValueError(f"margin_m must be >= 0, got {margin_m}")
    lower = vertices.min(axis=0) - margin_m
    upper = vertices.max(axis=0) + margin_m
    if spacing_m is None:
        spacing_m = float(np.max(upper - lower)) / (max_nodes_per_axis - 1)
    counts = np.maximum(np.ceil((upper - lower) / spacing_m).astype(int) + 1, 2)
    axes = [lower[i] + spacing_m * np.arange(counts[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    signed, _, _, _ = igl.signed_distance(
        grid, vertices, faces, sign_type=igl.SignedDistanceType.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER
    )
    return DistanceField(origin=lower, spacing_m=spacing_m, values=signed.reshape(tuple(counts)))
