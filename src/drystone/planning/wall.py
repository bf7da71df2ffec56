"""The target wall: centre surface, the two outer surfaces and the closed bounding volume M_b.

Paper, Geometric planning (Fig. 8A-B): a wall is an open triangle mesh M_c for its centre surface,
offset both ways "with a specified distance and rake angle" into the outer surfaces M_s^-1 and
M_s^1 (or these are given explicitly), which are joined into the closed bounding volume
M_b = (V_s^-1 u V_s^1, F_s^-1 u F_s^1 u F_n), F_n triangulating corresponding naked-border
edges of the two outer surfaces.

Conventions (what rim and seeding code may rely on):

- World frame, metres, z up. ``h`` is the height of a centre vertex above the local bottom edge
  of the centre surface, ``H`` the local wall height (top edge minus bottom edge, both read at
  the vertex's plan position); for parametric walls the bottom edge is the foundation level.
- The +1 side is the side the centre surface's face normals point to (right-hand winding). For
  a parametric wall the normal is ``z x tangent``: walking along the plan path, side +1 is on
  the left, side -1 on the right.
- Offset rule: on side s the outer surface lies at distance
  ``d_s(h) = t_mean / 2 - (h - H / 2) tan(rake_s)`` from the centre, so the wall has its mean
  thickness at mid-height and each face leans inward by tan(rake) per metre. A vertex moves
  along its normal, lengthened so that the planes of its adjacent centre faces are all at d_s
  (the mitre of a polyline corner; plain normal offset on flat parts).
- Outer surfaces keep the centre's topology and winding (vertex i is offset from centre vertex
  i; face normals of both point to side +1). In M_b the vertices are [side -1 | side +1] and the
  faces [side -1 reversed | side +1 | F_n], so every face points outward;
  ``volume_face_side`` labels them -1 / +1 / 0.
- ``bottom_border()`` runs along the lowest naked edge of the centre surface in the direction
  of the path (side +1 on the left), i.e. against the half-edge direction of that border.

A parametric design in TOML (lengths in ``units``, default metres; keys are WallDesign's field
names without the ``_m`` suffix)::

    name = "freestanding"
    units = "m"
    path_xy = [[0.0, 0.0], [10.0, 0.0]]   # plan path control points
    spline = false                         # true: smooth cubic spline through them
    height = 4.0                           # or [[s, height], ...] along the path's arc length
    mean_thickness = 1.7                   # at mid-height
    rake_deg = [3.0, 3.0]                  # (-1 side, +1 side); one number for both
    free_faces = [true, true]              # false: the face is against earth
    foundation_z = 0.0
    segment_length = 0.25                  # mesh resolution along the path
    layer_height = 0.25                    # mesh resolution up the wall

A wall from a centre mesh: ``centre.obj`` beside a sidecar ``centre.toml`` (or one TOML naming
the mesh with ``centre_mesh = "centre.obj"``) holding ``mesh_units``, ``mean_thickness``,
``rake_deg``, ``free_faces``, ``foundation_z``, ``name`` and ``units`` (of its own lengths).
"""

from __future__ import annotations

import functools
import json
import math
import os
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from drystone.config import read_toml
from drystone.errors import InputError
from drystone.geometry.arrays import checked_array
from drystone.geometry.io import MESH_SUFFIXES, read_mesh, unit_scale

if TYPE_CHECKING:
    import trimesh

WALL_PLAUSIBLE_M = (0.5, 1000.0)
"""Largest extent, in metres, that a wall mesh may have once its units are applied."""

BORDER_VERTICAL_COS = 0.5
"""A naked border edge whose in-surface inward direction is within 60 deg of up is a bottom
edge, within 60 deg of down a top edge; the rest are end edges."""

MERGE_TOLERANCE_M = 1e-6
"""Vertices of a loaded mesh closer than this are merged (STL and some OBJ exports are soups)."""

CORNER_CLEARANCE = 1.5
"""Interior stations of a polyline path keep this many times the inner mitre reach from a corner."""

OVERLAP_PROBE_STEP = 1e-5
"""Distance, as a fraction of the wall's size, of the winding-number probes off each face of M_b."""

_SPLINE_SAMPLES_PER_METRE = 200
"""Dense samples of a spline path for its arc length (0.005 m spacing: length error < 1e-6)."""

_DESIGN_KEYS = {
    "name": "name",
    "units": "units",
    "path_xy": "path_xy_m",
    "spline": "spline",
    "height": "height_m",
    "mean_thickness": "mean_thickness_m",
    "rake_deg": "rake_deg",
    "free_faces": "free_faces",
    "foundation_z": "foundation_z_m",
    "segment_length": "segment_length_m",
    "layer_height": "layer_height_m",
}
_MESH_KEYS = ("name", "units", "centre_mesh", "mesh_units", "mean_thickness", "rake_deg", "free_faces", "foundation_z")


def _pair(value: Any, *, name: str, kind: type) -> tuple:
    if isinstance(value, (int, float, bool)) or value is None or len(value) != 2:
        raise InputError(f"{name} must be a pair (-1 side, +1 side), got {value!r}")
    if kind is bool:
        if not all(isinstance(v, (bool, np.bool_)) for v in value):
            raise InputError(f"{name} must be two booleans, got {value!r}")
        return (bool(value[0]), bool(value[1]))
    try:
        return (float(value[0]), float(value[1]))
    except (TypeError, ValueError):
        raise InputError(f"{name} must be two numbers, got {value!r}") from None


def _check_rakes(rake_deg: tuple[float, float]) -> None:
    for side, rake in zip((-1, 1), rake_deg):
        if not (math.isfinite(rake) and -90.0 < rake < 90.0):
            raise InputError(f"rake_deg on side {side:+d} must lie strictly between -90 and 90 degrees, got {rake}")


def _check_thickness(mean_thickness_m: float) -> None:
    if not (math.isfinite(mean_thickness_m) and mean_thickness_m > 0):
        raise InputError(f"mean_thickness_m must be positive (zero or negative thickness), got {mean_thickness_m}")


def _fmt(point: np.ndarray) -> str:
    return "(" + ", ".join(f"{c:.3f}" for c in point) + ") m"


# ---------------------------------------------------------------------------------------------
# The record


