"""Static equilibrium of a stone on its contacts (paper, "Torque and intersection constrained registration", Eq. 7).

Each TICR iteration asks whether the candidate stone, resting on its contact points H (a 0.1 m
voxel subsample of the stone's sample points within the contact distance d_c of rigid objects),
can be held still by contact forces inside the friction cones. Eq. 7 minimises the residual
force and torque over the contact forces; the residual torque gives the contact-induced rotation
axis omega that Eq. 8 makes the registration follow while the stone is not in equilibrium.

Method. The friction cone of contact i is replaced by a pyramid inscribed in it, with K edges

    e_ij = n_i + mu (cos(2 pi j / K) t_i1 + sin(2 pi j / K) t_i2),    j = 0 .. K-1,

so every admissible contact force is f_i = sum_j lambda_ij e_ij with lambda_ij >= 0 (lambda_ij is
then the normal force carried by edge j). The wrench balance A lambda = b, with b the wrench that
cancels gravity, is solved in the least-squares sense with lambda >= 0: a non-negative
least-squares problem (Lawson-Hanson, compiled: :func:`drystone.planning.least_squares.nnls`;
6 rows, H K columns). Forces are in units of the stone's weight m g, torques of m g L with L a
length scale of the stone, so that the force and the torque rows weigh alike and the tolerances
are fractions of m g and m g L.

The inscribed pyramid is conservative: it admits a friction force up to mu in the edge
directions and down to mu cos(pi / K) between them (0.92 mu for K = 8, 0.71 mu for K = 4). Its
first edge is turned uphill: t_i1 is the part of "up" tangent to the contact, so the friction
that resists sliding under gravity is represented exactly (a plane tilted at atan(mu) is the
exact threshold, for any K); only friction in other directions sees the smaller cone.

Conventions (world frame, metres, z up, gravity along -z):

- ``contact_normals`` n_i are normals of the SUPPORTING surface (the ground or a placed stone)
  pointing toward the stone: the direction in which the support pushes the stone. The contact
  force on the stone satisfies n_i . f_i >= 0 and |f_i . t_ij| <= mu n_i . f_i. The paper writes
  the same constraints as -n_q . f >= 0 and |f . t| <= mu (-n_q . f): its n_q is the normal of
  the search volume's surface at the foot point, which points from the stone into the rigid
  object, i.e. n_q = -n_i. A TICR caller holding n_q passes ``-n_q``.
- The residuals are the net, unbalanced wrench on the stone: gravity plus the best contact
  forces, torque about the centroid. With no contact the residual force is the stone's weight
  (0, 0, -m g). On a plane sloping at theta > atan(mu) it points down the slope: it is the part
  of the weight perpendicular to the cone's uphill edge, of size m g sin(theta - atan(mu)),
  tilted off the plane by atan(mu) (the least-squares optimum eases the normal force too), so
  its part along the slope is m g (sin theta - mu cos theta) / (1 + mu^2).
- ``rotation_axis`` omega is the direction in which the stone would rotate (right-hand rule)
  under the unbalanced torque: the residual torque normalised (the paper derives omega "from
  the sum of residual torques of Eq. 7"; the inertia is not used). It is a non-penetrating
  escape motion: by the optimality conditions of the NNLS every contact edge e_ij has
  e_ij . (r_F + (r_tau / L^2) x (p_i - c)) >= 0 for the residual (r_F, r_tau), so moving along
  the residual wrench pushes no contact into its support.
  When the torque is balanced but the force is not (pure sliding, no tipping), the residual
  torque is ~0 and has no axis; omega is then up x r_F normalised: the horizontal axis,
  perpendicular to the sliding direction, about which a rotation tips the stone's top toward
  the sliding direction, i.e. down the slope (the axis of a stone rolling downhill). This
  agrees in sign with the torque axis when a stone tips over a downhill edge. omega is zeros
  when the stone is balanced, has no contact, or the unbalanced force is vertical (a stone
  falling straight, e.g. between two smooth walls).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from drystone.errors import InputError
from drystone.planning.least_squares import NNLS_ITERATIONS_PER_COLUMN, nnls, nnls_residuals_of_groups

UP = np.array([0.0, 0.0, 1.0])
"""World up; gravity acts along -UP."""

_DEGENERATE = 1e-9
"""Norms below this (relative) count as zero: parallel vectors, vanishing axes."""


@dataclass(frozen=True, kw_only=True)
class EquilibriumConfig:
    """Parameters of the static-equilibrium test (Eq. 7)."""

    friction_coefficient: float = 0.6
    """mu, stone on stone (dry, broken or rough surfaces). Tables of dry rock friction for drystone
    walls give 0.51-0.67 (friction angle 27-34 deg) for gneiss, sandstone and similar rocks and
    0.67-0.84 for granite, basalt and limestone (Statics of drystone walls, stonewalls.ch,
    "Statics / Friction"); the paper's walls are mostly gneiss and it gives no value, so
    mu = 0.6 (31 deg), the middle of gneiss's range. Wet joints or fines in them lower it."""
    cone_edges: int = 8
    """K: edges of the linearised friction pyramid (4-8 usual; at least 3). More edges: a
    larger cone (mu cos(pi/K) at worst), more NNLS columns (time grows about linearly)."""
    contact_voxel_m: float = 0.1
    """Voxel size of the contact subsample H (paper: "a 0.1-m voxel subsampling"), for
    :func:`voxel_subsample`; :func:`static_equilibrium` takes contacts as given."""
    force_tolerance: float = 1e-3
    """A residual |F| below this fraction of m g counts as balanced. A feasible problem solves
    to round-off (~1e-12); the tolerance only absorbs that and near-threshold noise."""
    torque_tolerance: float = 1e-3
    """A residual |tau| below this fraction of m g L counts as balanced (L: the length scale, see
    :func:`static_equilibrium`). Also the level below which the residual torque is too small to
    give omega its axis (then the sliding rule applies)."""
    gravity_m_s2: float = 9.81
    """g, along -z."""

    def __post_init__(self) -> None:
        mu = self.friction_coefficient
        if not (math.isfinite(mu) and mu >= 0.0):
            raise InputError(f"friction_coefficient must be finite and >= 0, got {mu}")
        if isinstance(self.cone_edges, bool) or not isinstance(self.cone_edges, int) or self.cone_edges < 3:
            raise InputError(f"cone_edges must be an int >= 3 (4-8 usual), got {self.cone_edges!r}")
        for name in ("contact_voxel_m", "force_tolerance", "torque_tolerance", "gravity_m_s2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise InputError(f"{name} must be finite and > 0, got {value}")


@dataclass(frozen=True, kw_only=True)
class EquilibriumResult:
    """Outcome of :func:`static_equilibrium`; an unbalanced stone is a result, not an error."""

    ok: bool
    """The stone is in static equilibrium: both residuals within tolerance."""
    reason: str
    """"balanced", "no contacts", "tipping" (residual torque above tolerance) or "sliding"
    (force unbalanced, torque balanced)."""
    residual_force_n: np.ndarray
    """(3,) newtons, world frame: net unbalanced force on the stone (gravity plus contact forces)."""
    residual_torque_nm: np.ndarray
    """(3,) newton metres, world frame: net unbalanced torque about the centroid."""
    rotation_axis: np.ndarray
    """(3,) omega, unit or zeros: the direction the stone would rotate (right-hand rule) under the
    unbalanced torque; for pure sliding up x residual force (tips the stone toward the sliding
    direction); zeros when balanced, without contact, or falling straight down (module docstring)."""
    contact_forces_n: np.ndarray
    """(H, 3) newtons, world frame: the force on the stone at each contact, inside its pyramid."""
    contact_count: int
    """H: contacts used."""
    force_residual_fraction: float
    """|residual force| / (m g)."""
    torque_residual_fraction: float
    """|residual torque| / (m g L)."""
    length_scale_m: float
    """L used to weigh torques against forces."""


def voxel_subsample(points: np.ndarray, normals: np.ndarray, voxel_m: float) -> tuple[np.ndarray, np.ndarray]:
    """One representative contact per voxel of size ``voxel_m`` (paper: 0.1 m voxels of H).

    Args:
        points: (N, 3) float, metres: contact points (any frame; voxels are aligned with its axes
            and origin).
        normals: (N, 3) float: their normals (need not be unit).
        voxel_m: voxel edge length, metres, > 0.

    Returns:
        (M, 3) points: in each occupied voxel the input point nearest to the centroid of the
        voxel's points (an actual sample, not an average), voxels in lexicographic order; and
        (M, 3) unit normals: the mean of the voxel's unit normals renormalised (the
        representative's own normal where they cancel). A representative sits inside its points'
        extent, so the subsample's support polygon is up to half a voxel smaller than the
        full contact patch: the equilibrium test on it is slightly conservative.
    """
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"points must be (N, 3), got {points.shape}")
    if normals.shape != points.shape:
        raise InputError(f"normals must have the shape of points {points.shape}, got {normals.shape}")
    if not (math.isfinite(voxel_m) and voxel_m > 0.0):
        raise InputError(f"voxel_m must be finite and > 0, got {voxel_m}")
    if not (np.isfinite(points).all() and np.isfinite(normals).all()):
        raise InputError("points and normals must be finite, got NaN or inf")
    if len(points) == 0:
        return points.copy(), normals.copy()
    length = np.linalg.norm(normals, axis=1)
    if (length <= _DEGENERATE).any():
        raise InputError(f"normals must be non-zero, got {int((length <= _DEGENERATE).sum())} zero normals")
    unit = normals / length[:, None]
    points, normals, _ = voxel_subsample_groups(points, unit, np.zeros(len(points), dtype=np.int64), voxel_m)
    return points, normals


