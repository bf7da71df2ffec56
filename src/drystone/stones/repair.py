"""Validation and repair of stone meshes into closed, manifold, outward-oriented single solids.

Paper, "Scanning": each mesh was automatically validated and repaired if necessary (ref. 99,
Attene 2010). The repairs here are the conservative part of that approach: merge duplicate
vertices, drop degenerate and duplicate faces and faces on non-manifold edges, keep the largest
component, close small holes, and orient every face outward. A mesh that would need more
invention than that (large holes, several solids) is refused with the reason.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drystone.errors import AmbiguousScanError, ReconstructionError
from drystone.geometry.sampling import triangle_areas


@dataclass(frozen=True, kw_only=True)
class RepairConfig:
    """Limits of automatic repair."""

    max_hole_area_fraction: float = 0.05
    """Holes may be closed while their patches add at most this fraction of the surface area;
    beyond it repair would invent the stone rather than mend it."""
    second_component_ratio: float = 0.25
    """A second component with at least this fraction of the largest one's area means two
    solids, an error; smaller ones are debris and are dropped."""
    merge_digits: int = 9
    """Vertices equal to this many decimals (of a metre) are merged."""


@dataclass(frozen=True, kw_only=True)
class RepairReport:
    """What repair changed."""

    merged_vertices: int
    removed_faces: int
    """Degenerate, duplicate and non-manifold faces removed."""
    removed_components: int
    filled_holes: int
    filled_area_fraction: float
    reoriented: bool
    """True when the winding had to be made consistent or flipped outward."""


def _boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Vertex loops around the holes, each ordered opposite to the faces' winding."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.sort(edges, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    border = edges[counts[inverse.ravel()] == 1]
    # A border half-edge a->b of a face; the hole's loop runs b->a.
    next_of = {}
    for a, b in border:
        next_of.setdefault(int(b), []).append(int(a))
    loops = []
    while next_of:
        start = next(iter(next_of))
        loop = [start]
        current = start
        while True:
            targets = next_of.get(current)
            if not targets:
                break
            nxt = targets.pop()
            if not targets:
                del next_of[current]
            if nxt == start:
                break
            loop.append(nxt)
            current = nxt
            if len(loop) > len(border):
                break
        if len(loop) >= 3:
            loops.append(np.array(loop))
    return loops


def _non_manifold_faces(faces: np.ndarray) -> np.ndarray:
    """(F,) bool: faces that touch an edge shared by more than two faces."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, inverse, counts = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    bad = (counts[inverse.ravel()] > 2).reshape(3, -1)
    return bad.any(axis=0)


def is_closed_solid(vertices: np.ndarray, faces: np.ndarray) -> tuple[bool, str]:
    """Whether the mesh is watertight, manifold, consistently outward and one edge-connected component."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    if not mesh.is_watertight:
        return False, "not watertight (open edges or edges shared by more than two faces)"
    if not mesh.is_winding_consistent:
        return False, "inconsistent face winding"
    if mesh.body_count != 1:
        return False, f"{mesh.body_count} separate components"
    # Two solids touching at a single vertex (a pinch, as decimation can leave) are one body by
    # their vertices but two surfaces by their edges: VSA and edge finding need one surface.
    from trimesh.graph import connected_components

    if len(connected_components(mesh.face_adjacency, nodes=np.arange(len(faces)), min_len=1)) != 1:
        return False, "faces not edge-connected (solids joined at a vertex)"
    if not mesh.volume > 0:
        return False, f"non-positive enclosed volume {mesh.volume:.3e}"
    return True, "closed solid"


def repair_mesh(
    vertices: np.ndarray, faces: np.ndarray, *, config: RepairConfig = RepairConfig()
) -> tuple[np.ndarray, np.ndarray, RepairReport]:
    """A closed, manifold, consistently outward single solid from a nearly closed mesh.

    vertices: (V, 3) metres; faces: (F, 3). Raises ReconstructionError when the holes are too
    large or the result is still not a valid solid, AmbiguousScanError when the mesh holds two
    solids of similar size.
    """
    import trimesh

    vertices = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ReconstructionError(f"mesh arrays must be (V, 3) and (F, 3), got {vertices.shape} and {faces.shape}")
    if len(faces) < 4:
        raise ReconstructionError(f"a closed solid needs at least 4 faces, got {len(faces)}")

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    vertex_count = len(mesh.vertices)
    mesh.merge_vertices(digits_vertex=config.merge_digits)
    merged = vertex_count - len(mesh.vertices)
    face_count = len(mesh.faces)
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.update_faces(mesh.unique_faces())
    mesh.update_faces(~_non_manifold_faces(np.asarray(mesh.faces)))
    mesh.remove_unreferenced_vertices()
    removed_faces = face_count - len(mesh.faces)
    if len(mesh.faces) < 4:
        raise ReconstructionError("no faces are left after removing degenerate and non-manifold ones")

    parts = mesh.split(only_watertight=False)
    removed_components = 0
    if len(parts) > 1:
        areas = np.array([part.area for part in parts])
        order = np.argsort(areas)[::-1]
        if areas[order[1]] >= config.second_component_ratio * areas[order[0]]:
            raise AmbiguousScanError(
                f"the mesh holds {len(parts)} separate parts, the two largest of {areas[order[0]]:.3g} and "
                f"{areas[order[1]]:.3g} m^2: one stone per mesh"
            )
        mesh = parts[order[0]]
        removed_components = len(parts) - 1

    v = np.asarray(mesh.vertices, dtype=float)
    f = np.asarray(mesh.faces, dtype=np.int64)
    area = float(triangle_areas(v, f).sum())
    loops = _boundary_loops(f)
    patches_v, patches_f, filled_area = [], [], 0.0
    next_index = len(v)
    for loop in loops:
        centre = v[loop].mean(axis=0)
        ring = np.stack([loop, np.roll(loop, -1)], axis=1)
        fan = np.column_stack([ring, np.full(len(ring), next_index)])
        a, b = v[ring[:, 0]] - centre, v[ring[:, 1]] - centre
        filled_area += float(0.5 * np.linalg.norm(np.cross(a, b), axis=1).sum())
        patches_v.append(centre)
        patches_f.append(fan)
        next_index += 1
    if filled_area > config.max_hole_area_fraction * area:
        raise ReconstructionError(
            f"the mesh has {len(loops)} holes whose patches would cover {100 * filled_area / area:.1f} % of its "
            f"surface, more than the {100 * config.max_hole_area_fraction:g} % repair may invent"
        )
    if loops:
        v = np.vstack([v, np.array(patches_v)])
        f = np.vstack([f, *patches_f])

    mesh = trimesh.Trimesh(v, f, process=False)
    consistent = mesh.is_winding_consistent
    trimesh.repair.fix_normals(mesh, multibody=False)
    reoriented = (not consistent) or not np.array_equal(np.asarray(mesh.faces), f)
    ok, reason = is_closed_solid(mesh.vertices, mesh.faces)
    if not ok:
        raise ReconstructionError(f"the mesh could not be repaired into a closed solid: {reason}")
    report = RepairReport(
        merged_vertices=int(merged),
        removed_faces=int(removed_faces),
        removed_components=int(removed_components),
        filled_holes=len(loops),
        filled_area_fraction=filled_area / area,
        reoriented=bool(reoriented),
    )
    return np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.faces, dtype=np.int64), report