@dataclass(frozen=True, kw_only=True)
class WallTarget:
    """The designed wall: centre surface M_c, outer surfaces M_s^-1, M_s^1 and bounding volume M_b."""

    centre_vertices: np.ndarray
    """(Vc, 3) float64, metres, world frame (z up): vertices of the open centre surface M_c."""
    centre_faces: np.ndarray
    """(Fc, 3) int64: faces of M_c; their normals point to side +1."""
    outer_vertices: tuple[np.ndarray, np.ndarray]
    """(Vc, 3) each, metres: M_s^-1 and M_s^1; vertex i is offset from centre vertex i."""
    outer_faces: tuple[np.ndarray, np.ndarray]
    """(Fc, 3) each: the centre's faces (same topology and winding, normals towards side +1)."""
    volume_vertices: np.ndarray
    """(2 Vc, 3) float64, metres: vertices of M_b, side -1's outer vertices then side +1's."""
    volume_faces: np.ndarray
    """(Fb, 3) int64: faces of the closed, watertight, outward M_b: side -1 (reversed), side +1, F_n."""
    volume_face_side: np.ndarray
    """(Fb,) int8: -1 / +1 for faces of the outer surfaces, 0 for the border faces F_n."""
    rake_deg: tuple[float, float]
    """Rake (batter) from the vertical of the -1 and +1 faces, degrees; positive leans inward."""
    free_faces: tuple[bool, bool]
    """Whether the -1 and +1 faces are free; False for a face against earth (retaining wall)."""
    foundation_z_m: float
    """Foundation level, metres, world z."""
    name: str = ""
    """Name of the design."""

    def __post_init__(self) -> None:
        set_ = functools.partial(object.__setattr__, self)
        centre = checked_array(self.centre_vertices, dtype=float, shape=(None, 3), name="centre_vertices")
        faces = checked_array(self.centre_faces, dtype=np.int64, shape=(None, 3), name="centre_faces")
        if len(faces) == 0 or faces.min() < 0 or faces.max() >= len(centre):
            raise ValueError(f"centre_faces must index the {len(centre)} centre vertices")
        set_("centre_vertices", centre)
        set_("centre_faces", faces)
        if len(self.outer_vertices) != 2 or len(self.outer_faces) != 2:
            raise ValueError("outer_vertices and outer_faces must each hold two surfaces (-1 side, +1 side)")
        outer_v = tuple(
            checked_array(v, dtype=float, shape=(len(centre), 3), name=f"outer_vertices[{k}]") for k, v in enumerate(self.outer_vertices)
        )
        outer_f = tuple(checked_array(f, dtype=np.int64, shape=faces.shape, name=f"outer_faces[{k}]") for k, f in enumerate(self.outer_faces))
        if not all(np.array_equal(f, faces) for f in outer_f):
            raise ValueError("outer_faces must have the centre surface's topology (equal to centre_faces)")
        set_("outer_vertices", outer_v)
        set_("outer_faces", outer_f)
        volume_v = checked_array(self.volume_vertices, dtype=float, shape=(None, 3), name="volume_vertices")
        volume_f = checked_array(self.volume_faces, dtype=np.int64, shape=(None, 3), name="volume_faces")
        if len(volume_f) == 0 or volume_f.min() < 0 or volume_f.max() >= len(volume_v):
            raise ValueError(f"volume_faces must index the {len(volume_v)} volume vertices")
        side = checked_array(self.volume_face_side, dtype=np.int8, shape=(len(volume_f),), name="volume_face_side")
        if not np.isin(side, (-1, 0, 1)).all():
            raise ValueError(f"volume_face_side must hold -1, 0 or +1, got {np.unique(side).tolist()}")
        set_("volume_vertices", volume_v)
        set_("volume_faces", volume_f)
        set_("volume_face_side", side)
        rake = _pair(self.rake_deg, name="rake_deg", kind=float)
        _check_rakes(rake)
        set_("rake_deg", rake)
        set_("free_faces", _pair(self.free_faces, name="free_faces", kind=bool))
        if not math.isfinite(self.foundation_z_m):
            raise ValueError(f"foundation_z_m must be finite, got {self.foundation_z_m}")
        set_("foundation_z_m", float(self.foundation_z_m))

    def bottom_border_indices(self) -> np.ndarray:
        """(K,) int64 indices into centre_vertices of the lowest naked edge, ordered along the path."""
        return _border(self.centre_vertices, self.centre_faces).bottom

    def bottom_border(self) -> np.ndarray:
        """(K, 3) metres: V_nb of Eq. 1, the lowest naked-border vertices of M_c, ordered along the path."""
        return self.centre_vertices[self.bottom_border_indices()]

    def centre_vertex_normals(self) -> np.ndarray:
        """(Vc, 3) unit normals of M_c (pointing to side +1): the directions the offsets move along."""
        mitre = _mitre_vectors(self.centre_vertices, self.centre_faces)
        return mitre / np.linalg.norm(mitre, axis=1, keepdims=True)

    def to_trimesh(self) -> trimesh.Trimesh:
        """M_b as a trimesh (not processed: vertex and face order as stored)."""
        import trimesh

        return trimesh.Trimesh(np.array(self.volume_vertices), np.array(self.volume_faces), process=False)

    def centre_trimesh(self) -> trimesh.Trimesh:
        """M_c as a trimesh (not processed)."""
        import trimesh

        return trimesh.Trimesh(np.array(self.centre_vertices), np.array(self.centre_faces), process=False)


