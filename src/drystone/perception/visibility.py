"""Which points of a cloud a viewpoint can see: generalized hidden point removal (paper ref. 94).

Paper, "Mapping and segmentation": LiDAR scans projected onto the current image plane are filtered
with the generalized hidden point removal operator of Katz and Tal ("On the visibility of point
clouds", ICCV 2015), because the camera and the LiDARs sit some distance apart and the camera does
not see every return. The operator needs no surface: with the viewpoint C at the origin, each
point p is moved along its ray to

    F(p) = p / ||p|| * f(||p||)

by a monotonically decreasing kernel f, and the points whose images are vertices of the convex
hull of {F(p_i)} and C are the visible ones. Two kernels are provided, both scale-free because
distances are first divided by the largest one (d in (0, 1]):

- ``"exponential"`` (exponential inversion, the 2015 paper): f(d) = d ** gamma with gamma < 0.
  ``parameter`` is gamma. gamma near 0 keeps almost everything (all images lie near the unit
  sphere); more negative values keep only points with nothing in front of them nearby, and with
  range noise also drop visible points on flat ground. Default -3e-4, measured against exact ray
  casting on a LiDAR cloud of a ground and two stones with 5 mm noise (55k returns, 4 m away):
  91 % of the visible returns kept, 5 % of the hidden ones; gamma = -1e-3 keeps 69 % / 1 %,
  -1e-4 97 % / 8 %, -0.02 only 10 % of the visible ones. A noise-free sphere loses its far side
  at any of these.
- ``"spherical"`` (spherical flipping, Katz, Tal and Basri 2007): f(d) = 2 R - d with
  R = 10 ** parameter (in units of the largest distance). Default 2.7 (R about 500 times the
  largest distance): 84 % / 2 % on the same cloud (parameter 3: 92 % / 5 %).

Besides hidden point removal, two occlusion tests that the instance map adds: ``hidden_by_boxes``
(behind the machine's own body, known from its kinematic state) and ``splat_depth_image`` (a
z-buffer of the map's voxels).
"""

from __future__ import annotations

import numpy as np

from drystone.errors import InputError

DEFAULT_PARAMETERS = {"exponential": -3e-4, "spherical": 2.7}
"""The kernel parameter used when none is given (see the module docstring for why)."""


def hidden_point_removal(
    points: np.ndarray,
    viewpoint: np.ndarray,
    *,
    kernel: str = "exponential",
    parameter: float | None = None,
    cell_m: float | None = None,
) -> np.ndarray:
    """(N,) bool: the points of ``points`` (N, 3) visible from ``viewpoint`` (3,), same frame.

    ``kernel`` is ``"exponential"`` (``parameter`` = gamma < 0) or ``"spherical"`` (``parameter``
    = log10 of the flipping radius in units of the largest distance, > 0); None picks
    ``DEFAULT_PARAMETERS[kernel]``. Points at the viewpoint itself are reported hidden. Fewer than
    four points, or points that do not span 3D, are all reported visible (no hull to test).

    ``cell_m``: group the points into cubes of this side, run the operator on the cube means and
    give each point its cube's answer. The hull then has a few times fewer points (the cost of
    Qhull grows with the number of hull vertices, and most points of a surface seen from outside
    are hull vertices) and range noise averages out in each mean; a cube straddling an occlusion
    edge takes one answer for all its points, so keep it well below the size of the occluders.
    """
    from scipy.spatial import ConvexHull, QhullError

    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"points must be (N, 3), got {points.shape}")
    viewpoint = np.asarray(viewpoint, dtype=float).reshape(-1)
    if viewpoint.shape != (3,):
        raise InputError(f"viewpoint must be (3,), got {viewpoint.shape}")
    if kernel not in DEFAULT_PARAMETERS:
        raise InputError(f"kernel must be one of {sorted(DEFAULT_PARAMETERS)}, got {kernel!r}")
    parameter = DEFAULT_PARAMETERS[kernel] if parameter is None else float(parameter)
    if kernel == "exponential" and not parameter < 0:
        raise InputError(f"the exponential kernel needs gamma < 0, got parameter={parameter}")
    if kernel == "spherical" and not parameter > 0:
        raise InputError(f"the spherical kernel needs log10 of the radius > 0, got parameter={parameter}")
    if cell_m is not None:
        if not cell_m > 0:
            raise InputError(f"cell_m must be positive, got {cell_m}")
        if len(points) == 0:
            return np.zeros(0, dtype=bool)
        _, cell_of_point, counts = np.unique(np.floor(points / cell_m).astype(np.int64), axis=0,
                                             return_inverse=True, return_counts=True)
        cell_of_point = cell_of_point.ravel()
        means = np.column_stack([np.bincount(cell_of_point, weights=points[:, a]) for a in range(3)]) / counts[:, None]
        return hidden_point_removal(means, viewpoint, kernel=kernel, parameter=parameter)[cell_of_point]
    visible = np.zeros(len(points), dtype=bool)
    if len(points) == 0:
        return visible
    relative = points - viewpoint
    distance = np.linalg.norm(relative, axis=1)
    usable = distance > 1e-9
    if usable.sum() < 4:
        visible[usable] = True
        return visible
    relative, distance = relative[usable], distance[usable]
    d = distance / distance.max()
    if kernel == "exponential":
        radius = d**parameter
    else:
        radius = 2.0 * 10.0**parameter - d
    transformed = relative * (radius / distance)[:, None]
    try:
        hull = ConvexHull(np.vstack([transformed, np.zeros((1, 3))]))
    except QhullError:  # all points on a plane or a line: nothing can hide behind anything
        visible[usable] = True
        return visible
    on_hull = hull.vertices[hull.vertices < len(transformed)]
    visible[np.flatnonzero(usable)[on_hull]] = True
    return visible



