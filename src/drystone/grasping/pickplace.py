"""Pick and place with grasps valid at both ends, and reorientation when there are none.

Paper, "Pick and place": "We first generated grasp hypotheses on the desired stone by transforming
its mesh to the target placement pose and sampling noncolliding grasps. These grasp hypotheses
were then reprojected to the current stone pose (for picking), evaluated for collision and force
closure, and ranked by task-specific heuristic costs." "If no direct pick-and-place sequence was
feasible, then we reoriented the stone to a more suitable intermediate pose ...: We first selected
a preferred placement grasp that was unconstrained by the picking orientation and context. Then,
we planned for an intermediate pose by letting the stone settle in a physics simulation from
several starting orientations: The settled pose that allowed for a grasp closest to the preferred
one was selected as a stable intermediate placement pose. A reorientation grasp was then planned
that lies on the mid-plane between the actual ground plane and the projected ground plane of the
intermediate pose. By revolving the stone about the wrist's infinite yaw axis while it was held in
the reorientation grasp, the stone was brought into the intermediate pose, and grasp planning for
placement was applied again." Paper, approach direction: the stone arrives along -n_place over
the last metre.

How the mid-plane is used here: let m be the world direction that is "up" in the intermediate
pose, seen on the stone at its current pose (m = R_current R_intermediate^T e_z; its plane is the
projected ground plane). A rotation about an axis a maps m onto e_z (brings the intermediate pose's
up to the world's up) exactly when a . m = a . e_z, i.e. when a lies in the bisecting (mid-)plane
of the two ground planes, whose normal is e_z - m. The reorientation grasp is therefore one whose
wrist yaw axis (EE z) lies in that mid-plane within ``midplane_tolerance_deg``, and whose axis line
lies on it (sample points within ``midplane_distance_m`` of it, normals in the plane): the mid-plane is
where the signed distances to the two planes are equal, so the turn about that line swaps them and
the intermediate pose's support lands on the ground where the stone stood. The yaw turn is the
angle about the axis from m to e_z. The stone is lifted, turned, lowered until it touches the
ground, released and settled by physics; the pose it settles in is planned from again.

Tip-over (not in the paper): a flat stone lying upside down relative to its target has no grasp
on the yaw turn's mid-plane (a horizontal plane through its middle) that stays out of the ground.
When no yaw turn leads to a direct grasp, a grasp from above turns the stone about the jaws'
closing axis by ``tip_angle_deg`` (the wrist's pitch; 100 deg by default, past the edge) and
releases it low over the ground; physics settles it, on its edge or its other side, and the
placement is planned from there.

At the target, grasp sample points are drawn only on the stone's exposed surface (clear of the
ground and the placed stones by ``target_sample_clearance_m``, normals not facing down): about
three quarters of a stone set in a course is hidden.

Collision at the target and along the placement motion: obstacle points of the scene (ground and
placed stones, sampled at ``obstacle_spacing_m``) must stay outside the gripper boxes by the grasp
margin, and no deeper in the held stone (its signed distance field) than they lie at the target,
by ``penetration_tolerance_m``; the stone is placed in contact with its neighbours, so touching
them at the end of the motion is allowed.

``scene`` is anything with ``ground_vertices`` (V, 3), ``ground_faces`` (F, 3) and ``placed``
(items with ``stone`` and ``T_world_stone``): `drystone.planning.scene.Scene` is one (grasping
does not import planning).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from drystone.errors import InputError
from drystone.geometry.sampling import (
    sample_surface,
    sample_surface_by_density,
    triangle_areas,
)
from drystone.geometry.transforms import (
    check_transform,
    invert_transform,
    make_transform,
    random_rotation,
    rotation_about_axis,
    transform_points,
)
from drystone.grasping.grasp import (
    Grasp,
    GraspConfig,
    GraspTarget,
    evaluate_grasp,
    grasp_distance,
    sample_grasps,
)
from drystone.grasping.gripper import HeapConfig, gripper_boxes, points_in_gripper
from drystone.sim.physics import HeightField, PhysicsConfig, PhysicsWorld, RigidBody

_UP = np.array([0.0, 0.0, 1.0])
_HEAP = HeapConfig()


@dataclass(frozen=True, kw_only=True)
class PickPlaceConfig:
    """Settings of pick-and-place planning; the paper gives the 1 m approach, the rest is chosen."""

    grasp: GraspConfig = field(default_factory=GraspConfig)
    """Sampling, validity and ranking of grasps."""
    surface_density_per_m2: float = 1200.0
    """Points per square metre sampled on the stone's mesh for grasp planning (about 3 cm apart)."""
    obstacle_spacing_m: float = 0.04
    """Spacing of the obstacle points sampled on the ground and the placed stones."""
    obstacle_radius_m: float = 2.5
    """Obstacles farther than this from the stone's centroid cannot touch the gripper."""
    approach_length_m: float = 1.0
    """Length of the linear placement motion (paper: 1 m)."""
    approach_steps: int = 10
    """Poses checked along the placement motion, from the target outward."""
    penetration_tolerance_m: float = 0.015
    """On the way in along the approach, obstacle points may lie this much deeper in the held
    stone than they do at the target (sampling; the target pose itself, in contact or a few
    centimetres into its neighbours by the registration's and the fields' errors, is the planner's:
    on the demo wall 2 of 8 planned placements penetrated the ground or a neighbour by 2.5-3.6 cm
    and had no plan while this tolerance applied to the target too)."""
    target_sample_clearance_m: float = 0.05
    """At the target, grasp sample points are drawn only where the stone is exposed: at least
    this far from the ground and the placed stones (a jaw needs room beside the point), with
    ``target_sample_min_normal_z``. Hidden points (on the bed, against a neighbour) give no grasp
    and used to take most of the samples."""
    target_sample_min_normal_z: float = -0.2
    """At the target, sample points whose outward normal points further down than this are
    skipped (the gripper would approach from below)."""
    place_candidates: int = 40
    """Best grasps at the target that are carried to the other end."""
    settle_orientations: int = 8
    """Starting orientations settled in physics for an intermediate pose (the target's
    orientation and random ones)."""
    release_height_m: float = 0.02
    """A stone is released this far above the ground (settling, lowering after a turn)."""
    midplane_tolerance_deg: float = 8.0
    """Largest angle of the reorientation grasp's yaw axis out of the mid-plane."""
    midplane_distance_m: float = 0.15
    """Largest distance of a reorientation grasp's sample point from the mid-plane: on it, the turn
    puts the stone down where it stood; off it, the stone is lowered or raised to the ground after
    the turn (and the release is checked there), so a band gives small stones room for the jaws."""
    max_intermediates: int = 3
    """Settled poses tried, closest first, before giving up."""
    max_reorientation_grasps: int = 6
    """Reorientation grasps tried per intermediate pose, best first."""
    tip_angle_deg: float = 100.0
    """Tip-over (when no turn about the wrist's yaw leads to a direct grasp; not in the paper): a
    grasp from above turns the stone this far about the jaws' closing axis, within the wrist's
    pitch range, and releases it low over the ground, past its edge: it settles on its edge or
    its other side (physics decides; the plan goes on from wherever it rests).
    A flat stone stored upside down relative to its target has no grasp on the yaw turn's mid-plane
    that stays out of the ground (on the demo wall 3 of the first 5 planned placements)."""
    tip_from_above_deg: float = 30.0
    """Tip-over grasps approach within this of vertical (the closing axis is then nearly horizontal)."""
    settle_cell_m: float = 0.15
    """Cell of the local height field the stone settles on (the scene's ground resampled)."""
    physics: PhysicsConfig = field(default_factory=lambda: PhysicsConfig(max_time_s=5.0))
    """Physics of the settling runs (longer than a drop: a stone may tumble)."""

    def __post_init__(self) -> None:
        for name in ("surface_density_per_m2", "obstacle_spacing_m", "obstacle_radius_m", "approach_length_m",
                     "midplane_distance_m", "settle_cell_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise InputError(f"{name} must be positive, got {value!r}")
        for name in ("approach_steps", "place_candidates", "settle_orientations", "max_intermediates",
                     "max_reorientation_grasps"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise InputError(f"{name} must be a positive integer, got {value!r}")
        if not (self.target_sample_clearance_m >= 0 and -1.0 <= self.target_sample_min_normal_z <= 1.0):
            raise InputError("target_sample_clearance_m must be >= 0 and target_sample_min_normal_z in [-1, 1], got "
                             f"{self.target_sample_clearance_m!r}, {self.target_sample_min_normal_z!r}")
        if not (self.penetration_tolerance_m >= 0 and self.release_height_m >= 0):
            raise InputError("penetration_tolerance_m and release_height_m must be >= 0")
        if not (0 < self.tip_angle_deg < 180 and 0 <= self.tip_from_above_deg < 90):
            raise InputError(f"tip_angle_deg must be in (0, 180) and tip_from_above_deg in [0, 90), got "
                             f"{self.tip_angle_deg!r}, {self.tip_from_above_deg!r}")
        if not 0 < self.midplane_tolerance_deg < 90:
            raise InputError(f"midplane_tolerance_deg must be in (0, 90), got {self.midplane_tolerance_deg}")


@dataclass(frozen=True, kw_only=True, eq=False)
class PickPlaceLeg:
    """One pick and one place of a stone with the same grasp."""

    T_world_pick: np.ndarray
    """(4, 4) stone pose where it is picked."""
    T_world_place: np.ndarray
    """(4, 4) stone pose where it is released (the wall target, or the ground before a turn)."""
    pick: Grasp
    """The grasp at the pick pose."""
    place: Grasp
    """The same grasp at the place pose (the stone frame's grasp moved with the stone)."""
    T_stone_ee: np.ndarray
    """(4, 4) the grasp in the stone frame."""


@dataclass(frozen=True, kw_only=True, eq=False)
class Reorientation:
    """The turn of a stone into an intermediate pose on the ground: about the wrist's yaw (the
    paper's) or, failing that, a tip-over about the closing axis."""

    leg: PickPlaceLeg
    """Pick at the current pose, release after the yaw turn (T_world_place: the planned release)."""
    yaw_rad: float
    """Signed turn about the wrist's yaw axis (EE z) while the stone is held (0 for a tip-over)."""
    tip_rad: float = 0.0
    """Signed turn about the jaws' closing axis (EE y) of a tip-over (0 for a yaw turn)."""
    T_world_preferred_intermediate: np.ndarray
    """(4, 4) the settled pose chosen for its grasp closest to the preferred placement grasp."""
    T_world_intermediate: np.ndarray
    """(4, 4) where the stone settled after the turn and release (planned from again)."""
    preferred_place: Grasp
    """The preferred placement grasp (the best at the target, whatever the pick side)."""


@dataclass(frozen=True, kw_only=True, eq=False)
class PickPlacePlan:
    """The plan for one stone: legs to execute in order, or why there is none."""

    ok: bool
    """A feasible sequence was found."""
    reason: str
    """"" when ok, else why not."""
    legs: tuple[PickPlaceLeg, ...] = ()
    """One leg (direct) or two (a reorientation leg on the ground, then the placement)."""
    reorientation: Reorientation | None = None
    """The turn, when one was needed."""
    n_place: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    """(3,) unit approach direction at the target (the stone arrives along -n_place)."""
    place_grasps: int = 0
    """Grasps valid at the target (collision-free there and along the approach)."""
    planning_time_s: float = 0.0
    """Wall time of the planning call."""

    @property
    def needs_reorientation(self) -> bool:
        """The plan turns the stone on the ground before placing it."""
        return self.reorientation is not None

    @property
    def placement(self) -> PickPlaceLeg | None:
        """The last leg: the one that places the stone in the wall."""
        return self.legs[-1] if self.legs else None


# --- scene sampling --------------------------------------------------------------------------
def scene_obstacle_points(scene, centre_world: np.ndarray, *, radius_m: float, spacing_m: float,
                          rng: np.random.Generator, extra_points: np.ndarray | None = None) -> np.ndarray:
    """(M, 3) points on the scene's ground and placed stones within ``radius_m`` of
    ``centre_world`` (3,), about ``spacing_m`` apart, plus ``extra_points`` (M', 3) if given."""
    centre = np.asarray(centre_world, dtype=float)
    density = 1.0 / spacing_m**2
    chunks = []
    meshes = [(np.asarray(scene.ground_vertices, float), np.asarray(scene.ground_faces, np.int64))]
    for placed in scene.placed:
        meshes.append((transform_points(placed.T_world_stone, placed.stone.low_vertices),
                       np.asarray(placed.stone.low_faces, np.int64)))
    for vertices, faces in meshes:
        corners = vertices[faces]
        near = np.linalg.norm(corners.mean(axis=1) - centre, axis=1) - np.max(
            np.linalg.norm(corners - corners.mean(axis=1, keepdims=True), axis=2), axis=1) <= radius_m
        if not np.any(near):
            continue
        faces_near = faces[near]
        if not triangle_areas(vertices, faces_near).sum() > 0:
            continue
        points, _, _ = sample_surface_by_density(vertices, faces_near, density, rng=rng)
        # also the vertices: corners and edges of coarse meshes stay covered
        points = np.vstack([points, vertices[np.unique(faces_near)]])
        chunks.append(points[np.linalg.norm(points - centre, axis=1) <= radius_m])
    if extra_points is not None and len(extra_points):
        chunks.append(np.asarray(extra_points, dtype=float).reshape(-1, 3))
    return np.vstack(chunks) if chunks else np.zeros((0, 3))


def stone_grasp_target(stone, T_world_stone: np.ndarray, obstacles_world: np.ndarray, *, rng: np.random.Generator,
                       density_per_m2: float = 1200.0) -> GraspTarget:
    """A digitized stone at a pose as a `GraspTarget`: points and face normals sampled on its full
    mesh, its exact centroid (the stone frame's origin), the given obstacle points."""
    T = check_transform(T_world_stone, name="T_world_stone")
    area = float(triangle_areas(stone.vertices, stone.faces).sum())
    points, normals, _ = sample_surface(stone.vertices, stone.faces, max(200, math.ceil(density_per_m2 * area)),
                                        rng=rng)
    return GraspTarget(points_world=transform_points(T, points), normals_world=normals @ T[:3, :3].T,
                       centroid_world=T[:3, 3], obstacles_world=obstacles_world, mass_kg=stone.mass.mass_kg)


# --- the planner -----------------------------------------------------------------------------
def plan_pick_and_place(stone, T_world_current: np.ndarray, T_world_target: np.ndarray, n_place: np.ndarray,
                        scene, *, rng: np.random.Generator, heap: HeapConfig = _HEAP,
                        config: PickPlaceConfig = PickPlaceConfig(), T_world_base: np.ndarray | None = None,
                        obstacles_current: np.ndarray | None = None,
                        convex_parts: Callable | None = None) -> PickPlacePlan:
    """Grasps to pick ``stone`` at ``T_world_current`` (4, 4) and place it at ``T_world_target``
    (4, 4), arriving along -``n_place`` (3,), in ``scene``; with a reorientation on the ground
    when no grasp is valid at both ends (module docstring).

    ``T_world_base`` (4, 4): the excavator's base (slew axis) for reach checks at both ends (None:
    wrist tilt limits only). ``obstacles_current`` (M, 3): other objects near the current pose
    (inventory stones), beside the scene's ground. ``convex_parts(stone)`` gives the stone's
    convex parts for settling (default: `drystone.sim.convex.convex_parts` of its low mesh; pass
    the planner's `ConvexPartsCache`). Expected failures come back as ``ok=False`` with a reason.
    """
    start = time.perf_counter()
    T_current = check_transform(T_world_current, name="T_world_current").copy()
    T_target, n_place = _target_inputs(T_world_target, n_place, scene)
    planner = _Planner(stone, scene, rng, heap, config, T_world_base, obstacles_current)
    place = planner.place_grasps(T_target, n_place)

    def done(**kwargs) -> PickPlacePlan:
        return PickPlacePlan(n_place=n_place, place_grasps=len(place), planning_time_s=time.perf_counter() - start,
                             **kwargs)

    if not place:
        return done(ok=False, reason="no collision-free, force-closed, reachable grasp at the target pose "
                                     "and along the placement motion")
    leg = planner.direct(T_current, T_target, place)
    if leg is not None:
        return done(ok=True, reason="", legs=(leg,))

    reorientation, final = planner.reorient(T_current, T_target, place, convex_parts)
    if reorientation is None:
        reorientation, final = planner.tip_over(T_current, T_target, place, convex_parts)
    if reorientation is None:
        return done(ok=False, reason="no direct grasp valid at both ends, and no reorientation led to one "
                                     f"({planner.diagnostics})")
    return done(ok=True, reason="", legs=(reorientation.leg, final), reorientation=reorientation)


def placement_grasps(stone, T_world_target: np.ndarray, n_place: np.ndarray, scene, *, rng: np.random.Generator,
                     heap: HeapConfig = _HEAP, config: PickPlaceConfig = PickPlaceConfig(),
                     T_world_base: np.ndarray | None = None, first: bool = False) -> list[Grasp]:
    """The grasps that can place ``stone`` at ``T_world_target`` (4, 4) arriving along -``n_place``
    (3,) in ``scene``: force-closed, reachable and collision-free there and along the placement
    motion, best first, at most ``config.place_candidates``. The first step of
    `plan_pick_and_place`, without the pick end: when this is empty the placement cannot be
    executed, wherever the stone lies (a reorientation changes the pick, not the place).
    ``first``: only whether there is one, the first found (sampling stops there; on three top
    stones of the freestanding wall a check that found one took 0.4-8 s instead of 14-24 s)."""
    T_target, n_place = _target_inputs(T_world_target, n_place, scene)
    return _Planner(stone, scene, rng, heap, config, T_world_base, None).place_grasps(T_target, n_place, first=first)


def _target_inputs(T_world_target: np.ndarray, n_place: np.ndarray, scene) -> tuple[np.ndarray, np.ndarray]:
    """The checked target pose and unit approach direction; the scene checked for what planning reads."""
    T_target = check_transform(T_world_target, name="T_world_target").copy()
    n_place = np.asarray(n_place, dtype=float).reshape(-1)
    if n_place.shape != (3,) or not np.all(np.isfinite(n_place)) or not np.linalg.norm(n_place) > 0:
        raise InputError(f"n_place must be a finite non-zero (3,) vector, got {n_place!r}")
    for name in ("ground_vertices", "ground_faces", "placed"):
        if not hasattr(scene, name):
            raise InputError(f"scene must have {name!r} (a drystone.planning.scene.Scene), got {type(scene).__name__}")
    return T_target, n_place / np.linalg.norm(n_place)


class _Planner:
    """The state of one `plan_pick_and_place` call (sampled obstacles, settings)."""

    def __init__(self, stone, scene, rng, heap: HeapConfig, config: PickPlaceConfig, T_world_base, obstacles_current):
        self.stone, self.scene, self.rng, self.heap, self.config = stone, scene, rng, heap, config
        self.T_world_base = T_world_base
        self.obstacles_current = obstacles_current
        self.radius = float(np.max(np.linalg.norm(stone.vertices, axis=1)))
        self._ground_cache: dict[tuple, np.ndarray] = {}
        self.diagnostics = ""

    # obstacles ----------------------------------------------------------------------------
    def obstacles(self, centre: np.ndarray, *, placed: bool) -> np.ndarray:
        cfg = self.config
        radius = self.radius + cfg.obstacle_radius_m
        if placed:
            return scene_obstacle_points(self.scene, centre, radius_m=radius, spacing_m=cfg.obstacle_spacing_m,
                                         rng=self.rng)
        key = tuple(np.round(centre, 3))
        if key not in self._ground_cache:
            ground_only = _GroundOnly(self.scene)
            self._ground_cache[key] = scene_obstacle_points(ground_only, centre, radius_m=radius,
                                                            spacing_m=cfg.obstacle_spacing_m, rng=self.rng,
                                                            extra_points=self.obstacles_current)
        return self._ground_cache[key]

    def target_at(self, T_world_stone: np.ndarray, obstacles: np.ndarray) -> GraspTarget:
        return stone_grasp_target(self.stone, T_world_stone, obstacles, rng=self.rng,
                                  density_per_m2=self.config.surface_density_per_m2)

    def check_at(self, T_world_stone: np.ndarray, T_stone_ee: np.ndarray, opening_m: float,
                 target: GraspTarget) -> Grasp | None:
        check = evaluate_grasp(T_world_stone @ T_stone_ee, opening_m, target, gripper=self.heap.gripper,
                               config=self.config.grasp, arm=self.heap.arm, T_world_base=self.T_world_base)
        return check.grasp

    # the target end -----------------------------------------------------------------------
    def place_grasps(self, T_target: np.ndarray, n_place: np.ndarray, *, first: bool = False) -> list[Grasp]:
        cfg = self.config
        obstacles = self.obstacles(T_target[:3, 3], placed=True)
        target = self.target_at(T_target, obstacles)
        exposed = target.normals_world[:, 2] >= cfg.target_sample_min_normal_z
        if len(obstacles):
            distance, _ = cKDTree(obstacles).query(target.points_world, distance_upper_bound=cfg.target_sample_clearance_m)
            exposed &= distance >= cfg.target_sample_clearance_m
        if not np.any(exposed):
            self.target_grasps = target
            return []
        accept = (lambda grasp: self.approach_free(grasp, T_target, n_place, obstacles)) if first else None
        found = sample_grasps(target, rng=self.rng, gripper=self.heap.gripper, config=cfg.grasp, arm=self.heap.arm,
                              T_world_base=self.T_world_base, candidates=np.flatnonzero(exposed), stay_at_candidates=False,
                              accept=accept)
        if first:
            self.target_grasps = target
            return list(found.grasps)
        kept = []
        for grasp in found.grasps:
            if self.approach_free(grasp, T_target, n_place, obstacles):
                kept.append(grasp)
                if len(kept) >= self.config.place_candidates:
                    break
        self.target_grasps = target
        return kept

    def approach_free(self, grasp: Grasp, T_target: np.ndarray, n_place: np.ndarray, obstacles: np.ndarray) -> bool:
        """The stone and the closed gripper stay clear along the last approach_length_m."""
        cfg = self.config
        if len(obstacles) == 0:
            return True
        gripper = self.heap.gripper
        closed = max(grasp.width_m, gripper.min_opening_m)
        margin = cfg.grasp.collision_margin_m
        ee_radius = math.hypot(0.5 * closed + gripper.jaw_thickness_m, 0.5 * gripper.jaw_height_m + gripper.palm_height_m,
                               0.5 * max(gripper.jaw_width_m, gripper.palm_width_m)) + margin
        length = cfg.approach_length_m
        # only points near the swept segments of the EE origin and the stone centre can be hit
        ee_near = obstacles[_segment_distance(obstacles, grasp.T_world_ee[:3, 3], n_place, length) <= ee_radius]
        stone_near = obstacles[_segment_distance(obstacles, T_target[:3, 3], n_place, length) <= self.radius]
        # The target pose is the planner's: where it already touches (or, by the registration's
        # and the fields' errors, slightly penetrates) the ground or a neighbour, the stone settles;
        # on the way in, no point may lie deeper in it than it does at the end, by the tolerance.
        allowed = None
        if len(stone_near):
            at_target, _ = self.stone.distance_field.sample((stone_near - T_target[:3, 3]) @ T_target[:3, :3])
            allowed = np.minimum(at_target, 0.0) - cfg.penetration_tolerance_m
        for s in np.linspace(0.0, length, cfg.approach_steps + 1)[1:]:
            offset = s * n_place
            if len(ee_near):
                local = (ee_near - grasp.T_world_ee[:3, 3] - offset) @ grasp.T_world_ee[:3, :3]
                if np.any(points_in_gripper(local, gripper, closed, margin_m=margin)):
                    return False
            if allowed is not None:
                in_stone = (stone_near - T_target[:3, 3] - offset) @ T_target[:3, :3]
                distance, _ = self.stone.distance_field.sample(in_stone)
                if np.any(distance < allowed):
                    return False
        return True

    # direct -------------------------------------------------------------------------------
    def direct(self, T_pick: np.ndarray, T_place: np.ndarray, place: list[Grasp],
               *, ground_place: bool = False) -> PickPlaceLeg | None:
        """The cheapest grasp of ``place`` (valid at T_place) that is also valid at T_pick."""
        target_pick = self.target_at(T_pick, self.obstacles(T_pick[:3, 3], placed=False))
        best, best_cost = None, math.inf
        T_place_inv = invert_transform(T_place)
        for grasp in place:
            T_stone_ee = T_place_inv @ grasp.T_world_ee
            pick = self.check_at(T_pick, T_stone_ee, grasp.opening_m, target_pick)
            if pick is not None and pick.cost + grasp.cost < best_cost:
                best_cost = pick.cost + grasp.cost
                best = PickPlaceLeg(T_world_pick=T_pick, T_world_place=T_place, pick=pick, place=grasp,
                                    T_stone_ee=T_stone_ee)
        return best

    # reorientation ------------------------------------------------------------------------
    def reorient(self, T_current, T_target, place: list[Grasp], convex_parts):
        cfg = self.config
        preferred = place[0]
        T_stone_preferred = invert_transform(T_target) @ preferred.T_world_ee
        parts = convex_parts(self.stone) if convex_parts is not None else _default_parts(self.stone)
        ground = self.obstacles(T_current[:3, 3], placed=False)
        with PhysicsWorld.from_height_field(self.local_ground(T_current[:3, 3]), [], config=cfg.physics) as world:
            settled = self.settled_poses(world, parts, T_current, T_target, ground)
            ranked = []
            for T_settled in settled:
                target = self.target_at(T_settled, ground)
                distances = []
                for grasp in place:
                    T_stone_ee = invert_transform(T_target) @ grasp.T_world_ee
                    if self.check_at(T_settled, T_stone_ee, grasp.opening_m, target) is not None:
                        distances.append(grasp_distance(T_stone_ee, T_stone_preferred, length_m=max(self.radius, 0.1)))
                if distances:
                    ranked.append((min(distances), T_settled))
            ranked.sort(key=lambda item: item[0])
            self.diagnostics = (f"{len(settled)} settled poses, {len(ranked)} with a placement grasp valid there; "
                                "reorientation grasps on the mid-plane tried: ")
            if not ranked:
                return None, None
            target_current = self.target_at(T_current, ground)
            for _, T_settled in ranked[: cfg.max_intermediates]:
                result = self.turn_into(world, parts, T_current, T_settled, T_target, target_current, place, preferred)
                if result is not None:
                    return result
        return None, None

    def local_ground(self, centre: np.ndarray) -> HeightField:
        """The ground within a few stone sizes of ``centre`` as a height field of settle_cell_m
        cells (a fine grid ground, such as 5 cm, let a resting box spin in MuJoCo 4.0.1)."""
        vertices = np.asarray(self.scene.ground_vertices, dtype=float)
        faces = np.asarray(self.scene.ground_faces, dtype=np.int64)
        reach = 3 * self.radius + 1.0
        near = np.all(np.abs(vertices[faces][:, :, :2].mean(axis=1) - centre[:2]) <= reach, axis=1)
        if np.count_nonzero(near) < 2:
            raise InputError(f"the scene's ground does not extend under the stone's current position {centre[:2]}")
        return HeightField.from_mesh(vertices, faces[near], cell_m=self.config.settle_cell_m)

    def settled_poses(self, world, parts, T_current, T_target, ground) -> list[np.ndarray]:
        """Poses the stone settles in on the ground near its current position, from the target's
        orientation and random ones."""
        cfg = self.config
        rotations = [T_target[:3, :3]] + [random_rotation(self.rng) for _ in range(cfg.settle_orientations - 1)]
        poses = []
        for R in rotations:
            T = self.lowered(make_transform(R, T_current[:3, 3]), ground)
            body = RigidBody.from_stone(self.stone, T, convex_parts=parts)
            result = world.settle([body])
            T_final = result.T_world_body_final[0]
            if result.reason in ("rested", "time_limit") and T_final[2, 3] > T_current[2, 3] - 2 * self.radius:
                poses.append(T_final)
        return poses

    def lowered(self, T: np.ndarray, ground: np.ndarray) -> np.ndarray:
        """``T`` moved vertically so that the stone's lowest point is release_height_m above the
        highest ground point under it."""
        vertices = transform_points(T, self.stone.low_vertices)
        lowest = float(vertices[:, 2].min())
        under = ground[np.linalg.norm(ground[:, :2] - T[:3, 3][:2], axis=1) <= self.radius] if len(ground) else ground
        ground_z = float(under[:, 2].max()) if len(under) else lowest - self.config.release_height_m
        T = T.copy()
        T[2, 3] += ground_z + self.config.release_height_m - lowest
        return T

    def turn_into(self, world, parts, T_current, T_settled, T_target, target_current, place, preferred):
        cfg = self.config
        m = T_current[:3, :3] @ (T_settled[:3, :3].T @ _UP)  # the intermediate pose's up, current stone
        midplane_normal = _UP - m
        if np.linalg.norm(midplane_normal) < 1e-6:
            return None  # already the right side up: no turn makes a difference
        scale = np.linalg.norm(midplane_normal)
        # Signed distances to the ground plane (z = lowest point) and to the projected ground plane
        # (support plane of the intermediate pose, normal -m) are equal on the mid-plane.
        vertices = transform_points(T_current, self.stone.low_vertices)
        offset = (float(vertices[:, 2].min()) - float((vertices @ m).min())) / scale
        midplane_normal = midplane_normal / scale
        tolerance = math.sin(math.radians(cfg.midplane_tolerance_deg))
        points, normals = target_current.points_world, target_current.normals_world
        on_plane = ((np.abs(points @ midplane_normal - offset) <= cfg.midplane_distance_m)
                    & (np.abs(normals @ midplane_normal) <= tolerance))
        if not np.any(on_plane):
            self.diagnostics += "[no points on the mid-plane] "
            return None
        found = sample_grasps(target_current, rng=self.rng, gripper=self.heap.gripper, config=cfg.grasp,
                              arm=self.heap.arm, T_world_base=self.T_world_base, candidates=np.flatnonzero(on_plane))
        grasps = found.grasps
        rejected = ", ".join(f"{k} {v}" for k, v in found.rejected.items() if v)
        self.diagnostics += f"[{np.count_nonzero(on_plane)} points, {len(grasps)} grasps ({rejected})"
        ground = self.obstacles(T_current[:3, 3], placed=False)
        tried = 0
        for grasp in grasps:
            axis = grasp.T_world_ee[:3, 2]
            if abs(axis @ midplane_normal) > tolerance:
                continue
            yaw = _turn_angle(axis, m, _UP)
            R_turn = rotation_about_axis(axis, yaw)
            pivot = grasp.T_world_ee[:3, 3]
            T_turn = make_transform(R_turn, pivot - R_turn @ pivot)
            T_release = self.lowered(T_turn @ T_current, ground)
            T_move = T_release @ invert_transform(T_current)
            release = self.check_at(T_release, invert_transform(T_current) @ grasp.T_world_ee, grasp.opening_m,
                                    self.target_at(T_release, ground))
            if release is None:
                continue
            tried += 1
            self.diagnostics += ", one released"
            result = world.settle([RigidBody.from_stone(self.stone, T_release, convex_parts=parts)])
            T_intermediate = result.T_world_body_final[0]
            final = self.direct(T_intermediate, T_target, place)
            if final is not None:
                leg = PickPlaceLeg(T_world_pick=T_current, T_world_place=T_release, pick=grasp,
                                   place=grasp.moved(T_move), T_stone_ee=invert_transform(T_current) @ grasp.T_world_ee)
                return Reorientation(leg=leg, yaw_rad=yaw, T_world_preferred_intermediate=T_settled,
                                     T_world_intermediate=T_intermediate, preferred_place=preferred), final
            if tried >= cfg.max_reorientation_grasps:
                break
        self.diagnostics += "] "
        return None


    def gripper_lift(self, T_world_ee: np.ndarray, opening_m: float, ground: np.ndarray) -> float:
        """How far the gripper at ``T_world_ee`` must rise for its boxes to clear the ground points
        under them by the collision margin (a tipped gripper's palm dips toward the ground; the
        stone is then released a little higher)."""
        centres, half = gripper_boxes(self.heap.gripper, opening_m)
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
        corners = (centres[:, None, :] + signs[None] * half[:, None, :]).reshape(-1, 3)
        corners = transform_points(T_world_ee, corners)
        if not len(ground):
            return 0.0
        lower, upper = corners[:, :2].min(axis=0), corners[:, :2].max(axis=0)
        under = ground[np.all((ground[:, :2] >= lower) & (ground[:, :2] <= upper), axis=1)]
        if not len(under):
            return 0.0
        return max(0.0, float(under[:, 2].max()) + 1.5 * self.config.grasp.collision_margin_m - float(corners[:, 2].min()))

    def tip_over(self, T_current, T_target, place: list[Grasp], convex_parts):
        """A grasp from above turns the stone by ``tip_angle_deg`` about the closing axis and
        releases it low over the ground; physics settles it; a direct grasp from there to the
        target makes the plan (config docstring)."""
        cfg = self.config
        parts = convex_parts(self.stone) if convex_parts is not None else _default_parts(self.stone)
        ground = self.obstacles(T_current[:3, 3], placed=False)
        target_current = self.target_at(T_current, ground)
        found = sample_grasps(target_current, rng=self.rng, gripper=self.heap.gripper, config=cfg.grasp,
                              arm=self.heap.arm, T_world_base=self.T_world_base)
        from_above = math.cos(math.radians(cfg.tip_from_above_deg))
        grasps = [g for g in found.grasps if g.T_world_ee[2, 2] >= from_above]
        self.diagnostics += f"tip-over: {len(grasps)} grasps from above"
        tried = 0
        with PhysicsWorld.from_height_field(self.local_ground(T_current[:3, 3]), [], config=cfg.physics) as world:
            for grasp in grasps:
                for sign in (1.0, -1.0):
                    angle = sign * math.radians(cfg.tip_angle_deg)
                    R_turn = rotation_about_axis(grasp.T_world_ee[:3, 1], angle)
                    pivot = grasp.T_world_ee[:3, 3]
                    T_release = self.lowered(make_transform(R_turn, pivot - R_turn @ pivot) @ T_current, ground)
                    T_stone_ee = invert_transform(T_current) @ grasp.T_world_ee
                    T_release[2, 3] += self.gripper_lift(T_release @ T_stone_ee, grasp.opening_m, ground)
                    if self.check_at(T_release, T_stone_ee, grasp.opening_m, self.target_at(T_release, ground)) is None:
                        continue
                    tried += 1
                    result = world.settle([RigidBody.from_stone(self.stone, T_release, convex_parts=parts)])
                    T_intermediate = result.T_world_body_final[0]
                    final = self.direct(T_intermediate, T_target, place)
                    if final is not None:
                        leg = PickPlaceLeg(T_world_pick=T_current, T_world_place=T_release, pick=grasp,
                                           place=grasp.moved(T_release @ invert_transform(T_current)),
                                           T_stone_ee=T_stone_ee)
                        return Reorientation(leg=leg, yaw_rad=0.0, tip_rad=angle, T_world_preferred_intermediate=T_intermediate,
                                             T_world_intermediate=T_intermediate, preferred_place=place[0]), final
                    if tried >= cfg.max_reorientation_grasps:
                        break
                if tried >= cfg.max_reorientation_grasps:
                    break
        self.diagnostics += f", {tried} released, none led to a direct grasp"
        return None, None


class _GroundOnly:
    """A scene's ground without its placed stones (the stone's current pose is off the wall)."""

    def __init__(self, scene) -> None:
        self.ground_vertices = scene.ground_vertices
        self.ground_faces = scene.ground_faces
        self.placed = ()


def _segment_distance(points: np.ndarray, start: np.ndarray, direction: np.ndarray, length: float) -> np.ndarray:
    """(N,) distances of points (N, 3) from the segment start + [0, length] * direction (unit)."""
    along = np.clip((points - start) @ direction, 0.0, length)
    return np.linalg.norm(points - start - along[:, None] * direction, axis=1)


def _turn_angle(axis: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Signed angle about ``axis`` that brings ``a``'s component normal to it onto ``b``'s."""
    axis = axis / np.linalg.norm(axis)
    a_perp = a - (a @ axis) * axis
    b_perp = b - (b @ axis) * axis
    if np.linalg.norm(a_perp) < 1e-9 or np.linalg.norm(b_perp) < 1e-9:
        return 0.0
    return float(math.atan2(np.cross(a_perp, b_perp) @ axis, a_perp @ b_perp))


def _default_parts(stone) -> tuple[np.ndarray, ...]:
    from drystone.sim.convex import convex_parts

    return convex_parts(stone.low_vertices, stone.low_faces)


__all__ = ["PickPlaceConfig", "PickPlaceLeg", "PickPlacePlan", "Reorientation", "placement_grasps", "plan_pick_and_place",
           "scene_obstacle_points", "stone_grasp_target"]