@dataclass(frozen=True, kw_only=True)
class WallDesign:
    """A parametric wall: a vertical centre surface over a plan path, offset by thickness and rake."""

    name: str
    """Name of the design."""
    path_xy_m: tuple[tuple[float, float], ...]
    """Plan path control points (x, y), metres, world frame; at least two, open (not a ring)."""
    spline: bool = False
    """Interpolate the path with a natural cubic spline (chord-length parameter) instead of segments."""
    height_m: float | tuple[tuple[float, float], ...]
    """Wall height above the foundation: constant, or (arc length s, height) pairs, s increasing,
    linear in between and held constant beyond the ends."""
    mean_thickness_m: float
    """Thickness at mid-height (the paper's 1.7 m freestanding and 1.8 m retaining walls)."""
    rake_deg: tuple[float, float]
    """Rake of the -1 and +1 faces from the vertical, degrees (3 deg each for the freestanding wall)."""
    free_faces: tuple[bool, bool] = (True, True)
    """Whether the -1 and +1 faces are free; False for a face against earth."""
    foundation_z_m: float = 0.0
    """Foundation level: world z of the bottom edge."""
    segment_length_m: float = 0.25
    """Largest spacing of the centre surface's vertices along the path."""
    layer_height_m: float = 0.25
    """Largest spacing of the centre surface's vertices up the wall."""
    units: str = "m"
    """The unit the design was written in (provenance only: every field here is in metres)."""

    def __post_init__(self) -> None:
        set_ = functools.partial(object.__setattr__, self)
        unit_scale(self.units)
        try:
            path = np.array(self.path_xy_m, dtype=float)
        except (TypeError, ValueError):
            raise InputError(f"path_xy_m must be (x, y) pairs, got {self.path_xy_m!r}") from None
        if path.ndim != 2 or path.shape[1] != 2 or len(path) < 2:
            raise InputError(f"path_xy_m must hold at least two (x, y) points, got shape {path.shape}")
        if not np.all(np.isfinite(path)):
            raise InputError("path_xy_m must be finite")
        steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
        if np.any(steps < 1e-9):
            k = int(np.argmax(steps < 1e-9))
            raise InputError(f"path_xy_m points {k} and {k + 1} coincide at {tuple(path[k])}")
        if np.linalg.norm(path[-1] - path[0]) < 1e-9:
            raise InputError("path_xy_m starts and ends at the same point: closed (ring) walls are not supported")
        set_("path_xy_m", tuple((float(x), float(y)) for x, y in path))
        if not isinstance(self.spline, (bool, np.bool_)):
            raise InputError(f"spline must be true or false, got {self.spline!r}")
        set_("spline", bool(self.spline))
        if isinstance(self.height_m, (int, float)) and not isinstance(self.height_m, bool):
            if not (math.isfinite(self.height_m) and self.height_m > 0):
                raise InputError(f"height_m must be positive, got {self.height_m}")
            set_("height_m", float(self.height_m))
        else:
            try:
                profile = np.array(self.height_m, dtype=float)
            except (TypeError, ValueError):
                raise InputError(f"height_m must be a number or (s, height) pairs, got {self.height_m!r}") from None
            if profile.ndim != 2 or profile.shape[1] != 2 or len(profile) < 1 or not np.all(np.isfinite(profile)):
                raise InputError(f"height_m profile must be finite (s, height) pairs, got {self.height_m!r}")
            if np.any(np.diff(profile[:, 0]) <= 0) or profile[0, 0] < 0:
                raise InputError(f"height_m profile arc lengths must be >= 0 and increasing, got {profile[:, 0].tolist()}")
            if np.any(profile[:, 1] <= 0):
                raise InputError(f"height_m profile heights must be positive, got {profile[:, 1].tolist()}")
            set_("height_m", tuple((float(s), float(h)) for s, h in profile))
        _check_thickness(self.mean_thickness_m)
        set_("mean_thickness_m", float(self.mean_thickness_m))
        rake = _pair(self.rake_deg, name="rake_deg", kind=float)
        _check_rakes(rake)
        set_("rake_deg", rake)
        set_("free_faces", _pair(self.free_faces, name="free_faces", kind=bool))
        if not math.isfinite(self.foundation_z_m):
            raise InputError(f"foundation_z_m must be finite, got {self.foundation_z_m}")
        for field in ("segment_length_m", "layer_height_m"):
            value = getattr(self, field)
            if not (math.isfinite(value) and value > 0):
                raise InputError(f"{field} must be positive, got {value}")
        _check_rake_for_height(self.mean_thickness_m, rake, self.max_height_m)

    @property
    def max_height_m(self) -> float:
        """The largest height of the profile (the profile is linear between its points)."""
        if isinstance(self.height_m, float):
            return self.height_m
        return max(h for _, h in self.height_m)


def _check_rake_for_height(mean_thickness_m: float, rake_deg: tuple[float, float], height_m: float) -> None:
    """Each face must stay on its side of the centre from bottom to top: t > H |tan(rake)|."""
    half = mean_thickness_m / 2
    for side, rake in zip((-1, 1), rake_deg):
        shift = height_m / 2 * abs(math.tan(math.radians(rake)))
        if shift >= half:
            top = mean_thickness_m - height_m / 2 * sum(math.tan(math.radians(r)) for r in rake_deg)
            end = "top" if rake > 0 else "bottom"
            raise InputError(
                f"rake too large for the height: a rake of {rake:g} deg on side {side:+d} over a height of "
                f"{height_m:g} m moves that face {shift:.3f} m at the {end}, not less than half the mean "
                f"thickness {mean_thickness_m:g} m (the wall would be {top:.3f} m thick at the top)"
            )


# ---------------------------------------------------------------------------------------------
# Centre-surface topology


@dataclass(frozen=True)
class _Border:
    loop: np.ndarray
    """(L,) vertex indices of the naked border in half-edge order (edge k joins loop[k], loop[k+1])."""
    kind: np.ndarray
    """(L,) int8 per border edge: -1 bottom, +1 top, 0 end."""
    bottom: np.ndarray
    """(K,) vertex indices of the lowest bottom run, ordered along the path."""


