"""Compatible subset selection (paper, "Subset selection", Eq. 10-11).

The planner's stable candidates are spread over the whole wall: one stone may have valid poses in
several places, one place valid poses with several stones. Eq. 10 picks the subset C of the
solution set S with the largest total fitness sum v_i such that no two chosen candidates are
incompatible, and Eq. 11 calls two candidates incompatible when they use the same stone or their
meshes intersect. That is a maximum-weight independent set on the conflict graph:

1. :func:`candidate_conflicts` builds the graph's edges. Intersection is decided without new
   mesh distance queries: probe points on candidate a's low-resolution surface are moved into
   candidate b's stone frame and looked up in b's own distance field from digitization (and the
   other way round); a bounding-sphere test on a KD-tree of the centroids skips far pairs, and
   the lookups are compiled (numba), each pair stopping at its first probe found inside.
2. :func:`candidate_fitness` scores each candidate v_i from its registration, classifier
   probability, contacts and height (the paper does not define v_i; see `SubsetConfig`).
3. :func:`select_subset` solves the set exactly as a binary integer program with HiGHS
   (scipy.optimize.milp) within a time budget, and otherwise by a greedy construction improved
   by local search; the result says which, and its gap to an upper bound.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np

from drystone.errors import InputError
from drystone.geometry.sampling import sample_surface, triangle_areas
from drystone.planning.executor import Executor
from drystone.stones.record import Stone

METHODS = ("milp", "greedy")
"""How :func:`select_subset` found its answer: the integer program, or the heuristic."""


@dataclass(frozen=True, kw_only=True)
class SubsetConfig:
    """Parameters of subset selection. The paper gives none of these values (it names the
    criteria and the fast winding number test only); each default says why it was chosen."""

    intersection_tolerance_m: float = 0.01
    """Two candidates intersect (Eq. 11, c_a cap c_b != empty) when a probe point of one lies
    deeper than this inside the other. 1 cm, the registration's contact distance d_c: stones that
    touch (registered onto each other) must stay compatible."""
    probe_spacing_m: float = 0.05
    """Besides its low-resolution vertices, each stone is probed at random surface points, as
    many as bring the total to area / spacing^2, so that a flat face crossing another stone's
    corner is seen even when no vertex is inside (a box's low mesh has only its 8 corners). The
    low mesh of a boulder (523 faces/m^2, paper) has about 260 vertices/m^2, one every 6 cm,
    and gets a few more."""
    max_probe_points: int = 1000
    """Cap on the surface probe points per stone (a 2 m boulder at 5 cm would need about 5000)."""
    probe_seed: int = 0
    """Seed of the surface probe sampling: the same stones give the same conflicts."""
    time_limit_s: float = 5.0
    """Time budget of the exact integer program. HiGHS proves optimality for a few hundred
    candidates in well under a second; past the budget its best answer competes with the
    heuristic's."""
    mip_relative_gap: float = 1e-6
    """HiGHS stops when its incumbent is within this relative gap of its bound (its default,
    1e-4, could return a subset 0.01 % short of the optimum)."""
    max_exact_candidates: int = 1500
    """Above this many candidates the heuristic is used directly. Measured on the planner
    benchmark's survivors (2142 candidates, 432,142 conflicts), the top n by fitness: HiGHS proved
    the optimum of 300 in 0.4 s (12 % above the heuristic's total), of 600 in 0.6 s (equal), of
    1000 in 4.3 s (3 % above); of 1500 it had no better answer than the heuristic's at the 5 s
    budget, nor of all 2142 after 20 s. With 5000, each planner iteration spent those 5 s for
    nothing."""
    local_search_rounds: int = 200
    """Improving moves the heuristic's local search makes at most."""
    rmse_weight: float = 0.3
    """Fitness weight of registration quality, q_rmse = exp(-rmse / rmse_scale_m)."""
    rmse_scale_m: float = 0.05
    """Foot-point RMSE at which q_rmse falls to 1/e (registrations that settle well reach 1-3 cm)."""
    probability_weight: float = 0.3
    """Fitness weight of the classifier's placeability probability (1 without a classifier)."""
    contact_weight: float = 0.2
    """Fitness weight of support, q_contacts = 1 - exp(-contacts / contact_scale)."""
    contact_scale: float = 10.0
    """Contact points (after the 0.1 m voxel subsample of Eq. 7) at which q_contacts reaches 63 %:
    a stone bedded on a whole face of 0.5 m x 0.4 m has about 20."""
    height_weight: float = 0.2
    """Fitness weight of height, q_height = exp(-(h - min h) / height_scale_m): low placements
    first, so that the wall fills up course by course (the paper seeds in a low band for this)."""
    height_scale_m: float = 0.3
    """Height above the lowest candidate at which q_height falls to 1/e: the paper's band height
    b = 0.3 m (rim filter), so candidates a course higher count about a third."""
    volume_exponent: float = 0.0
    """The weighted mean of the terms above is multiplied by q_volume = (V / V_max)^p, V the
    candidate stone's volume and V_max the largest among the candidates, p this exponent. With
    p = 1, Eq. 10's sum is the stone volume placed, weighted by the quality of each placement:
    a large stone is not outscored by the two small ones that would take its place. p = 0 (the
    default) scores the quality alone, every stone alike (the paper defines no v_i). Measured on
    the planner benchmark (`benchmarks/planner.py --spread-seeds`, 40 stones of 490 kg on
    average): p = 1 placed 19 stones of 3.79 m^3 (519 kg on average), p = 0 placed 23 of 4.24 m^3
    (478 kg): the fewer, larger stones filled less, so it stays off."""

    def __post_init__(self) -> None:
        for name in ("intersection_tolerance_m", "rmse_weight", "probability_weight", "contact_weight", "height_weight",
                     "mip_relative_gap", "volume_exponent"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise InputError(f"{name} must be finite and >= 0, got {value}")
        for name in ("probe_spacing_m", "time_limit_s", "rmse_scale_m", "contact_scale", "height_scale_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise InputError(f"{name} must be finite and > 0, got {value}")
        for name in ("max_probe_points", "max_exact_candidates", "local_search_rounds"):
            if getattr(self, name) < 0:
                raise InputError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.rmse_weight + self.probability_weight + self.contact_weight + self.height_weight <= 0:
            raise InputError("at least one fitness weight must be positive")


@dataclass(frozen=True, kw_only=True)
class SubsetResult:
    """The chosen compatible subset of the candidates (Eq. 10) and how it was found."""

    chosen: np.ndarray
    """(K,) int64, sorted: indices of the chosen candidates; no two of them conflict."""
    total_fitness: float
    """Sum of the chosen candidates' fitness."""
    method: str
    """One of METHODS: "milp" (the integer program's answer) or "greedy" (greedy plus local search)."""
    gap: float
    """(upper bound - total) / upper bound, >= 0; 0 when proven optimal (and when the bound is
    0). The upper bound is the smallest known: HiGHS's dual bound when the integer program ran,
    and, whenever the heuristic ran, the LP relaxation of the clique formulation (x in [0, 1],
    every clique of the conflict graph's clique cover sums to <= 1; solved by HiGHS), which is
    never above the sum of the fitness."""
    upper_bound: float
    """The upper bound on the optimum that ``gap`` is measured against."""
    optimal: bool
    """The answer is proven optimal (within SubsetConfig.mip_relative_gap)."""
    solve_time_s: float
    """Wall-clock time of select_subset."""

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")


# --- conflicts (Eq. 11) --------------------------------------------------------------------------


def candidate_conflicts(
    stones: Sequence[Stone],
    stone_index: np.ndarray,
    T_world_stone: np.ndarray,
    *,
    config: SubsetConfig = SubsetConfig(),
    executor: Executor | None = None,
) -> np.ndarray:
    """Incompatible pairs of candidates (Eq. 11): the same stone, or intersecting meshes.

    stones: the inventory; stone_index: (N,) int, candidate i is ``stones[stone_index[i]]``;
    T_world_stone: (N, 4, 4) candidate poses, stone frame to world. Returns (E, 2) int64 pairs
    (i, j), i < j, sorted lexicographically.

    Candidates a and b intersect when a probe point of a (its low-resolution vertices and surface
    samples, `SubsetConfig.probe_spacing_m`, and its centroid where that lies inside a) lies
    deeper than the tolerance inside b's distance field (signed distance to b's full mesh, b's
    stone frame), or the other way round. This is
    the paper's "physical intersection of the two candidate meshes" up to the probe spacing,
    with grid lookups instead of fast winding numbers. Pairs whose bounding spheres (centroid,
    farthest vertex) or world bounding boxes are apart are not tested. With an ``executor`` of
    several workers, many pairs are tested on them (the same answer).
    """
    stone_index, T_world_stone = _check_candidates(stones, stone_index, T_world_stone)
    count = len(stone_index)
    if count < 2:
        return np.zeros((0, 2), dtype=np.int64)
    pairs = [_same_stone_pairs(stone_index)]

    used = np.unique(stone_index)
    probes = {int(s): _probe_points(stones[int(s)], config) for s in used}
    # Stone-frame bounding box of the full mesh and the probes: nothing outside it is inside the stone.
    boxes = {s: np.array([np.minimum(stones[s].vertices.min(axis=0), p.min(axis=0)),
                          np.maximum(stones[s].vertices.max(axis=0), p.max(axis=0))]) for s, p in probes.items()}
    radius_of = np.zeros(len(stones))
    for s in used:
        extreme = np.concatenate([stones[s].vertices, probes[int(s)]])
        radius_of[s] = float(np.sqrt(np.max(np.einsum("ij,ij->i", extreme, extreme))))
    radius = radius_of[stone_index]
    centroids = T_world_stone[:, :3, 3]

    from scipy.spatial import cKDTree

    near = cKDTree(centroids).query_pairs(r=2.0 * float(radius.max()), output_type="ndarray").astype(np.int64)
    if len(near):
        near = near[stone_index[near[:, 0]] != stone_index[near[:, 1]]]  # same stone: already a conflict
        gap = np.linalg.norm(centroids[near[:, 0]] - centroids[near[:, 1]], axis=1)
        near = near[gap < radius[near[:, 0]] + radius[near[:, 1]] - config.intersection_tolerance_m]
    if len(near):
        # World boxes of the stone-frame boxes' corners: pairs whose boxes are apart cannot meet.
        corners = np.array(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij")).reshape(3, -1).T  # (8, 3)
        lower_w, upper_w = np.empty((count, 3)), np.empty((count, 3))
        for s in used:
            members = np.flatnonzero(stone_index == s)
            lo, hi = boxes[int(s)]
            points = np.where(corners, hi, lo)  # (8, 3) stone frame
            world = np.matmul(points, T_world_stone[members, :3, :3].transpose(0, 2, 1)) + T_world_stone[members, None, :3, 3]
            lower_w[members], upper_w[members] = world.min(axis=1), world.max(axis=1)
        apart = np.any((lower_w[near[:, 0]] > upper_w[near[:, 1]]) | (lower_w[near[:, 1]] > upper_w[near[:, 0]]), axis=1)
        near = near[~apart]
    if len(near):
        tables = _ProbeTables.of(stones, probes, boxes, config.intersection_tolerance_m)
        shared = dict(stone_index=stone_index, T_world_stone=T_world_stone, tables=tables,
                      tolerance=config.intersection_tolerance_m)
        workers = getattr(executor, "workers", 1) if executor is not None else 1
        if workers > 1 and len(near) >= _PARALLEL_PAIRS:
            parts = 2 * workers  # interleaved: crowded spots (runs of neighbouring pairs) are shared out
            hit = np.empty(len(near), dtype=bool)
            for k, part in enumerate(executor.map_shared(_intersecting, (near[k::parts] for k in range(parts)), shared)):
                hit[k::parts] = part
        else:
            hit = _intersecting(near, **shared)
        pairs.append(near[hit])

    out = np.concatenate(pairs)
    out = np.sort(out, axis=1)
    out = np.unique(out, axis=0) if len(out) else out.reshape(0, 2)
    return out.astype(np.int64)


def _intersecting(near: np.ndarray, *, stone_index: np.ndarray, T_world_stone: np.ndarray, tables: _ProbeTables,
                  tolerance: float) -> np.ndarray:
    """(M,) bool: the pairs ``near`` (M, 2) whose candidates intersect (`candidate_conflicts`).
    Pairs are independent: any split of them gives the same answers."""
    near = np.ascontiguousarray(near, dtype=np.int64)
    return _intersecting_kernel(near[:, 0].copy(), near[:, 1].copy(), stone_index, np.ascontiguousarray(T_world_stone),
                                tables.points, tables.point_start, tables.cluster_centres, tables.cluster_radii,
                                tables.cluster_first, tables.cluster_last, tables.cluster_start, tables.values,
                                tables.value_start, tables.shape, tables.origin, tables.upper, tables.spacing,
                                tables.box_lower, tables.box_upper, tables.centred, float(tolerance), _COARSE_PROBE_STRIDE,
                                _SQRT3, _CERTIFICATE_SLACK_M)


@dataclass(frozen=True)
class _ProbeTables:
    """The used stones' probe points, probe clusters and distance fields packed into flat arrays
    for `_intersecting_kernel`, each indexed by stone (the inventory's index; unused stones have
    empty ranges)."""

    points: np.ndarray
    """(P, 3) every used stone's probe points (stone frame), one stone after another; those of a
    stone with clusters grouped by cluster."""
    point_start: np.ndarray
    """(S + 1,) stone s's probes are points[point_start[s]:point_start[s + 1]]."""
    cluster_centres: np.ndarray
    """(C, 3) the centre (mean) of each probe cluster, a grid of `_CLUSTER_CELL_M` cells."""
    cluster_radii: np.ndarray
    """(C,) the distance of a cluster's farthest member from its centre."""
    cluster_first: np.ndarray
    """(C,) a cluster's members are points[cluster_first[c]:cluster_last[c]]."""
    cluster_last: np.ndarray
    cluster_start: np.ndarray
    """(S + 1,) stone s's clusters are cluster_start[s]:cluster_start[s + 1] (none: probes tested one by one)."""
    values: np.ndarray
    """(V,) float32 every used stone's distance field values, flat, one after another."""
    value_start: np.ndarray
    """(S,) where stone s's field starts in ``values``."""
    shape: np.ndarray
    """(S, 3) int64 nodes of each field along x, y, z."""
    origin: np.ndarray
    """(S, 3) each field's node (0, 0, 0)."""
    upper: np.ndarray
    """(S, 3) each field's last node."""
    spacing: np.ndarray
    """(S,) each field's node spacing."""
    box_lower: np.ndarray
    """(S, 3) stone-frame bounding box of the full mesh and the probes: nothing outside is inside."""
    box_upper: np.ndarray
    centred: np.ndarray
    """(S,) bool: the stone's centroid lies deeper than the tolerance inside it (tested first)."""

    @classmethod
    def of(cls, stones: Sequence[Stone], probes: dict[int, np.ndarray], boxes: dict[int, np.ndarray],
           tolerance: float) -> _ProbeTables:
        count = len(stones)
        points, point_start = [], np.zeros(count + 1, dtype=np.int64)
        centres, radii, first, last, cluster_start = [], [], [], [], np.zeros(count + 1, dtype=np.int64)
        values, value_start = [], np.zeros(count, dtype=np.int64)
        shape, origin, upper = np.full((count, 3), 2, dtype=np.int64), np.zeros((count, 3)), np.ones((count, 3))
        spacing, box_lower, box_upper = np.ones(count), np.zeros((count, 3)), np.zeros((count, 3))
        centred = np.zeros(count, dtype=bool)
        used_points = used_clusters = used_values = 0
        for s in range(count):
            point_start[s] = used_points
            cluster_start[s] = used_clusters
            value_start[s] = used_values
            if s not in probes:
                continue
            p = probes[s]
            if len(p) >= _CLUSTERED_PROBES:
                _, labels = np.unique(np.floor(p / _CLUSTER_CELL_M).astype(np.int64), axis=0, return_inverse=True)
                labels = labels.reshape(-1)
                order = np.argsort(labels, kind="stable")
                p, labels = p[order], labels[order]
                sizes = np.bincount(labels)
                ends = np.cumsum(sizes)
                mean = np.add.reduceat(p, ends - sizes, axis=0) / sizes[:, None]
                reach = np.zeros(len(sizes))
                np.maximum.at(reach, labels, np.linalg.norm(p - mean[labels], axis=1))
                centres.append(mean)
                radii.append(reach)
                first.append(used_points + ends - sizes)
                last.append(used_points + ends)
                used_clusters += len(sizes)
            points.append(p)
            used_points += len(p)
            field_ = stones[s].distance_field
            values.append(field_.values.reshape(-1))
            used_values += field_.values.size
            shape[s], origin[s], upper[s], spacing[s] = field_.shape, field_.origin, field_.upper, field_.spacing_m
            box_lower[s], box_upper[s] = boxes[s]
            centred[s] = float(field_.sample(np.zeros((1, 3)))[0][0]) < -tolerance
        point_start[count] = used_points
        cluster_start[count] = used_clusters

        def joined(parts, empty):
            return np.ascontiguousarray(np.concatenate(parts)) if parts else empty

        return cls(points=joined(points, np.zeros((0, 3))), point_start=point_start,
                   cluster_centres=joined(centres, np.zeros((0, 3))), cluster_radii=joined(radii, np.zeros(0)),
                   cluster_first=joined(first, np.zeros(0, dtype=np.int64)).astype(np.int64),
                   cluster_last=joined(last, np.zeros(0, dtype=np.int64)).astype(np.int64), cluster_start=cluster_start,
                   values=joined(values, np.zeros(0, dtype=np.float32)).astype(np.float32), value_start=value_start,
                   shape=shape, origin=origin, upper=upper, spacing=spacing, box_lower=box_lower, box_upper=box_upper,
                   centred=centred)

_PARALLEL_PAIRS = 20_000
"""Pairs to test from which `candidate_conflicts` splits them over the executor's workers."""


def _check_candidates(stones: Sequence[Stone], stone_index: np.ndarray, T_world_stone: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    stone_index = np.asarray(stone_index)
    T_world_stone = np.asarray(T_world_stone, dtype=float)
    if stone_index.ndim != 1 or not (np.issubdtype(stone_index.dtype, np.integer) or stone_index.size == 0):
        raise InputError(f"stone_index must be a (N,) integer array, got shape {stone_index.shape} dtype {stone_index.dtype}")
    stone_index = stone_index.astype(np.int64)
    if T_world_stone.shape != (len(stone_index), 4, 4):
        raise InputError(f"T_world_stone must be (N, 4, 4) with N = len(stone_index) = {len(stone_index)}, got {T_world_stone.shape}")
    if len(stone_index) and (stone_index.min() < 0 or stone_index.max() >= len(stones)):
        raise InputError(f"stone_index must lie in [0, {len(stones)}), got [{stone_index.min()}, {stone_index.max()}]")
    if not np.all(np.isfinite(T_world_stone)):
        raise InputError("T_world_stone must be finite")
    R = T_world_stone[:, :3, :3]
    error = np.abs(np.einsum("nij,nkj->nik", R, R) - np.eye(3)).max(axis=(1, 2)) if len(R) else np.zeros(0)
    if np.any(error > 1e-6) or (len(R) and np.any(np.abs(np.linalg.det(R) - 1.0) > 1e-6)):
        bad = int(np.argmax(error)) if np.any(error > 1e-6) else int(np.argmax(np.abs(np.linalg.det(R) - 1.0)))
        raise InputError(f"T_world_stone[{bad}] rotation must be orthonormal with det +1")
    return stone_index, T_world_stone


def _same_stone_pairs(stone_index: np.ndarray) -> np.ndarray:
    """(E, 2) every pair i < j of candidates with the same stone."""
    order = np.argsort(stone_index, kind="stable")
    _, starts, sizes = np.unique(stone_index[order], return_index=True, return_counts=True)
    pairs = []
    for start, size in zip(starts, sizes):
        if size > 1:
            members = np.sort(order[start:start + size])
            i, j = np.triu_indices(size, k=1)
            pairs.append(np.column_stack([members[i], members[j]]))
    return np.concatenate(pairs) if pairs else np.zeros((0, 2), dtype=np.int64)


def _probe_points(stone: Stone, config: SubsetConfig) -> np.ndarray:
    """(P, 3) stone frame: the low-resolution vertices topped up with surface samples to the probe spacing."""
    area = float(triangle_areas(stone.low_vertices, stone.low_faces).sum())
    count = int(np.clip(np.ceil(area / config.probe_spacing_m ** 2) - len(stone.low_vertices), 0, config.max_probe_points))
    samples, _, _ = sample_surface(stone.low_vertices, stone.low_faces, count, rng=np.random.default_rng(config.probe_seed))
    return np.concatenate([stone.low_vertices, samples])


@numba.njit(cache=True)
def _intersecting_kernel(first, second, stone_index, T, points, point_start, centres, radii, cluster_first, cluster_last,
                         cluster_start, values, value_start, shape, origin, upper, spacing, box_lower, box_upper, centred,
                         tolerance, stride, sqrt3, slack):
    """`_intersecting` on `_ProbeTables`' arrays: for each pair (first[k], second[k]) of
    candidates, whether a probe point of one lies deeper than ``tolerance`` inside the other.

    Each direction (probes of a moved into b's stone frame, T_b_a = inv(T_world_b) T_world_a, and
    looked up in b's field; then the other way round) is tried in three passes, and the first
    hit ends the pair: a's centroid where it lies inside a (crowded candidates sit inside each
    other), every ``stride``-th probe (most other overlapping pairs show it there), then all of
    them. Only probes inside b's bounding box are looked up; the others are outside b.

    The last pass tests a stone's probe clusters (centre c, radius r) by a certificate: b's field
    interpolates exact signed distances at its nodes (each axis' difference at most the spacing),
    so the trilinear interpolant (and its extension outside the grid) changes by at most sqrt(3)
    per metre, and no member lies deeper than the tolerance unless d(c) < sqrt(3) r - tolerance
    (+ ``slack`` for the float32 field); only the clusters left are tested point by point. The
    same answers as testing every probe.

    On the planner benchmark's 2,155 survivors (432,512 conflicts), the same conflicts as the
    numpy passes it replaced: 2.7 s instead of 5.3 s in one process, 1.6 s instead of 4.1 s on
    2 workers (both with another job running)."""
    out = np.zeros(len(first), dtype=np.bool_)
    R = np.empty((2, 3, 3))
    t = np.empty((2, 3))
    for k in range(len(first)):
        pair = (first[k], second[k])
        for direction in range(2):
            a, b = pair[direction], pair[1 - direction]
            for i in range(3):  # R_ba = R_wb^T R_wa, t_ba = R_wb^T (t_wa - t_wb)
                t[direction, i] = 0.0
                for j in range(3):
                    R[direction, i, j] = 0.0
                    for m in range(3):
                        R[direction, i, j] += T[b, m, i] * T[a, m, j]
                    t[direction, i] += T[b, j, i] * (T[a, j, 3] - T[b, j, 3])
        hit = False
        for stage in range(3):
            for direction in range(2):
                sa = stone_index[pair[direction]]
                sb = stone_index[pair[1 - direction]]
                Rd, td = R[direction], t[direction]
                if stage == 0:
                    if centred[sa]:
                        hit = _probe_inside(td[0], td[1], td[2], sb, values, value_start, shape, origin, upper, spacing,
                                            box_lower, box_upper, tolerance)
                elif stage == 1:
                    for p in range(point_start[sa], point_start[sa + 1], stride):
                        x, y, z = _moved(Rd, td, points[p])
                        if _probe_inside(x, y, z, sb, values, value_start, shape, origin, upper, spacing, box_lower,
                                         box_upper, tolerance):
                            hit = True
                            break
                elif cluster_start[sa] == cluster_start[sa + 1]:
                    for p in range(point_start[sa], point_start[sa + 1]):
                        x, y, z = _moved(Rd, td, points[p])
                        if _probe_inside(x, y, z, sb, values, value_start, shape, origin, upper, spacing, box_lower,
                                         box_upper, tolerance):
                            hit = True
                            break
                else:
                    for c in range(cluster_start[sa], cluster_start[sa + 1]):
                        x, y, z = _moved(Rd, td, centres[c])
                        r = radii[c]
                        if (x + r <= box_lower[sb, 0] or x - r >= box_upper[sb, 0] or y + r <= box_lower[sb, 1]
                                or y - r >= box_upper[sb, 1] or z + r <= box_lower[sb, 2] or z - r >= box_upper[sb, 2]):
                            continue  # the cluster's ball misses b's box
                        if (_field_value(x, y, z, sb, values, value_start, shape, origin, upper, spacing) - sqrt3 * r
                                >= -tolerance + slack):
                            continue  # the certificate: no member lies deeper than the tolerance
                        for p in range(cluster_first[c], cluster_last[c]):
                            x, y, z = _moved(Rd, td, points[p])
                            if _probe_inside(x, y, z, sb, values, value_start, shape, origin, upper, spacing,
                                             box_lower, box_upper, tolerance):
                                hit = True
                                break
                        if hit:
                            break
                if hit:
                    break
            if hit:
                break
        out[k] = hit
    return out


@numba.njit(cache=True, inline="always")
def _moved(R, t, p):
    return (R[0, 0] * p[0] + R[0, 1] * p[1] + R[0, 2] * p[2] + t[0],
            R[1, 0] * p[0] + R[1, 1] * p[1] + R[1, 2] * p[2] + t[1],
            R[2, 0] * p[0] + R[2, 1] * p[1] + R[2, 2] * p[2] + t[2])


@numba.njit(cache=True, inline="always")
def _probe_inside(x, y, z, s, values, value_start, shape, origin, upper, spacing, box_lower, box_upper, tolerance):
    """The point (stone frame of s) lies inside s's bounding box and deeper than the tolerance in its field."""
    if not (box_lower[s, 0] < x < box_upper[s, 0] and box_lower[s, 1] < y < box_upper[s, 1]
            and box_lower[s, 2] < z < box_upper[s, 2]):
        return False
    return _field_value(x, y, z, s, values, value_start, shape, origin, upper, spacing) < -tolerance


@numba.njit(cache=True)
def _field_value(x, y, z, s, values, value_start, shape, origin, upper, spacing):
    """`DistanceField.sample`'s value of stone s's field at one point: the same operations in
    the same precision (`drystone.geometry.distance_field.trilinear`), the value only; equal to
    the last digit but for rounding (1 unit in the last place at a few points)."""
    nx, ny, nz = shape[s, 0], shape[s, 1], shape[s, 2]
    cx = min(max(x, origin[s, 0]), upper[s, 0])
    cy = min(max(y, origin[s, 1]), upper[s, 1])
    cz = min(max(z, origin[s, 2]), upper[s, 2])
    ox, oy, oz = x - cx, y - cy, z - cz
    outside = np.sqrt(ox * ox + oy * oy + oz * oz)
    h = spacing[s]
    ux, uy, uz = (cx - origin[s, 0]) / h, (cy - origin[s, 1]) / h, (cz - origin[s, 2]) / h
    i, j, m = min(int(np.floor(ux)), nx - 2), min(int(np.floor(uy)), ny - 2), min(int(np.floor(uz)), nz - 2)
    tx, ty, tz = ux - i, uy - j, uz - m
    sx, sy = ny * nz, nz
    base = value_start[s] + (i * ny + j) * nz + m
    c000, c100, c010, c110 = values[base], values[base + sx], values[base + sy], values[base + sx + sy]
    c001, c101, c011, c111 = values[base + 1], values[base + sx + 1], values[base + sy + 1], values[base + sx + sy + 1]
    x00, x10, x01, x11 = c100 - c000, c110 - c010, c101 - c001, c111 - c011  # float32, as trilinear
    c00 = np.float64(c000) + tx * np.float64(x00)
    c10 = np.float64(c010) + tx * np.float64(x10)
    c01 = np.float64(c001) + tx * np.float64(x01)
    c11 = np.float64(c011) + tx * np.float64(x11)
    c0 = ty * (c10 - c00) + c00
    c1 = ty * (c11 - c01) + c01
    return (tz * (c1 - c0) + c0) + outside


_SQRT3 = float(np.sqrt(3.0))
_CERTIFICATE_SLACK_M = 1e-6
"""Kept in `_intersecting_kernel`'s certificate for rounding (float32 fields)."""
_CLUSTER_CELL_M = 0.15
"""Probe clusters' grid cell (`_ProbeTables`): on the planner benchmark's candidates (loaded)
0.12 m and 0.15 m were fastest, 0.1 m and 0.2-0.3 m slower (measured with numpy, before the
kernel was compiled)."""
_CLUSTERED_PROBES = 200
"""Probe sets of at least this many points are tested by clusters in the last pass."""
_COARSE_PROBE_STRIDE = 16
"""The second pass of `_intersecting_kernel` tests every this-many-th probe point (with numpy,
1,650 crowded seeds, 228k conflicts: 52 s with all probes at once, 31 s with a stride of 4, 17 s
with 16)."""


# --- fitness -------------------------------------------------------------------------------------


def candidate_fitness(
    rmse_m: np.ndarray,
    probability: np.ndarray,
    contacts: np.ndarray,
    height_m: np.ndarray,
    volume_m3: np.ndarray | None = None,
    *,
    config: SubsetConfig = SubsetConfig(),
) -> np.ndarray:
    """Fitness v_i of Eq. 10 of each candidate, in [0, 1].

    rmse_m: (N,) foot-point RMSE after registration, metres (inf if nothing matched);
    probability: (N,) classifier placeability probability in [0, 1] (ones without a classifier);
    contacts: (N,) contact points at the final pose (RegistrationBatch.contacts);
    height_m: (N,) candidate centroid height, metres, any common reference (world z): only the
    height above the lowest candidate counts;
    volume_m3: (N,) volume of each candidate's stone, m^3, or None: no size term.

    v = q_volume (w_r q_rmse + w_p probability + w_c q_contacts + w_h q_height) / (w_r + w_p + w_c + w_h)
    with q_rmse = exp(-rmse / s_r), q_contacts = 1 - exp(-contacts / s_c),
    q_height = exp(-(h - min h) / s_h) and q_volume = (V / max V)^p (1 without volumes); weights,
    scales and p are in `SubsetConfig`. Each term lies in [0, 1] and rises with what a mason
    prefers: a close fit, a likely placeable stone, firm support, low places filled first, and
    large stones set while there is room for them.
    """
    rmse_m = np.asarray(rmse_m, dtype=float)
    probability = np.asarray(probability, dtype=float)
    contacts = np.asarray(contacts, dtype=float)
    height_m = np.asarray(height_m, dtype=float)
    if rmse_m.ndim != 1:
        raise InputError(f"rmse_m must be (N,), got {rmse_m.shape}")
    count = len(rmse_m)
    for name, value in (("probability", probability), ("contacts", contacts), ("height_m", height_m)):
        if value.shape != (count,):
            raise InputError(f"{name} must be (N,) = ({count},) like rmse_m, got {value.shape}")
    if count == 0:
        return np.zeros(0)
    if np.any(np.isnan(rmse_m) | (rmse_m < 0)):
        bad = int(np.flatnonzero(np.isnan(rmse_m) | (rmse_m < 0))[0])
        raise InputError(f"rmse_m must be >= 0 (inf allowed, NaN not), got {rmse_m[bad]} at index {bad}")
    if not np.all(np.isfinite(probability) & (probability >= 0) & (probability <= 1)):
        bad = int(np.flatnonzero(~(np.isfinite(probability) & (probability >= 0) & (probability <= 1)))[0])
        raise InputError(f"probability must be finite and in [0, 1], got {probability[bad]} at index {bad}")
    if not np.all(np.isfinite(contacts) & (contacts >= 0)):
        bad = int(np.flatnonzero(~(np.isfinite(contacts) & (contacts >= 0)))[0])
        raise InputError(f"contacts must be finite and >= 0, got {contacts[bad]} at index {bad}")
    if not np.all(np.isfinite(height_m)):
        bad = int(np.flatnonzero(~np.isfinite(height_m))[0])
        raise InputError(f"height_m must be finite, got {height_m[bad]} at index {bad}")
    q_volume = np.ones(count)
    if volume_m3 is not None:
        volume_m3 = np.asarray(volume_m3, dtype=float)
        if volume_m3.shape != (count,):
            raise InputError(f"volume_m3 must be (N,) = ({count},) like rmse_m, got {volume_m3.shape}")
        if not np.all(np.isfinite(volume_m3) & (volume_m3 > 0)):
            bad = int(np.flatnonzero(~(np.isfinite(volume_m3) & (volume_m3 > 0)))[0])
            raise InputError(f"volume_m3 must be finite and > 0, got {volume_m3[bad]} at index {bad}")
        q_volume = (volume_m3 / volume_m3.max()) ** config.volume_exponent
    q_rmse = np.exp(-rmse_m / config.rmse_scale_m)
    q_contacts = 1.0 - np.exp(-contacts / config.contact_scale)
    q_height = np.exp(-(height_m - height_m.min()) / config.height_scale_m)
    weights = np.array([config.rmse_weight, config.probability_weight, config.contact_weight, config.height_weight])
    terms = np.stack([q_rmse, probability, q_contacts, q_height])
    return q_volume * (weights @ terms) / weights.sum()


# --- selection (Eq. 10) --------------------------------------------------------------------------


@dataclass(frozen=True)
class ConflictGraph:
    """The conflict graph of ``count`` candidates, checked once, with its clique cover and
    adjacency made when first needed: `select_subset` called again on the same conflicts with
    other fitness (the planner's robustness rounds) does not redo them."""

    count: int
    edges: np.ndarray
    """(E, 2) int64 unique pairs i < j."""

    @classmethod
    def from_conflicts(cls, conflicts: np.ndarray, count: int) -> ConflictGraph:
        """conflicts: (E, 2) integer pairs of incompatible candidates, any order, duplicates allowed."""
        return cls(count=int(count), edges=_check_conflicts(conflicts, int(count)))

    @functools.cached_property
    def cliques(self) -> list[np.ndarray]:
        """The greedy clique cover of the edges (`_clique_cover`)."""
        return _clique_cover(self.edges, self.count)

    @functools.cached_property
    def adjacency(self):
        """(count, count) scipy CSR matrix, 1 for every conflict, both directions."""
        return _adjacency(self.edges, self.count)


def select_subset(fitness: np.ndarray, conflicts: np.ndarray | ConflictGraph, *,
                  config: SubsetConfig = SubsetConfig()) -> SubsetResult:
    """The compatible subset of largest total fitness (Eq. 10): a maximum-weight independent set.

    fitness: (N,) finite values v_i (candidates with v_i <= 0 are never chosen);
    conflicts: (E, 2) integer pairs of incompatible candidates (from `candidate_conflicts`; any
    order, duplicates allowed), or their `ConflictGraph` (to solve the same graph again).

    Exact when N <= max_exact_candidates: a binary program, x_i = 1 if candidate i is chosen,
    maximise sum v_i x_i subject to sum_{i in K} x_i <= 1 for every clique K of a greedy clique
    cover of the conflict edges (same feasible sets as x_i + x_j <= 1 per edge, but a much
    tighter LP relaxation: a stone's candidates form one clique), HiGHS within time_limit_s.
    Otherwise, or when HiGHS is not done in time, greedy plus local search (see `_heuristic`);
    the better of its answer and HiGHS's incumbent is returned.
    """
    start = time.perf_counter()
    fitness = np.asarray(fitness, dtype=float)
    if fitness.ndim != 1:
        raise InputError(f"fitness must be (N,), got {fitness.shape}")
    if not np.all(np.isfinite(fitness)):
        bad = np.flatnonzero(~np.isfinite(fitness))
        raise InputError(f"fitness must be finite, got {fitness[bad[0]]} at index {bad[0]} ({len(bad)} non-finite)")
    count = len(fitness)
    if isinstance(conflicts, ConflictGraph):
        if conflicts.count != count:
            raise InputError(f"the conflict graph has {conflicts.count} candidates, the fitness {count}")
        graph = conflicts
    else:
        graph = ConflictGraph.from_conflicts(conflicts, count)
    if count == 0:
        return SubsetResult(chosen=np.zeros(0, dtype=np.int64), total_fitness=0.0, method="milp", gap=0.0,
                            upper_bound=0.0, optimal=True, solve_time_s=time.perf_counter() - start)

    weight = np.maximum(fitness, 0.0)  # a candidate of non-positive fitness never helps
    cliques = graph.cliques
    upper = float(weight.sum())
    best: np.ndarray | None = None
    optimal = False
    if count <= config.max_exact_candidates:
        remaining = config.time_limit_s - (time.perf_counter() - start)
        x, bound, optimal = _solve_milp(weight, cliques, count, max(remaining, 1e-3), config.mip_relative_gap)
        upper = min(upper, bound)
        if x is not None:
            best = np.flatnonzero(x)
    if optimal:
        chosen, method = best, "milp"
    else:
        lp_bound, lp_x = _lp_relaxation(weight, cliques, count)
        upper = min(upper, lp_bound)
        chosen, method = _heuristic(weight, graph.adjacency, count, rounds=config.local_search_rounds, lp_x=lp_x), "greedy"
        if best is not None and weight[best].sum() > weight[chosen].sum():
            chosen, method = best, "milp"
    chosen = np.sort(chosen).astype(np.int64)
    total = float(fitness[chosen].sum())
    gap = 0.0 if optimal or upper <= 0 else max(0.0, (upper - total) / upper)
    return SubsetResult(chosen=chosen, total_fitness=total, method=method, gap=gap, upper_bound=float(max(upper, total)),
                        optimal=bool(optimal), solve_time_s=time.perf_counter() - start)


def _check_conflicts(conflicts: np.ndarray, count: int) -> np.ndarray:
    """(E, 2) int64 unique pairs i < j, self-pairs dropped."""
    conflicts = np.asarray(conflicts)
    if conflicts.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    if conflicts.ndim != 2 or conflicts.shape[1] != 2:
        raise InputError(f"conflicts must be (E, 2), got {conflicts.shape}")
    if not np.issubdtype(conflicts.dtype, np.integer) and not (
            np.all(np.isfinite(conflicts)) and np.all(conflicts == np.round(conflicts))):
        raise InputError(f"conflicts must hold integer candidate indices, got dtype {conflicts.dtype}")
    conflicts = conflicts.astype(np.int64)
    if conflicts.min() < 0 or conflicts.max() >= count:
        raise InputError(f"conflicts must index candidates in [0, {count}), got [{conflicts.min()}, {conflicts.max()}]")
    conflicts = np.sort(conflicts, axis=1)
    conflicts = conflicts[conflicts[:, 0] != conflicts[:, 1]]
    return np.unique(conflicts, axis=0) if len(conflicts) else np.zeros((0, 2), dtype=np.int64)


def _adjacency(edges: np.ndarray, count: int):
    from scipy import sparse

    data = np.ones(2 * len(edges), dtype=np.int8)
    rows = np.concatenate([edges[:, 0], edges[:, 1]])
    cols = np.concatenate([edges[:, 1], edges[:, 0]])
    return sparse.csr_matrix((data, (rows, cols)), shape=(count, count))


def _clique_cover(edges: np.ndarray, count: int) -> list[np.ndarray]:
    """Cliques of the conflict graph covering every edge (greedy: grow each uncovered edge, in the
    edges' order, by common neighbours, highest degree first and the lowest index on ties).
    Isolated candidates belong to no clique.

    Compiled (`_clique_cover_kernel`) on dense boolean rows: the same cliques as growing Python
    sets, which took 24 s on a freestanding-wall iteration's 2,619 survivors (1.08 M conflicts,
    213 cliques) and more than 20 min on the next one's; numpy on the dense rows took 4.4 s on the
    planner benchmark's 2,142 survivors (432,142 conflicts, 1,894 cliques), compiled 0.6 s. Past
    ``_DENSE_CLIQUE_COVER_LIMIT`` candidates (n^2 bytes twice) the sets are used."""
    if len(edges) == 0:
        return []
    if count > _DENSE_CLIQUE_COVER_LIMIT:
        return _clique_cover_sets(edges, count)
    adjacent = np.zeros((count, count), dtype=bool)
    adjacent[edges[:, 0], edges[:, 1]] = True
    adjacent[edges[:, 1], edges[:, 0]] = True
    members, ends = _clique_cover_kernel(adjacent, adjacent.sum(axis=1).astype(np.int64))
    return [np.sort(clique) for clique in np.split(members, ends[:-1])]


@numba.njit(cache=True)
def _clique_cover_kernel(adjacent, degree):
    """`_clique_cover` on the (n, n) bool ``adjacent`` with ``degree`` (n,) int64: (members of
    every clique, in the order added, one after another; (K,) the end of each in it). Plain loops
    (numba compiles each numpy call inside at a cost)."""
    n = adjacent.shape[0]
    uncovered = np.zeros((n, n), dtype=np.bool_)  # edge (i, j), i < j, not yet in a clique
    for i in range(n):
        for j in range(i + 1, n):
            uncovered[i, j] = adjacent[i, j]
    members = np.empty(max(n, 16), dtype=np.int64)
    ends = np.empty(16, dtype=np.int64)
    used = 0
    cliques = 0
    common = np.empty(n, dtype=np.int64)  # the candidates adjacent to every member so far
    for i in range(n):
        j = i + 1
        while True:
            while j < n and not uncovered[i, j]:  # the first edge of row i not yet covered
                j += 1
            if j >= n:
                break
            start = used
            if used + n > len(members):
                grown = np.empty(2 * len(members) + n, dtype=np.int64)
                grown[:used] = members[:used]
                members = grown
            members[used] = i
            members[used + 1] = j
            used += 2
            size = 0
            for v in range(n):
                if adjacent[i, v] and adjacent[j, v]:
                    common[size] = v
                    size += 1
            while size > 0:
                best = 0
                for c in range(1, size):  # the highest degree, the lowest index on ties
                    if degree[common[c]] > degree[common[best]]:
                        best = c
                k = common[best]
                members[used] = k
                used += 1
                kept = 0
                for c in range(size):
                    if adjacent[k, common[c]]:
                        common[kept] = common[c]
                        kept += 1
                size = kept
            for a in range(start, used):
                for b in range(start, used):
                    uncovered[members[a], members[b]] = False
            if cliques == len(ends):
                grown_ends = np.empty(2 * len(ends), dtype=np.int64)
                grown_ends[:cliques] = ends[:cliques]
                ends = grown_ends
            ends[cliques] = used
            cliques += 1
    return members[:used].copy(), ends[:cliques].copy()


_DENSE_CLIQUE_COVER_LIMIT = 12_000
"""Candidates up to which `_clique_cover` works on dense boolean rows (two n x n arrays)."""


def _clique_cover_sets(edges: np.ndarray, count: int) -> list[np.ndarray]:
    """`_clique_cover` with Python sets (for graphs too large for dense rows; slow on dense graphs)."""
    neighbours = [set() for _ in range(count)]
    for i, j in edges.tolist():
        neighbours[i].add(j)
        neighbours[j].add(i)
    degree = np.array([len(n) for n in neighbours])
    covered: set[tuple[int, int]] = set()
    cliques = []
    for i, j in edges.tolist():
        if (i, j) in covered:
            continue
        clique = [i, j]
        common = neighbours[i] & neighbours[j]
        while common:
            k = max(common, key=lambda v: (degree[v], -v))
            clique.append(k)
            common &= neighbours[k]
        clique.sort()
        for a in range(len(clique)):
            for b in range(a + 1, len(clique)):
                covered.add((clique[a], clique[b]))
        cliques.append(np.array(clique, dtype=np.int64))
    return cliques


def _clique_matrix(cliques: list[np.ndarray], count: int):
    from scipy import sparse

    rows = np.concatenate([np.full(len(c), k) for k, c in enumerate(cliques)])
    cols = np.concatenate(cliques)
    return sparse.csr_matrix((np.ones(len(cols)), (rows, cols)), shape=(len(cliques), count))


def _solve_milp(weight: np.ndarray, cliques: list[np.ndarray], count: int, time_limit_s: float,
                relative_gap: float) -> tuple[np.ndarray | None, float, bool]:
    """HiGHS on the clique formulation: (x or None, dual bound, proven optimal)."""
    from scipy.optimize import Bounds, LinearConstraint, milp

    constraints = [LinearConstraint(_clique_matrix(cliques, count), -np.inf, 1.0)] if cliques else []
    result = milp(-weight, integrality=np.ones(count), bounds=Bounds(0.0, 1.0), constraints=constraints,
                  options={"time_limit": time_limit_s, "mip_rel_gap": relative_gap, "disp": False})
    bound = float(weight.sum())
    dual = getattr(result, "mip_dual_bound", None)
    if dual is not None and np.isfinite(dual):
        bound = min(bound, -float(dual))
    if result.x is None:
        return None, bound, False
    x = np.round(result.x) > 0.5
    optimal = result.status == 0
    if optimal:
        bound = min(bound, float(weight[x].sum()) * (1.0 + relative_gap))
    return x, bound, optimal


def _lp_relaxation(weight: np.ndarray, cliques: list[np.ndarray], count: int) -> tuple[float, np.ndarray | None]:
    """The LP relaxation of the clique formulation: (upper bound on the optimum, its x or None)."""
    if not cliques:
        return float(weight.sum()), np.ones(count)
    from scipy.optimize import linprog

    result = linprog(-weight, A_ub=_clique_matrix(cliques, count), b_ub=np.ones(len(cliques)), bounds=(0.0, 1.0),
                     method="highs")
    if result.status != 0:
        return float(weight.sum()), None
    return -float(result.fun), result.x


def _heuristic(weight: np.ndarray, adjacency, count: int, *, rounds: int,
               lp_x: np.ndarray | None = None) -> np.ndarray:
    """Greedy construction and local search for the maximum-weight independent set.

    Construction: the best of three greedy orders, by w_i, by w_i / (1 + degree_i) (GWMIN,
    Sakai et al. 2003, which guarantees at least sum w_i / (1 + d_i)) and, given the LP
    relaxation's solution ``lp_x``, by x_i then w_i (LP-guided rounding: the relaxation of the
    clique formulation is often nearly integral); each takes the best remaining candidate and
    drops its neighbours. Local search, best move first, until none
    improves or ``rounds`` moves were made:
    - insertion ((k,1)-swap): add an unchosen candidate v whose weight exceeds that of its chosen
      neighbours, which leave (k = 0 is a plain addition, k = 1 a 1-swap);
    - (1,2)-swap: drop one chosen candidate u and add two or more unchosen ones whose only chosen
      neighbour was u and that do not conflict with each other, when their weight exceeds u's.
    After each move, candidates left without a chosen neighbour are added greedily.
    adjacency: the conflict graph's (`ConflictGraph.adjacency`). Returns (K,) int64 indices of
    an independent set.
    """
    indptr, indices = adjacency.indptr, adjacency.indices
    degree = np.diff(indptr)
    positive = weight > 0

    def greedy(key: np.ndarray) -> np.ndarray:
        chosen = np.zeros(count, dtype=bool)
        blocked = ~positive
        for v in np.argsort(-key, kind="stable"):
            if not blocked[v]:
                chosen[v] = True
                blocked[v] = True
                blocked[indices[indptr[v]:indptr[v + 1]]] = True
        return chosen

    options = [greedy(weight), greedy(weight / (1.0 + degree))]
    if lp_x is not None:
        options.append(greedy(np.round(lp_x, 6) + 1e-3 * weight / max(float(weight.max()), 1e-12)))
    chosen = max(options, key=lambda c: weight[c].sum())

    def fill(chosen: np.ndarray) -> None:
        """Add free candidates (no chosen neighbour) greedily by weight."""
        free = positive & ~chosen & (adjacency @ chosen.astype(np.int64) == 0)
        for v in np.flatnonzero(free)[np.argsort(-weight[free], kind="stable")]:
            if not np.any(chosen[indices[indptr[v]:indptr[v + 1]]]):
                chosen[v] = True

    fill(chosen)
    eps = 1e-12
    for _ in range(rounds):
        chosen_weight = adjacency @ (weight * chosen)  # weight of each candidate's chosen neighbours
        gain = np.where(chosen | ~positive, -np.inf, weight - chosen_weight)
        v = int(np.argmax(gain))
        if gain[v] > eps:
            chosen[indices[indptr[v]:indptr[v + 1]]] = False
            chosen[v] = True
            fill(chosen)
            continue
        if not _two_for_one(weight, chosen, adjacency, positive, eps):
            break
        fill(chosen)
    return np.flatnonzero(chosen).astype(np.int64)


def _two_for_one(weight: np.ndarray, chosen: np.ndarray, adjacency, positive: np.ndarray, eps: float) -> bool:
    """The best (1,2)-swap, applied in place; False if none improves."""
    indptr, indices = adjacency.indptr, adjacency.indices
    chosen_count = adjacency @ chosen.astype(np.int64)
    tight = np.flatnonzero(positive & ~chosen & (chosen_count == 1))  # one chosen neighbour each
    if len(tight) < 2:
        return False
    # The single chosen neighbour of each tight candidate.
    owner = np.empty(len(tight), dtype=np.int64)
    for k, v in enumerate(tight):
        row = indices[indptr[v]:indptr[v + 1]]
        owner[k] = row[chosen[row]][0]
    best_gain, best_move = eps, None
    for u in np.unique(owner):
        group = tight[owner == u]
        if len(group) < 2 or weight[group].sum() <= weight[u] + eps:
            continue
        picked = np.zeros(len(weight), dtype=bool)
        for v in group[np.argsort(-weight[group], kind="stable")]:
            if not np.any(picked[indices[indptr[v]:indptr[v + 1]]]):
                picked[v] = True
        gain = weight[picked].sum() - weight[u]
        if np.count_nonzero(picked) >= 2 and gain > best_gain:
            best_gain, best_move = gain, (u, np.flatnonzero(picked))
    if best_move is None:
        return False
    chosen[best_move[0]] = False
    chosen[best_move[1]] = True
    return True


__all__ = ["METHODS", "SubsetConfig", "SubsetResult", "candidate_conflicts", "candidate_fitness", "select_subset"]
