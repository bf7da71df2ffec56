"""Placeability labels without hand labelling: masonry rules plus a simulated look-ahead.

The paper hand-labelled 9000 candidates ("subjectively labeled SDFs"), guided by masonry
guidebooks: "having the top surface of stones slope toward the interior of the wall and avoiding
solutions that leave too little space for adjacent stones by extending close to the opposite side
of the wall", with special cases for through-stones and stones in the wall's centre (paper,
"Classification"). We have no hand labels, so :func:`label_candidates` decides the way a mason
would, by four rules, each a plain geometric test on a registered and stable candidate:

1. **Top slope** (`LabelConfig.max_outward_slope_deg`). The candidate's top surface (the faces of
   its low-resolution mesh that face upward, above its centroid, area-weighted mean normal m) must
   not slope toward the face it stands on: its outward slope atan2(m . u, m_z), u the horizontal
   unit vector from the wall's centre surface toward that face, is at most 5 deg. A stone within
   ``hearting_band_m`` of the centre surface (hearting) has no face to slope toward: no test.
2. **Room for adjacent stones** (`min_gap_m`, `face_tolerance_m`). Across the wall, at the
   candidate's position, the gap from the stone to each outer face of M_b must be either closed
   (at most 0.1 m: the stone is set on that face's line) or open (at least 0.3 m: room for
   another stone). A gap in between is a sliver no stone fills; a through-stone closes both.
3. **No running joint** (`min_lap_m`). Stones below the candidate (placed stones whose top lies
   within ``support_band_m`` of the candidate's bottom, overlapping it across the wall) have
   vertical joints at their ends along the wall. Each end of the candidate must lap such a
   joint by at least 0.1 m ("one over two, two over one"); ends at the wall's own ends, where
   there is no joint, do not count.
4. **Look-ahead** (simulated). After the candidate is placed, can the next placements around it
   still be found and stay stable? The other stable candidates of the same iteration within
   ``lookahead_radius_m`` are the placements that were available around it. If there were any,
   at least one of them must stay compatible with it (no intersection, another stone: Eq. 11)
   and the pair, released together in the physics engine, must come to rest within the physics
   check's thresholds. A candidate that blocks or destabilises all of its surroundings is not
   placeable. The physics of a pair is chaotic: released again with every pose moved by 2 mm and
   0.2 deg (far below what the registration or the 32^3 features resolve), a single look-ahead
   disagreed with itself on 11.2 % of the candidates while failing only 8.2 % of them (14
   generated walls, 2,281 candidates; `DatasetConfig.repeat_labels`): of its failures 68 %
   failed again, of its passes 9.4 % failed the second time. Rules 1-3 agreed with themselves on
   99.1-99.8 %. A look-ahead failure therefore counts only when it repeats
   (``lookahead_trials``): the candidate fails rule 4 only if it fails again at such perturbed
   poses (5.6 % of those candidates).

A candidate is placeable when it passes all four. The rules' numbers are masons' rules of thumb
at the scale of the paper's walls (stones 0.3-1.2 m, walls 1.5-1.9 m thick), not values from the
paper; users can train on their own labels instead (`drystone.planning.training.read_labels_csv`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from drystone.errors import InputError
from drystone.planning.scene import Scene
from drystone.planning.wall import WallTarget
from drystone.stones.record import Stone

RULES = ("top slope", "room for adjacent stones", "running joint", "look-ahead")
"""The labelling rules, in the order of `Labels.failed`'s columns."""


