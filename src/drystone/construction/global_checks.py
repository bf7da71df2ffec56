"""Global checks of the as-built wall: sliding, overturning and the middle third, course by course.

Paper, "Stability probing": "the possible failure modes of slipping and overturning must be
considered globally, but also locally ... Global failure modes can be mitigated in the design
stage using established formulas to verify the resistance to overturning and sliding given the
overall geometry and the assumed density of the wall (113, 114)". This module applies those
formulas (the gravity-wall checks of McCombie et al. 2015 and Alejano et al. 2012) to the wall as
built: the placed stones at their believed poses, their own masses, the voids between them.

Method (pure numpy, no physics):

- Mass points: each stone's volume is sampled on a regular grid of ``cell_m`` in its own frame
  (cell centres inside its mesh, by winding number), each point carrying an equal share of the
  stone's mass, shifted so that their centre is exactly the stone's centroid.
- Cross-sections: the points are projected onto the wall's plan path (the bottom border of the
  designed centre surface): arc length ``s`` along it and signed offset ``d`` to its left (the
  +1 side). The path is cut into segments of ``segment_length_m`` (default 1 m, "per metre of
  wall"; None: the whole wall as one section), each analysed as a plane gravity wall in (d, z)
  with its own length; curvature is ignored within a segment.
- Course heights: sections at ``h = z_base + k section_step_m`` (z_base: the bottom of the lowest
  mass point). The section's base is the material in the band ``h <= z < h + base_band_m``: its
  width B spans that band in d, its toe is the band's extreme in the direction of the load. What
  lies above h has weight W at centroid (d_W, z_W).
- Loads: on a freestanding wall a wind pressure on the exposed height (resultant at its middle)
  plus a seismic coefficient times W (at the centroid), checked in both directions; on a retaining
  wall (one face not free) Coulomb's active thrust of the backfill on the back face,
  P_a = K_a gamma H_r^2 / 2 (H_r: the retained height above h), inclined at delta + theta below
  the horizontal (theta: the back face's batter, the rake of the earth face), applied at H_r / 3
  above h on the back face, plus the seismic and the wind on the parapet, pushing toward the free
  face. Water pressure is not included (dry stone drains) nor seismic earth pressure
  (Mononobe-Okabe).
- Safety factors: sliding FS = mu (W + P_v) / (P_h + lateral loads); overturning FS = resisting
  moment / overturning moment about the toe (the vertical thrust P_v resists); resultant at
  x = (M_R - M_O) / N from the toe, N = W + P_v, eccentricity e = B / 2 - x; the middle-third rule
  holds when |e| <= B / 6. Reported per section, with the minimum, against the usual design
  values of 1.5 (issue 6).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from drystone.errors import InputError
from drystone.geometry.transforms import check_transform

if TYPE_CHECKING:
    from drystone.planning.scene import Scene
    from drystone.planning.wall import WallTarget

GRAVITY_M_S2 = 9.81
"""Standard gravity (the physics wrapper's value)."""

WALL_KINDS = ("freestanding", "retaining")
"""Both faces free; one face against earth."""


@dataclass(frozen=True, kw_only=True)
class SoilConfig:
    """The retained backfill, for Coulomb's active earth pressure."""

    unit_weight_N_m3: float = 18_000.0
    """gamma: unit weight of the backfill (18 kN/m^3, a compacted granular fill)."""
    friction_angle_deg: float = 30.0
    """phi: the backfill's angle of internal friction (30 deg, a loose to medium sand or gravel)."""
    wall_friction_deg: float = 20.0
    """delta: friction angle between backfill and the back face (2 phi / 3, the usual assumption
    for a rough masonry back)."""
    backfill_slope_deg: float = 0.0
    """beta: slope of the backfill surface behind the wall, rising away from it (0: level)."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.unit_weight_N_m3) and self.unit_weight_N_m3 > 0):
            raise InputError(f"unit_weight_N_m3 must be positive, got {self.unit_weight_N_m3}")
        if not (math.isfinite(self.friction_angle_deg) and 0.0 < self.friction_angle_deg < 90.0):
            raise InputError(f"friction_angle_deg must lie in (0, 90), got {self.friction_angle_deg}")
        if not (math.isfinite(self.wall_friction_deg) and 0.0 <= self.wall_friction_deg <= self.friction_angle_deg):
            raise InputError(f"wall_friction_deg must lie in [0, friction_angle_deg = {self.friction_angle_deg}], "
                             f"got {self.wall_friction_deg}")
        if not (math.isfinite(self.backfill_slope_deg) and 0.0 <= self.backfill_slope_deg <= self.friction_angle_deg):
            raise InputError(f"backfill_slope_deg must lie in [0, friction_angle_deg = {self.friction_angle_deg}] "
                             f"(a steeper fill is not stable by itself), got {self.backfill_slope_deg}")


@dataclass(frozen=True, kw_only=True)
class GlobalCheckConfig:
    """Parameters of the global checks (module docstring)."""

    section_step_m: float = 0.25
    """Spacing of the course heights checked (the designs' layer height, planning/walls/*.toml)."""
    segment_length_m: float | None = 1.0
    """Length of wall analysed as one cross-section (1 m: the per-metre check of design guides);
    None: the whole wall as one section."""
    base_band_m: float = 0.1
    """Thickness of the band above a section height whose material forms that section's base."""
    cell_m: float = 0.05
    """Spacing of the mass points sampled inside each stone."""
    friction_coefficient: float = 0.6
    """mu between stones, and between the wall and its foundation (the physics check's value)."""
    wind_pressure_Pa: float = 1_000.0
    """Wind pressure on the exposed face (1 kPa: the peak velocity pressure of a ~40 m/s gust,
    0.5 rho v^2 with rho = 1.25 kg/m^3)."""
    seismic_coefficient: float = 0.0
    """Horizontal seismic coefficient k_h: a lateral force k_h W at the centroid (0: none)."""
    parapet_height_m: float = 0.0
    """Retaining walls: height of the wall's top above the retained earth (the paper's retaining
    wall has a 1.5 m parapet, Results); the backfill reaches the top when 0."""
    soil: SoilConfig = field(default_factory=SoilConfig)
    """The backfill (retaining walls)."""
    required_fs_sliding: float = 1.5
    """Design value of the sliding safety factor (issue 6: about 1.5)."""
    required_fs_overturning: float = 1.5
    """Design value of the overturning safety factor (issue 6: about 1.5)."""

    def __post_init__(self) -> None:
        for name in ("section_step_m", "base_band_m", "cell_m", "required_fs_sliding", "required_fs_overturning"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise InputError(f"{name} must be positive, got {value}")
        if self.segment_length_m is not None and not (math.isfinite(self.segment_length_m) and self.segment_length_m > 0):
            raise InputError(f"segment_length_m must be None or positive, got {self.segment_length_m}")
        for name in ("friction_coefficient", "wind_pressure_Pa", "seismic_coefficient", "parapet_height_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise InputError(f"{name} must be >= 0, got {value}")
        if not isinstance(self.soil, SoilConfig):
            raise InputError(f"soil must be a SoilConfig, got {type(self.soil).__name__}")


@dataclass(frozen=True, kw_only=True)
class SectionCheck:
    """One cross-section: a segment of the wall cut at one course height."""

    segment: int
    """Index of the wall segment along the path, from 0."""
    s_start_m: float
    """Arc length along the plan path where the segment starts."""
    s_end_m: float
    """Arc length where it ends (the segment's length is the difference)."""
    z_m: float
    """World height of the section (the cut)."""
    width_m: float
    """B: width of the base across the wall (the band above the cut)."""
    height_m: float
    """Height of the material above the cut (top of the segment minus z_m)."""
    retained_height_m: float
    """H_r: height of backfill above the cut (0 for a freestanding wall)."""
    weight_N: float
    """W: weight of the stones above the cut in this segment."""
    horizontal_load_N: float
    """Total lateral load: P_h plus wind plus seismic."""
    vertical_thrust_N: float
    """P_v: the vertical component of the earth thrust (0 for a freestanding wall)."""
    overturning_moment_Nm: float
    """M_O about the toe."""
    resisting_moment_Nm: float
    """M_R about the toe."""
    fs_sliding: float
    """mu (W + P_v) / horizontal load; inf without lateral load."""
    fs_overturning: float
    """M_R / M_O; inf without lateral load."""
    eccentricity_m: float
    """e = B / 2 - x of the resultant on the base, positive toward the toe."""
    middle_third: bool
    """|e| <= B / 6."""
    direction: int
    """+1 / -1: the side (of the plan path's left, +1) the governing load pushes toward."""


@dataclass(frozen=True, kw_only=True, eq=False)
class GlobalChecks:
    """The global checks of a wall: every section, the minima and the verdict."""

    kind: str
    """One of WALL_KINDS."""
    sections: tuple[SectionCheck, ...]
    """Every section, by segment then height."""
    ka: float
    """Coulomb's active earth pressure coefficient used (NaN for a freestanding wall)."""
    min_fs_sliding: float
    """Smallest sliding safety factor over the sections."""
    min_fs_overturning: float
    """Smallest overturning safety factor over the sections."""
    governing_sliding: int
    """Index into ``sections`` of the smallest sliding safety factor."""
    governing_overturning: int
    """Index into ``sections`` of the smallest overturning safety factor."""
    middle_third: bool
    """Every section's resultant lies in its middle third."""
    ok: bool
    """Both minima reach the required values and every resultant is in the middle third."""
    config: GlobalCheckConfig
    """The parameters used."""

    def summary(self) -> dict:
        """JSON-ready figures: kind, K_a, the minima with their sections, the verdict."""
        def where(i: int) -> dict:
            s = self.sections[i]
            return {"segment": s.segment, "s_m": [s.s_start_m, s.s_end_m], "z_m": s.z_m}

        return {"kind": self.kind, "ka": None if math.isnan(self.ka) else self.ka, "sections": len(self.sections),
                "min_fs_sliding": self.min_fs_sliding, "at_sliding": where(self.governing_sliding),
                "min_fs_overturning": self.min_fs_overturning, "at_overturning": where(self.governing_overturning),
                "middle_third": self.middle_third, "ok": self.ok,
                "required": {"sliding": self.config.required_fs_sliding, "overturning": self.config.required_fs_overturning}}


def coulomb_ka(friction_angle_deg: float, *, wall_friction_deg: float = 0.0, back_batter_deg: float = 0.0,
               backfill_slope_deg: float = 0.0) -> float:
    """Coulomb's active earth pressure coefficient K_a (P_a = K_a gamma H^2 / 2).

    K_a = cos^2(phi - theta) / (cos^2 theta cos(delta + theta) (1 + sqrt(sin(phi + delta) sin(phi - beta)
    / (cos(delta + theta) cos(theta - beta))))^2), with phi the soil's friction angle, delta the
    wall friction, theta the back face's batter from the vertical (positive when the face leans
    toward the wall's front going up, so the backfill lies over it: the wall's rake on its earth
    face) and beta the backfill slope. A vertical smooth wall with a level fill gives Rankine's
    tan^2(45 deg - phi / 2). The thrust acts at delta + theta below the horizontal.
    """
    phi, delta, theta, beta = (math.radians(v) for v in (friction_angle_deg, wall_friction_deg, back_batter_deg,
                                                          backfill_slope_deg))
    if not 0.0 < phi < math.pi / 2:
        raise InputError(f"friction_angle_deg must lie in (0, 90), got {friction_angle_deg}")
    if not 0.0 <= delta <= phi:
        raise InputError(f"wall_friction_deg must lie in [0, {friction_angle_deg}], got {wall_friction_deg}")
    if not 0.0 <= beta <= phi:
        raise InputError(f"backfill_slope_deg must lie in [0, {friction_angle_deg}], got {backfill_slope_deg}")
    if not (-math.pi / 2 < theta < math.pi / 2 and math.cos(delta + theta) > 0 and math.cos(theta - beta) > 0):
        raise InputError(f"back_batter_deg = {back_batter_deg} is outside the range of Coulomb's wedge "
                         f"(needs |theta| < 90, delta + theta < 90 and theta - beta > -90)")
    root = math.sqrt(math.sin(phi + delta) * math.sin(phi - beta) / (math.cos(delta + theta) * math.cos(theta - beta)))
    return math.cos(phi - theta) ** 2 / (math.cos(theta) ** 2 * math.cos(delta + theta) * (1.0 + root) ** 2)


def stone_mass_points(vertices: np.ndarray, faces: np.ndarray, *, mass_kg: float, centroid: np.ndarray,
                      cell_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Mass points of one closed stone mesh: (P, 3) points, its own frame, and (P,) masses, kg.

    Cell centres of a ``cell_m`` grid over the mesh's bounds that lie inside it (winding number
    > 1/2), each with mass_kg / P, shifted so that their mean is ``centroid`` exactly. A stone
    smaller than a cell is one point at its centroid.
    """
    import igl

    vertices = np.ascontiguousarray(vertices, dtype=np.float64)
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) < 4:
        raise InputError(f"vertices must be (V >= 4, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) < 4:
        raise InputError(f"faces must be (F >= 4, 3), got {faces.shape}")
    centroid = np.asarray(centroid, dtype=np.float64)
    if centroid.shape != (3,):
        raise InputError(f"centroid must be (3,), got {centroid.shape}")
    if not (math.isfinite(mass_kg) and mass_kg > 0):
        raise InputError(f"mass_kg must be positive, got {mass_kg}")
    if not (math.isfinite(cell_m) and cell_m > 0):
        raise InputError(f"cell_m must be positive, got {cell_m}")
    lower, upper = vertices.min(axis=0), vertices.max(axis=0)
    counts = np.maximum(np.floor((upper - lower) / cell_m + 1e-9).astype(int), 1)
    if counts.prod() > 20_000_000:
        raise InputError(f"a {cell_m} m grid over a {upper - lower} m stone needs {counts.prod()} points; pass a larger cell_m")
    start = 0.5 * (lower + upper) - 0.5 * (counts - 1) * cell_m  # centred: a box of whole cells is tiled exactly
    axes = [start[k] + cell_m * np.arange(counts[k]) for k in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    inside = grid[igl.fast_winding_number(vertices, faces, grid) > 0.5]
    if len(inside) == 0:
        return centroid[None, :].copy(), np.array([float(mass_kg)])
    inside += centroid - inside.mean(axis=0)
    return inside, np.full(len(inside), float(mass_kg) / len(inside))


def wall_mass_points(scene: Scene, *, cell_m: float = GlobalCheckConfig.cell_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mass points of every placed stone of a scene: (P, 3) world points, (P,) masses in kg and
    (P,) int64 index of the stone in ``scene.placed`` (full-resolution meshes)."""
    points, masses, owner = [], [], []
    for index, placed in enumerate(scene.placed):
        stone = placed.stone
        p, m = stone_mass_points(stone.vertices, stone.faces, mass_kg=stone.mass.mass_kg, centroid=stone.mass.centroid,
                                 cell_m=cell_m)
        T = placed.T_world_stone
        points.append(p @ T[:3, :3].T + T[:3, 3])
        masses.append(m)
        owner.append(np.full(len(m), index, dtype=np.int64))
    if not points:
        raise InputError("scene has no placed stones: there is no wall to check")
    return np.vstack(points), np.concatenate(masses), np.concatenate(owner)


def check_sections(points_world: np.ndarray, masses_kg: np.ndarray, path_xy_m: np.ndarray, *,
                   earth_side: int = 0, back_batter_deg: float = 0.0, base_z_m: float | None = None,
                   config: GlobalCheckConfig = GlobalCheckConfig()) -> GlobalChecks:
    """The global checks of a wall given as mass points (module docstring).

    points_world: (P, 3) metres, world frame, z up; masses_kg: (P,); path_xy_m: (K >= 2, 2) the
    plan path, side +1 on its left. earth_side: 0 for a freestanding wall, -1 or +1 for the side
    the backfill is on (retaining wall); back_batter_deg: the earth face's rake (positive leans
    toward the front going up). base_z_m: the lowest section (default: the bottom of the lowest
    mass point, so the first section carries the whole wall).
    """
    if not isinstance(config, GlobalCheckConfig):
        raise InputError(f"config must be a GlobalCheckConfig, got {type(config).__name__}")
    points = np.asarray(points_world, dtype=np.float64)
    masses = np.asarray(masses_kg, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0 or not np.all(np.isfinite(points)):
        raise InputError(f"points_world must be finite (P >= 1, 3), got {points.shape}")
    if masses.shape != (len(points),) or not np.all(np.isfinite(masses) & (masses > 0)):
        raise InputError(f"masses_kg must be ({len(points)},) positive masses, got shape {masses.shape}")
    path = np.asarray(path_xy_m, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 2 or len(path) < 2 or not np.all(np.isfinite(path)):
        raise InputError(f"path_xy_m must be finite (K >= 2, 2), got {path.shape}")
    lengths = np.linalg.norm(np.diff(path, axis=0), axis=1)
    if not np.all(lengths > 0):
        raise InputError(f"path_xy_m must not repeat a point (segment {int(np.argmin(lengths))} has zero length)")
    if earth_side not in (-1, 0, 1):
        raise InputError(f"earth_side must be -1, +1 (retaining wall) or 0 (freestanding), got {earth_side!r}")
    kind = "freestanding" if earth_side == 0 else "retaining"
    soil = config.soil
    ka = float("nan")
    if kind == "retaining":
        ka = coulomb_ka(soil.friction_angle_deg, wall_friction_deg=soil.wall_friction_deg,
                        back_batter_deg=back_batter_deg, backfill_slope_deg=soil.backfill_slope_deg)
    s, d = _project_on_path(points[:, :2], path)
    total = float(lengths.sum())
    step = total if config.segment_length_m is None else config.segment_length_m
    count = max(1, math.ceil(total / step - 1e-9))
    segment = np.clip(np.floor(s / step).astype(np.int64), 0, count - 1)
    half = 0.5 * config.cell_m
    z_base = float(points[:, 2].min() - half) if base_z_m is None else float(base_z_m)
    if not math.isfinite(z_base):
        raise InputError(f"base_z_m must be finite, got {base_z_m}")
    sections = []
    for k in range(count):
        mask = segment == k
        if not mask.any():
            continue
        s0, s1 = k * step, min((k + 1) * step, total)
        sections.extend(_segment_sections(k, s0, s1, d[mask], points[mask, 2], masses[mask], z_base=z_base,
                                          earth_side=earth_side, ka=ka, back_batter_deg=back_batter_deg, config=config))
    if not sections:
        raise InputError("no section of the wall has material above its cut")
    fs_s = np.array([c.fs_sliding for c in sections])
    fs_o = np.array([c.fs_overturning for c in sections])
    i_s, i_o = int(np.argmin(fs_s)), int(np.argmin(fs_o))
    third = all(c.middle_third for c in sections)
    ok = bool(fs_s[i_s] >= config.required_fs_sliding and fs_o[i_o] >= config.required_fs_overturning and third)
    return GlobalChecks(kind=kind, sections=tuple(sections), ka=ka, min_fs_sliding=float(fs_s[i_s]),
                        min_fs_overturning=float(fs_o[i_o]), governing_sliding=i_s, governing_overturning=i_o,
                        middle_third=third, ok=ok, config=config)


def check_wall(scene: Scene, wall: WallTarget, *, config: GlobalCheckConfig = GlobalCheckConfig()) -> GlobalChecks:
    """The global checks of the wall as built in ``scene`` against its design ``wall``: the plan
    path is the bottom border of the design's centre surface; a face that is not free holds the
    backfill, with the design's rake on that face as the back face's batter."""
    earth_side, batter = _earth_side(wall)
    for placed in scene.placed:
        check_transform(placed.T_world_stone, name=f"T_world_stone of {placed.stone.id!r}")
    points, masses, _ = wall_mass_points(scene, cell_m=config.cell_m)
    path = wall.bottom_border()[:, :2]
    # No section below the foundation: the ground carries what lies on it. A stone sunk into the
    # ground (its refined pose a few cm low) made the lowest cut one through its buried part alone,
    # with the whole wall's weight above a base of that stone's width: on the freestanding
    # benchmark's 58-stone twin (49 of 80,395 mass points below the ground) an overturning factor
    # of -4.6, and 28 for the same segment cut at the foundation.
    base = max(float(points[:, 2].min() - 0.5 * config.cell_m), wall.foundation_z_m)
    return check_sections(points, masses, path, earth_side=earth_side, back_batter_deg=batter, base_z_m=base, config=config)



def check_design(wall: WallTarget, *, density_kg_m3: float = 2700.0, void_ratio: float = 0.42,
                 config: GlobalCheckConfig = GlobalCheckConfig()) -> GlobalChecks:
    """The global checks of a designed wall before it is built (paper: "global failure modes can be
    mitigated in the design stage"): its closed volume M_b filled at ``density_kg_m3`` (gneiss,
    `drystone.stones.mass.GNEISS_DENSITY_KG_M3`) less ``void_ratio`` (0.42: the paper's
    freestanding wall had 42.2 % voids, its retaining wall 40.2 %, Results), as one solid."""
    from drystone.stones.mass import mass_properties

    if not (math.isfinite(density_kg_m3) and density_kg_m3 > 0):
        raise InputError(f"density_kg_m3 must be positive, got {density_kg_m3}")
    if not (math.isfinite(void_ratio) and 0.0 <= void_ratio < 1.0):
        raise InputError(f"void_ratio must lie in [0, 1), got {void_ratio}")
    earth_side, batter = _earth_side(wall)
    solid = mass_properties(wall.volume_vertices, wall.volume_faces, density_kg_m3=density_kg_m3 * (1.0 - void_ratio))
    points, masses = stone_mass_points(wall.volume_vertices, wall.volume_faces, mass_kg=solid.mass_kg,
                                       centroid=solid.centroid, cell_m=config.cell_m)
    return check_sections(points, masses, wall.bottom_border()[:, :2], earth_side=earth_side, back_batter_deg=batter,
                          base_z_m=wall.foundation_z_m, config=config)


def _earth_side(wall: WallTarget) -> tuple[int, float]:
    """(earth side: 0 freestanding, -1 / +1 the face not free; that face's rake)."""
    free = tuple(bool(f) for f in wall.free_faces)
    if not any(free):
        raise InputError("wall has no free face (free_faces = (False, False)): neither check applies")
    earth_side = 0 if all(free) else (-1 if not free[0] else 1)
    batter = 0.0 if earth_side == 0 else float(wall.rake_deg[0 if earth_side == -1 else 1])
    return earth_side, batter

# --- internals ---------------------------------------------------------------------------------
def _project_on_path(xy: np.ndarray, path: np.ndarray, chunk: int = 20_000) -> tuple[np.ndarray, np.ndarray]:
    """(s, d): arc length of the nearest point of the polyline and signed distance to its left,
    for each of (P, 2) points; beyond the ends s runs on along the end segments' lines."""
    a, b = path[:-1], path[1:]
    seg = b - a
    seg_len = np.linalg.norm(seg, axis=1)
    tangent = seg / seg_len[:, None]
    arc0 = np.concatenate([[0.0], np.cumsum(seg_len)[:-1]])
    lower = np.zeros(len(seg))
    lower[0] = -np.inf                                                   # open before the start
    upper = seg_len.copy()
    upper[-1] = np.inf                                                   # and after the end
    s_out = np.empty(len(xy))
    d_out = np.empty(len(xy))
    for lo in range(0, len(xy), chunk):
        p = xy[lo:lo + chunk]
        rel = p[:, None, :] - a[None, :, :]                              # (n, K-1, 2)
        along = np.einsum("nkj,kj->nk", rel, tangent)
        t = np.clip(along, lower[None, :], upper[None, :])
        nearest = a[None] + t[..., None] * tangent[None]
        dist = np.linalg.norm(p[:, None, :] - nearest, axis=2)
        k = np.argmin(dist, axis=1)
        rows = np.arange(len(p))
        s_out[lo:lo + chunk] = arc0[k] + t[rows, k]
        r = rel[rows, k]
        tk = tangent[k]
        d_out[lo:lo + chunk] = tk[:, 0] * r[:, 1] - tk[:, 1] * r[:, 0]   # z . (tangent x rel): left positive
    return s_out, d_out


def _segment_sections(segment: int, s0: float, s1: float, d: np.ndarray, z: np.ndarray, m: np.ndarray, *,
                      z_base: float, earth_side: int, ka: float, back_batter_deg: float,
                      config: GlobalCheckConfig) -> list[SectionCheck]:
    """The sections of one segment at every course height (module docstring)."""
    g = GRAVITY_M_S2
    length = s1 - s0
    half = 0.5 * config.cell_m
    z_top = float(z.max() + half)
    order = np.argsort(-z, kind="stable")                                 # from the top down
    z_sorted, d_sorted, w_sorted = z[order], d[order], m[order] * g
    cum_w = np.cumsum(w_sorted)
    cum_wd = np.cumsum(w_sorted * d_sorted)
    cum_wz = np.cumsum(w_sorted * z_sorted)
    neg_z = -z_sorted                                                     # ascending, for searchsorted
    soil = config.soil
    retaining = earth_side != 0
    z_earth = z_top - config.parapet_height_m if retaining else -math.inf
    if retaining:
        inclination = math.radians(soil.wall_friction_deg + back_batter_deg)
        tan_batter = math.tan(math.radians(back_batter_deg))
    out = []
    heights = z_base + config.section_step_m * np.arange(max(1, math.ceil((z_top - z_base) / config.section_step_m)))
    for h in (float(v) for v in heights):
        above = int(np.searchsorted(neg_z, -h, side="right"))            # points with z >= h
        band_end = int(np.searchsorted(neg_z, -(h + config.base_band_m), side="right"))
        if above == 0 or above == band_end:
            continue                                                      # nothing rests on this cut
        band = d_sorted[band_end:above]
        W = float(cum_w[above - 1])
        d_W = float(cum_wd[above - 1]) / W
        z_W = float(cum_wz[above - 1]) / W
        d_lo, d_hi = float(band.min() - half), float(band.max() + half)
        B = d_hi - d_lo
        H = z_top - h
        H_r = max(0.0, z_earth - h) if retaining else 0.0
        exposed = z_top - max(h, z_earth)                                 # wind-loaded height
        F_wind = config.wind_pressure_Pa * exposed * length
        arm_wind = max(h, z_earth) - h + 0.5 * exposed
        F_seis = config.seismic_coefficient * W
        candidates = []
        # Against earth the load pushes toward the free face; a parapet above the earth (and a
        # freestanding wall) is checked both ways.
        for sigma in ((-earth_side,) if H_r > 0 else (1, -1)):
            toe = d_hi if sigma > 0 else d_lo
            heel = d_lo if sigma > 0 else d_hi
            M_R = W * sigma * (toe - d_W)
            M_O = F_wind * arm_wind + F_seis * (z_W - h)
            P_h = P_v = 0.0
            if retaining and H_r > 0:
                P = 0.5 * ka * soil.unit_weight_N_m3 * H_r ** 2 * length
                P_h, P_v = P * math.cos(inclination), P * math.sin(inclination)
                z_a = h + H_r / 3.0
                d_a = heel + sigma * (z_a - h) * tan_batter               # on the battered back face
                M_O += P_h * (z_a - h)
                M_R += P_v * sigma * (toe - d_a)
            lateral = P_h + F_wind + F_seis
            N = W + P_v
            fs_s = math.inf if lateral == 0 else config.friction_coefficient * N / lateral
            fs_o = math.inf if M_O == 0 else M_R / M_O
            e = 0.5 * B - (M_R - M_O) / N
            candidates.append(SectionCheck(
                segment=segment, s_start_m=float(s0), s_end_m=float(s1), z_m=float(h), width_m=B, height_m=H,
                retained_height_m=H_r, weight_N=W, horizontal_load_N=lateral, vertical_thrust_N=P_v,
                overturning_moment_Nm=M_O, resisting_moment_Nm=M_R, fs_sliding=fs_s, fs_overturning=fs_o,
                eccentricity_m=e, middle_third=bool(abs(e) <= B / 6.0 + 1e-12), direction=int(sigma)))
        out.append(min(candidates, key=lambda c: (c.fs_overturning, -abs(c.eccentricity_m))))
    return out


__all__ = [
    "WALL_KINDS",
    "GlobalCheckConfig",
    "GlobalChecks",
    "SectionCheck",
    "SoilConfig",
    "check_design",
    "check_sections",
    "check_wall",
    "coulomb_ka",
    "stone_mass_points",
    "wall_mass_points",
]
