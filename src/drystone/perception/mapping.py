"""The volumetric site map: LiDAR sweeps accumulated into voxels around the machine.

Paper, "Mapping and segmentation": incoming scans "are filtered using the kinematic state of the
machine (to remove self-seen points from the excavator's arm and legs) and integrated into a
volumetric map that is built around the current robot location, uncorrupted by its moving parts".
Localisation (LaserSLAM, GNSS/IMU fusion, ICP scan matching) is upstream: each sweep arrives with
``T_world_sensor`` as the machine believes it, and the map trusts it.

Each voxel (cube of side ``voxel_size_m``, indexed by ``ijk = floor(p / voxel_size_m)`` in the
world frame) stores its point count, the sums needed for its mean and covariance, the summed unit
directions towards the sensors that saw it (to orient normals), the sweep that created it, the
most recent raw points that fell into it, and label votes (column 0 background, column k
instance k) with the diffused label state that ``perception.instances`` maintains. Voxel keys
are the three indices packed into one int64 and looked up by binary search in a sorted copy: no
per-point Python.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drystone.errors import InputError
from drystone.geometry.transforms import check_transform, invert_transform, transform_points

_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1
NEIGHBOUR_OFFSETS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)])
"""(26, 3) the voxel offsets of the 26-neighbourhood."""


@dataclass(frozen=True, kw_only=True)
class MappingConfig:
    """Parameters of the voxel map (the paper gives none; the values are ours, with reasons)."""

    voxel_size_m: float = 0.05
    """Voxel side: five times the simulated 1 cm LiDAR range noise, about a tenth of a small
    excavator-scale boulder (0.5-1.7 m), so a stone spans tens of voxels across."""
    crop_radius_m: float = 15.0
    """Horizontal distance from the machine beyond which points are not integrated and voxels are
    dropped: the map is "built around the current robot location". 15 m is a little more than the
    reach of the arm (about 8 m) plus the size of a stone pile."""
    self_margin_m: float = 0.10
    """Inflation of the machine's body boxes when removing self-seen points: the believed joint
    state and the box model are a few centimetres off the true body."""
    recrop_distance_m: float = 3.0
    """Voxels beyond the crop radius are dropped once the machine has moved this far since the
    last crop (a fifth of the radius: cropping every sweep would copy the whole map each time)."""
    points_per_voxel: int = 8
    """Most recent raw points kept per voxel (the instance point clouds grasp planning samples)."""
    normal_radius_voxels: int = 1
    """Normals come from a PCA over the voxel and its neighbours up to this many voxels away
    (1: the 3 x 3 x 3 block, 15 cm at the default size, three times the voxel's own noise scale)."""

    def __post_init__(self) -> None:
        if not self.voxel_size_m > 0:
            raise InputError(f"voxel_size_m must be positive, got {self.voxel_size_m}")
        if not self.crop_radius_m > 0:
            raise InputError(f"crop_radius_m must be positive, got {self.crop_radius_m}")
        if not self.recrop_distance_m >= 0:
            raise InputError(f"recrop_distance_m must be >= 0, got {self.recrop_distance_m}")
        if not self.self_margin_m >= 0:
            raise InputError(f"self_margin_m must be >= 0, got {self.self_margin_m}")
        if self.points_per_voxel < 1 or self.normal_radius_voxels < 1:
            raise InputError("points_per_voxel and normal_radius_voxels must be >= 1, "
                             f"got {self.points_per_voxel} and {self.normal_radius_voxels}")


@dataclass(frozen=True, kw_only=True, eq=False)
class IntegratedSweep:
    """What one sweep added to the map."""

    points_world: np.ndarray
    """(N, 3) the returns kept (believed world frame): finite, not on the machine, within the crop."""
    voxels: np.ndarray
    """(N,) int64 slot of the voxel each kept return fell into (valid until the next crop)."""
    source_index: np.ndarray
    """(N,) int64 index of each kept return in the sweep's ``points_sensor``."""
    sensor_world: np.ndarray
    """(3,) the sensor origin, believed world frame."""
    removed_self: int
    """Returns inside the (inflated) boxes of the machine's body."""
    removed_far: int
    """Returns beyond the crop radius, or not finite."""


def remove_self_points(points_world: np.ndarray, boxes: Sequence[tuple[np.ndarray, np.ndarray]], margin_m: float) -> np.ndarray:
    """(N,) bool, True for the points outside every box of the machine's body (the ones to keep).

    ``boxes`` are ``[(T_world_box (4, 4), half_extents (3,)), ...]`` from the machine's kinematic
    state (paper: self-seen points of the arm and legs are removed); each box is inflated by
    ``margin_m`` on every side.
    """
    points_world = np.asarray(points_world, dtype=float)
    if points_world.ndim != 2 or points_world.shape[1] != 3:
        raise InputError(f"points_world must be (N, 3), got {points_world.shape}")
    if not margin_m >= 0:
        raise InputError(f"margin_m must be >= 0, got {margin_m}")
    keep = np.ones(len(points_world), dtype=bool)
    for index, (T_world_box, half_extents) in enumerate(boxes):
        T_world_box = check_transform(T_world_box, name=f"boxes[{index}] T_world_box")
        half_extents = np.asarray(half_extents, dtype=float).reshape(-1)
        if half_extents.shape != (3,) or not np.all(half_extents >= 0):
            raise InputError(f"boxes[{index}] half_extents must be (3,) and >= 0, got {half_extents}")
        points_box = transform_points(invert_transform(T_world_box), points_world)
        keep &= ~np.all(np.abs(points_box) <= half_extents + margin_m, axis=1)
    return keep


def voxel_indices(points: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """(N, 3) int64 voxel indices floor(p / voxel_size_m)."""
    return np.floor(np.asarray(points, dtype=float) / voxel_size_m).astype(np.int64)


def pack_keys(ijk: np.ndarray) -> np.ndarray:
    """(N,) int64 keys of (N, 3) voxel indices (21 bits each: +-2^20 voxels, 52 km at 5 cm)."""
    ijk = np.asarray(ijk, dtype=np.int64)
    if ijk.size and (ijk.min() < -_OFFSET or ijk.max() >= _OFFSET - 1):
        raise InputError(f"voxel indices must lie within +-{_OFFSET - 1}, got [{ijk.min()}, {ijk.max()}]")
    shifted = ijk + _OFFSET
    return (shifted[:, 0] << (2 * _BITS)) | (shifted[:, 1] << _BITS) | shifted[:, 2]


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    """(N, 3) int64 voxel indices of (N,) keys (inverse of ``pack_keys``)."""
    keys = np.asarray(keys, dtype=np.int64)
    return np.column_stack([(keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK, keys & _MASK]) - _OFFSET


class VoxelMap:
    """A growing set of voxels with per-voxel statistics, raw points and label votes.

    Slots (rows of the per-voxel arrays) are stable between crops; ``crop`` compacts them and
    returns the old-to-new slot map. All per-voxel arrays are views of the first ``size`` rows.
    """

    def __init__(self, config: MappingConfig = MappingConfig()) -> None:
        self.config = config
        self._size = 0
        self._capacity = 0
        self._labels = 1  # label columns: 0 is background
        self._keys = np.zeros(0, dtype=np.int64)
        self._count = np.zeros(0, dtype=np.int64)
        self._sum = np.zeros((0, 3))
        self._sum_outer = np.zeros((0, 6))  # xx, yy, zz, xy, xz, yz
        self._view = np.zeros((0, 3))
        self._votes = np.zeros((0, 1), dtype=np.float32)
        self._state = np.zeros((0, 1), dtype=np.float32)
        self._sorted_keys = np.zeros(0, dtype=np.int64)
        self._sorted_slots = np.zeros(0, dtype=np.int64)
        k = config.points_per_voxel
        self._ring = np.zeros((0, k, 3))  # the most recent returns of each voxel, a ring buffer
        self._ring_next = np.zeros(0, dtype=np.int64)  # total returns ever written per voxel
        self._birth = np.zeros(0, dtype=np.int64)  # sweeps integrated before the voxel's first return
        self._last_crop_centre: np.ndarray | None = None
        self.sweeps_integrated = 0

    # ----- per-voxel views ---------------------------------------------------------------
    @property
    def size(self) -> int:
        """Number of voxels."""
        return self._size

    @property
    def label_count(self) -> int:
        """Number of label columns (background plus instance ids)."""
        return self._labels

    @property
    def keys(self) -> np.ndarray:
        """(V,) int64 packed voxel keys."""
        return self._keys[: self._size]

    @property
    def indices(self) -> np.ndarray:
        """(V, 3) int64 voxel indices."""
        return unpack_keys(self.keys)

    @property
    def centres(self) -> np.ndarray:
        """(V, 3) voxel centres, world frame."""
        return (self.indices + 0.5) * self.config.voxel_size_m

    @property
    def counts(self) -> np.ndarray:
        """(V,) returns integrated into each voxel."""
        return self._count[: self._size]

    @property
    def means(self) -> np.ndarray:
        """(V, 3) mean position of each voxel's returns, world frame."""
        return self._sum[: self._size] / np.maximum(self.counts, 1)[:, None]

    @property
    def votes(self) -> np.ndarray:
        """(V, L) float32 accumulated label votes (column 0 background); writable view."""
        return self._votes[: self._size, : self._labels]

    @property
    def label_state(self) -> np.ndarray:
        """(V, L) float32 the diffused label distribution (warm start of the next diffusion); writable view."""
        return self._state[: self._size, : self._labels]

    @property
    def birth(self) -> np.ndarray:
        """(V,) int64 the value of ``sweeps_integrated`` when each voxel received its first return
        (the sweep that created it: voxels with ``birth >= n`` are newer than the first n sweeps)."""
        return self._birth[: self._size]

    def _ring_valid(self) -> np.ndarray:
        k = self.config.points_per_voxel
        return np.arange(k)[None, :] < np.minimum(self._ring_next[: self._size], k)[:, None]

    @property
    def points(self) -> np.ndarray:
        """(M, 3) the raw returns kept (at most ``points_per_voxel`` most recent per voxel), by voxel."""
        return self._ring[: self._size][self._ring_valid()]

    @property
    def point_voxels(self) -> np.ndarray:
        """(M,) int64 slot of each point of ``points``."""
        return np.nonzero(self._ring_valid())[0].astype(np.int64)

    # ----- lookups -----------------------------------------------------------------------
    def lookup_keys(self, keys: np.ndarray) -> np.ndarray:
        """(N,) int64 slots of the voxels with these keys, -1 where the map has none."""
        keys = np.asarray(keys, dtype=np.int64)
        if len(self._sorted_keys) == 0:
            return np.full(len(keys), -1, dtype=np.int64)
        position = np.searchsorted(self._sorted_keys, keys)
        position = np.minimum(position, len(self._sorted_keys) - 1)
        found = self._sorted_keys[position] == keys
        return np.where(found, self._sorted_slots[position], -1)

    def lookup(self, points_world: np.ndarray) -> np.ndarray:
        """(N,) int64 slots of the voxels holding these world points, -1 outside the map."""
        points_world = np.asarray(points_world, dtype=float).reshape(-1, 3)
        return self.lookup_keys(pack_keys(voxel_indices(points_world, self.config.voxel_size_m)))

    def neighbour_pairs(self, radius_voxels: int = 1, *, slots: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Directed pairs (i, j, offset (P, 3)) of occupied voxels within ``radius_voxels`` of each
        other along every axis (radius 1: the 26-neighbourhood), excluding i == j; i restricted to
        ``slots`` when given."""
        r = range(-radius_voxels, radius_voxels + 1)
        offsets = np.array([(a, b, c) for a in r for b in r for c in r if (a, b, c) != (0, 0, 0)], dtype=np.int64)
        source_slots = np.arange(self._size) if slots is None else np.asarray(slots, dtype=np.int64)
        keys = self._keys[source_slots]
        sources, targets, used = [], [], []
        for offset in offsets:
            delta = (int(offset[0]) << (2 * _BITS)) + (int(offset[1]) << _BITS) + int(offset[2])
            found = self.lookup_keys(keys + delta)
            hit = np.flatnonzero(found >= 0)
            sources.append(source_slots[hit])
            targets.append(found[hit])
            used.append(np.broadcast_to(offset, (len(hit), 3)))
        if not sources:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros((0, 3), dtype=np.int64)
        return np.concatenate(sources), np.concatenate(targets), np.concatenate(used)

    def normals(self, slots: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Per voxel (of ``slots``, default all): unit normal (V, 3), oriented towards the sensors
        that saw it, and surface variation (V,) lambda_min / (lambda_0 + lambda_1 + lambda_2) in
        [0, 1/3] (0: planar), from a PCA of the returns in the voxel and its neighbours
        (``normal_radius_voxels``)."""
        from scipy.sparse import coo_matrix

        slots = np.arange(self._size) if slots is None else np.asarray(slots, dtype=np.int64)
        n = len(slots)
        if n == 0:
            return np.zeros((0, 3)), np.zeros(0)
        row_of = np.full(self._size, -1, dtype=np.int64)
        row_of[slots] = np.arange(n)
        i, j, _ = self.neighbour_pairs(self.config.normal_radius_voxels, slots=slots)
        adjacency = coo_matrix((np.ones(len(i) + n), (np.concatenate([row_of[i], np.arange(n)]), np.concatenate([j, slots]))),
                               shape=(n, self._size)).tocsr()
        m = self._size
        stats = np.column_stack([self.counts, self._sum[:m], self._sum_outer[:m]])
        total = adjacency @ stats
        count = np.maximum(total[:, 0], 1.0)
        mean = total[:, 1:4] / count[:, None]
        xx, yy, zz, xy, xz, yz = (total[:, 4 + k] / count for k in range(6))
        covariance = np.empty((n, 3, 3))
        covariance[:, 0, 0] = xx - mean[:, 0] ** 2
        covariance[:, 1, 1] = yy - mean[:, 1] ** 2
        covariance[:, 2, 2] = zz - mean[:, 2] ** 2
        covariance[:, 0, 1] = covariance[:, 1, 0] = xy - mean[:, 0] * mean[:, 1]
        covariance[:, 0, 2] = covariance[:, 2, 0] = xz - mean[:, 0] * mean[:, 2]
        covariance[:, 1, 2] = covariance[:, 2, 1] = yz - mean[:, 1] * mean[:, 2]
        eigenvalues, eigenvectors = np.linalg.eigh(covariance)
        normal = eigenvectors[:, :, 0]
        flip = np.einsum("ij,ij->i", normal, self._view[slots]) < 0
        normal[flip] *= -1.0
        eigenvalues = np.maximum(eigenvalues, 0.0)
        variation = eigenvalues[:, 0] / np.maximum(eigenvalues.sum(axis=1), 1e-18)
        return normal, variation

    # ----- integration -------------------------------------------------------------------
    def integrate(self, sweep, *, centre_world: np.ndarray | None = None) -> IntegratedSweep:
        """Add one ``LidarSweep``: transform ``points_sensor`` by ``T_world_sensor``, drop returns
        on the machine's body (``self_boxes``), beyond the crop radius around ``centre_world``
        (default: the machine, as the mean centre of its body boxes, or the sensor origin when the
        sweep has none) or not finite, accumulate the rest, and drop voxels outside the crop once
        the centre has moved ``recrop_distance_m``."""
        T_world_sensor = check_transform(sweep.T_world_sensor, name="sweep.T_world_sensor")
        points_sensor = np.asarray(sweep.points_sensor, dtype=float)
        if points_sensor.ndim != 2 or points_sensor.shape[1] != 3:
            raise InputError(f"sweep.points_sensor must be (N, 3), got {points_sensor.shape}")
        sensor_world = T_world_sensor[:3, 3].copy()
        if centre_world is not None:
            centre = np.asarray(centre_world, dtype=float).reshape(3)
        elif len(sweep.self_boxes):
            centre = np.mean([np.asarray(T, dtype=float)[:3, 3] for T, _ in sweep.self_boxes], axis=0)
        else:
            centre = sensor_world
        points_world = transform_points(T_world_sensor, points_sensor)
        finite = np.all(np.isfinite(points_world), axis=1)
        near = finite & (np.hypot(points_world[:, 0] - centre[0], points_world[:, 1] - centre[1]) <= self.config.crop_radius_m)
        not_self = remove_self_points(np.where(finite[:, None], points_world, 0.0), sweep.self_boxes, self.config.self_margin_m)
        keep = near & not_self
        source_index = np.flatnonzero(keep)
        kept = points_world[keep]
        if self._last_crop_centre is None or np.hypot(*(centre - self._last_crop_centre)[:2]) > self.config.recrop_distance_m:
            self.crop(centre)
        slots = self.add_points(kept, sensor_world)
        self.sweeps_integrated += 1
        return IntegratedSweep(points_world=kept, voxels=slots, source_index=source_index, sensor_world=sensor_world,
                               removed_self=int(np.sum(finite & ~not_self)), removed_far=int(np.sum(~near & not_self)))

    def add_points(self, points_world: np.ndarray, sensor_world: np.ndarray) -> np.ndarray:
        """Accumulate world points seen from ``sensor_world`` (no filtering); their (N,) slots."""
        points_world = np.asarray(points_world, dtype=float).reshape(-1, 3)
        if len(points_world) == 0:
            return np.zeros(0, dtype=np.int64)
        keys = pack_keys(voxel_indices(points_world, self.config.voxel_size_m))
        slots = self.lookup_keys(keys)
        new = slots < 0
        if np.any(new):
            new_keys, inverse = np.unique(keys[new], return_inverse=True)
            first = self._size
            self._grow(first + len(new_keys))
            self._keys[first : first + len(new_keys)] = new_keys
            self._birth[first : first + len(new_keys)] = self.sweeps_integrated
            self._size = first + len(new_keys)
            slots[new] = first + inverse.ravel()
            order = np.argsort(self.keys, kind="stable")
            self._sorted_keys = self.keys[order]
            self._sorted_slots = order.astype(np.int64)
        n = self._size
        self._count[:n] += np.bincount(slots, minlength=n)
        for axis in range(3):
            self._sum[:n, axis] += np.bincount(slots, weights=points_world[:, axis], minlength=n)
        x, y, z = points_world.T
        for column, value in enumerate((x * x, y * y, z * z, x * y, x * z, y * z)):
            self._sum_outer[:n, column] += np.bincount(slots, weights=value, minlength=n)
        towards = np.asarray(sensor_world, dtype=float).reshape(3) - points_world
        towards /= np.maximum(np.linalg.norm(towards, axis=1, keepdims=True), 1e-12)
        for axis in range(3):
            self._view[:n, axis] += np.bincount(slots, weights=towards[:, axis], minlength=n)
        self._keep_recent_points(points_world, slots)
        return slots

    def _keep_recent_points(self, points_world: np.ndarray, slots: np.ndarray) -> None:
        """Write the returns into their voxels' ring buffers (the last k of a sweep per voxel)."""
        k = self.config.points_per_voxel
        order = np.argsort(slots, kind="stable")
        sorted_slots = slots[order]
        start = np.searchsorted(sorted_slots, sorted_slots, side="left")
        end = np.searchsorted(sorted_slots, sorted_slots, side="right")
        rank = np.arange(len(order)) - start
        keep = rank >= (end - start) - k  # only the last k of each voxel survive anyway
        written = self._ring_next[sorted_slots[keep]] + rank[keep] - np.maximum(end - start - k, 0)[keep]
        self._ring[sorted_slots[keep], written % k] = points_world[order[keep]]
        self._ring_next[: self._size] += np.bincount(slots, minlength=self._size)

    def ensure_labels(self, count: int) -> None:
        """Make room for ``count`` label columns (background plus instances)."""
        if count <= self._labels:
            return
        if count <= self._votes.shape[1]:  # the columns beyond label_count are kept zero
            self._labels = count
            return
        width = max(count, 2 * self._votes.shape[1])
        for name in ("_votes", "_state"):
            old = getattr(self, name)
            wider = np.zeros((old.shape[0], width), dtype=np.float32)
            wider[:, : old.shape[1]] = old
            setattr(self, name, wider)
        self._labels = count

    def _grow(self, needed: int) -> None:
        if needed <= self._capacity:
            return
        capacity = max(needed, 2 * self._capacity, 1024)
        for name in ("_keys", "_count", "_sum", "_sum_outer", "_view", "_votes", "_state", "_ring", "_ring_next", "_birth"):
            old = getattr(self, name)
            new = np.zeros((capacity, *old.shape[1:]), dtype=old.dtype)
            new[: old.shape[0]] = old
            setattr(self, name, new)
        self._capacity = capacity

    def crop(self, centre_world: np.ndarray) -> np.ndarray | None:
        """Drop voxels farther than ``crop_radius_m`` (horizontally) from ``centre_world``.

        Returns None when nothing was dropped, else the (V_old,) int64 map from old slots to new
        slots (-1 for dropped voxels)."""
        centre = np.asarray(centre_world, dtype=float).reshape(3)
        if self._size == 0:
            return None
        self._last_crop_centre = centre.copy()
        c = self.centres
        inside = np.hypot(c[:, 0] - centre[0], c[:, 1] - centre[1]) <= self.config.crop_radius_m
        if np.all(inside):
            return None
        old_to_new = np.full(self._size, -1, dtype=np.int64)
        old_to_new[inside] = np.arange(int(inside.sum()))
        for name in ("_keys", "_count", "_sum", "_sum_outer", "_view", "_votes", "_state", "_ring", "_ring_next", "_birth"):
            array = getattr(self, name)
            if name in ("_votes", "_state"):
                array = array[:, : self._labels]
            kept = array[: self._size][inside]
            array[: len(kept)] = kept
            array[len(kept) : self._size] = 0
        self._size = int(inside.sum())
        order = np.argsort(self.keys, kind="stable")
        self._sorted_keys, self._sorted_slots = self.keys[order], order.astype(np.int64)
        return old_to_new
