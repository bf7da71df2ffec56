"""Grasp hypotheses on a stone's points: sampling, collision, force closure and ranking.

Paper, "Grasp planning": "We generated grasp hypotheses for a two-finger gripper model by sampling
surface points on the point cloud representation of the object instance. For each sample point,
a local reference frame was assigned with its x axis pointing along the normal and its z axis in
the direction of minimal curvature. A convex polyhedral gripper collision model was aligned with
the reference frame and moved along the normal direction with several opening angles until the
palm or jaws were in contact with the sampling point cloud." Valid grasps are "collision-free and
have contact wrenches that span the object's centroid (force closure)", "further ranked by a
task-specific heuristic cost".

Here, per sample point s with outward normal n and minimal-curvature axis a (the eigenvector of
the smallest eigenvalue of the neighbouring normals' scatter, GPD's frame), the gripper's EE frame
(`drystone.grasping.gripper`) gets z = n (it approaches along -n), its jaw width x along a and
the closing axis y = z cross x; `GraspConfig.rotations` turns x and y about n as well. The frame
then slides along its x axis until the pads' middle lies on the (estimated) centroid
(``centre_on_centroid``): the closing line passes through it and the stone is not pinched by the
pads' corners. For each opening the gripper descends along -n from far away until its palm or a jaw first comes within
``collision_margin_m`` of a point of the object or the obstacles: the descent is one maximum over
the points under the boxes' footprints, no stepping. It is then moved along its closing axis so
that both jaws are equally far from the object and touch it at the same time (an asymmetric
closure shoves the stone before the second jaw arrives, one of the paper's failure causes).

Validity (`evaluate_grasp`), in this order, each failure counted under its name in
`GraspSet.rejected`: ``collision`` (an obstacle point within the margin of a box, or between
the jaws where they close), ``no_contact`` (too few object points between the jaws, or a closed
width outside the opening range), ``not_antipodal`` (the two-finger condition of Nguyen 1988:
no contact on a jaw whose surface normal lies within the friction cone of that jaw's closing
direction, or the line between the two jaws' contacts, the centres of their patches, outside the
friction cone about either patch's mean normal; it rejects pinches across an edge or a wedge,
and jaws that touch a slope at different heights: there the squeeze alone slides the stone in
the hand until its contacts line up), ``no_force_closure`` (the friction cone wrenches of the
antipodal contacts about the centroid do not positively span R^6), ``cannot_hold`` (with a
known or estimated mass: `grip_utilisation` of the weight times ``hold_safety_factor`` above 1
in some gravity direction of the hold and the scan, `scan_gravity_ee`; force closure says a
grasp can resist every wrench, not that the squeeze suffices) and ``unreachable``
(`drystone.grasping.gripper.reach`).

Contact model of force closure: a point contact with Coulomb friction at each object point on a
jaw's contact patch, its normal the object's surface normal there (the cloud's normal), the
friction cone linearised by ``friction_cone_edges`` edges. Force closure: the wrenches
w = (f, (p - c) x f / L) (c the centroid, L the grasp's size) positively span R^6, tested as rank
6 plus each of the twelve unit wrenches +-e_i being a non-negative combination of W's columns
(NNLS, 12 x ~0.05 ms instead of a linear program's ~8 ms); `Grasp.closure_margin` is the
smallest 1 / sum(lam) over them.

Contact model of the hold: a rigid pad on a rigid stone touches it at one place per jaw, not
over its whole patch: one soft-finger contact at each patch's centre, with the patch's mean
normal and the torsional friction of a disc of radius ``holding_radius_m`` (`grip_utilisation`).
Through the lift, the tilt and the spin of the scan the weight turns in the hand; the squeeze's
slide along a tilted contact, the weight's share, the couple that carries the weight's moment
across the contact line and the twist about that line must all stay within each contact's
elliptic limit surface. Why: the slips in the hand of the grasping benchmark (seed 11, 8 of 35
executed grasps) came from jaws touching a slope at a pad's lower edge, the contact line 33-44
degrees from the patch normal (the cone's half angle is 31: the squeeze slid the stone until its
contacts lined up), and from stones of 1.2-1.8 t twisting about the contact line; the closing
axis and the single points within the cone, tested before, saw neither.

Ranking (the "task-specific heuristic cost", lower is better), each term in [0, 1] times its
weight in `GraspConfig`: ``centring`` (distance from the centroid to the closing line through the
contact patches' centre, over the stone's half size: off-centre grasps twist in the jaws),
``holding`` (the utilisation that ``cannot_hold`` tests: in [0, 1] for valid grasps, how much of
the friction the hold takes in its worst orientation; 0 when the mass is unknown),
``contact_area`` (1 - the smaller jaw's contact patch area over a quarter of the pad area),
``from_above`` ((1 - z_ee . up) / 2: the arm works best from above), ``clearance`` (1 - the
distance of the obstacles from the gripper over ``clearance_reference_m``) and ``wrist_effort``
(horizontal offset of the centroid from the wrist point over wrist offset plus the stone's half
size: the gravity torque the wrist must hold).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numba
import numpy as np
from scipy.optimize import nnls
from scipy.spatial import ConvexHull, QhullError, cKDTree

from drystone.errors import EmptyInputError, InputError
from drystone.geometry.transforms import check_transform, rotation_angle
from drystone.grasping.gripper import (
    ArmConfig,
    GripperConfig,
    gripper_boxes,
    gripper_clearance,
    reach,
)

REJECTIONS = ("collision", "no_contact", "not_antipodal", "no_force_closure", "cannot_hold", "unreachable")
"""Names under which `sample_grasps` counts rejected hypotheses, in the order they are tested."""
COST_TERMS = ("centring", "holding", "contact_area", "from_above", "clearance", "wrist_effort")
"""The terms of the ranking cost (module docstring)."""
_UP = np.array([0.0, 0.0, 1.0])
GRAVITY_M_S2 = 9.81
_GRIPPER = GripperConfig()


@dataclass(frozen=True, kw_only=True)
class GraspConfig:
    """Settings of grasp sampling, validity and ranking; the paper gives no values, these were
    chosen here (see `benchmarks/grasping.py` for what they achieve in simulation)."""

    sample_count: int = 120
    """Surface points sampled per planning call."""
    rotations: int = 4
    """Orientations of the jaws about the normal per sample point, spread over 180 degrees
    (the gripper is symmetric under a half turn)."""
    neighbours: int = 20
    """Nearest points whose normals give a sample's minimal-curvature axis."""
    collision_margin_m: float = 0.02
    """Clearance kept between the open gripper and every point: execution error of the arm."""
    contact_tolerance_m: float = 0.02
    """Object points within this of the innermost point on a jaw's side form that jaw's patch."""
    min_patch_points: int = 2
    """Fewest object points between the jaws on each side for a contact at all."""
    max_contacts_per_jaw: int = 8
    """Contacts kept per jaw for the force closure test (farthest point subsampling of the patch)."""
    friction_cone_edges: int = 6
    """Edges of the linearised friction cone at each contact."""
    weight_centring: float = 3.0
    """Weight of the ``centring`` cost term."""
    weight_holding: float = 6.0
    """Weight of the ``holding`` cost term (raised from 3: in simulation the gravity torque about
    the closing axis predicted a slip in the hand better than any other term; the term is now the
    whole grip's utilisation, of which that torque is a part)."""
    holding_radius_m: float = 0.05
    """Radius r of each jaw's contact: its torsional friction is (2/3) mu r times its normal force
    (Coulomb friction under uniform pressure on a disc; the simulation's torsional friction,
    `drystone.sim.grasp_sim.SimGripper.torsional_friction_m`, is the same 2/3 mu r). A fixed
    radius, not the patch's extent: two rigid bodies press on a few asperities, not uniformly."""
    hold_safety_factor: float = 1.0
    """``cannot_hold``: the weight times this must stay within the friction of the two contacts
    (`grip_utilisation` <= 1) at the grasp pose and through the scan (tilted by ``scan_tilt_deg``,
    spun a whole turn); only when the mass is known or estimated. The estimate is already high
    (the solid under a partial view down to the ground: +10 to +44 % on the benchmark's stones)
    and the contact is a point's, not the patch's. Measured (`benchmarks/grasping.py`, seed 11,
    26 stones): 2 and 1.5 left the heaviest elongated stones (1.5-1.8 t) without any grasp (3
    and 1 stones), 1 planned every stone, 96 % held at the first attempt."""
    scan_tilt_deg: float = 40.0
    """Tilt of the EE z axis from vertical while the stone spins for its scan (paper, "Scanning";
    `drystone.sim.grasp_sim.GraspSimConfig.tilt_deg`)."""
    hidden_ground_spacing_m: float = 0.05
    """`plan_segment_grasps`: the ground the sensors did not see around the segment (shadowed by
    the stone, within the gripper's reach of it) is filled in at the ground height with points
    this far apart, so that no jaw is planned into it; 0 turns the fill off."""
    centre_on_centroid: bool = True
    """Slide each hypothesis along the jaw width (EE x) so that the pads centre on the centroid
    before the descent: the closing line then passes through it and the pads' middle, not their
    corners, touches the stone (not when `sample_grasps` is given ``candidates``)."""
    weight_contact_area: float = 0.5
    """Weight of the ``contact_area`` cost term."""
    weight_from_above: float = 0.5
    """Weight of the ``from_above`` cost term."""
    weight_clearance: float = 0.3
    """Weight of the ``clearance`` cost term."""
    weight_wrist_effort: float = 0.3
    """Weight of the ``wrist_effort`` cost term."""
    clearance_reference_m: float = 0.3
    """Obstacles farther than this from the gripper cost nothing."""

    def __post_init__(self) -> None:
        for name in ("sample_count", "rotations", "neighbours", "min_patch_points", "max_contacts_per_jaw"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise InputError(f"{name} must be a positive integer, got {value!r}")
        if not (isinstance(self.friction_cone_edges, int) and self.friction_cone_edges >= 3):
            raise InputError(f"friction_cone_edges must be an integer >= 3, got {self.friction_cone_edges!r}")
        for name in ("collision_margin_m", "contact_tolerance_m", "hidden_ground_spacing_m", "weight_centring", "weight_holding", "weight_contact_area",
                     "weight_from_above", "weight_clearance", "weight_wrist_effort"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise InputError(f"{name} must be >= 0, got {value!r}")
        if not (math.isfinite(self.hold_safety_factor) and self.hold_safety_factor > 0):
            raise InputError(f"hold_safety_factor must be positive, got {self.hold_safety_factor!r}")
        if not 0 <= self.scan_tilt_deg < 90:
            raise InputError(f"scan_tilt_deg must be in [0, 90), got {self.scan_tilt_deg!r}")
        if not (self.clearance_reference_m > 0 and self.holding_radius_m > 0):
            raise InputError(f"clearance_reference_m and holding_radius_m must be positive, got "
                             f"{self.clearance_reference_m}, {self.holding_radius_m}")

    def weights(self) -> dict[str, float]:
        """Weight of each of COST_TERMS."""
        return {name: getattr(self, f"weight_{name}") for name in COST_TERMS}


@dataclass(frozen=True, kw_only=True, eq=False)
class Grasp:
    """One valid grasp: where the gripper goes, how wide it opens and where it touches."""

    T_world_ee: np.ndarray
    """(4, 4) EE pose at the end of the approach, jaws open (gripper module docstring)."""
    opening_m: float
    """Jaw opening on the approach (inner faces apart)."""
    width_m: float
    """Distance between the jaws once closed on the object (its width between the patches)."""
    contacts_world: np.ndarray
    """(K, 3) metres, world frame: the contact points used for force closure."""
    normals_world: np.ndarray
    """(K, 3) outward unit surface normals of the object at the contacts."""
    contact_jaw: np.ndarray
    """(K,) int8: 0 for the jaw at -y, 1 for the jaw at +y."""
    closure_margin: float
    """Force closure margin (`force_closure`), > 0: larger is farther from losing it."""
    cost: float
    """Weighted ranking cost; lower is better."""
    cost_terms: dict = field(default_factory=dict)
    """Each of COST_TERMS, unweighted, in [0, 1]."""

    def __post_init__(self) -> None:
        T = check_transform(self.T_world_ee, name="T_world_ee").copy()
        T.flags.writeable = False
        object.__setattr__(self, "T_world_ee", T)
        for name in ("contacts_world", "normals_world"):
            array = np.array(getattr(self, name), dtype=float).reshape(-1, 3)
            array.flags.writeable = False
            object.__setattr__(self, name, array)
        jaw = np.array(self.contact_jaw, dtype=np.int8).reshape(-1)
        if jaw.shape != (len(self.contacts_world),):
            raise ValueError(f"contact_jaw must be ({len(self.contacts_world)},), got {jaw.shape}")
        jaw.flags.writeable = False
        object.__setattr__(self, "contact_jaw", jaw)

    def moved(self, T_new_old: np.ndarray) -> Grasp:
        """The same grasp on the object moved rigidly by ``T_new_old`` (world to world)."""
        R, t = T_new_old[:3, :3], T_new_old[:3, 3]
        return Grasp(T_world_ee=T_new_old @ self.T_world_ee, opening_m=self.opening_m, width_m=self.width_m,
                     contacts_world=self.contacts_world @ R.T + t, normals_world=self.normals_world @ R.T,
                     contact_jaw=self.contact_jaw, closure_margin=self.closure_margin, cost=self.cost,
                     cost_terms=dict(self.cost_terms))


@dataclass(frozen=True, kw_only=True, eq=False)
class GraspCheck:
    """The verdict on one grasp hypothesis."""

    ok: bool
    """Collision-free, in contact, antipodal, force-closed and reachable."""
    reason: str
    """"" when ok, else one of REJECTIONS."""
    grasp: Grasp | None
    """The grasp when ok (None otherwise)."""


@dataclass(frozen=True, kw_only=True, eq=False)
class GraspSet:
    """Every valid grasp found by one planning call, best first, with what was rejected and why."""

    grasps: tuple[Grasp, ...]
    """Valid grasps sorted by cost (best first); empty when none was found."""
    hypotheses: int
    """Hypotheses evaluated (sample points x rotations x openings)."""
    rejected: dict
    """Count per reason of REJECTIONS."""
    planning_time_s: float
    """Wall time of the call."""

    @property
    def ok(self) -> bool:
        """At least one valid grasp."""
        return bool(self.grasps)

    @property
    def best(self) -> Grasp | None:
        """The lowest-cost grasp, or None."""
        return self.grasps[0] if self.grasps else None


@dataclass(frozen=True, kw_only=True, eq=False)
class GraspTarget:
    """What grasps are planned on: the object's points and normals, its centroid and the rest."""

    points_world: np.ndarray
    """(N, 3) metres, world frame: the object's surface points (a segmented view or a mesh sample)."""
    normals_world: np.ndarray
    """(N, 3) outward unit normals at the points."""
    centroid_world: np.ndarray
    """(3,) the object's centroid (estimated from a partial view, exact after digitization)."""
    obstacles_world: np.ndarray
    """(M, 3) points of everything else near the object: ground, other stones (may be empty)."""
    mass_kg: float | None = None
    """Mass if known (exact after digitization, `estimate_mass_kg` before): weighs the ``holding``
    cost term; None leaves it out."""

    def __post_init__(self) -> None:
        points = _points(self.points_world, "points_world")
        if len(points) < 4:
            raise EmptyInputError(f"points_world must hold at least 4 points, got {len(points)}")
        normals = _points(self.normals_world, "normals_world")
        if normals.shape != points.shape:
            raise InputError(f"normals_world must be {points.shape} like points_world, got {normals.shape}")
        norms = np.linalg.norm(normals, axis=1, keepdims=True)
        if not np.all(norms > 0):
            raise InputError("normals_world must be non-zero")
        centroid = np.asarray(self.centroid_world, dtype=float).reshape(-1)
        if centroid.shape != (3,) or not np.all(np.isfinite(centroid)):
            raise InputError(f"centroid_world must be a finite (3,) point, got {self.centroid_world!r}")
        obstacles = _points(self.obstacles_world, "obstacles_world")
        for name, array in (("points_world", points), ("normals_world", normals / norms),
                            ("centroid_world", centroid), ("obstacles_world", obstacles)):
            array.flags.writeable = False
            object.__setattr__(self, name, array)

    @property
    def half_size_m(self) -> float:
        """Half the largest extent of the points: the scale of the cost terms."""
        return 0.5 * float(np.max(np.ptp(self.points_world, axis=0)))


def _points(array, name: str) -> np.ndarray:
    array = np.array(array, dtype=float)
    if array.size == 0:
        return np.zeros((0, 3))
    if array.ndim != 2 or array.shape[1] != 3:
        raise InputError(f"{name} must be (N, 3), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise InputError(f"{name} must be finite")
    return array


# --- partial views ---------------------------------------------------------------------------
def estimate_normals(points: np.ndarray, *, viewpoint: np.ndarray | None = None, interior: np.ndarray | None = None,
                     neighbours: int = 16) -> np.ndarray:
    """(N, 3) unit normals of a cloud (N, 3) by local PCA, oriented toward ``viewpoint`` (3,) (the
    one sensor that saw all the points), or away from ``interior`` (3,) (a point inside the object:
    a cloud seen from several sides, where no single sensor saw every point), or, with neither,
    away from the cloud's mean."""
    points = _points(points, "points")
    if len(points) < 3:
        raise EmptyInputError(f"points must hold at least 3 points, got {len(points)}")
    if viewpoint is not None and interior is not None:
        raise InputError("give viewpoint or interior, not both")
    k = min(neighbours, len(points))
    _, index = cKDTree(points).query(points, k=k)
    local = points[index] - points[index].mean(axis=1, keepdims=True)
    _, vectors = np.linalg.eigh(np.einsum("nki,nkj->nij", local, local))
    normals = vectors[:, :, 0]
    if viewpoint is not None:
        reference = np.asarray(viewpoint, dtype=float) - points
    else:
        reference = points - (np.asarray(interior, dtype=float) if interior is not None else points.mean(axis=0))
    flip = np.einsum("ij,ij->i", normals, reference) < 0
    normals[flip] *= -1
    return normals


def estimate_centroid(points: np.ndarray, *, ground_z_m: float | None = None) -> np.ndarray:
    """The centroid of a stone seen from one side (before its in-hand scan), (3,) metres.

    A stone lying on the ground hides its underside down to the ground. With ``ground_z_m``, the
    estimate is the solid under the visible points: (x, y) the centroid of the convex hull of the
    points and their projections onto the ground (the mean of the points leans toward the sides
    the sensors saw densely), z midway between the ground and the top of the points (a body
    symmetric about its mid-height). Without it, the points' mean.
    """
    points = _points(points, "points")
    if len(points) == 0:
        raise EmptyInputError("points must not be empty")
    centroid = points.mean(axis=0)
    if ground_z_m is None:
        return centroid
    volume, solid_centroid = _solid_under(points, float(ground_z_m))
    if volume > 0:
        centroid[:2] = solid_centroid[:2]
    centroid[2] = 0.5 * (float(ground_z_m) + float(points[:, 2].max()))
    return centroid


def estimate_mass_kg(points: np.ndarray, *, ground_z_m: float, density_kg_m3: float = 2700.0) -> float:
    """Mass of the solid under a partial view down to the ground (`estimate_centroid`) at
    ``density_kg_m3`` (gneiss); an overestimate for stones that bulge over their footprint."""
    volume, _ = _solid_under(_points(points, "points"), float(ground_z_m))
    return density_kg_m3 * volume


def _solid_under(points: np.ndarray, ground_z_m: float) -> tuple[float, np.ndarray]:
    """Volume and centroid of the convex hull of ``points`` and their ground projections."""
    ground = points.copy()
    ground[:, 2] = ground_z_m
    solid = np.vstack([points, ground])
    try:
        hull = ConvexHull(solid)
    except QhullError:  # flat or too few points
        return 0.0, points.mean(axis=0)
    simplices = solid[hull.simplices]
    apex = solid[hull.vertices].mean(axis=0)
    volumes = np.abs(np.einsum("ij,ij->i", simplices[:, 0] - apex,
                               np.cross(simplices[:, 1] - apex, simplices[:, 2] - apex))) / 6.0
    total = float(volumes.sum())
    if not total > 0:
        return 0.0, points.mean(axis=0)
    centres = (simplices.sum(axis=1) + apex) / 4.0
    return total, (volumes[:, None] * centres).sum(axis=0) / total


# --- force closure ---------------------------------------------------------------------------
def force_closure(contacts: np.ndarray, normals: np.ndarray, centroid: np.ndarray, *, friction_coefficient: float,
                  cone_edges: int = 6, length_m: float | None = None) -> float:
    """Force closure of point contacts with Coulomb friction about ``centroid``.

    contacts: (K, 3) metres; normals: (K, 3) outward unit surface normals (the jaw pushes along
    -normal, within the friction cone of half-angle atan(friction_coefficient)); centroid (3,).
    Returns 0 when the cone edge wrenches do not positively span R^6, else a margin > 0: the
    smallest, over the twelve unit wrenches +-e_i, of 1 / sum(lam) for the non-negative
    combination lam of the (unit-normal-force) edge wrenches that makes it (module docstring).
    """
    contacts = np.asarray(contacts, dtype=float).reshape(-1, 3)
    normals = np.asarray(normals, dtype=float).reshape(-1, 3)
    if len(contacts) != len(normals):
        raise InputError(f"contacts and normals must have the same length, got {len(contacts)}, {len(normals)}")
    if len(contacts) < 2:
        return 0.0
    centroid = np.asarray(centroid, dtype=float)
    normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    helper = np.where(np.abs(normals[:, [0]]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = np.cross(normals, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(normals, t1)
    angles = 2 * np.pi * np.arange(cone_edges) / cone_edges
    forces = (-normals[:, None, :] + friction_coefficient * (np.cos(angles)[None, :, None] * t1[:, None, :]
                                                             + np.sin(angles)[None, :, None] * t2[:, None, :]))
    forces = forces.reshape(-1, 3)
    arms = np.repeat(contacts - centroid, cone_edges, axis=0)
    if length_m is None:
        length_m = max(float(np.max(np.linalg.norm(contacts - centroid, axis=1))), 1e-6)
    W = np.hstack([forces, np.cross(arms, forces) / length_m]).T  # (6, M)
    singular = np.linalg.svd(W, compute_uv=False)
    if singular[-1] < 1e-6 * singular[0]:
        return 0.0
    # The twelve unit wrenches +-e_i positively span R^6: W does iff each is a non-negative
    # combination of its columns (NNLS residual ~0). 1 / sum(lam) is how far the hull of W reaches
    # along that wrench for the combination found: the margin is the smallest over the twelve.
    gauge = 0.0
    for sign in (1.0, -1.0):
        for axis in range(6):
            target = np.zeros(6)
            target[axis] = sign
            lam, residual = nnls(W, target)
            if residual > 1e-7:
                return 0.0
            gauge = max(gauge, float(lam.sum()))
    return 1.0 / gauge


# --- one hypothesis --------------------------------------------------------------------------
def evaluate_grasp(T_world_ee: np.ndarray, opening_m: float, target: GraspTarget, *,
                   gripper: GripperConfig = _GRIPPER, config: GraspConfig = GraspConfig(),
                   arm: ArmConfig | None = None, T_world_base: np.ndarray | None = None) -> GraspCheck:
    """Validity and cost of the gripper at ``T_world_ee`` (4, 4), open to ``opening_m``, on
    ``target``; REJECTIONS in the module docstring's order. ``arm`` None skips the reach test."""
    T = check_transform(T_world_ee, name="T_world_ee")
    if not gripper.min_opening_m <= opening_m <= gripper.max_opening_m + 1e-9:
        raise InputError(f"opening_m must lie in [{gripper.min_opening_m}, {gripper.max_opening_m}], got {opening_m}")
    R, origin = T[:3, :3], T[:3, 3]
    object_ee = (target.points_world - origin) @ R
    obstacles_ee = (target.obstacles_world - origin) @ R
    return _evaluate(T, opening_m, object_ee, np.arange(len(object_ee)), obstacles_ee, target, gripper, config, arm,
                     T_world_base)


@numba.njit(cache=True)
def _any_in_boxes(points: np.ndarray, centres: np.ndarray, half: np.ndarray) -> bool:
    """Some point (N, 3) lies in some axis-aligned box (centre (K, 3), half extents (K, 3), faces
    included): the test of `points_in_gripper`, stopping at the first point found (`_evaluate`
    runs it on every hypothesis; with numpy it was a third of grasp planning on a site's map)."""
    for i in range(points.shape[0]):
        for b in range(centres.shape[0]):
            if (abs(points[i, 0] - centres[b, 0]) <= half[b, 0] and abs(points[i, 1] - centres[b, 1]) <= half[b, 1]
                    and abs(points[i, 2] - centres[b, 2]) <= half[b, 2]):
                return True
    return False


@numba.njit(cache=True)
def _footprint_first_cut(points: np.ndarray, near: np.ndarray, point: np.ndarray, frames: np.ndarray, slides: np.ndarray,
                         half_x: float, half_y: float) -> np.ndarray:
    """(R, N) bool: which of ``points[near]`` lie within ``half_x`` of the EE x axis (shifted by
    ``slides[r]``) and ``half_y`` of its y axis, for each rotation ``frames`` (R, 3, 3) about
    ``point``: `sample_grasps`' rough footprint, in one pass instead of moving the neighbourhood
    (often 10^5 map points) once per rotation."""
    out = np.zeros((frames.shape[0], len(near)), dtype=np.bool_)
    for n in range(len(near)):
        dx = points[near[n], 0] - point[0]
        dy = points[near[n], 1] - point[1]
        dz = points[near[n], 2] - point[2]
        for r in range(frames.shape[0]):
            x = dx * frames[r, 0, 0] + dy * frames[r, 1, 0] + dz * frames[r, 2, 0] - slides[r]
            y = dx * frames[r, 0, 1] + dy * frames[r, 1, 1] + dz * frames[r, 2, 1]
            out[r, n] = abs(x) <= half_x and abs(y) <= half_y
    return out


def _evaluate(T: np.ndarray, opening_m: float, object_ee: np.ndarray, object_index: np.ndarray,
              obstacles_ee: np.ndarray, target: GraspTarget, gripper: GripperConfig, config: GraspConfig,
              arm: ArmConfig | None, T_world_base: np.ndarray | None, *, centre: bool = False) -> GraspCheck:
    """`evaluate_grasp` on points already in the EE frame; ``object_ee`` are the target's points
    ``object_index`` (a subset near the gripper), ``obstacles_ee`` the obstacles near it.

    ``centre``: first move the gripper along EE y so that the jaws are equally far from the object
    on both sides (both touch at once: an asymmetric closure shoves the stone, paper), then check.
    """
    if centre:
        g = gripper
        region = ((np.abs(object_ee[:, 0]) <= 0.5 * g.jaw_width_m) & (np.abs(object_ee[:, 1]) < 0.5 * opening_m)
                  & (np.abs(object_ee[:, 2]) <= 0.5 * g.jaw_height_m))
        if np.count_nonzero(region) >= 2:
            y = object_ee[region, 1]
            shift = 0.5 * (float(y.min()) + float(y.max()))
            if abs(shift) > 1e-3:
                T = T.copy()
                T[:3, 3] += shift * T[:3, 1]
                offset = np.array([0.0, shift, 0.0])
                object_ee, obstacles_ee = object_ee - offset, obstacles_ee - offset
    g = gripper
    margin = config.collision_margin_m
    centres, half = gripper_boxes(g, opening_m)
    # Obstacles: none within the margin of a box, none in the volume the jaws sweep when closing.
    if len(obstacles_ee):
        swept_half = np.array([[0.5 * g.jaw_width_m, 0.5 * opening_m, 0.5 * g.jaw_height_m]])  # about the EE origin
        if _any_in_boxes(obstacles_ee, np.vstack([centres, np.zeros((1, 3))]), np.vstack([half + margin, swept_half])):
            return GraspCheck(ok=False, reason="collision", grasp=None)
    # The object itself may touch the gripper only through the jaws' closing (never the boxes).
    if _any_in_boxes(object_ee, centres, half):
        return GraspCheck(ok=False, reason="collision", grasp=None)

    region = ((np.abs(object_ee[:, 0]) <= 0.5 * g.jaw_width_m) & (np.abs(object_ee[:, 1]) < 0.5 * opening_m)
              & (np.abs(object_ee[:, 2]) <= 0.5 * g.jaw_height_m))
    index = np.flatnonzero(region)
    if len(index) < 2 * config.min_patch_points:
        return GraspCheck(ok=False, reason="no_contact", grasp=None)
    y = object_ee[index, 1]
    y_minus, y_plus = float(y.min()), float(y.max())
    width = y_plus - y_minus
    if width < g.min_opening_m:
        return GraspCheck(ok=False, reason="no_contact", grasp=None)
    tolerance = config.contact_tolerance_m
    patches = [index[y <= y_minus + tolerance], index[y >= y_plus - tolerance]]
    if min(len(p) for p in patches) < config.min_patch_points:
        return GraspCheck(ok=False, reason="no_contact", grasp=None)

    # Antipodal: the surface normal on each jaw's patch within the friction cone of its push.
    y_axis = T[:3, 1]
    cos_cone = math.cos(math.atan(g.friction_coefficient))
    chosen, jaws = [], []
    for jaw, (patch, sign) in enumerate(zip(patches, (-1.0, 1.0))):
        facing = patch[sign * (target.normals_world[object_index[patch]] @ y_axis) >= cos_cone]
        if len(facing) == 0:
            return GraspCheck(ok=False, reason="not_antipodal", grasp=None)
        facing = facing[_farthest_points(object_ee[facing][:, [0, 2]], config.max_contacts_per_jaw)]
        chosen.append(facing)
        jaws.append(np.full(len(facing), jaw, dtype=np.int8))
    # Two-finger condition on the contacts the rigid pads make (Nguyen 1988): the line between the
    # patches' centres inside both friction cones (about their mean normals), not only the closing axis.
    centres = np.array([object_ee[p].mean(axis=0) for p in patches])
    mean_normals = np.array([target.normals_world[object_index[p]].mean(axis=0) for p in patches]) @ T[:3, :3]
    norms = np.linalg.norm(mean_normals, axis=1)
    if not np.all(norms > 1e-9):
        return GraspCheck(ok=False, reason="not_antipodal", grasp=None)
    mean_normals /= norms[:, None]
    line = centres[1] - centres[0]
    length = float(np.linalg.norm(line))
    if length < 1e-6 or -mean_normals[0] @ line < cos_cone * length or mean_normals[1] @ line < cos_cone * length:
        return GraspCheck(ok=False, reason="not_antipodal", grasp=None)
    contacts_index = object_index[np.concatenate(chosen)]
    contacts = target.points_world[contacts_index]
    normals = target.normals_world[contacts_index]
    closure = force_closure(contacts, normals, target.centroid_world, friction_coefficient=g.friction_coefficient,
                            cone_edges=config.friction_cone_edges, length_m=max(target.half_size_m, 1e-3))
    if closure <= 0:
        return GraspCheck(ok=False, reason="no_force_closure", grasp=None)
    patches_ee = [object_ee[c] for c in chosen]
    hold = _hold_utilisation(T, centres, mean_normals, target, g, config)
    if hold > 1.0:
        return GraspCheck(ok=False, reason="cannot_hold", grasp=None)
    if arm is not None and not reach(T, arm, T_world_base).ok:
        return GraspCheck(ok=False, reason="unreachable", grasp=None)

    terms = _cost_terms(T, opening_m, object_ee, obstacles_ee, patches_ee, target, g, config, arm, hold)
    weights = config.weights()
    cost = float(sum(weights[name] * terms[name] for name in COST_TERMS))
    grasp = Grasp(T_world_ee=T, opening_m=float(opening_m), width_m=width, contacts_world=contacts,
                  normals_world=normals, contact_jaw=np.concatenate(jaws), closure_margin=closure, cost=cost,
                  cost_terms=terms)
    return GraspCheck(ok=True, reason="", grasp=grasp)


def hold_torque_nm(T_world_ee: np.ndarray, line_point_ee: np.ndarray, centroid_world: np.ndarray, mass_kg: float, *,
                   scan_tilt_deg: float = 40.0) -> float:
    """The largest gravity torque (N m) about the jaws' closing axis (EE y through
    ``line_point_ee`` (3,), EE frame) on a stone of ``mass_kg`` with its centroid at
    ``centroid_world`` (3,): at the grasp pose ``T_world_ee`` (4, 4), and through the lift, the
    tilt of EE z to ``scan_tilt_deg`` from vertical and a whole turn about EE z (paper, "Scanning").

    With the centroid offset d = (d_x, d_z) from the closing line (EE x, z) and gravity g at
    angle t from -EE z, the torque is m g (d_z sin t cos phi + d_x cos t) at spin angle phi: its
    largest magnitude for tilts 0..T is m g |d| when the offset's angle atan(|d_z| / |d_x|) <= T,
    else m g (|d_x| cos T + |d_z| sin T).
    """
    T = check_transform(T_world_ee, name="T_world_ee")
    d = (np.asarray(centroid_world, dtype=float) - T[:3, 3]) @ T[:3, :3] - np.asarray(line_point_ee, dtype=float)
    dx, dz = abs(float(d[0])), abs(float(d[2]))
    weight = float(mass_kg) * GRAVITY_M_S2
    gravity_ee = T[:3, :3].T @ np.array([0.0, 0.0, -weight])
    at_grasp = abs(float(d[2] * gravity_ee[0] - d[0] * gravity_ee[2]))
    tilt = math.radians(scan_tilt_deg)
    scan = math.hypot(dx, dz) if math.atan2(dz, dx) <= tilt else dx * math.cos(tilt) + dz * math.sin(tilt)
    return max(at_grasp, weight * scan)


def grip_utilisation(contacts_ee: np.ndarray, normals_ee: np.ndarray, centroid_ee: np.ndarray, weight_n: float,
                     gravity_ee: np.ndarray, *, squeeze_n: float, friction_coefficient: float,
                     torsion_radius_m: float) -> np.ndarray:
    """How much of the friction two jaw contacts have the held stone takes, per gravity direction.

    contacts_ee (2, 3) metres: where the jaw at -y and the jaw at +y touch the stone; normals_ee
    (2, 3) the stone's outward unit normals there; centroid_ee (3,); weight_n the stone's weight;
    gravity_ee (G, 3) unit directions of gravity (all in one frame, the EE's: y the closing axis).
    Returns (G,): the larger over the two contacts of sqrt((t / (mu N))^2 + (tau / (mu rho N))^2),
    <= 1 where the contacts hold the stone still (an elliptic limit surface of a soft finger,
    Howe and Cutkosky 1996, the same as MuJoCo's elliptic cones with torsion); inf where a contact
    would have to pull.

    Rigid body statics of two soft-finger contacts c0, c1 (e their unit line, L apart, m their
    midpoint): each jaw pushes with its squeeze F along y, i.e. S = F / |e_y| along e; the weight W
    is shared equally, -W / 2 at each; its moment M = (g - m) x W about the midpoint is taken by the
    couple of tangential forces +-(e x M) / L for the part across e, and by the contacts'
    torsional friction for the part along e, M . e, split in proportion to their capacities
    mu rho N (rho = ``torsion_radius_m``: 2/3 r for a patch of radius r under uniform pressure). The
    contact force f_j = +-S e - W / 2 -+ (e x M) / L then has a normal part N = -f . n and a
    tangential part t.
    """
    contacts = np.asarray(contacts_ee, dtype=float)
    inward = -np.asarray(normals_ee, dtype=float)
    gravity = np.asarray(gravity_ee, dtype=float)
    for name, array in (("contacts_ee", contacts), ("normals_ee", inward)):
        if array.shape != (2, 3):
            raise InputError(f"{name} must be (2, 3), got {array.shape}")
    if gravity.ndim != 2 or gravity.shape[1] != 3:
        raise InputError(f"gravity_ee must be (G, 3), got {gravity.shape}")
    for name, value in (("squeeze_n", squeeze_n), ("friction_coefficient", friction_coefficient),
                        ("torsion_radius_m", torsion_radius_m)):
        if not (math.isfinite(value) and value > 0):
            raise InputError(f"{name} must be positive, got {value!r}")
    if not (math.isfinite(weight_n) and weight_n >= 0):
        raise InputError(f"weight_n must be >= 0, got {weight_n!r}")
    line = contacts[1] - contacts[0]
    length = float(np.linalg.norm(line))
    if length < 1e-9:
        return np.full(len(gravity), math.inf)
    e = line / length
    midpoint = contacts.mean(axis=0)
    W = float(weight_n) * gravity
    M = np.cross(np.asarray(centroid_ee, dtype=float) - midpoint, W)
    couple = np.cross(e, M) / length
    squeeze = float(squeeze_n) / max(abs(float(e[1])), 1e-6)
    twist = np.abs(M @ e)
    forces = np.stack([squeeze * e - 0.5 * W - couple, -squeeze * e - 0.5 * W + couple], axis=1)  # (G, 2, 3)
    normal = np.einsum("gjk,jk->gj", forces, inward)
    tangential = np.linalg.norm(forces - normal[:, :, None] * inward[None], axis=2)
    mu = float(friction_coefficient)
    pushing = np.all(normal > 0, axis=1)
    normal = np.maximum(normal, 1e-12)
    capacity = mu * float(torsion_radius_m) * normal
    torsion = twist[:, None] * capacity / capacity.sum(axis=1, keepdims=True)
    use = np.sqrt((tangential / (mu * normal)) ** 2 + (torsion / capacity) ** 2).max(axis=1)
    return np.where(pushing, use, math.inf)


def scan_gravity_ee(R_world_ee: np.ndarray, *, scan_tilt_deg: float = 40.0, spins: int = 12) -> np.ndarray:
    """(1 + 3 spins, 3) unit directions of gravity in the EE frame while a stone is held: at the
    grasp pose (R_world_ee (3, 3)), and with EE z tilted 0, half and all of ``scan_tilt_deg`` from
    vertical at ``spins`` angles of the spin about it (the lift, the tilt and the scan's turn)."""
    R = np.asarray(R_world_ee, dtype=float)
    if R.shape != (3, 3):
        raise InputError(f"R_world_ee must be (3, 3), got {R.shape}")
    if not (isinstance(spins, int) and spins >= 1):
        raise InputError(f"spins must be a positive integer, got {spins!r}")
    tilt = np.radians([0.0, 0.5 * scan_tilt_deg, scan_tilt_deg])[:, None]
    spin = np.linspace(0.0, 2 * np.pi, spins, endpoint=False)[None, :]
    scan = np.stack([np.sin(tilt) * np.cos(spin), np.sin(tilt) * np.sin(spin), -np.cos(tilt) * np.ones_like(spin)],
                    axis=-1).reshape(-1, 3)
    return np.vstack([R.T @ -_UP, scan])


def _hold_utilisation(T, centres_ee, normals_ee, target: GraspTarget, gripper: GripperConfig,
                      config: GraspConfig) -> float:
    """The worst `grip_utilisation` through the hold and the scan of the stone's weight times
    ``hold_safety_factor``, on the patches' centres and mean normals; 0 when the mass is unknown."""
    if target.mass_kg is None:
        return 0.0
    centroid_ee = (target.centroid_world - T[:3, 3]) @ T[:3, :3]
    use = grip_utilisation(centres_ee, normals_ee, centroid_ee,
                           config.hold_safety_factor * target.mass_kg * GRAVITY_M_S2,
                           scan_gravity_ee(T[:3, :3], scan_tilt_deg=config.scan_tilt_deg),
                           squeeze_n=gripper.closing_force_n, friction_coefficient=gripper.friction_coefficient,
                           torsion_radius_m=(2.0 / 3.0) * config.holding_radius_m)
    return float(use.max())


def _cost_terms(T, opening_m, object_ee, obstacles_ee, patches_ee, target, gripper, config, arm,
                hold: float) -> dict[str, float]:
    size = max(target.half_size_m, 1e-3)
    centroid_ee = (target.centroid_world - T[:3, 3]) @ T[:3, :3]
    centre = np.mean([p.mean(axis=0) for p in patches_ee], axis=0)
    offset_m = math.hypot(centroid_ee[0] - centre[0], centroid_ee[2] - centre[2])
    centring = min(1.0, offset_m / size)
    holding = min(1.0, hold)
    pad_area = gripper.jaw_width_m * gripper.jaw_height_m
    areas = [_patch_area(p[:, [0, 2]]) for p in patches_ee]
    contact_area = 1.0 - min(1.0, min(areas) / (0.25 * pad_area))
    from_above = 0.5 * (1.0 - float(T[:3, 2] @ _UP))
    clearance = 1.0 - min(1.0, gripper_clearance(obstacles_ee, gripper, opening_m) / config.clearance_reference_m)
    wrist_offset = (arm or ArmConfig()).wrist_offset_m
    wrist = T[:3, 3] + wrist_offset * T[:3, 2]
    offset = float(np.linalg.norm((target.centroid_world - wrist)[:2]))
    wrist_effort = min(1.0, offset / (wrist_offset + size))
    return {"centring": centring, "holding": holding, "contact_area": contact_area, "from_above": from_above, "clearance": clearance,
            "wrist_effort": wrist_effort}


def _patch_area(points_2d: np.ndarray) -> float:
    if len(points_2d) < 3:
        return 0.0
    try:
        return float(ConvexHull(points_2d).volume)
    except QhullError:
        return 0.0


def _farthest_points(points: np.ndarray, count: int) -> np.ndarray:
    """Indices of up to ``count`` points spread by farthest point sampling (first: the first)."""
    if len(points) <= count:
        return np.arange(len(points))
    chosen = [0]
    distance = np.linalg.norm(points - points[0], axis=1)
    for _ in range(count - 1):
        nxt = int(np.argmax(distance))
        chosen.append(nxt)
        distance = np.minimum(distance, np.linalg.norm(points - points[nxt], axis=1))
    return np.array(chosen)


# --- sampling --------------------------------------------------------------------------------
def grasp_frames(target: GraspTarget, sample_index: np.ndarray, *, config: GraspConfig = GraspConfig()) -> np.ndarray:
    """(S, R, 3, 3) EE rotations per sample point and jaw rotation: z along the outward normal,
    x along the minimal-curvature axis turned by k * 180 / R degrees about z, y = z cross x."""
    points, normals = target.points_world, target.normals_world
    k = min(config.neighbours, len(points))
    _, neighbours = cKDTree(points).query(points[sample_index], k=k)
    neighbour_normals = normals[neighbours]
    scatter = np.einsum("ski,skj->sij", neighbour_normals, neighbour_normals)
    _, vectors = np.linalg.eigh(scatter)
    z = normals[sample_index]
    axis = vectors[:, :, 0]
    axis = axis - np.einsum("si,si->s", axis, z)[:, None] * z
    norm = np.linalg.norm(axis, axis=1)
    fallback = np.cross(z, np.where(np.abs(z[:, [0]]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]]))
    axis = np.where(norm[:, None] > 1e-6, axis, fallback)
    x0 = axis / np.linalg.norm(axis, axis=1, keepdims=True)
    y0 = np.cross(z, x0)
    frames = np.empty((len(sample_index), config.rotations, 3, 3))
    for r in range(config.rotations):
        angle = np.pi * r / config.rotations
        x = np.cos(angle) * x0 + np.sin(angle) * y0
        y = np.cross(z, x)
        frames[:, r] = np.stack([x, y, z], axis=2)
    return frames


def descend(points_local: np.ndarray, gripper: GripperConfig, opening_m: float, *, margin_m: float) -> float:
    """How far above the sample point the EE origin stops when the gripper, open to
    ``opening_m``, descends along -z onto the points (N, 3, in the EE orientation with the sample
    point as origin): the largest height at which the palm or a jaw comes within ``margin_m`` of
    a point under its footprint (-inf when no point is under any footprint)."""
    g = gripper
    x, y, z = points_local[:, 0], points_local[:, 1], points_local[:, 2]
    jaw_offset = 0.5 * (opening_m + g.jaw_thickness_m)
    in_jaw = (np.abs(x) <= 0.5 * g.jaw_width_m + margin_m) & (
        np.abs(np.abs(y) - jaw_offset) <= 0.5 * g.jaw_thickness_m + margin_m)
    in_palm = (np.abs(x) <= 0.5 * g.palm_width_m + margin_m) & (np.abs(y) <= 0.5 * opening_m + g.jaw_thickness_m + margin_m)
    stops = np.concatenate([z[in_jaw] + 0.5 * g.jaw_height_m, z[in_palm] - 0.5 * g.jaw_height_m])
    # just past the margin, so that the collision test (within the margin) passes at the stop
    return float(stops.max()) + margin_m * (1 + 1e-6) + 1e-9 if len(stops) else -math.inf


_FIRST_CUT_SLACK_M = 1e-6
"""`sample_grasps`' first cut of the footprint (the neighbourhood turned about the sample point
once for all rotations) keeps points this much outside it: far more than rounding, so the exact
test after it sees every point it would have seen."""


def sample_grasps(target: GraspTarget, *, rng: np.random.Generator, gripper: GripperConfig = _GRIPPER,
                  config: GraspConfig = GraspConfig(), arm: ArmConfig | None = None,
                  T_world_base: np.ndarray | None = None, keep: int | None = None,
                  candidates: np.ndarray | None = None, stay_at_candidates: bool = True,
                  accept: Callable[[Grasp], bool] | None = None) -> GraspSet:
    """Valid grasps on ``target``, ranked (module docstring); ``keep`` caps how many come back;
    ``candidates`` (indices into the target's points) restricts where sample points may lie (and
    then, with ``stay_at_candidates``, the grasps stay at them: no slide onto the centroid).
    ``accept``: sampling stops at the first valid grasp it accepts, which comes back alone (whether
    one exists, not the best: the hypotheses after it are not evaluated); none accepted, none.

    On a site's map the neighbourhood of a sample point holds up to 10^5 points; its first cut
    (`_footprint_first_cut`) and the collision boxes (`_any_in_boxes`) are compiled: on eight
    captured picks of the freestanding build's site, 57 s with numpy, 18-22 s compiled, the same
    grasps and rejections."""
    start = time.perf_counter()
    pool = np.arange(len(target.points_world)) if candidates is None else np.asarray(candidates, dtype=np.int64)
    count = min(config.sample_count, len(pool))
    sample_index = rng.choice(pool, size=count, replace=False)
    frames = grasp_frames(target, sample_index, config=config)
    everything = np.vstack([target.points_world, target.obstacles_world])
    tree = cKDTree(everything)
    n_object = len(target.points_world)
    reach_radius = math.hypot(0.5 * gripper.max_opening_m + gripper.jaw_thickness_m,
                              gripper.jaw_height_m + gripper.palm_height_m, 0.5 * max(gripper.palm_width_m,
                                                                                       gripper.jaw_width_m))
    half_x = 0.5 * max(gripper.palm_width_m, gripper.jaw_width_m) + config.collision_margin_m + 1e-6
    # the centring along EE y (`_evaluate`) moves the jaws by up to half the opening after the descent
    half_y = gripper.max_opening_m + gripper.jaw_thickness_m + config.collision_margin_m + 1e-6
    rejected = {name: 0 for name in REJECTIONS}
    grasps: list[Grasp] = []
    hypotheses = 0
    # a caller that restricts the sample points (a reorientation grasp on the mid-plane) wants the
    # grasps there: no slide
    slide_onto_centroid = config.centre_on_centroid and (candidates is None or not stay_at_candidates)
    for s, point_index in enumerate(sample_index):
        point = target.points_world[point_index]
        # the gripper lies within reach_radius of its origin, which is within reach_radius (the slide
        # onto the centroid, clipped) plus the descent of the sample point, and then moves by up to
        # half the opening when it is centred on the object
        near = np.asarray(tree.query_ball_point(point, 2 * reach_radius + 0.5 * gripper.max_opening_m
                                                + config.collision_margin_m), dtype=np.int64)
        is_object = near < n_object
        slides = np.zeros(config.rotations)
        if slide_onto_centroid:
            # along the jaw width onto the centroid (within the neighbourhood queried above)
            slides = np.array([np.clip((target.centroid_world - point) @ frames[s, r, :, 0], -reach_radius, reach_radius)
                               for r in range(config.rotations)])
        # A first cut of the footprint test below, every rotation in one pass over the
        # neighbourhood: its points are then moved into the EE frame and tested exactly as before.
        rough_all = _footprint_first_cut(everything, near, point, frames[s], slides, half_x + _FIRST_CUT_SLACK_M,
                                         half_y + _FIRST_CUT_SLACK_M)
        for r in range(config.rotations):
            R = frames[s, r]
            origin = point
            if slide_onto_centroid:
                origin = point + float(slides[r]) * R[:, 0]
            rough = np.flatnonzero(rough_all[r])
            local = (everything[near[rough]] - origin) @ R
            # only points within the gripper's widest footprint can touch it
            footprint = ((np.abs(local[:, 0]) <= half_x) & (np.abs(local[:, 1]) <= half_y))
            local, local_object, local_near = local[footprint], is_object[rough][footprint], near[rough][footprint]
            object_local, obstacle_local, object_near = local[local_object], local[~local_object], local_near[local_object]
            for opening in gripper.openings_m():
                hypotheses += 1
                height = descend(local, gripper, float(opening), margin_m=config.collision_margin_m)
                shift = np.array([0.0, 0.0, height])
                T = np.eye(4)
                T[:3, :3] = R
                T[:3, 3] = origin + R @ shift
                check = _evaluate(T, float(opening), object_local - shift, object_near, obstacle_local - shift, target,
                                  gripper, config, arm, T_world_base, centre=True)
                if not check.ok:
                    rejected[check.reason] += 1
                elif accept is None:
                    grasps.append(check.grasp)
                elif accept(check.grasp):
                    return GraspSet(grasps=(check.grasp,), hypotheses=hypotheses, rejected=rejected,
                                    planning_time_s=time.perf_counter() - start)
    grasps.sort(key=lambda grasp: grasp.cost)
    if keep is not None:
        grasps = grasps[:keep]
    return GraspSet(grasps=tuple(grasps), hypotheses=hypotheses, rejected=rejected,
                    planning_time_s=time.perf_counter() - start)


def plan_segment_grasps(points_world: np.ndarray, obstacles_world: np.ndarray, *, rng: np.random.Generator,
                        viewpoint: np.ndarray | None = None, normals_world: np.ndarray | None = None,
                        ground_z_m: float | None = None, centroid_world: np.ndarray | None = None,
                        mass_kg: float | None = None, gripper: GripperConfig = _GRIPPER,
                        config: GraspConfig = GraspConfig(), arm: ArmConfig | None = None,
                        T_world_base: np.ndarray | None = None, keep: int | None = None) -> GraspSet:
    """Grasps on a segmented stone instance before its scan (paper, Fig. 6G): the one call for a
    cloud from perception. points_world (N, 3) the segment, obstacles_world (M, 3) the rest of the
    map near it (ground, other stones; the ground it hides is filled in, `hidden_ground`, unless
    ``config.hidden_ground_spacing_m`` is 0); the centroid and mass from `estimate_centroid` and
    `estimate_mass_kg` with ``ground_z_m`` (default: `segment_ground_z`) unless ``centroid_world``
    (3,) and ``mass_kg`` are given (known stones); normals, unless given, from `estimate_normals`
    toward ``viewpoint`` when one sensor saw the whole segment, else (a map from several sensors
    or views) away from the centroid. A failed execution is retried by calling again with the
    cloud as it is then (a fresh plan)."""
    points = _points(points_world, "points_world")
    obstacles = _points(obstacles_world, "obstacles_world")
    if len(points) < 4:
        raise EmptyInputError(f"points_world must hold at least 4 points, got {len(points)}")
    if ground_z_m is None:
        ground_z_m = segment_ground_z(points, obstacles)
    if centroid_world is None:
        centroid_world = estimate_centroid(points, ground_z_m=ground_z_m)
    if normals_world is None:
        normals = (estimate_normals(points, viewpoint=viewpoint) if viewpoint is not None
                   else estimate_normals(points, interior=centroid_world))
    else:
        normals = normals_world
    if mass_kg is None:
        mass_kg = estimate_mass_kg(points, ground_z_m=ground_z_m)
    if config.hidden_ground_spacing_m > 0:
        obstacles = np.vstack([obstacles, hidden_ground(points, obstacles, ground_z_m=ground_z_m, gripper=gripper,
                                                        spacing_m=config.hidden_ground_spacing_m)])
    target = GraspTarget(points_world=points, normals_world=normals, centroid_world=centroid_world,
                         obstacles_world=obstacles, mass_kg=mass_kg)
    return sample_grasps(target, rng=rng, gripper=gripper, config=config, arm=arm, T_world_base=T_world_base, keep=keep)


def segment_ground_z(points_world: np.ndarray, obstacles_world: np.ndarray, *, band_m: float = 0.05,
                     grow_m: float = 0.3) -> float:
    """The ground height under a segment (N, 3) lying on it: the median height of the map points
    (obstacles_world, (M, 3)) within ``grow_m`` of its footprint and no higher than ``band_m``
    above its lowest point (the ground around its base, not the stones beside it); the segment's
    lowest point when there are none. The lowest map point, used before, sat 2-3 cm under the
    ground with 1 cm LiDAR noise, and the hidden ground filled in there let jaws be planned into
    the true ground."""
    points = _points(points_world, "points_world")
    obstacles = _points(obstacles_world, "obstacles_world")
    lowest = float(points[:, 2].min())
    if not len(obstacles):
        return lowest
    lower, upper = points[:, :2].min(axis=0) - grow_m, points[:, :2].max(axis=0) + grow_m
    near = np.all((obstacles[:, :2] >= lower) & (obstacles[:, :2] <= upper), axis=1) & (obstacles[:, 2] <= lowest + band_m)
    return float(np.median(obstacles[near, 2])) if np.any(near) else lowest


def hidden_ground(points_world: np.ndarray, obstacles_world: np.ndarray, *, ground_z_m: float,
                  gripper: GripperConfig = _GRIPPER, spacing_m: float = 0.05) -> np.ndarray:
    """(K, 3) points at ``ground_z_m`` on a ``spacing_m`` grid over the segment's footprint grown
    by the gripper's half span (half the widest opening, a jaw and the palm's half width), where
    no point of the segment or of the map (obstacles_world, (M, 3)) lies within 1.5 cells in
    (x, y): the ground hidden behind the stone from the sensors, assumed at the ground height."""
    points = _points(points_world, "points_world")
    obstacles = _points(obstacles_world, "obstacles_world")
    if not (math.isfinite(spacing_m) and spacing_m > 0):
        raise InputError(f"spacing_m must be positive, got {spacing_m!r}")
    grow = 0.5 * gripper.max_opening_m + gripper.jaw_thickness_m + 0.5 * max(gripper.palm_width_m, gripper.jaw_width_m)
    lower, upper = points[:, :2].min(axis=0) - grow, points[:, :2].max(axis=0) + grow
    xs = np.arange(lower[0], upper[0] + 1e-9, spacing_m)
    ys = np.arange(lower[1], upper[1] + 1e-9, spacing_m)
    grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    seen = np.vstack([points, obstacles])[:, :2]
    distance, _ = cKDTree(seen).query(grid, distance_upper_bound=1.5 * spacing_m)
    hidden = grid[~np.isfinite(distance)]
    return np.column_stack([hidden, np.full(len(hidden), float(ground_z_m))])


def grasp_distance(T_stone_ee_a: np.ndarray, T_stone_ee_b: np.ndarray, *, length_m: float = 0.5) -> float:
    """Distance between two grasps in the stone frame: EE origins apart over ``length_m`` plus the
    rotation between them in radians, the gripper's half turn about z counted as the same grasp."""
    position = float(np.linalg.norm(T_stone_ee_a[:3, 3] - T_stone_ee_b[:3, 3])) / length_m
    R = T_stone_ee_a[:3, :3].T @ T_stone_ee_b[:3, :3]
    half_turn = np.diag([-1.0, -1.0, 1.0])
    angle = min(rotation_angle(R), rotation_angle(R @ half_turn))
    return position + angle


__all__ = [
    "COST_TERMS",
    "REJECTIONS",
    "Grasp",
    "GraspCheck",
    "GraspConfig",
    "GraspSet",
    "GraspTarget",
    "descend",
    "estimate_centroid",
    "estimate_normals",
    "evaluate_grasp",
    "force_closure",
    "grasp_distance",
    "grasp_frames",
    "grip_utilisation",
    "hidden_ground",
    "hold_torque_nm",
    "plan_segment_grasps",
    "sample_grasps",
    "scan_gravity_ee",
    "segment_ground_z",
]
