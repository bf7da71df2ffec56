import numpy as np
import pytest
import trimesh

from drystone.errors import AmbiguousScanError, ReconstructionError
from drystone.stones.repair import is_closed_solid, repair_mesh


def test_small_hole_is_closed_and_volume_kept():
    sphere = trimesh.creation.icosphere(4)
    vertices, faces, report = repair_mesh(sphere.vertices, sphere.faces[3:])
    assert is_closed_solid(vertices, faces)[0]
    assert report.filled_holes >= 1
    assert trimesh.Trimesh(vertices, faces).volume == pytest.approx(sphere.volume, rel=1e-3)


def test_large_hole_cannot_be_closed():
    sphere = trimesh.creation.icosphere(4)
    half = sphere.faces[sphere.triangles_center[:, 2] < 0.3]
    with pytest.raises(ReconstructionError, match=r"holes .* % of its surface"):
        repair_mesh(sphere.vertices, half)


def test_inward_winding_and_duplicates_are_fixed():
    box = trimesh.creation.box()
    faces = np.vstack([box.faces[:, ::-1], box.faces[:2, ::-1]])
    vertices, faces, report = repair_mesh(box.vertices, faces)
    assert report.reoriented and report.removed_faces == 2
    assert trimesh.Trimesh(vertices, faces).volume == pytest.approx(1.0)


def test_two_solids_are_refused_and_debris_dropped():
    a = trimesh.creation.box()
    b = trimesh.creation.box()
    b.apply_translation([3.0, 0.0, 0.0])
    both = trimesh.util.concatenate([a, b])
    with pytest.raises(AmbiguousScanError, match="separate parts"):
        repair_mesh(both.vertices, both.faces)
    chip = trimesh.creation.box(extents=[0.1, 0.1, 0.1])
    chip.apply_translation([3.0, 0.0, 0.0])
    with_debris = trimesh.util.concatenate([a, chip])
    vertices, faces, report = repair_mesh(with_debris.vertices, with_debris.faces)
    assert report.removed_components == 1 and len(faces) == 12


def test_two_solids_joined_at_one_vertex_are_not_one_closed_solid():
    # watertight and one body by its vertices, but two surfaces by their edges (a decimation pinch)
    first, second = trimesh.creation.box(), trimesh.creation.box()
    second.apply_translation((1.0, 1.0, 1.0))
    joined = trimesh.util.concatenate([first, second])
    joined.merge_vertices()
    assert len(joined.vertices) == 15 and joined.is_watertight
    closed, reason = is_closed_solid(joined.vertices, joined.faces)
    assert not closed and "edge-connected" in reason
