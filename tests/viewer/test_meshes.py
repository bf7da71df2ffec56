"""Stone meshes read straight from the twin's blobs, and their previews."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from drystone.errors import StorageError
from drystone.twin.database import Inventory
from drystone.viewer.meshes import MeshReader, RecordMeshes, preview_mesh
from drystone.viewer.state import ViewerConfig


def test_mesh_reader_returns_the_stored_meshes_only(tmp_path, make_stone):
    path = tmp_path / "twin.db"
    stones = [make_stone("a"), make_stone("b", extents_m=(0.5, 0.2, 0.1))]
    with Inventory(path) as inventory:
        inventory.add_many(stones)
        for reader in (MeshReader(f"sqlite:///{path}"), RecordMeshes(inventory)):
            low = reader.meshes(["b", "missing", "a", "b"])
            assert set(low) == {"a", "b"}
            np.testing.assert_allclose(low["b"][0], stones[1].low_vertices, atol=1e-7)
            np.testing.assert_array_equal(low["b"][1], stones[1].low_faces)
            full = reader.meshes(["a"], full=True)
            assert full["a"][1].shape == stones[0].faces.shape and full["a"][0].dtype == np.float32
            reader.close()
    closed = MeshReader(f"sqlite:///{path}")
    closed.close()
    with pytest.raises(StorageError, match="closed"):
        closed.meshes(["a"])


def test_preview_is_a_coarse_copy_of_the_same_shape():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.5)  # 1280 faces
    vertices, faces = preview_mesh((sphere.vertices, sphere.faces), faces=120)
    assert 100 <= len(faces) <= 130
    assert faces.max() < len(vertices)
    radii = np.linalg.norm(vertices, axis=1)
    assert 0.45 < radii.min() and radii.max() < 0.55  # still the sphere, within 10 %
    small = (sphere.vertices[:4], np.array([[0, 1, 2], [0, 2, 3]]))
    assert preview_mesh(small, faces=120) is small  # nothing to decimate
    assert preview_mesh((sphere.vertices, sphere.faces), faces=0)[1].shape == sphere.faces.shape


def test_the_default_first_pass_is_coarse_but_keeps_the_shape():
    # The default preview is what a thousand-stone wall is first drawn with: a few dozen faces,
    # and still the stone (a software renderer's frame time grows with the triangles drawn).
    target = ViewerConfig().preview_faces
    assert 30 <= target <= 100
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    vertices, faces = preview_mesh((sphere.vertices, sphere.faces), faces=target)
    assert len(faces) <= 1.5 * target
    coarse = trimesh.Trimesh(vertices, faces, process=False)
    assert coarse.is_watertight
    assert abs(coarse.volume / sphere.volume - 1.0) < 0.2  # the mass of the stone stays where it was
    np.testing.assert_allclose(coarse.extents, sphere.extents, rtol=0.15)
