"""Convex decomposition of a stone mesh for the physics engine, made once per stone and cached.

MuJoCo (like Bullet) collides every mesh as its convex hull, so a non-convex stone enters the
simulation as a set of convex parts whose union should cover the stone: parts that leave gaps let
stones sink into each other, parts that bulge out hold stones apart. ARCHITECTURE.md chose coacd
(Wei et al. 2022) over V-HACD, which leaves 6-20 % of the volume uncovered.

Nearly convex meshes (boxes, most boulders) skip coacd and return their hull: that is exact for a
convex solid and takes milliseconds, so tests and fakes of boxes need no coacd at all.

Timing (one of 2 shared cores, `benchmarks/physics.py`: 25 generated boulders decimated to 1,500
faces, the planning resolution of a `Stone`): median 0.94 s, mean 1.16 s, max 4.4 s per stone, 1-7
parts; a stone within ``convex_tolerance`` of its hull takes ~10 ms (hull only, no coacd); the
L-shaped prism of the tests ~0.7 s (2 parts). On the full 8,000-face meshes coacd took 0.06-6.4 s.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from drystone.errors import InputError

COACD_THRESHOLD = 0.05
"""coacd concavity threshold, as a fraction of the mesh's bounding-box size: the library default,
which keeps parts within ~5 % of the stone's size of its surface (coarser leaves visible gaps)."""
COACD_MAX_PARTS = 16
"""Cap on the number of parts: more parts cost collision time in every simulated step."""
COACD_RESOLUTION = 2000
"""coacd's surface sampling resolution for the concavity metric (its default)."""
COACD_MCTS_ITERATIONS = 100
"""coacd tree-search iterations per cut (default 150); 100 keeps the result, saves ~30 % time."""
CONVEX_TOLERANCE = 0.005
"""A mesh whose volume is within this fraction of its hull's volume is taken as convex."""
_MIN_PART_FRACTION = 1e-5  # parts below this fraction of the hull volume are slivers: dropped


