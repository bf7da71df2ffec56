"""Shared fixtures: seeded generators, the path of the real data folder, and small valid `Stone`
records built directly from boxes, with every part from the box formulas (`make_box_stone`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture
def shared_data() -> Path:
    """../shared/data beside the project; the test skips with a reason when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder {SHARED_DATA} is absent (see ../shared/data/README.md)")
    return SHARED_DATA


# --- box stones ------------------------------------------------------------------------------

from collections.abc import Callable

import numpy as np
import pytest
import trimesh

from drystone.geometry.distance_field import distance_field_from_mesh
from drystone.stones.record import Edges, FormDescriptors, MassProperties, MetaFaces, Stone

GRANITE_DENSITY_KG_M3 = 2650.0


def _zingg_class(elongation: float, flatness: float) -> str:
    """Zingg (1935): I/L and S/I against 2/3."""
    if elongation > 2 / 3:
        return "equant" if flatness > 2 / 3 else "disc"
    return "rod" if flatness > 2 / 3 else "blade"


def make_box_stone(
    stone_id: str = "box-1",
    *,
    extents_m: tuple[float, float, float] = (0.4, 0.3, 0.12),
    density_kg_m3: float = GRANITE_DENSITY_KG_M3,
    n_edges: int = 3,
) -> Stone:
    """A box stone: x, y, z along L >= I >= S, centred at the origin.

    The low-resolution mesh is the 12-triangle box, the full one its subdivision (48 triangles);
    meta-faces are the six sides; ``n_edges`` of the twelve box edges carry frames, FPFH zeros.
    """
    a, b, c = (float(e) for e in extents_m)
    if not a >= b >= c:
        raise ValueError(f"extents_m must be sorted L >= I >= S, got {extents_m}")
    low = trimesh.creation.box(extents=(a, b, c))
    full = low.subdivide()

    volume = a * b * c
    mass = volume * density_kg_m3
    area = 2 * (a * b + b * c + c * a)
    mass_properties = MassProperties(
        volume_m3=volume,
        density_kg_m3=density_kg_m3,
        mass_kg=mass,
        centroid=np.zeros(3),
        inertia_kg_m2=np.diag([b * b + c * c, a * a + c * c, a * a + b * b]) * mass / 12,
        surface_area_m2=area,
    )

    # Region 2 * axis + (1 if the outward normal is positive): -x, +x, -y, +y, -z, +z.
    normals = np.asarray(low.face_normals)
    axis = np.argmax(np.abs(normals), axis=1)
    labels = 2 * axis + (normals[np.arange(len(normals)), axis] > 0)
    region_normals = np.zeros((6, 3))
    for region in range(6):
        region_normals[region, region // 2] = 1.0 if region % 2 else -1.0
    face_areas = np.asarray(low.area_faces)
    face_centroids = np.asarray(low.triangles_center)
    region_areas = np.bincount(labels, weights=face_areas, minlength=6)
    region_centroids = np.stack(
        [np.bincount(labels, weights=face_areas * face_centroids[:, k], minlength=6) for k in range(3)], axis=1
    ) / region_areas[:, None]
    region_axis = np.arange(6) // 2
    adjacency = region_axis[:, None] != region_axis[None, :]
    meta_faces = MetaFaces(
        face_labels=labels,
        normals=region_normals,
        areas_m2=region_areas,
        centroids=region_centroids,
        errors=np.zeros(6),
        adjacency=adjacency,
    )

    half = np.array([a, b, c]) / 2
    pairs = [(i, j) for i in range(6) for j in range(i + 1, 6) if adjacency[i, j]][:n_edges]
    midpoints, directions, lengths, frames = [], [], [], []
    for i, j in pairs:
        n_a, n_b = region_normals[i], region_normals[j]
        direction = np.cross(n_a, n_b)  # so that y = n_a x direction = -n_b points into face a
        midpoints.append(half * (n_a + n_b))
        directions.append(direction)
        lengths.append(float(np.abs(direction) @ np.array([a, b, c])))
        pair_frames = []
        for z, x in ((n_a, direction), (n_b, -direction)):
            frame = np.eye(4)
            frame[:3, :3] = np.column_stack([x, np.cross(z, x), z])
            frame[:3, 3] = half * (n_a + n_b)
            pair_frames.append(frame)
        frames.append(pair_frames)
    n = len(pairs)
    edges = Edges(
        region_pairs=np.array(pairs, dtype=np.int64).reshape(n, 2),
        midpoints=np.array(midpoints).reshape(n, 3),
        directions=np.array(directions).reshape(n, 3),
        lengths_m=np.array(lengths).reshape(n),
        T_stone_edge=np.array(frames).reshape(n, 2, 4, 4),
        fpfh=np.zeros((n, 33)),
    )

    elongation, flatness = b / a, c / b
    form = FormDescriptors(
        dimensions_m=np.array([a, b, c]),
        zingg_class=_zingg_class(elongation, flatness),
        sphericity=float(np.pi ** (1 / 3) * (6 * volume) ** (2 / 3) / area),
        flatness=flatness,
        elongation=elongation,
        rectangularity=1.0,
        convexity=1.0,
        stackability=1.0,
    )
    field = distance_field_from_mesh(full.vertices, full.faces, margin_m=0.05, max_nodes_per_axis=12)
    return Stone(
        id=stone_id,
        vertices=full.vertices,
        faces=full.faces,
        low_vertices=low.vertices,
        low_faces=low.faces,
        mass=mass_properties,
        meta_faces=meta_faces,
        edges=edges,
        form=form,
        distance_field=field,
        T_source_stone=np.eye(4),
        provenance={"source": "generated", "generator": "tests/twin/conftest.py box", "extents_m": [a, b, c]},
    )


@pytest.fixture(scope="session")
def make_stone() -> Callable[..., Stone]:
    """The factory `make_box_stone`, for tests that need several stones."""
    return make_box_stone


@pytest.fixture
def stone() -> Stone:
    """One 0.4 x 0.3 x 0.12 m box stone with three edges."""
    return make_box_stone("box-1")
