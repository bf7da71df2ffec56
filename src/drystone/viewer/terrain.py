"""Terrain for the viewer: the surveyed, designed and current height maps of a landscaping run and
their differences (paper, "Excavation"; Fig. 8J shows the same interface for walls).

`drystone excavate --out DIR` writes ``final.asc`` (the current terrain as last surveyed); the
survey and the design are the run's inputs (``drystone design --out``). A terrain folder is read by
file name (stem, case-insensitive):

- surveyed: ``survey``, ``surveyed``, ``initial``, ``before``
- designed: ``design``, ``designed``, ``target``
- current: ``final``, ``current``, ``after``, ``as_built``

Any other ``.asc`` / ``.tif`` in the folder is shown under its own stem. Differences are taken
where two maps share a grid: current - designed (what is left to dig, positive) and designed -
surveyed (cut negative, fill positive).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from drystone.errors import InputError

TERRAIN_ROLES: dict[str, tuple[str, ...]] = {
    "surveyed": ("survey", "surveyed", "initial", "before"),
    "designed": ("design", "designed", "target"),
    "current": ("final", "current", "after", "as_built"),
}
"""File stems that name each role in a terrain folder."""

DIFFERENCES: dict[str, tuple[str, str]] = {
    "current - designed": ("current", "designed"),
    "designed - surveyed": ("designed", "surveyed"),
    "current - surveyed": ("current", "surveyed"),
}
"""Difference maps, each (minuend, subtrahend), shown when both maps are present on one grid."""

MAX_CELLS_PER_AXIS = 256
"""Height maps larger than this per axis are shown subsampled (every k-th cell)."""


def load_terrain(folder: str | os.PathLike[str], *, units: str = "m") -> dict[str, object]:
    """The height maps in ``folder`` by role (TERRAIN_ROLES) or stem, roles first.

    units: the unit of x, y and z in the files (``drystone excavate`` writes metres). A folder
    without any height map raises `InputError` naming what it holds.
    """
    from drystone.excavation.heightmap import GRID_SUFFIXES, read_heightmap

    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"terrain must be a folder of height maps, got {str(folder)!r} (not a folder)")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in GRID_SUFFIXES)
    if not files:
        held = sorted(p.name for p in folder.iterdir())[:10]
        raise InputError(f"terrain folder {str(folder)!r} holds no height map ({', '.join(GRID_SUFFIXES)}); it holds {held}")
    by_stem = {p.stem.lower(): p for p in files}
    maps: dict[str, object] = {}
    used: set[str] = set()
    for role, stems in TERRAIN_ROLES.items():
        for stem in stems:
            if stem in by_stem:
                maps[role] = read_heightmap(by_stem[stem], units=units)
                used.add(stem)
                break
    for stem, path in by_stem.items():
        if stem not in used:
            maps[stem] = read_heightmap(path, units=units)
    return maps


def difference_maps(maps: dict[str, object]) -> dict[str, object]:
    """DIFFERENCES among ``maps`` (HeightMaps by role) that share a grid, as HeightMaps of the
    difference in metres (NaN where either has no data)."""
    out: dict[str, object] = {}
    for name, (a, b) in DIFFERENCES.items():
        if a in maps and b in maps and maps[a].same_grid(maps[b]):
            out[name] = maps[a].with_heights(maps[a].heights_m - maps[b].heights_m)
    return out


def difference_summary(difference) -> dict[str, float]:
    """Mean, RMSE, largest |difference| (metres) and the volumes above and below zero (m^3)."""
    values = difference.heights_m[difference.valid]
    if values.size == 0:
        return {"mean_m": float("nan"), "rmse_m": float("nan"), "max_abs_m": float("nan"), "above_m3": 0.0, "below_m3": 0.0}
    return {
        "mean_m": float(values.mean()),
        "rmse_m": float(np.sqrt(np.mean(values**2))),
        "max_abs_m": float(np.abs(values).max()),
        "above_m3": float(values[values > 0].sum() * difference.cell_area_m2),
        "below_m3": float(-values[values < 0].sum() * difference.cell_area_m2),
    }


def terrain_mesh(heightmap, *, values: np.ndarray | None = None, value_range: tuple[float, float] | None = None,
                 colormap: str = "terrain", max_cells_per_axis: int = MAX_CELLS_PER_AXIS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A coloured triangle mesh of a height map: one vertex per cell centre, two triangles per
    square of four valid cells.

    values: (ny, nx) what the colours show (default: the heights); value_range: the colour scale's
    (low, high) (default: the values' range); colormap: a matplotlib colormap name.
    Returns (V, 3) float32 vertices (metres, site frame), (F, 3) uint32 faces counter-clockwise
    from above, and (V, 4) uint8 RGBA colours.
    """
    import matplotlib

    heights = np.asarray(heightmap.heights_m, dtype=float)
    ny, nx = heights.shape
    values = heights if values is None else np.asarray(values, dtype=float)
    if values.shape != heights.shape:
        raise InputError(f"values must have the height map's shape {heights.shape}, got {values.shape}")
    stride = max(1, int(np.ceil(max(ny, nx) / max_cells_per_axis)))
    x, y = heightmap.cell_centres()
    x, y, z, v = (a[::stride, ::stride] for a in (x, y, heights, values))
    my, mx = z.shape
    valid = np.isfinite(z)
    index = np.arange(my * mx).reshape(my, mx)
    a, b, c, d = index[:-1, :-1], index[:-1, 1:], index[1:, 1:], index[1:, :-1]
    square = valid[:-1, :-1] & valid[:-1, 1:] & valid[1:, 1:] & valid[1:, :-1]
    a, b, c, d = (q[square] for q in (a, b, c, d))
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.uint32)
    vertices = np.stack([x.ravel(), y.ravel(), np.where(valid, z, 0.0).ravel()], axis=1).astype(np.float32)
    finite = v[np.isfinite(v)]
    if value_range is None:
        value_range = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    low, high = value_range
    scaled = (v.ravel() - low) / (high - low) if high > low else np.full(v.size, 0.5)
    colours = (np.asarray(matplotlib.colormaps[colormap](np.clip(np.nan_to_num(scaled, nan=0.5), 0, 1))) * 255).astype(np.uint8)
    return vertices, faces, colours


__all__ = ["DIFFERENCES", "MAX_CELLS_PER_AXIS", "TERRAIN_ROLES", "difference_maps", "difference_summary", "load_terrain", "terrain_mesh"]