def hidden_by_boxes(points: np.ndarray, viewpoint: np.ndarray, boxes, *, margin_m: float = 0.0) -> np.ndarray:
    """(N,) bool: the points whose line of sight from ``viewpoint`` passes through one of ``boxes``
    [(T_world_box (4, 4), half_extents (3,)), ...], each inflated by ``margin_m`` (slab test of the
    segment). Boxes that hold the viewpoint are skipped (a camera mounted on the cab).

    The machine's own arm and cabin occlude the site from its camera; their boxes come from the
    kinematic state, so returns behind them can be told hidden although the map holds no returns
    of the machine itself (self-seen returns are removed).
    """
    from drystone.geometry.transforms import check_transform

    points = np.asarray(points, dtype=float).reshape(-1, 3)
    viewpoint = np.asarray(viewpoint, dtype=float).reshape(3)
    hidden = np.zeros(len(points), dtype=bool)
    if len(points) == 0:
        return hidden
    ray = points - viewpoint
    length = np.linalg.norm(ray, axis=1)
    unit = ray / np.maximum(length, 1e-12)[:, None]
    for index, (T_world_box, half_extents) in enumerate(boxes):
        T_world_box = check_transform(T_world_box, name=f"boxes[{index}] T_world_box")
        half = np.asarray(half_extents, dtype=float).reshape(3) + margin_m
        R, t = T_world_box[:3, :3], T_world_box[:3, 3]
        o = R.T @ (viewpoint - t)
        if np.all(np.abs(o) <= half):
            continue
        # Only rays within the cone around the box's bounding sphere can meet it.
        to_centre = t - viewpoint
        distance = float(np.linalg.norm(to_centre))
        radius = float(np.linalg.norm(half))
        cos_limit = np.sqrt(max(0.0, 1.0 - (radius / distance) ** 2)) if distance > radius else -1.0
        candidate = np.flatnonzero((unit @ (to_centre / max(distance, 1e-12)) >= cos_limit) & (length > distance - radius))
        if len(candidate) == 0:
            continue
        d = ray[candidate] @ R  # segment o + s d, s in [0, 1], box frame
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-half - o) / d, (half - o) / d
        parallel = d == 0.0
        inside_slab = np.abs(o) <= half
        low = np.where(parallel, np.where(inside_slab, -np.inf, np.inf), np.minimum(t1, t2)).max(axis=1)
        high = np.where(parallel, np.where(inside_slab, np.inf, -np.inf), np.maximum(t1, t2)).min(axis=1)
        hidden[candidate] |= (low <= high) & (high > 0.0) & (low < 1.0)
    return hidden


def splat_depth_image(intrinsics, T_world_camera: np.ndarray, centres_world: np.ndarray, size_m: float, *,
                      max_radius_px: int = 8) -> np.ndarray:
    """(H, W) float depth image of cubes of side ``size_m`` centred at ``centres_world`` (M, 3)
    (the occupied voxels of a map), each drawn as a square of its projected size: the nearest
    depth per pixel, inf where none. A z-buffer of the map's own surface."""
    from drystone.geometry.camera import pixel_indices, project

    height, width = intrinsics.height, intrinsics.width
    zbuffer = np.full(height * width, np.inf)
    uv, depth = project(intrinsics, T_world_camera, centres_world)
    row, col, inside = pixel_indices(intrinsics, uv, depth)
    # Cubes whose centre is just outside the image still cover its border.
    row, col, depth = row[inside], col[inside], depth[inside]
    radius = np.clip(np.ceil(0.5 * size_m * intrinsics.fx / np.maximum(depth, 1e-6) - 0.5), 0, max_radius_px).astype(np.int64)
    for r in np.unique(radius):
        pick = radius == r
        offsets = np.arange(-r, r + 1)
        rr = (row[pick, None, None] + offsets[None, :, None]).clip(0, height - 1)
        cc = (col[pick, None, None] + offsets[None, None, :]).clip(0, width - 1)
        index = (rr * width + cc).ravel()
        np.minimum.at(zbuffer, index, np.repeat(depth[pick], (2 * r + 1) ** 2))
    return zbuffer.reshape(height, width)