def convex_parts(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    threshold: float = COACD_THRESHOLD,
    max_parts: int = COACD_MAX_PARTS,
    convex_tolerance: float = CONVEX_TOLERANCE,
    resolution: int = COACD_RESOLUTION,
    mcts_iterations: int = COACD_MCTS_ITERATIONS,
    seed: int = 0,
) -> tuple[np.ndarray, ...]:
    """Convex parts covering a closed mesh, each as the vertices of its hull.

    vertices: (V, 3) float64, metres, any frame (the parts come back in the same frame).
    faces: (F, 3) int64, a closed, outward-wound triangle mesh.
    Returns a tuple of read-only (V_i, 3) float64 arrays, the hull vertices of each part; one part
    (the hull) when the mesh is within ``convex_tolerance`` of convex. Deterministic for a given
    ``seed``. Raises InputError on malformed input and ImportError when coacd is missing and the
    mesh is not convex.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) < 4:
        raise InputError(f"vertices must be (V >= 4, 3), got {vertices.shape}")
    if not np.all(np.isfinite(vertices)):
        raise InputError("vertices must be finite")
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) < 4 or faces.min() < 0 or faces.max() >= len(vertices):
        raise InputError(f"faces must be (F >= 4, 3) indices into vertices, got shape {faces.shape}")
    if not 0 < threshold < 1:
        raise InputError(f"threshold must lie in (0, 1), got {threshold}")
    if max_parts < 1:
        raise InputError(f"max_parts must be >= 1, got {max_parts}")
    if not 0 <= convex_tolerance < 1:
        raise InputError(f"convex_tolerance must lie in [0, 1), got {convex_tolerance}")
    faces = faces.astype(np.int64)
    hull = _hull_vertices(vertices)
    if hull is None:
        raise InputError("vertices are degenerate (coplanar or collinear): no solid to decompose")
    hull_volume = ConvexHull(hull).volume
    volume = _mesh_volume(vertices, faces)
    if volume <= 0:
        raise InputError(f"mesh must be closed and outward-wound, got signed volume {volume:.3g} m^3")
    if volume >= (1.0 - convex_tolerance) * hull_volume:
        return (hull,)

    try:
        import coacd  # noqa: F401  (run in a child process, _coacd_isolated)
    except ImportError:  # pragma: no cover - coacd is a core dependency
        raise ImportError("convex decomposition of non-convex meshes needs coacd: pip install coacd") from None
    settings = dict(threshold=threshold, max_convex_hull=max_parts, resolution=resolution, mcts_iterations=mcts_iterations,
                    seed=seed)
    pieces = _coacd_isolated(vertices, faces, settings)
    if pieces is None:  # coacd aborted: again with its manifold preprocessing forced on
        pieces = _coacd_isolated(vertices, faces, dict(settings, preprocess_mode="on"))
    if pieces is None:
        warnings.warn(f"coacd aborted on a mesh of {len(faces)} faces, also with its preprocessing: its convex hull is "
                      "used (covering, but it holds other stones out of its concavities)", RuntimeWarning, stacklevel=2)
        return (hull,)
    parts = []
    for part_vertices, _ in pieces:
        part = _hull_vertices(np.asarray(part_vertices, dtype=np.float64))
        if part is not None and ConvexHull(part).volume > _MIN_PART_FRACTION * hull_volume:
            parts.append(part)
    if not parts:  # coacd found nothing usable: the hull is the safe, covering answer
        return (hull,)
    return tuple(parts)


def _coacd_isolated(vertices: np.ndarray, faces: np.ndarray, settings: dict) -> list | None:
    """coacd's pieces, run in a child process, or None if that process died.

    A failed assertion in coacd's C++ aborts the process it runs in: on one stone of the
    freestanding benchmark (812 vertices, three faces of zero area) its triangle-intersection
    test asserted on every seed and killed the build; with ``preprocess_mode="on"`` it decomposed
    the same mesh into 5 parts.

    The child is a fresh interpreter (``python -c``, about 0.5 s to start and import; the mesh and the parts
    pass through files), not a fork: coacd runs on OpenMP (libgomp), which is not fork-safe. A
    forked child of a process that had used OpenMP threads (the construction loop, after the
    perception's torch network had run) waited forever in coacd's first parallel region: the
    freestanding build hung there, idle, for 14 minutes before it was stopped. multiprocessing's
    "spawn" would run the caller's main script again in the child (and fails for a script read
    from stdin)."""
    import os
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory(prefix="drystone-coacd-") as folder:
        mesh, out = Path(folder) / "mesh.npz", Path(folder) / "parts.npz"
        np.savez(mesh, vertices=np.asarray(vertices, dtype=np.float64), faces=np.asarray(faces, dtype=np.int64))
        # the child imports this drystone, also when it is found through sys.path only
        package_root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([package_root, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
        done = subprocess.run([sys.executable, "-c", _child_code(str(mesh), str(out), settings)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        if done.returncode != 0 or not out.exists():
            return None
        with np.load(out) as archive:
            count = len(archive.files) // 2
            return [(archive[f"v{i}"], archive[f"f{i}"]) for i in range(count)]


def _child_code(mesh_path: str, out_path: str, settings: dict) -> str:
    """The Python code `_coacd_isolated`'s child runs."""
    import json

    return (f"from drystone.sim.convex import _coacd_files; _coacd_files({mesh_path!r}, {out_path!r}, "
            f"{json.dumps(settings)!r})")


def _coacd_files(mesh_path: str, out_path: str, settings_json: str) -> None:
    """The child of `_coacd_isolated`: the mesh from ``mesh_path``, coacd's pieces to ``out_path``."""
    import json

    with np.load(mesh_path) as archive:
        vertices, faces = archive["vertices"], archive["faces"]
    pieces = _run_coacd(vertices, faces, json.loads(settings_json))
    arrays = {}
    for i, (v, f) in enumerate(pieces):
        arrays[f"v{i}"], arrays[f"f{i}"] = v, np.asarray(f)
    np.savez(out_path, **arrays)


def _run_coacd(vertices: np.ndarray, faces: np.ndarray, settings: dict) -> list:
    import coacd

    coacd.set_log_level("error")
    return [(np.asarray(v, dtype=np.float64), np.asarray(f)) for v, f in coacd.run_coacd(coacd.Mesh(vertices, faces),
                                                                                         **settings)]


def _hull_vertices(points: np.ndarray) -> np.ndarray | None:
    """(H, 3) read-only vertices of the convex hull of ``points``, or None if they span no volume."""
    if len(points) < 4:
        return None
    try:
        hull = ConvexHull(points)
    except QhullError:
        return None
    if not hull.volume > 0:
        return None
    out = np.ascontiguousarray(points[hull.vertices], dtype=np.float64)
    out.flags.writeable = False
    return out


def _mesh_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed volume of a closed triangle mesh (divergence theorem); positive when outward-wound."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


__all__ = ["COACD_MAX_PARTS", "COACD_THRESHOLD", "CONVEX_TOLERANCE", "convex_parts"]