def voxel_subsample_groups(
    points: np.ndarray, unit_normals: np.ndarray, groups: np.ndarray, voxel_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`voxel_subsample` of many point sets at once (one per candidate of a batch).

    Args:
        points: (N, 3) float64, metres; unit_normals: (N, 3) float64, unit (not checked: the
            batched registration calls this in its inner loop).
        groups: (N,) int64 >= 0: which set each point belongs to; voxels never span two sets.
        voxel_m: voxel edge length, metres.

    Returns:
        Representatives (M, 3), their unit normals (M, 3) and groups (M,), ordered by group and
        then lexicographically by voxel (the order :func:`voxel_subsample` gives one set).
    """
    if len(points) == 0:
        return points.copy(), unit_normals.copy(), np.asarray(groups, dtype=np.int64).copy()
    cells = np.floor(points / voxel_m).astype(np.int64)
    cells -= cells.min(axis=0)
    span = cells.max(axis=0) + 1
    # One integer per (group, voxel), ordered like the tuple (group, ix, iy, iz).
    keys = ((np.asarray(groups, dtype=np.int64) * span[0] + cells[:, 0]) * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
    _, voxel, counts = np.unique(keys, return_inverse=True, return_counts=True)
    voxel = voxel.ravel()
    m = len(counts)
    centroid = np.stack([np.bincount(voxel, points[:, k], minlength=m) for k in range(3)], axis=1) / counts[:, None]
    distance = np.einsum("ij,ij->i", points - centroid[voxel], points - centroid[voxel])
    # Nearest point to its voxel centroid: sort by (voxel, distance), take each voxel's first.
    order = np.lexsort((distance, voxel))
    first = order[np.searchsorted(voxel[order], np.arange(m))]
    mean = np.stack([np.bincount(voxel, unit_normals[:, k], minlength=m) for k in range(3)], axis=1)
    mean_length = np.sqrt(np.einsum("ij,ij->i", mean, mean))
    cancelled = mean_length <= _DEGENERATE * counts
    mean[cancelled] = unit_normals[first[cancelled]]
    mean_length[cancelled] = 1.0
    return points[first].copy(), mean / mean_length[:, None], np.asarray(groups, dtype=np.int64)[first]


def friction_pyramid(normals: np.ndarray, friction_coefficient: float, edges: int) -> np.ndarray:
    """(H, K, 3) edge directions e_ij = n_i + mu t_ij of the pyramids inscribed in the cones.

    ``normals`` (H, 3) must be unit. Edge 0 points uphill (t_i1 the part of UP tangent to the
    contact; any perpendicular where the contact is horizontal). With mu = 0, K = 1: the normal.
    """
    return _pyramid_wrenches(normals, np.zeros_like(normals), friction_coefficient, edges)[:, :, :3]


def _pyramid_wrenches(normals: np.ndarray, lever: np.ndarray, mu: float, edges: int) -> np.ndarray:
    """(H, K, 6): each pyramid edge e_ij and its moment lever_i x e_ij, for unit ``normals`` (H, 3)."""
    if mu == 0.0:
        return np.concatenate([normals, _cross(lever, normals)], axis=1)[:, None, :]
    t1 = UP - normals[:, 2:3] * normals
    length = np.sqrt(np.einsum("ij,ij->i", t1, t1))
    flat = length < 1e-6
    if flat.any():
        # Horizontal contact (n = +-z): any tangent; x unless n is along it.
        other = np.where(np.abs(normals[flat, 0:1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        t1[flat] = other - np.sum(other * normals[flat], axis=1, keepdims=True) * normals[flat]
        length[flat] = np.linalg.norm(t1[flat], axis=1)
    t1 /= length[:, None]
    # basis[i] = rows (n, t1, t2), each with its moment: edges and moments are linear in them.
    count = len(normals)
    basis = np.empty((count, 3, 6))
    basis[:, 0, :3] = normals
    basis[:, 1, :3] = t1
    basis[:, 2, :3] = _cross(normals, t1)
    basis[:, :, 3:] = _cross(np.repeat(lever, 3, axis=0), basis[:, :, :3].reshape(-1, 3)).reshape(count, 3, 3)
    return _edge_coefficients(mu, edges) @ basis


@functools.lru_cache(maxsize=16)
def _edge_coefficients(mu: float, edges: int) -> np.ndarray:
    """(K, 3) read-only: e_j = 1 n + mu cos(2 pi j / K) t1 + mu sin(2 pi j / K) t2."""
    angle = 2.0 * np.pi * np.arange(edges) / edges
    coefficients = np.column_stack([np.ones(edges), mu * np.cos(angle), mu * np.sin(angle)])
    coefficients.setflags(write=False)
    return coefficients


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a x b of (H, 3) arrays (np.cross costs tens of microseconds in overhead here)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def static_equilibrium(
    contact_points: np.ndarray,
    contact_normals: np.ndarray,
    mass_kg: float,
    centroid: np.ndarray,
    *,
    config: EquilibriumConfig = EquilibriumConfig(),
    length_scale_m: float | None = None,
) -> EquilibriumResult:
    """Whether a stone can rest on its contacts: Eq. 7 with a linearised friction cone, by NNLS.

    Args:
        contact_points: (H, 3) float, metres, world frame: the contacts (usually
            :func:`voxel_subsample` of the points within d_c of rigid objects).
        contact_normals: (H, 3) float, world frame: normals of the supporting surfaces pointing
            toward the stone (the direction the support pushes; the paper's -n_q). Normalised here.
        mass_kg: stone mass, > 0.
        centroid: (3,) metres, world frame: the stone's centre of mass c_s.
        config: friction coefficient, pyramid edges, tolerances, g.
        length_scale_m: L, metres, > 0: torques are weighed as torque / L against forces and
            ``torque_tolerance`` is a fraction of m g L. Pass a size of the stone (e.g. its
            bounding radius) so the weighing does not change with the contact set; default:
            the largest distance of a contact from the centroid (1 m without contacts).

    Returns:
        The result: ok, residual force and torque, omega, the contact forces. Conventions in the
        module docstring.
    """
    points = np.asarray(contact_points, dtype=np.float64)
    normals = np.asarray(contact_normals, dtype=np.float64)
    c = np.asarray(centroid, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"contact_points must be (H, 3), got {points.shape}")
    if normals.shape != points.shape:
        raise InputError(f"contact_normals must have the shape of contact_points {points.shape}, got {normals.shape}")
    if c.shape != (3,):
        raise InputError(f"centroid must be (3,), got {c.shape}")
    if not (math.isfinite(mass_kg) and mass_kg > 0.0):
        raise InputError(f"mass_kg must be finite and > 0, got {mass_kg}")
    if not (np.isfinite(points).all() and np.isfinite(normals).all() and np.isfinite(c).all()):
        raise InputError("contact_points, contact_normals and centroid must be finite, got NaN or inf")
    if length_scale_m is not None and not (math.isfinite(length_scale_m) and length_scale_m > 0.0):
        raise InputError(f"length_scale_m must be finite and > 0, got {length_scale_m}")
    weight_n = mass_kg * config.gravity_m_s2
    count = len(points)

    if count == 0:
        return EquilibriumResult(
            ok=False, reason="no contacts", residual_force_n=-weight_n * UP, residual_torque_nm=np.zeros(3),
            rotation_axis=np.zeros(3), contact_forces_n=np.zeros((0, 3)), contact_count=0,
            force_residual_fraction=1.0, torque_residual_fraction=0.0,
            length_scale_m=1.0 if length_scale_m is None else float(length_scale_m),
        )
    length = np.sqrt(np.einsum("ij,ij->i", normals, normals))
    if (length <= _DEGENERATE).any():
        raise InputError(f"contact_normals must be non-zero, got {int((length <= _DEGENERATE).sum())} zero normals")
    return solve_equilibrium(points, normals / length[:, None], weight_n, c, length_scale_m, config)


def solve_equilibrium(points: np.ndarray, normals: np.ndarray, weight_n: float, c: np.ndarray, length_scale_m: float | None,
                      config: EquilibriumConfig) -> EquilibriumResult:
    """:func:`static_equilibrium` for callers that checked their input: (H >= 1, 3) contacts,
    (H, 3) unit normals, the weight m g in newtons."""
    count = len(points)
    lever = points - c
    if length_scale_m is None:
        length_scale_m = float(np.sqrt(np.einsum("ij,ij->i", lever, lever).max()))
        if length_scale_m <= _DEGENERATE:
            length_scale_m = 1.0
    scale = float(length_scale_m)

    # Column (i, j) of the wrench matrix: pyramid edge e_ij and its moment about c_s over L.
    wrench = _pyramid_wrenches(normals, lever / scale, config.friction_coefficient, config.cone_edges)
    k = wrench.shape[1]
    lam, residual, ok, reason, axis = _balance(wrench, config)
    forces = np.einsum("hk,hkd->hd", lam.reshape(count, k), wrench[:, :, :3]) * weight_n
    return EquilibriumResult(
        ok=ok, reason=reason, residual_force_n=residual[:3] * weight_n,
        residual_torque_nm=residual[3:] * (weight_n * scale), rotation_axis=axis, contact_forces_n=forces,
        contact_count=count, force_residual_fraction=float(np.linalg.norm(residual[:3])),
        torque_residual_fraction=float(np.linalg.norm(residual[3:])), length_scale_m=scale,
    )


def equilibria_of_groups(points: np.ndarray, normals: np.ndarray, groups: np.ndarray, centroids: np.ndarray,
                         length_scale_m: np.ndarray, config: EquilibriumConfig) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 7 for many stones at once (the batched registration's inner loop; input not checked).

    Args:
        points, normals: (H, 3) contacts and unit support normals of all stones, world frame.
        groups: (H,) int64 in [0, B), sorted: the stone of each contact.
        centroids: (B, 3) the stones' centres of mass; length_scale_m: (B,) their L.

    Returns:
        (B,) in equilibrium (False without contacts) and (B, 3) omega (zeros when balanced,
        without contacts or falling straight), as :func:`static_equilibrium` gives them.
    """
    batch = len(centroids)
    ok = np.zeros(batch, dtype=bool)
    axes = np.zeros((batch, 3))
    if len(points) == 0:
        return ok, axes
    lever = (points - centroids[groups]) / length_scale_m[groups, None]
    wrench = _pyramid_wrenches(normals, lever, config.friction_coefficient, config.cone_edges)
    edges = wrench.shape[1]
    bounds = np.searchsorted(groups, np.arange(batch + 1)) * edges
    residual = nnls_residuals_of_groups(np.ascontiguousarray(wrench.reshape(-1, 6)), bounds, _WEIGHT)
    has = np.flatnonzero(np.diff(bounds))
    ok[has], axes[has] = _verdicts(residual[has], config)
    return ok, axes


def _balance(wrench: np.ndarray, config: EquilibriumConfig) -> tuple[np.ndarray, np.ndarray, bool, str, np.ndarray]:
    """NNLS of Eq. 7 on (H, K, 6) pyramid-edge wrenches (units m g, m g L): edge loads lambda,
    the residual wrench, ok, reason and omega (module docstring)."""
    columns = np.ascontiguousarray(wrench.reshape(-1, 6))
    lam = nnls(columns, _WEIGHT, NNLS_ITERATIONS_PER_COLUMN * len(columns))
    residual = columns.T @ lam - _WEIGHT  # net wrench on the stone, units m g and m g L
    ok, axis = (v[0] for v in _verdicts(residual[None], config))
    if ok:
        reason = "balanced"
    elif math.sqrt(residual[3:].dot(residual[3:])) > config.torque_tolerance:
        reason = "tipping"
    else:
        reason = "sliding"
    return lam, residual, bool(ok), reason, axis


def _verdicts(residual: np.ndarray, config: EquilibriumConfig) -> tuple[np.ndarray, np.ndarray]:
    """(B,) balanced and (B, 3) omega of (B, 6) residual wrenches (module docstring): the
    residual torque's direction when it tips, up x the residual force when it only slides."""
    force, torque = residual[:, :3], residual[:, 3:]
    force_fraction = np.sqrt(np.einsum("bi,bi->b", force, force))
    torque_fraction = np.sqrt(np.einsum("bi,bi->b", torque, torque))
    force_ok = force_fraction <= config.force_tolerance
    torque_ok = torque_fraction <= config.torque_tolerance
    ok = force_ok & torque_ok
    axis = np.zeros((len(residual), 3))
    tipping = ~torque_ok
    axis[tipping] = torque[tipping] / torque_fraction[tipping, None]
    sliding = torque_ok & ~force_ok
    slide_axis = np.stack([-force[sliding, 1], force[sliding, 0], np.zeros(int(sliding.sum()))], axis=1)  # UP x residual force
    axis_length = np.hypot(slide_axis[:, 0], slide_axis[:, 1])
    horizontal = axis_length > 1e-6 * force_fraction[sliding]  # vertical: no axis
    slide_axis[horizontal] /= axis_length[horizontal, None]
    slide_axis[~horizontal] = 0.0
    axis[sliding] = slide_axis
    return ok, axis


_WEIGHT = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
_WEIGHT.setflags(write=False)
"""The wrench the contacts must balance: the weight, in units of m g (a read-only constant)."""