def _half_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(3F, 2) directed half-edges and (3F,) the face of each."""
    edges = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    return edges, np.repeat(np.arange(len(faces)), 3)


def _check_centre_mesh(vertices: Any, faces: Any) -> tuple[np.ndarray, np.ndarray]:
    """The centre mesh as arrays after checking it is one open, manifold, consistently wound sheet."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    vertices = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise InputError(f"centre mesh arrays must be (V, 3) and (F, 3), got {vertices.shape} and {faces.shape}")
    if len(faces) == 0:
        raise InputError("centre mesh has no faces")
    if not np.all(np.isfinite(vertices)):
        raise InputError("centre mesh has non-finite vertex coordinates")
    if faces.dtype.kind not in "iu" or faces.min() < 0 or faces.max() >= len(vertices):
        raise InputError(f"centre mesh faces must be integer indices into its {len(vertices)} vertices")
    faces = faces.astype(np.int64)
    unused = np.setdiff1d(np.arange(len(vertices)), faces)
    if len(unused):
        raise InputError(f"centre mesh has {len(unused)} vertices used by no face (first: {int(unused[0])})")
    scale = float(np.max(np.ptp(vertices, axis=0)))
    tri = vertices[faces]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    degenerate = area2 <= 1e-12 * scale**2
    if degenerate.any():
        k = int(np.argmax(degenerate))
        raise InputError(f"centre mesh has {int(degenerate.sum())} degenerate (zero-area) faces, first near {_fmt(tri[k].mean(0))}")
    half, _ = _half_edges(faces)
    undirected = np.sort(half, axis=1)
    _, edge_id, count = np.unique(undirected, axis=0, return_inverse=True, return_counts=True)
    edge_id = edge_id.ravel()
    if np.any(count > 2):
        k = int(np.argmax(count[edge_id] > 2))
        raise InputError(
            f"centre mesh is non-manifold: {int(np.sum(count > 2))} edges are shared by more than two faces, "
            f"first at {_fmt(vertices[half[k]].mean(0))}"
        )
    _, directed_count = np.unique(half, axis=0, return_counts=True)
    if np.any(directed_count > 1):
        raise InputError("centre mesh winding is inconsistent (neighbouring faces point to opposite sides)")
    boundary = half[count[edge_id] == 1]
    if len(boundary) == 0:
        raise InputError("centre mesh is closed (it has no naked border); the centre surface must be an open sheet")
    starts, outgoing = np.unique(boundary[:, 0], return_counts=True)
    if np.any(outgoing > 1):
        v = int(starts[np.argmax(outgoing > 1)])
        raise InputError(f"centre mesh is non-manifold at vertex {v} {_fmt(vertices[v])}: separate fans meet there")
    n = len(vertices)
    adjacency = coo_matrix((np.ones(len(half)), (half[:, 0], half[:, 1])), shape=(n, n))
    components, _ = connected_components(adjacency, directed=False)
    if components != 1:
        raise InputError(f"centre mesh has {components} separate components; a wall has one centre surface")
    loops = len(_loops(boundary))
    if loops != 1:
        raise InputError(f"centre mesh has {loops} naked border loops (holes); the centre surface must be one sheet with one border")
    return vertices, faces


def _loops(boundary: np.ndarray) -> list[np.ndarray]:
    """Border loops of directed boundary half-edges (one outgoing edge per vertex)."""
    following = dict(zip(boundary[:, 0].tolist(), boundary[:, 1].tolist()))
    loops = []
    while following:
        start = next(iter(following))
        loop = [start]
        v = following.pop(start)
        while v != start:
            loop.append(v)
            v = following.pop(v)
        loops.append(np.array(loop, dtype=np.int64))
    return loops