@dataclass(frozen=True, kw_only=True)
class LabelConfig:
    """Thresholds of the labelling rules (module docstring); masons' rules of thumb, not the paper's."""

    max_outward_slope_deg: float = 5.0
    """Rule 1: largest slope of the top surface down toward the stone's own face."""
    top_normal_min_z: float = 0.5
    """Rule 1: faces whose world normal has at least this z (within 60 deg of up) form the top."""
    hearting_band_m: float = 0.1
    """Rule 1: a centroid this close to the centre surface belongs to neither face."""
    min_gap_m: float = 0.3
    """Rule 2: an open gap to a face must leave at least this much room for another stone."""
    face_tolerance_m: float = 0.1
    """Rule 2: a gap this small is closed (the stone is set on that face)."""
    min_lap_m: float = 0.1
    """Rule 3: least distance along the wall between a candidate's end and a joint below it."""
    support_band_m: float = 0.15
    """Rule 3: stones whose top lies within this of the candidate's bottom are the course below."""
    wall_end_margin_m: float = 0.3
    """Rule 3: ends of stones this close to the wall's ends are no joints."""
    lookahead_radius_m: float = 1.5
    """Rule 4: other candidates whose centroids lie this close are the placements around it."""
    lookahead_pairs: int = 3
    """Rule 4: compatible neighbours simulated together with the candidate, nearest first, until
    one pair rests."""
    lookahead_trials: int = 2
    """Rule 4: look-aheads a candidate must fail, each at freshly perturbed poses but the first, to
    fail the rule (module docstring: one run disagreed with itself on 11.2 % of candidates)."""
    lookahead_perturbation: tuple[float, float] = (0.002, 0.2)
    """Rule 4: standard deviation of the repeated trials' pose perturbation: metres per axis,
    degrees per axis (of every candidate's pose, about its origin)."""

    def __post_init__(self) -> None:
        for name in ("max_outward_slope_deg", "hearting_band_m", "min_gap_m", "face_tolerance_m", "min_lap_m",
                     "support_band_m", "wall_end_margin_m", "lookahead_radius_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise InputError(f"{name} must be >= 0, got {value}")
        if not 0.0 < self.top_normal_min_z < 1.0:
            raise InputError(f"top_normal_min_z must lie in (0, 1), got {self.top_normal_min_z}")
        if self.face_tolerance_m >= self.min_gap_m:
            raise InputError(f"face_tolerance_m ({self.face_tolerance_m}) must be below min_gap_m ({self.min_gap_m})")
        if self.lookahead_pairs < 1:
            raise InputError(f"lookahead_pairs must be >= 1, got {self.lookahead_pairs}")
        if self.lookahead_trials < 1:
            raise InputError(f"lookahead_trials must be >= 1, got {self.lookahead_trials}")
        sigma_m, sigma_deg = self.lookahead_perturbation
        if not (np.isfinite(sigma_m) and np.isfinite(sigma_deg) and sigma_m >= 0 and sigma_deg >= 0):
            raise InputError(f"lookahead_perturbation must be two values >= 0, got {self.lookahead_perturbation}")


@dataclass(frozen=True, kw_only=True)
class WallFrame:
    """The wall's local frame at some points: where the centre surface and the faces are."""

    centre: np.ndarray
    """(N, 3) nearest vertex of the centre surface M_c, world frame."""
    outward: np.ndarray
    """(N, 3) unit horizontal normal of M_c there, pointing to side +1."""
    along: np.ndarray
    """(N, 3) unit horizontal tangent of the wall (z x outward)."""
    half_thickness_m: np.ndarray
    """(N, 2) distance from M_c to the -1 face and to the +1 face, along ``outward``."""
    along_ends_m: np.ndarray
    """(N, 2) the wall's two ends, as coordinates along ``along`` from ``centre``."""


def wall_frame(wall: WallTarget, points: np.ndarray) -> WallFrame:
    """The wall's local frame at each of ``points`` ((N, 3) world): nearest centre vertex, its
    horizontal normal and tangent, the half-thicknesses to each face there, the wall's ends."""
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    _, nearest = cKDTree(wall.centre_vertices).query(points)
    centre = wall.centre_vertices[nearest]
    normal = wall.centre_vertex_normals()[nearest].copy()
    normal[:, 2] = 0.0
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    along = np.column_stack([-normal[:, 1], normal[:, 0], np.zeros(len(points))])
    half = np.column_stack([np.einsum("ij,ij->i", centre - wall.outer_vertices[0][nearest], normal),
                            np.einsum("ij,ij->i", wall.outer_vertices[1][nearest] - centre, normal)])
    border = wall.bottom_border()
    ends = np.column_stack([np.einsum("ij,ij->i", border[0] - centre, along), np.einsum("ij,ij->i", border[-1] - centre, along)])
    return WallFrame(centre=centre, outward=normal, along=along, half_thickness_m=half, along_ends_m=np.sort(ends, axis=1))


# --- the rules, on world-frame meshes --------------------------------------------------------------


def top_outward_slope_deg(vertices_world: np.ndarray, faces: np.ndarray, outward: np.ndarray, *,
                          min_normal_z: float = 0.5) -> float:
    """Rule 1: slope of the stone's top surface down toward ``outward`` ((3,) horizontal unit),
    degrees; negative when it slopes toward the wall's interior. NaN if no face points up.

    The top is every face whose unit normal has z >= ``min_normal_z`` and whose centroid lies
    above the vertices' mean height; m is their area-weighted mean normal; slope = atan2(m.u, m_z).
    """
    v = np.asarray(vertices_world, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # |cross| = 2 area, along the normal
    area2 = np.linalg.norm(cross, axis=1)
    unit = cross / np.maximum(area2, 1e-300)[:, None]
    centroid_z = v[f].mean(axis=1)[:, 2]
    top = (unit[:, 2] >= min_normal_z) & (centroid_z > v[:, 2].mean())
    if not top.any():
        return float("nan")
    m = cross[top].sum(axis=0)
    return float(np.degrees(np.arctan2(m @ np.asarray(outward, dtype=float), m[2])))


def face_gaps_m(vertices_world: np.ndarray, frame: WallFrame, index: int = 0) -> tuple[float, float]:
    """Rule 2: gaps (metres) from the stone to the -1 face and to the +1 face across the wall,
    in the frame ``frame`` at ``index``; negative where the stone reaches past the face."""
    s = (np.asarray(vertices_world, dtype=float) - frame.centre[index]) @ frame.outward[index]
    half_minus, half_plus = frame.half_thickness_m[index]
    return float(s.min() + half_minus), float(half_plus - s.max())


def gaps_ok(gap_minus_m: float, gap_plus_m: float, *, config: LabelConfig = LabelConfig()) -> bool:
    """Rule 2: every gap is closed (<= face_tolerance_m) or open (>= min_gap_m)."""
    return all(g <= config.face_tolerance_m or g >= config.min_gap_m for g in (gap_minus_m, gap_plus_m))


def joint_lap_m(vertices_world: np.ndarray, below_world: Sequence[np.ndarray], frame: WallFrame, index: int = 0, *,
                config: LabelConfig = LabelConfig()) -> float:
    """Rule 3: the smallest distance along the wall between an end of the stone and an end (a
    vertical joint) of a stone of the course below it; inf when there is none (on the ground).

    below_world: each placed stone's vertices, world frame. A placed stone is in the course below
    when its top lies within ``support_band_m`` of the stone's bottom and the two overlap across
    the wall and (within ``min_lap_m``) along it.
    """
    v = np.asarray(vertices_world, dtype=float)
    centre, outward, along = frame.centre[index], frame.outward[index], frame.along[index]
    a = (v - centre) @ along
    s = (v - centre) @ outward
    bottom = v[:, 2].min()
    ends = np.array([a.min(), a.max()])
    wall_ends = frame.along_ends_m[index]
    lap = np.inf
    for q in below_world:
        q = np.asarray(q, dtype=float)
        if abs(q[:, 2].max() - bottom) > config.support_band_m:
            continue
        qa = (q - centre) @ along
        qs = (q - centre) @ outward
        if qs.max() <= s.min() or qs.min() >= s.max():
            continue
        if qa.max() < ends[0] - config.min_lap_m or qa.min() > ends[1] + config.min_lap_m:
            continue
        for joint in (qa.min(), qa.max()):
            if joint - wall_ends[0] < config.wall_end_margin_m or wall_ends[1] - joint < config.wall_end_margin_m:
                continue
            lap = min(lap, float(np.abs(ends - joint).min()))
    return lap


# --- all rules on a set of candidates ---------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class Labels:
    """Labels of K candidates and the measurements behind them."""

    placeable: np.ndarray
    """(K,) bool: passes every rule."""
    failed: np.ndarray
    """(K, 4) bool: which of RULES each candidate fails."""
    outward_slope_deg: np.ndarray
    """(K,) rule 1's slope (NaN: no top face, or a hearting stone)."""
    gaps_m: np.ndarray
    """(K, 2) rule 2's gaps to the -1 and +1 faces."""
    lap_m: np.ndarray
    """(K,) rule 3's smallest lap of a joint below (inf: none below)."""
    neighbours: np.ndarray
    """(K,) int64: rule 4's candidates around it (0: nothing to look ahead to)."""

    def reasons(self, k: int) -> list[str]:
        """The rules candidate ``k`` fails, by name."""
        return [RULES[r] for r in np.flatnonzero(self.failed[k])]


def label_candidates(
    wall: WallTarget,
    scene: Scene,
    stones: Sequence[Stone],
    stone_index: np.ndarray,
    T_world_stone: np.ndarray,
    *,
    world=None,
    parts=None,
    conflicts: np.ndarray | None = None,
    config: LabelConfig = LabelConfig(),
    rng: np.random.Generator | None = None,
) -> Labels:
    """Label registered, stable candidates by the four rules (module docstring).

    stones: the inventory; stone_index (K,), T_world_stone (K, 4, 4): the candidates, all of one
    planning iteration (rule 4 looks at the others). world: the iteration's physics world
    (`drystone.planning.physics_check.physics_world`) and parts its `ConvexPartsCache`; without
    them rule 4 is not run (it passes). conflicts: (E, 2) incompatible pairs
    (`drystone.planning.subset.candidate_conflicts`), computed here when None. rng: draws rule
    4's repeated trials' perturbations (None: a generator seeded with 0, so the same candidates
    get the same labels).
    """
    stone_index = np.asarray(stone_index, dtype=np.int64)
    T_world_stone = np.asarray(T_world_stone, dtype=float)
    count = len(stone_index)
    if T_world_stone.shape != (count, 4, 4):
        raise InputError(f"T_world_stone must be ({count}, 4, 4), got {T_world_stone.shape}")
    origins = T_world_stone[:, :3, 3]
    frame = wall_frame(wall, origins) if count else None
    below = [p.low_vertices_world() for p in scene.placed]
    slope = np.full(count, np.nan)
    gaps = np.zeros((count, 2))
    lap = np.full(count, np.inf)
    failed = np.zeros((count, len(RULES)), dtype=bool)
    for k in range(count):
        stone = stones[int(stone_index[k])]
        T = T_world_stone[k]
        v = stone.low_vertices @ T[:3, :3].T + T[:3, 3]
        side_offset = (origins[k] - frame.centre[k]) @ frame.outward[k]
        if abs(side_offset) > config.hearting_band_m:
            slope[k] = top_outward_slope_deg(v, stone.low_faces, np.sign(side_offset) * frame.outward[k],
                                             min_normal_z=config.top_normal_min_z)
        failed[k, 0] = bool(slope[k] > config.max_outward_slope_deg)  # NaN compares False
        gaps[k] = face_gaps_m(v, frame, k)
        failed[k, 1] = not gaps_ok(*gaps[k], config=config)
        lap[k] = joint_lap_m(v, below, frame, k, config=config)
        failed[k, 2] = bool(lap[k] < config.min_lap_m)
    neighbours = np.zeros(count, dtype=np.int64)
    if world is not None and count > 1:
        from drystone.planning.subset import candidate_conflicts

        if conflicts is None:
            conflicts = candidate_conflicts(stones, stone_index, T_world_stone)
        rng = np.random.default_rng(0) if rng is None else rng
        failed[:, 3], neighbours = _look_ahead(stones, stone_index, T_world_stone, world, parts, conflicts, config,
                                               np.arange(count))
        for _ in range(config.lookahead_trials - 1):
            # Every pose moved a little (all drawn, so the draws do not depend on the verdicts); only the
            # candidates that failed every trial so far are simulated again.
            moved = perturbed_poses(T_world_stone, rng, *config.lookahead_perturbation)
            again = np.flatnonzero(failed[:, 3])
            if len(again):
                failed[again, 3] = _look_ahead(stones, stone_index, moved, world, parts, conflicts, config, again)[0][again]
    return Labels(placeable=~failed.any(axis=1), failed=failed, outward_slope_deg=slope, gaps_m=gaps, lap_m=lap,
                  neighbours=neighbours)


def perturbed_poses(T_world_stone: np.ndarray, rng: np.random.Generator, sigma_m: float, sigma_deg: float) -> np.ndarray:
    """(K, 4, 4) poses moved by small random rigid motions: a rotation about each stone's origin
    (rotation vector normal with ``sigma_deg`` per axis), then a translation (``sigma_m`` per axis)."""
    from scipy.spatial.transform import Rotation

    out = np.array(T_world_stone, dtype=float, copy=True)
    rotation = Rotation.from_rotvec(np.radians(rng.normal(0.0, sigma_deg, (len(out), 3)))).as_matrix()
    out[:, :3, :3] = rotation @ out[:, :3, :3]
    out[:, :3, 3] += rng.normal(0.0, sigma_m, (len(out), 3))
    return out


def _look_ahead(stones, stone_index, T_world_stone, world, parts, conflicts, config, which) -> tuple[np.ndarray, np.ndarray]:
    """Rule 4 for the candidates ``which`` (indices): (K,) failed (False elsewhere), (K,) number of neighbours."""
    from drystone.sim.physics import RigidBody

    count = len(stone_index)
    conflict = np.zeros((count, count), dtype=bool)
    if len(conflicts):
        conflict[conflicts[:, 0], conflicts[:, 1]] = True
        conflict[conflicts[:, 1], conflicts[:, 0]] = True
    origins = T_world_stone[:, :3, 3]
    distance = np.linalg.norm(origins[:, None] - origins[None], axis=2)
    near = (distance < config.lookahead_radius_m) & (stone_index[:, None] != stone_index[None])
    bodies = {}

    def body(k: int):
        i = int(stone_index[k])
        if i not in bodies:
            bodies[i] = RigidBody.from_stone(stones[i], np.eye(4), convex_parts=parts(stones[i]))
        return bodies[i].with_pose(T_world_stone[k])

    failed = np.zeros(count, dtype=bool)
    limit_m, limit_deg = world.config.survive_translation_m, world.config.survive_rotation_deg
    for k in which:
        around = np.flatnonzero(near[k])
        if len(around) == 0:
            continue
        compatible = around[~conflict[k, around]]
        compatible = compatible[np.argsort(distance[k, compatible], kind="stable")][: config.lookahead_pairs]
        ok = False
        for j in compatible:
            settled = world.settle([body(k), body(int(j))])
            if settled.rested and settled.translations_m.max() <= limit_m and settled.rotations_deg.max() <= limit_deg:
                ok = True
                break
        failed[k] = not ok
    return failed, near.sum(axis=1).astype(np.int64)


__all__ = [
    "RULES",
    "LabelConfig",
    "Labels",
    "WallFrame",
    "face_gaps_m",
    "gaps_ok",
    "joint_lap_m",
    "label_candidates",
    "perturbed_poses",
    "top_outward_slope_deg",
    "wall_frame",
]
