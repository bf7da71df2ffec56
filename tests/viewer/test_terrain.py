"""Terrain for the viewer: a folder of height maps by role, their differences, coloured meshes."""

from __future__ import annotations

import numpy as np
import pytest

from drystone.errors import InputError
from drystone.excavation.heightmap import HeightMap, write_esri_ascii
from drystone.viewer.terrain import difference_maps, difference_summary, load_terrain, terrain_mesh


def _slope(heights_offset_m: float = 0.0, *, nx: int = 6, ny: int = 4) -> HeightMap:
    x = np.arange(nx) * 0.5
    heights = np.tile(0.1 * x, (ny, 1)) + heights_offset_m
    return HeightMap(heights_m=heights, cell_size_m=0.5, origin_m=np.array([10.0, 20.0]))


def write_terrain(folder, *, offsets=(0.0, -0.5, -0.4)):
    """survey.asc, design.asc and final.asc (what excavate's --out and its inputs hold)."""
    folder.mkdir(exist_ok=True)
    for name, offset in zip(("survey", "design", "final"), offsets):
        write_esri_ascii(folder / f"{name}.asc", _slope(offset))
    return folder


def test_load_terrain_by_role_and_differences(tmp_path):
    folder = write_terrain(tmp_path / "run")
    write_esri_ascii(folder / "snapshot_3.asc", _slope(-0.2))
    maps = load_terrain(folder)
    assert list(maps) == ["surveyed", "designed", "current", "snapshot_3"]
    np.testing.assert_allclose(maps["current"].heights_m - maps["surveyed"].heights_m, -0.4)
    differences = difference_maps(maps)
    assert set(differences) == {"current - designed", "designed - surveyed", "current - surveyed"}
    np.testing.assert_allclose(differences["current - designed"].heights_m, 0.1, atol=1e-9)
    summary = difference_summary(differences["designed - surveyed"])
    cells = 6 * 4 * 0.25  # m^2
    assert summary["mean_m"] == pytest.approx(-0.5)
    assert summary["below_m3"] == pytest.approx(0.5 * cells) and summary["above_m3"] == 0.0


def test_differences_need_one_grid(tmp_path):
    folder = tmp_path / "run"
    folder.mkdir()
    write_esri_ascii(folder / "survey.asc", _slope())
    write_esri_ascii(folder / "final.asc", _slope(nx=7))
    assert difference_maps(load_terrain(folder)) == {}


def test_terrain_folder_errors(tmp_path):
    with pytest.raises(InputError, match="not a folder"):
        load_terrain(tmp_path / "nowhere")
    (tmp_path / "notes.txt").write_text("no maps")
    with pytest.raises(InputError, match="holds no height map"):
        load_terrain(tmp_path)


def test_terrain_mesh_drops_squares_without_data_and_colours_by_value():
    heights = np.arange(12, dtype=float).reshape(3, 4)
    heights[0, 0] = np.nan
    heightmap = HeightMap(heights_m=heights, cell_size_m=1.0, origin_m=np.array([0.0, 0.0]))
    vertices, faces, colours = terrain_mesh(heightmap, colormap="viridis")
    assert vertices.shape == (12, 3) and colours.shape == (12, 4)
    assert len(faces) == 2 * (6 - 1)  # 2 x 3 squares, one touches the missing cell
    np.testing.assert_allclose(vertices[5], [1.0, 1.0, 5.0])
    # Counter-clockwise from above: every triangle's normal points up.
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    assert np.all(np.cross(b - a, c - a)[:, 2] > 0)
    import matplotlib

    np.testing.assert_array_equal(colours[11, :3], (np.array(matplotlib.colormaps["viridis"](1.0)[:3]) * 255).astype(np.uint8))
    _, _, fixed = terrain_mesh(heightmap, values=np.zeros((3, 4)), value_range=(-1.0, 1.0), colormap="RdBu_r")
    np.testing.assert_array_equal(fixed[1], fixed[2])  # one value, one colour
    big = HeightMap(heights_m=np.zeros((600, 300)), cell_size_m=0.1, origin_m=np.zeros(2))
    vertices, _, _ = terrain_mesh(big, max_cells_per_axis=256)
    assert len(vertices) == 200 * 100  # every third cell
    with pytest.raises(InputError, match="values must have"):
        terrain_mesh(heightmap, values=np.zeros((2, 2)))