def _border(vertices: np.ndarray, faces: np.ndarray) -> _Border:
    """The naked border loop of a checked centre mesh, each edge classed bottom, top or end."""
    half, face_of = _half_edges(faces)
    _, edge_id, count = np.unique(np.sort(half, axis=1), axis=0, return_inverse=True, return_counts=True)
    is_boundary = count[edge_id.ravel()] == 1
    boundary, boundary_face = half[is_boundary], face_of[is_boundary]
    loop = _loops(boundary)[0]
    # the face and third vertex of each loop edge
    lookup = {(a, b): f for (a, b), f in zip(boundary.tolist(), boundary_face.tolist())}
    nxt = np.roll(loop, -1)
    edge_faces = np.array([lookup[(a, b)] for a, b in zip(loop.tolist(), nxt.tolist())])
    third = faces[edge_faces]
    third = third[(third != loop[:, None]) & (third != nxt[:, None])]
    a, b, c = vertices[loop], vertices[nxt], vertices[third]
    e = (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
    inward = (c - a) - np.sum((c - a) * e, axis=1, keepdims=True) * e
    inward_z = inward[:, 2] / np.linalg.norm(inward, axis=1)
    kind = np.where(inward_z > BORDER_VERTICAL_COS, -1, np.where(inward_z < -BORDER_VERTICAL_COS, 1, 0)).astype(np.int8)
    if not np.any(kind == -1):
        raise InputError(
            "centre mesh has no bottom edge (no naked border edge with the surface above it): "
            "the centre surface must stand up from its foundation"
        )
    if not np.any(kind == 1):
        raise InputError("centre mesh has no top edge (no naked border edge with the surface below it)")
    # runs of bottom edges along the cyclic loop; the lowest one is V_nb
    is_bottom = kind == -1
    order = np.roll(np.arange(len(loop)), -int(np.argmin(is_bottom)))  # start on a non-bottom edge
    runs, current = [], []
    for k in order:
        if is_bottom[k]:
            current.append(k)
        elif current:
            runs.append(np.array(current))
            current = []
    if current:
        runs.append(np.array(current))
    run_vertices = [np.append(loop[run], nxt[run[-1]]) for run in runs]
    lowest = min(run_vertices, key=lambda run: float(vertices[run, 2].mean()))
    return _Border(loop=loop, kind=kind, bottom=lowest[::-1].copy())


def _mitre_vectors(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) per vertex the vector m with m . n_f = 1 for its adjacent face normals (least squares).

    The direction is the vertex normal; the length is the mitre factor, so offsetting by d m puts
    every adjacent face plane at distance d (a polyline corner's mitre; |m| = 1 on flat parts).
    Faces are weighted by their angle at the vertex, so the triangulation does not bias it.
    """
    tri = vertices[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    A = np.zeros((len(vertices), 3, 3))
    b = np.zeros((len(vertices), 3))
    outer = normal[:, :, None] * normal[:, None, :]
    for k in range(3):
        u = tri[:, (k + 1) % 3] - tri[:, k]
        w = tri[:, (k + 2) % 3] - tri[:, k]
        angle = np.arctan2(np.linalg.norm(np.cross(u, w), axis=1), np.sum(u * w, axis=1))
        np.add.at(A, faces[:, k], angle[:, None, None] * outer)
        np.add.at(b, faces[:, k], angle[:, None] * normal)
    eigenvalues, eigenvectors = np.linalg.eigh(A)
    keep = eigenvalues > 1e-10 * eigenvalues[:, -1:]
    inverse = np.where(keep, 1.0 / np.where(keep, eigenvalues, 1.0), 0.0)
    coefficients = np.einsum("vij,vi->vj", eigenvectors, b) * inverse
    return np.einsum("vij,vj->vi", eigenvectors, coefficients)


def _local_heights(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(V,) height h above the local bottom edge and (V,) local wall height H of each vertex.

    The bottom and top edges are read at each vertex's plan position (the nearest point in plan
    on the bottom and on the top border edges): exact for a vertical wall, whose vertices stand
    above their border vertices.
    """
    border = _border(vertices, faces)
    nxt = np.roll(border.loop, -1)

    def z_at(kind: int) -> np.ndarray:
        a = vertices[border.loop[border.kind == kind]]
        b = vertices[nxt[border.kind == kind]]
        z = np.empty(len(vertices))
        ab = b[:, :2] - a[:, :2]
        length2 = np.maximum(np.sum(ab * ab, axis=1), 1e-300)
        chunk = max(1, 2_000_000 // len(a))
        for start in range(0, len(vertices), chunk):
            p = vertices[start : start + chunk, None, :2]
            t = np.clip(np.sum((p - a[None, :, :2]) * ab[None], axis=2) / length2, 0.0, 1.0)
            gap = p - (a[None, :, :2] + t[..., None] * ab[None])
            nearest = np.argmin(np.sum(gap * gap, axis=2), axis=1)
            rows = np.arange(len(nearest))
            t_near = t[rows, nearest]
            z[start : start + chunk] = a[nearest, 2] + t_near * (b[nearest, 2] - a[nearest, 2])
        return z

    bottom, top = z_at(-1), z_at(1)
    height = top - bottom
    if np.any(height <= 0):
        k = int(np.argmin(height))
        raise InputError(f"centre mesh top edge is not above its bottom edge near {_fmt(vertices[k])}")
    return np.clip(vertices[:, 2] - bottom, 0.0, height), height


# ---------------------------------------------------------------------------------------------
# Offsets and the bounding volume


def _check_no_fold(centre: np.ndarray, outer: np.ndarray, faces: np.ndarray, side: int, offset_m: np.ndarray) -> None:
    """An offset face whose normal turns against the centre's: the offset folds over itself."""
    c, o = centre[faces], outer[faces]
    n_centre = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
    n_centre /= np.linalg.norm(n_centre, axis=1, keepdims=True)
    n_outer = np.cross(o[:, 1] - o[:, 0], o[:, 2] - o[:, 0])
    scale = float(np.max(np.ptp(centre, axis=0)))
    folded = np.sum(n_outer * n_centre, axis=1) <= 1e-12 * scale**2
    if folded.any():
        k = int(np.argmax(folded))
        raise InputError(
            f"self-intersecting offset: the outer surface on side {side:+d} folds over itself at "
            f"{int(folded.sum())} faces, first near {_fmt(c[k].mean(0))}, where the centre surface curves "
            f"or turns more tightly than the offset distance (up to {float(np.max(offset_m)):.3f} m) allows; "
            f"reduce the thickness or the curvature, or lengthen the segments between corners"
        )


def _first_overlap(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, int] | None:
    """A point where the closed mesh overlaps or intersects itself, and at how many faces; None if none.

    A closed, outward mesh without self-intersections has winding number 1 just inside each face
    and 0 just outside; where parts of it overlap (crossing or coinciding surfaces) the numbers are
    2 and 1. This catches what an edge-crossing test misses: coinciding, touching surfaces.
    """
    import igl

    tri = vertices[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    centroid = tri.mean(axis=1)
    step = OVERLAP_PROBE_STEP * float(np.max(np.ptp(vertices, axis=0)))
    queries = np.vstack([centroid - step * normal, centroid + step * normal])
    winding = igl.fast_winding_number(np.ascontiguousarray(vertices), np.ascontiguousarray(faces), queries)
    inside, outside = winding[: len(faces)], winding[len(faces) :]
    bad = (np.abs(inside - 1.0) > 0.5) | (np.abs(outside) > 0.5)
    if not bad.any():
        return None
    return centroid[int(np.argmax(bad))], int(bad.sum())


def _assemble(
    centre: np.ndarray,
    faces: np.ndarray,
    outer_a: np.ndarray,
    outer_b: np.ndarray,
    *,
    rake_deg: tuple[float, float],
    free_faces: tuple[bool, bool],
    foundation_z_m: float,
    name: str,
) -> WallTarget:
    """M_b from the two outer surfaces (Fig. 8B), after checking the result is a valid solid."""
    from drystone.stones.repair import is_closed_solid

    n = len(centre)
    border = _border(centre, faces)
    a, b = border.loop, np.roll(border.loop, -1)
    # F_n: each naked centre half-edge a->b becomes the quad a, b, b', a' (primes on side +1), which
    # holds the twins of a->b on side -1 (reversed) and of a'->b' on side +1.
    quads = np.stack([np.stack([a, b, b + n], axis=1), np.stack([a, b + n, a + n], axis=1)], axis=1).reshape(-1, 3)
    volume_vertices = np.vstack([outer_a, outer_b])
    volume_faces = np.vstack([faces[:, ::-1], faces + n, quads])
    side = np.concatenate([np.full(len(faces), -1), np.full(len(faces), 1), np.zeros(len(quads))]).astype(np.int8)
    overlap = _first_overlap(volume_vertices, volume_faces)
    if overlap is not None:
        point, count = overlap
        raise InputError(
            f"self-intersecting offsets: the bounding volume intersects itself near {_fmt(point)} "
            f"({count} faces lie inside another part of it): parts of the wall overlap (a path curving more "
            f"tightly than the offset distance, crossing itself, or parts of the wall closer together than "
            f"its thickness)"
        )
    ok, reason = is_closed_solid(volume_vertices, volume_faces)
    if not ok:
        raise InputError(f"the bounding volume of wall {name!r} is not a valid closed solid: {reason}")
    return WallTarget(
        centre_vertices=centre,
        centre_faces=faces,
        outer_vertices=(outer_a, outer_b),
        outer_faces=(faces, faces),
        volume_vertices=volume_vertices,
        volume_faces=volume_faces,
        volume_face_side=side,
        rake_deg=rake_deg,
        free_faces=free_faces,
        foundation_z_m=foundation_z_m,
        name=name,
    )


# ---------------------------------------------------------------------------------------------
# Public constructors


def wall_from_centre_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    mean_thickness_m: float,
    rake_deg: tuple[float, float] = (0.0, 0.0),
    free_faces: tuple[bool, bool] = (True, True),
    foundation_z_m: float | None = None,
    name: str = "",
) -> WallTarget:
    """The wall whose centre surface M_c is the open mesh (vertices (V, 3) metres, faces (F, 3)).

    Offsets by the rule of the module docstring. ``foundation_z_m`` defaults to the lowest z of
    the bottom border. Convert file units first (``geometry.io.read_mesh(path, units=...)``) or use
    ``load_wall``. Raises InputError for a non-manifold, closed, multi-part or degenerate mesh,
    a non-positive thickness, a rake too large for the height, or offsets that self-intersect.
    """
    vertices, faces = _check_centre_mesh(vertices, faces)
    _check_thickness(mean_thickness_m)
    rake = _pair(rake_deg, name="rake_deg", kind=float)
    _check_rakes(rake)
    free = _pair(free_faces, name="free_faces", kind=bool)
    h, H = _local_heights(vertices, faces)
    _check_rake_for_height(float(mean_thickness_m), rake, float(H.max()))
    mitre = _mitre_vectors(vertices, faces)
    if not np.all(np.isfinite(mitre)) or np.any(np.linalg.norm(mitre, axis=1) < 0.5):
        raise InputError("centre mesh folds back on itself (a vertex whose faces point to opposite sides)")
    offsets = []
    for side, rake_s in zip((-1, 1), rake):
        # the offset rule: mean thickness at mid-height, inward by tan(rake) per metre of height
        d = mean_thickness_m / 2 - (h - H / 2) * math.tan(math.radians(rake_s))
        if np.any(d <= 0):
            k = int(np.argmin(d))
            raise InputError(
                f"rake too large for the height: the side {side:+d} face (rake {rake_s:g} deg) crosses the centre "
                f"surface near {_fmt(vertices[k])}, where the wall is {H[k]:.3f} m high"
            )
        outer = vertices + side * d[:, None] * mitre
        _check_no_fold(vertices, outer, faces, side, d * np.linalg.norm(mitre, axis=1))
        offsets.append(outer)
    if foundation_z_m is None:
        foundation_z_m = float(vertices[_border(vertices, faces).bottom, 2].min())
    return _assemble(
        vertices, faces, offsets[0], offsets[1], rake_deg=rake, free_faces=free, foundation_z_m=float(foundation_z_m), name=name
    )


def wall_from_outer_surfaces(
    centre_vertices: np.ndarray,
    centre_faces: np.ndarray,
    outer_a_vertices: np.ndarray,
    outer_b_vertices: np.ndarray,
    *,
    rake_deg: tuple[float, float] = (0.0, 0.0),
    free_faces: tuple[bool, bool] = (True, True),
    foundation_z_m: float | None = None,
    name: str = "",
) -> WallTarget:
    """The wall with explicitly given outer surfaces M_s^-1 (a) and M_s^1 (b), metres.

    Both have the centre's topology: vertex i of each corresponds to centre vertex i. ``rake_deg``
    is recorded as designed (not used to build). Raises InputError when an outer surface is not on
    its side of the centre, folds over, or the volume they bound intersects itself.
    """
    vertices, faces = _check_centre_mesh(centre_vertices, centre_faces)
    rake = _pair(rake_deg, name="rake_deg", kind=float)
    _check_rakes(rake)
    free = _pair(free_faces, name="free_faces", kind=bool)
    normal = _mitre_vectors(vertices, faces)
    outers = []
    for side, label, outer in ((-1, "outer_a_vertices", outer_a_vertices), (1, "outer_b_vertices", outer_b_vertices)):
        outer = np.asarray(outer, dtype=float)
        if outer.shape != vertices.shape:
            raise InputError(f"{label} must have the centre's shape {vertices.shape}, got {outer.shape}")
        if not np.all(np.isfinite(outer)):
            raise InputError(f"{label} must be finite")
        distance = side * np.sum((outer - vertices) * normal, axis=1)
        if np.any(distance <= 0):
            k = int(np.argmin(distance))
            raise InputError(
                f"{label} is not on the side {side:+d} of the centre surface at {int(np.sum(distance <= 0))} "
                f"vertices (zero or negative thickness), first at {_fmt(vertices[k])}"
            )
        _check_no_fold(vertices, outer, faces, side, distance)
        outers.append(outer)
    if foundation_z_m is None:
        foundation_z_m = float(vertices[_border(vertices, faces).bottom, 2].min())
    return _assemble(
        vertices, faces, outers[0], outers[1], rake_deg=rake, free_faces=free, foundation_z_m=float(foundation_z_m), name=name
    )


def _sample_polyline(points: np.ndarray, design: WallDesign) -> tuple[np.ndarray, np.ndarray]:
    """Stations along a polyline: every corner, and evenly spaced ones between, clear of corners.

    On the inner side of a corner the mitred offset reaches d tan(turn / 2) along each segment; a
    station closer to the corner than that would offset past the mitre and fold the outer surface
    over. So interior stations keep CORNER_CLEARANCE times that distance from each corner (the
    faces are flat along a straight segment, so nothing of the shape is lost).
    """
    steps = np.diff(points, axis=0)
    lengths = np.linalg.norm(steps, axis=1)
    direction = steps / lengths[:, None]
    turn = np.arccos(np.clip(np.sum(direction[:-1] * direction[1:], axis=1), -1.0, 1.0))
    max_offset = design.mean_thickness_m / 2 + design.max_height_m / 2 * max(abs(math.tan(math.radians(r))) for r in design.rake_deg)
    corner = np.concatenate([[0.0], CORNER_CLEARANCE * max_offset * np.tan(turn / 2), [0.0]])
    stations, arc = [points[:1]], [np.zeros(1)]
    start = 0.0
    for k, (a, length) in enumerate(zip(points[:-1], lengths)):
        low, high = corner[k], length - corner[k + 1]
        if high - low > 1e-9:
            count = max(1, math.ceil((high - low) / design.segment_length_m - 1e-9))
            t = low + (high - low) * np.arange(count + 1) / count
            t = t[(t > 1e-9) & (t < length - 1e-9)]
        else:
            t = np.zeros(0)
        t = np.append(t, length)
        stations.append(a + t[:, None] * direction[k])
        arc.append(start + t)
        start += length
    return np.vstack(stations), np.concatenate(arc)


def _sample_path(design: WallDesign) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) plan stations along the design's path and (N,) their arc lengths, metres."""
    points = np.array(design.path_xy_m)
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    if not design.spline:
        return _sample_polyline(points, design)
    from scipy.integrate import cumulative_trapezoid
    from scipy.interpolate import CubicSpline

    chord = np.concatenate([[0.0], np.cumsum(steps)])
    curve = CubicSpline(chord, points, bc_type="natural")
    dense = np.linspace(0.0, chord[-1], max(1000, int(_SPLINE_SAMPLES_PER_METRE * chord[-1])))
    arc = cumulative_trapezoid(np.linalg.norm(curve(dense, 1), axis=1), dense, initial=0.0)
    count = max(1, math.ceil(arc[-1] / design.segment_length_m - 1e-9))
    s = np.linspace(0.0, arc[-1], count + 1)
    return curve(np.interp(s, arc, dense)), s


def centre_mesh_from_design(design: WallDesign) -> tuple[np.ndarray, np.ndarray]:
    """The vertical centre surface of a design: vertices (N (L+1), 3) metres and faces.

    Vertex i (L + 1) + j is station i along the path at height H_i j / L above the foundation.
    Faces are wound so that their normals point left of the path direction (side +1).
    """
    xy, s = _sample_path(design)
    if isinstance(design.height_m, float):
        height = np.full(len(s), design.height_m)
    else:
        profile = np.array(design.height_m)
        height = np.interp(s, profile[:, 0], profile[:, 1])
    layers = max(1, math.ceil(float(height.max()) / design.layer_height_m - 1e-9))
    fraction = np.arange(layers + 1) / layers
    z = design.foundation_z_m + height[:, None] * fraction[None, :]
    vertices = np.column_stack(
        [np.repeat(xy[:, 0], layers + 1), np.repeat(xy[:, 1], layers + 1), z.ravel()]
    )
    i, j = np.meshgrid(np.arange(len(s) - 1), np.arange(layers), indexing="ij")
    v00 = (i * (layers + 1) + j).ravel()
    v10, v01, v11 = v00 + layers + 1, v00 + 1, v00 + layers + 2
    # (up) x (along) points left of the path: normal = z x tangent
    faces = np.stack([np.stack([v00, v01, v11], axis=1), np.stack([v00, v11, v10], axis=1)], axis=1).reshape(-1, 3)
    return vertices, faces


def wall_from_design(design: WallDesign) -> WallTarget:
    """The wall of a parametric design: its vertical centre surface offset by thickness and rake."""
    vertices, faces = centre_mesh_from_design(design)
    return wall_from_centre_mesh(
        vertices,
        faces,
        mean_thickness_m=design.mean_thickness_m,
        rake_deg=design.rake_deg,
        free_faces=design.free_faces,
        foundation_z_m=design.foundation_z_m,
        name=design.name,
    )


# ---------------------------------------------------------------------------------------------
# Files


def _toml_units(data: dict[str, Any], units: str | None, where: str) -> float:
    written = data.get("units")
    if written is not None and units is not None and written != units:
        raise InputError(f"{where} says units = {written!r} but units={units!r} was passed")
    return unit_scale(written or units or "m")


def _design_from_dict(data: dict[str, Any], *, name: str, units: str | None = None, where: str = "wall design") -> WallDesign:
    unknown = sorted(set(data) - set(_DESIGN_KEYS))
    if unknown:
        raise InputError(f"unknown keys {unknown} in {where}; known: {sorted(_DESIGN_KEYS)}")
    missing = sorted({"path_xy", "height", "mean_thickness", "rake_deg"} - set(data))
    if missing:
        raise InputError(f"{where} is missing {missing}")
    scale = _toml_units(data, units, where)
    values: dict[str, Any] = {"name": name, "units": data.get("units") or units or "m"}
    for key, value in data.items():
        field = _DESIGN_KEYS[key]
        if key in ("name", "units"):
            values[field] = value
            continue
        try:
            if key == "path_xy":
                value = tuple((float(x) * scale, float(y) * scale) for x, y in value)
            elif key == "height":
                value = (
                    float(value) * scale
                    if isinstance(value, (int, float))
                    else tuple((float(s) * scale, float(h) * scale) for s, h in value)
                )
            elif key in ("mean_thickness", "foundation_z", "segment_length", "layer_height"):
                value = float(value) * scale
            elif key == "rake_deg":
                value = (float(value), float(value)) if isinstance(value, (int, float)) else tuple(value)
            elif key == "free_faces":
                value = tuple(value)
        except (TypeError, ValueError):
            raise InputError(f"{key} in {where} has the wrong form: {value!r}") from None
        values[field] = value
    return WallDesign(**values)


def load_wall_design(path: str | os.PathLike) -> WallDesign:
    """The parametric design in a TOML file (module docstring); unknown keys raise InputError."""
    path = Path(path)
    return _design_from_dict(read_toml(path, what="wall file"), name=path.stem, where=f"wall design {path.name!r}")


def _merge_vertices(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge coincident vertices (within MERGE_TOLERANCE_M), keeping first-occurrence order."""
    key = np.round(vertices / MERGE_TOLERANCE_M).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    faces = rank[inverse.ravel()][faces]
    vertices = vertices[first[order]]
    used = np.unique(faces)
    if len(used) < len(vertices):
        remap = np.full(len(vertices), -1)
        remap[used] = np.arange(len(used))
        vertices, faces = vertices[used], remap[faces]
    return vertices, faces


def _wall_from_mesh_file(
    mesh_path: Path,
    settings: dict[str, Any],
    *,
    where: str,
    mesh_units: str | None,
    overrides: dict[str, Any],
) -> WallTarget:
    unknown = sorted(set(settings) - set(_MESH_KEYS))
    if unknown:
        raise InputError(f"unknown keys {unknown} in {where}; known: {sorted(_MESH_KEYS)}")
    scale = unit_scale(settings.get("units", "m"))
    mesh_units = mesh_units or settings.get("mesh_units")
    if mesh_units is None:
        raise InputError(
            f"the units of wall mesh {mesh_path.name!r} are not given: pass units= or set mesh_units in {where} "
            "(a wall's size does not tell cm from mm)"
        )
    parameters = {
        "mean_thickness_m": settings["mean_thickness"] * scale if "mean_thickness" in settings else None,
        "rake_deg": settings.get("rake_deg"),
        "free_faces": settings.get("free_faces"),
        "foundation_z_m": settings["foundation_z"] * scale if "foundation_z" in settings else None,
        "name": settings.get("name", mesh_path.stem),
    }
    parameters.update({k: v for k, v in overrides.items() if v is not None})
    if parameters["mean_thickness_m"] is None:
        raise InputError(
            f"wall mesh {mesh_path.name!r} needs a mean thickness: pass mean_thickness_m= or set mean_thickness "
            f"in a sidecar {mesh_path.with_suffix('.toml').name!r}"
        )
    if isinstance(parameters["rake_deg"], (int, float)):
        parameters["rake_deg"] = (parameters["rake_deg"], parameters["rake_deg"])
    parameters = {k: (tuple(v) if isinstance(v, list) else v) for k, v in parameters.items() if v is not None}
    vertices, faces, _ = read_mesh(mesh_path, units=mesh_units, plausible_m=WALL_PLAUSIBLE_M)
    vertices, faces = _merge_vertices(vertices, faces)
    return wall_from_centre_mesh(vertices, faces, **parameters)


def load_wall(
    path: str | os.PathLike,
    *,
    units: str | None = None,
    mean_thickness_m: float | None = None,
    rake_deg: tuple[float, float] | None = None,
    free_faces: tuple[bool, bool] | None = None,
    foundation_z_m: float | None = None,
    name: str | None = None,
) -> WallTarget:
    """The wall in a file: a TOML design, a TOML naming a centre mesh, or a centre mesh.

    ``units`` is the unit of the file: for a mesh its coordinates' (required, here or as
    ``mesh_units`` in the sidecar TOML ``<stem>.toml`` beside it); for a TOML the unit of its
    lengths when it has no ``units`` key. For a mesh, the keyword arguments override the sidecar
    and must supply ``mean_thickness_m`` when there is none.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    overrides = {
        "mean_thickness_m": mean_thickness_m,
        "rake_deg": rake_deg,
        "free_faces": free_faces,
        "foundation_z_m": foundation_z_m,
        "name": name,
    }
    if suffix == ".toml":
        data = read_toml(path, what="wall file")
        if "centre_mesh" not in data:
            given = {k: v for k, v in overrides.items() if v is not None}
            if given:
                raise InputError(f"{sorted(given)} apply to mesh walls; {path.name!r} is a parametric design")
            design = _design_from_dict(data, name=path.stem, units=units, where=f"wall design {path.name!r}")
            return wall_from_design(design)
        _toml_units(data, units, f"wall file {path.name!r}")
        if units is not None:
            data = {**data, "units": units}
        return _wall_from_mesh_file(
            path.parent / data["centre_mesh"], data, where=f"wall file {path.name!r}", mesh_units=None, overrides=overrides
        )
    if suffix in MESH_SUFFIXES:
        sidecar = path.with_suffix(".toml")
        settings = read_toml(sidecar, what="wall file") if sidecar.is_file() else {}
        if "centre_mesh" in settings:
            raise InputError(f"sidecar {sidecar.name!r} of a mesh must not name another centre_mesh")
        where = f"sidecar {sidecar.name!r}" if settings else "the keyword arguments"
        return _wall_from_mesh_file(path, settings, where=where, mesh_units=units, overrides=overrides)
    raise InputError(f"wall file {path.name!r}: suffix must be .toml or one of {MESH_SUFFIXES}")


def example_names() -> tuple[str, ...]:
    """Names of the walls shipped with drystone (``planning/walls/*.toml``)."""
    folder = resources.files("drystone.planning").joinpath("walls")
    return tuple(sorted(entry.name[: -len(".toml")] for entry in folder.iterdir() if entry.name.endswith(".toml")))


@functools.lru_cache(maxsize=None)
def example_wall(name: str) -> WallTarget:
    """A shipped wall: ``"freestanding"`` (the paper's 10 m x 1.7 m x 4 m, 3 deg rake) or
    ``"retaining_curved"`` (a curved retaining section, 1.8 m mean, 11.3 deg free face)."""
    return wall_from_design(example_design(name))


def example_design(name: str) -> WallDesign:
    """The parametric design of a shipped wall."""
    names = example_names()
    if name not in names:
        raise InputError(f"no example wall {name!r}; available: {list(names)}")
    text = resources.files("drystone.planning").joinpath("walls", f"{name}.toml").read_text()
    data = tomllib.loads(text)
    return _design_from_dict(data, name=name, where=f"example wall {name!r}")


def parse_wall_design(text: str, *, name: str = "wall") -> WallDesign:
    """The parametric design in TOML ``text`` (as `load_wall_design` reads from a file)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise InputError(f"wall design {name!r} is not valid TOML: {error}") from None
    return _design_from_dict(data, name=str(data.get("name", name)), where=f"wall design {name!r}")


def wall_design_toml(design: WallDesign) -> str:
    """``design`` as TOML text in metres, which `parse_wall_design` reads back to an equal design."""
    def number(value: float) -> str:
        return repr(float(value))

    def pairs(values) -> str:
        return "[" + ", ".join(f"[{number(a)}, {number(b)}]" for a, b in values) + "]"

    height = number(design.height_m) if isinstance(design.height_m, (int, float)) else pairs(design.height_m)
    lines = [
        f"name = {json.dumps(design.name)}",
        'units = "m"',
        f"path_xy = {pairs(design.path_xy_m)}",
        f"spline = {'true' if design.spline else 'false'}",
        f"height = {height}",
        f"mean_thickness = {number(design.mean_thickness_m)}",
        f"rake_deg = [{number(design.rake_deg[0])}, {number(design.rake_deg[1])}]",
        f"free_faces = [{', '.join('true' if f else 'false' for f in design.free_faces)}]",
        f"foundation_z = {number(design.foundation_z_m)}",
        f"segment_length = {number(design.segment_length_m)}",
        f"layer_height = {number(design.layer_height_m)}",
    ]
    return "\n".join(lines) + "\n"
