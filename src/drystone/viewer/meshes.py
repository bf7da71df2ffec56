"""Stone meshes for the viewer, read without decoding whole stone records.

A stone's blob (`Stone.to_npz_bytes`) is a compressed ``.npz`` whose largest member is the signed
distance field (about 0.4 MB of a 0.45 MB blob for a 4,000-face boulder). Decoding a whole
`Stone` costs about 10 ms; reading only ``low_vertices`` and ``low_faces`` from the archive about
1 ms. So `MeshReader` reads the blobs of the ``stones`` table itself (read-only, through the
table's model `drystone.twin.schema.StoneRow`) and opens only the members it needs: a wall of a
thousand stones is ready to draw in about a second instead of ten.

The first pass of a wall draws `preview_mesh` decimations of the low-resolution meshes (about
sixty faces each): a thousand stones at the low resolution are about a million triangles, which
a software renderer (a machine without a GPU) needs seconds per frame for.

`RecordMeshes` gives the same interface over any twin reader's ``get`` (slow, for in-memory fakes
and readers that are not a database).
"""

from __future__ import annotations

import io
from collections.abc import Iterable
from typing import Any

import numpy as np

from drystone.errors import StorageError

Mesh = tuple[np.ndarray, np.ndarray]
"""(V, 3) float32 vertices, metres, stone frame, and (F, 3) uint32 faces."""

_MEMBERS = {False: ("low_vertices", "low_faces"), True: ("vertices", "faces")}
_BATCH = 200  # ids per query: bounded parameter lists on every backend


def _mesh(vertices: Any, faces: Any) -> Mesh:
    return np.asarray(vertices, dtype=np.float32), np.asarray(faces, dtype=np.uint32)


def preview_mesh(mesh: Mesh, *, faces: int) -> Mesh:
    """``mesh`` decimated to about ``faces`` triangles (quadric decimation, fast-simplification):
    the first pass of a wall, cheap to send and to draw. Meshes already that small pass unchanged."""
    vertices, triangles = mesh
    if faces <= 0 or len(triangles) <= faces:
        return mesh
    import fast_simplification

    out_vertices, out_faces = fast_simplification.simplify(np.asarray(vertices, dtype=np.float32),
                                                           np.asarray(triangles, dtype=np.int64), target_count=int(faces))
    if len(out_faces) < 4:  # degenerate result: keep the original
        return mesh
    return _mesh(out_vertices, out_faces)


class MeshReader:
    """Reads the full or low-resolution meshes of stones straight from a twin database (read-only).

    url: a SQLAlchemy URL (`drystone.viewer.state.read_only_url` is applied). A resource: ``close()``.
    """

    def __init__(self, url: str) -> None:
        from sqlalchemy import create_engine
        from sqlalchemy.engine import make_url

        from drystone.viewer.state import read_only_url

        url = read_only_url(url)
        options: dict[str, Any] = {"hide_parameters": True}
        if make_url(url).get_backend_name() == "sqlite":
            options["connect_args"] = {"check_same_thread": False}  # pages read from their own threads
        self._engine = create_engine(url, **options)
        self._closed = False

    def meshes(self, stone_ids: Iterable[str], *, full: bool = False) -> dict[str, Mesh]:
        """``{id: (vertices, faces)}`` of the stones found among ``stone_ids`` (unknown ids are left out)."""
        from sqlalchemy import select

        from drystone.twin.schema import StoneRow

        if self._closed:
            raise StorageError("cannot read meshes: the mesh reader is closed")
        ids = list(dict.fromkeys(stone_ids))
        members = _MEMBERS[bool(full)]
        out: dict[str, Mesh] = {}
        with self._engine.connect() as connection:
            for start in range(0, len(ids), _BATCH):
                batch = ids[start : start + _BATCH]
                rows = connection.execute(select(StoneRow.id, StoneRow.data).where(StoneRow.id.in_(batch)))
                for stone_id, blob in rows:
                    with np.load(io.BytesIO(bytes(blob)), allow_pickle=False) as data:
                        out[stone_id] = _mesh(data[members[0]], data[members[1]])
        return out

    def close(self) -> None:
        """Release the connections. Safe to call twice."""
        if not self._closed:
            self._closed = True
            self._engine.dispose()


class RecordMeshes:
    """The `MeshReader` interface over a twin reader's ``get(id)`` (decodes whole records)."""

    def __init__(self, twin: Any) -> None:
        self._twin = twin

    def meshes(self, stone_ids: Iterable[str], *, full: bool = False) -> dict[str, Mesh]:
        known = {s["id"] for s in self._twin.list()}
        out: dict[str, Mesh] = {}
        for stone_id in dict.fromkeys(stone_ids):
            if stone_id in known:
                stone = self._twin.get(stone_id)
                out[stone_id] = _mesh(stone.vertices, stone.faces) if full else _mesh(stone.low_vertices, stone.low_faces)
        return out

    def close(self) -> None:
        """Nothing to release: the twin belongs to the caller."""


__all__ = ["Mesh", "MeshReader", "RecordMeshes", "preview_mesh"]
