"""What the viewer shows, computed from the digital twin without any web code (paper, Fig. 8J).

The viewer reads a twin through a small interface, `TwinReader`: the methods of
`drystone.twin.database.Inventory` it calls (``list``, ``get`` and the construction records
``builds``, ``placements``, ``events``, ``iterations``). Anything with those methods works, so
tests hand it an in-memory fake. A reader without the construction records (an inventory that
no loop has written to yet) shows the inventory alone.

Everything here is a free function over records and arrays: the wall state at a step of the
timeline, the colours of stones by status or by placement error (Eq. 12), the candidates of a
planner iteration filtered by the stage and reason that rejected them, the wall target of a build.
Nothing here writes: `open_twin` opens a SQLite file read-only, so a viewer cannot change the twin
even by mistake.
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from drystone.errors import InputError
from drystone.geometry.transforms import pose_error

PLACEMENT_STATUSES = ("planned", "placed", "refined", "removed")
"""A placement's life (mirrors `drystone.twin.records.PLACEMENT_STATUSES`)."""

REJECTIONS = ("chosen", "not in top n_top", "penetrating", "physics", "classifier", "conflict", "no approach", "fragile",
              "no grasp")
"""Why a candidate did not become a placement (mirrors `drystone.planning.planner.REJECTIONS`)."""

REJECTION_STAGE: Mapping[str, str] = {
    "chosen": "",
    "not in top n_top": "registration and physics",
    "penetrating": "registration and physics",
    "physics": "registration and physics",
    "classifier": "classification",
    "conflict": "subset",
    "no approach": "approach",
    "fragile": "subset",
    "no grasp": "grasps",
}
"""The planner stage (`drystone.planning.planner.STAGES`) at which each rejection happens."""

STATUS_COLOURS: Mapping[str, tuple[int, int, int]] = {
    "planned": (120, 160, 230),  # blue: chosen, not yet built
    "placed": (205, 170, 120),  # sandstone: released and settled
    "refined": (150, 150, 150),  # grey: as-built pose from the LiDAR scan
    "removed": (220, 60, 50),  # red: taken out of the wall
}
"""RGB of a stone by placement status."""

REJECTION_COLOURS: Mapping[str, tuple[int, int, int]] = {
    "chosen": (40, 190, 70),
    "not in top n_top": (150, 150, 150),
    "penetrating": (230, 80, 40),
    "physics": (240, 170, 30),
    "classifier": (170, 90, 220),
    "conflict": (60, 140, 230),
    "no approach": (230, 60, 150),
    "fragile": (120, 60, 30),
    "no grasp": (20, 170, 170),
}
"""RGB of a candidate by the reason it was (not) chosen."""


SECOND_PASSES = ("full", "low", "none")
"""What may replace a wall's first (preview) pass: `ViewerConfig.second_pass`."""


@dataclass(frozen=True, kw_only=True)
class ViewerConfig:
    """Display settings of the viewer."""

    error_range_m: float = 0.25
    """Placement position error (Eq. 12) shown as the far end of the colour scale; the paper reports
    a median of 0.108 m and a mean of 0.128 m between planned and as-built poses."""
    error_bins: int = 8
    """Colour steps of the error scale (stones of one step share one scene node)."""
    stones_per_node: int = 64
    """Stones merged into one mesh node: a few dozen draw calls for a wall of a thousand stones."""
    max_candidates_per_reason: int = 150
    """Most candidates drawn per rejection reason (the fittest); the table still counts them all."""
    approach_length_m: float = 0.6
    """Length of the drawn approach direction n_place."""
    band_height_m: float = 0.3
    """Height of the drawn search band above the rim (b of Eq. 3, `RimConfig.band_height_m`)."""
    poll_s: float = 1.0
    """How often the server looks for new records in the twin."""
    preview_faces: int = 60
    """Faces per stone in the first pass of a wall and in the drawn candidates (decimated from the
    low-resolution mesh; 0: the low-resolution mesh itself). A software renderer's frame time
    grows with the triangles drawn: for a thousand-stone wall in headless Chromium (SwiftShader)
    about 0.8 CPU-s per frame at 120 faces a stone, 0.5 at 30 (`benchmarks/viewer.py`)."""
    second_pass: str = "full"
    """What replaces the first pass, in the background, once it is drawn: ``"full"`` meshes,
    ``"low"``-resolution meshes, or ``"none"`` (keep the preview: for machines without a GPU,
    whose software renderer needs seconds per frame for millions of triangles)."""
    shadows: bool = False
    """Shadows from the default lights. Off: a wall of a thousand stones draws several times faster
    without them (in software rendering most of all), and colours carry the information."""

    def __post_init__(self) -> None:
        for name in ("error_range_m", "approach_length_m", "band_height_m", "poll_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise InputError(f"{name} must be a positive number, got {value!r}")
        if self.second_pass not in SECOND_PASSES:
            raise InputError(f"second_pass must be one of {SECOND_PASSES}, got {self.second_pass!r}")
        if not (isinstance(self.preview_faces, int) and self.preview_faces >= 0):
            raise InputError(f"preview_faces must be a non-negative integer, got {self.preview_faces!r}")
        for name in ("error_bins", "stones_per_node", "max_candidates_per_reason"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise InputError(f"{name} must be a positive integer, got {value!r}")


class TwinReader(Protocol):
    """The read methods of `drystone.twin.database.Inventory` the viewer uses."""

    def list(self, *, status: str | None = None) -> list[dict[str, Any]]: ...

    def get(self, stone_id: str) -> Any: ...


def read_only_url(url: str) -> str:
    """``url`` (a SQLAlchemy URL, from `drystone.twin.database.database_url`) opened read-only.

    A SQLite file becomes the URI form ``sqlite:///file:PATH?mode=ro&uri=true``, so every write
    fails inside SQLite itself; other backends are returned unchanged (the viewer only calls
    read methods on them).
    """
    from sqlalchemy.engine import make_url

    parsed = make_url(url)
    if parsed.get_backend_name() != "sqlite" or parsed.database in (None, "", ":memory:"):
        return url
    if parsed.query.get("uri"):
        return url
    return f"sqlite:///file:{parsed.database}?mode=ro&uri=true"


def open_twin(db: str | os.PathLike[str] | None) -> Any:
    """The twin at ``db`` (a path, a URL or None for the default) as a read-only `Inventory`.

    A missing database raises `StorageError` (the viewer never creates one).
    """
    from drystone.errors import StorageError
    from drystone.twin.database import Inventory, database_url

    url = database_url(db)
    from sqlalchemy.engine import make_url

    parsed = make_url(url)
    is_file = parsed.get_backend_name() == "sqlite" and parsed.database not in (None, "", ":memory:")
    if is_file and not os.path.exists(parsed.database):
        raise StorageError(f"no twin database at {url!r}: the file {parsed.database!r} does not exist")
    return Inventory(read_only_url(url), create=False)


def has_construction_records(twin: Any) -> bool:
    """Whether ``twin`` offers the construction loop's records (``builds`` and the rest)."""
    return all(callable(getattr(twin, name, None)) for name in ("builds", "placements", "events", "iterations"))


def builds_of(twin: Any) -> list[dict[str, Any]]:
    """``twin.builds()``, or no builds for a reader without construction records (or a database
    made before they existed: opened read-only, it cannot gain their tables)."""
    from drystone.errors import StorageError

    if not has_construction_records(twin):
        return []
    try:
        return list(twin.builds())
    except StorageError:
        return []


def build_label(build: Mapping[str, Any]) -> str:
    """How a build is named in the viewer: ``"<id>: <name>"``."""
    name = build.get("name") or ""
    return f"{build['id']}: {name}" if name else str(build["id"])


# --- the wall ------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class StoneState:
    """One stone of the wall as the timeline stands at some step."""

    stone_id: str
    step: int
    """Order of placement in the wall (PlacementRecord.step)."""
    status: str
    """One of PLACEMENT_STATUSES, as of the step viewed."""
    T_world_stone: np.ndarray
    """(4, 4) the pose shown: the best the twin had for this status (refined, settled, executed,
    planned; PlacementRecord.T_believed)."""
    position_error_m: float
    """|t_believed - t_planned| (Eq. 12-13), metres; NaN while only planned."""
    orientation_error: float
    """sin(theta) of R_believed R_planned^T (Eq. 13-14); NaN while only planned."""
    fitness: float


_REMOVING_EVENTS = ("removed", "fell", "settled badly")


def wall_state(placements: Sequence[Any], events: Sequence[Any] = (), *, step: int | None = None) -> list[StoneState]:
    """The stones of a build as they stood after ``step`` placements (None: now), by step.

    placements: `drystone.twin.records.PlacementRecord` (or anything with its fields); events:
    `EventRecord`. A stone
    whose record says removed is shown removed from the step of the first event that removed it
    ("removed", "fell", "settled badly"); before that step it shows its pose as placed.
    """
    if step is not None and (not isinstance(step, (int, np.integer)) or step < 0):
        raise InputError(f"step must be a non-negative integer or None, got {step!r}")
    removed_at: dict[str, int] = {}
    for event in events:
        if event.kind in _REMOVING_EVENTS and event.stone_id and event.stone_id not in removed_at:
            removed_at[event.stone_id] = int(event.step)
    states: list[StoneState] = []
    for record in sorted(placements, key=lambda r: r.step):
        if record.status not in PLACEMENT_STATUSES:
            raise InputError(f"placement {record.step} of stone {record.stone_id!r} has unknown status {record.status!r}")
        if step is not None and record.step >= step:
            continue
        status = record.status
        if status == "removed" and step is not None and removed_at.get(record.stone_id, -1) > step:
            status = "refined" if record.T_refined is not None else "placed"
        believed = _believed(record, status)
        if status == "planned" or believed is record.T_planned:
            position, orientation = float("nan"), float("nan")
        else:
            position, orientation = pose_error(believed, np.asarray(record.T_planned, dtype=float))
        states.append(
            StoneState(
                stone_id=record.stone_id,
                step=int(record.step),
                status=status,
                T_world_stone=np.asarray(believed, dtype=float),
                position_error_m=position,
                orientation_error=orientation,
                fitness=float(record.fitness),
            )
        )
    return states


def _believed(record: Any, status: str) -> np.ndarray:
    if status == "planned":
        return record.T_planned
    candidates = (record.T_settled, record.T_executed) if status == "placed" else (record.T_refined, record.T_settled, record.T_executed)
    for T in candidates:
        if T is not None:
            return T
    return record.T_planned


def timeline_steps(placements: Sequence[Any]) -> int:
    """Number of steps on the timeline: one past the last placement's step (0 for none)."""
    return max((int(r.step) + 1 for r in placements), default=0)


def status_colour(status: str) -> tuple[int, int, int]:
    """RGB of a placement status (STATUS_COLOURS)."""
    if status not in STATUS_COLOURS:
        raise InputError(f"status must be one of {PLACEMENT_STATUSES}, got {status!r}")
    return STATUS_COLOURS[status]


def error_bin(position_error_m: float, *, config: ViewerConfig = ViewerConfig()) -> int:
    """The colour step of a position error: 0 (none) to error_bins - 1 (error_range_m or more);
    -1 for NaN (no as-built pose yet)."""
    if not math.isfinite(position_error_m):
        return -1
    fraction = min(max(position_error_m / config.error_range_m, 0.0), 1.0)
    return min(int(fraction * config.error_bins), config.error_bins - 1)


def error_colour(bin_index: int, *, config: ViewerConfig = ViewerConfig()) -> tuple[int, int, int]:
    """RGB of an error step: green (0) through yellow to red (error_bins - 1); grey for -1."""
    if bin_index < 0:
        return (170, 170, 200)
    t = (bin_index + 0.5) / config.error_bins
    red = round(255 * min(1.0, 2 * t))
    green = round(255 * min(1.0, 2 * (1 - t)))
    return (red, green, 40)


def stone_groups(states: Sequence[StoneState], *, colour_by: str, config: ViewerConfig = ViewerConfig()) -> dict[str, dict[str, Any]]:
    """Stones gathered into scene nodes of one colour each, at most ``stones_per_node`` per node.

    colour_by: ``"status"`` or ``"error"`` (Eq. 12 position error). Removed stones always form
    their own groups (``removed-*``), so they can be hidden together. Returns ``{node name:
    {"colour": (r, g, b), "stone_ids": [...], "T_world_stone": [(4, 4), ...], "removed": bool}}``.
    """
    if colour_by not in ("status", "error"):
        raise InputError(f"colour_by must be 'status' or 'error', got {colour_by!r}")
    buckets: dict[str, tuple[tuple[int, int, int], list[StoneState]]] = {}
    for state in states:
        if state.status == "removed" or colour_by == "status":
            key, colour = state.status, status_colour(state.status)
        else:
            index = error_bin(state.position_error_m, config=config)
            key, colour = ("error-none" if index < 0 else f"error-{index}"), error_colour(index, config=config)
        buckets.setdefault(key, (colour, []))[1].append(state)
    groups: dict[str, dict[str, Any]] = {}
    for key, (colour, members) in buckets.items():
        for start in range(0, len(members), config.stones_per_node):
            chunk = members[start : start + config.stones_per_node]
            groups[f"{key}-{start // config.stones_per_node}"] = {
                "colour": colour,
                "stone_ids": [s.stone_id for s in chunk],
                "T_world_stone": [s.T_world_stone for s in chunk],
                "removed": key == "removed",
            }
    return groups


def merge_meshes(meshes: Sequence[tuple[np.ndarray, np.ndarray]], poses: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Meshes in their own frames, placed at ``poses`` (4, 4) and concatenated.

    Returns (V, 3) float32 world vertices, (F, 3) uint32 faces, and (F,) int64 the index into
    ``meshes`` of each face (which stone a picked face belongs to).
    """
    if len(meshes) != len(poses):
        raise InputError(f"meshes and poses must have the same length, got {len(meshes)} and {len(poses)}")
    vertices, faces, owner, offset = [], [], [], 0
    for index, ((v, f), T) in enumerate(zip(meshes, poses)):
        v = np.asarray(v, dtype=float)
        T = np.asarray(T, dtype=float)
        vertices.append(v @ T[:3, :3].T + T[:3, 3])
        faces.append(np.asarray(f, dtype=np.int64) + offset)
        owner.append(np.full(len(f), index, dtype=np.int64))
        offset += len(v)
    if not vertices:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32), np.zeros(0, np.int64)
    return (np.concatenate(vertices).astype(np.float32), np.concatenate(faces).astype(np.uint32), np.concatenate(owner))


# --- the build's wall target, ground and rim --------------------------------------------------------


def wall_target_of(build: Mapping[str, Any]) -> Any:
    """The `WallTarget` of a build, rebuilt from its WallDesign TOML text; None when it holds none
    or names a centre mesh file (a mesh design cannot be rebuilt from its text alone)."""
    from drystone.planning.wall import parse_wall_design, wall_from_design

    text = build.get("wall_design_toml") or ""
    if not text.strip():
        return None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"build {build.get('id')!r}: wall_design_toml is not valid TOML ({exc})") from exc
    if "centre_mesh" in data:
        return None
    return wall_from_design(parse_wall_design(text, name=str(build.get("name") or build.get("id", "wall"))))


def ground_of(build: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray] | None:
    """The build's ground mesh: (V, 3) metres, world frame, and (F, 3) faces; None when absent."""
    ground = build.get("ground")
    if not ground:
        return None
    vertices = np.asarray(ground.get("vertices", []), dtype=float).reshape(-1, 3)
    faces = np.asarray(ground.get("faces", []), dtype=np.int64).reshape(-1, 3)
    if len(vertices) == 0 or len(faces) == 0:
        return None
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise InputError(f"build {build.get('id')!r}: ground faces must index its {len(vertices)} vertices")
    return vertices, faces


def rim_segments(rim: Mapping[str, Any] | None) -> dict[str, np.ndarray]:
    """The rim path as line segments and its seed and key points.

    Returns ``{"segments": (R - 1, 2, 3), "seeds": (S, 3), "keys": (K, 3)}`` (metres, world);
    empty arrays when there is no rim. The seeds are the rim's seed points, then the core's
    (``rim["core"]``, `drystone.planning.rim.core_frames`), when the iteration had any.
    """
    empty = {"segments": np.zeros((0, 2, 3)), "seeds": np.zeros((0, 3)), "keys": np.zeros((0, 3))}
    if not rim:
        return empty
    points = np.asarray(rim["points"], dtype=float).reshape(-1, 3)
    if len(points) == 0:
        return empty
    seed = np.asarray(rim.get("seed", np.zeros(len(points), bool)), dtype=bool).reshape(-1)
    key = np.asarray(rim.get("key", np.zeros(len(points), bool)), dtype=bool).reshape(-1)
    if len(seed) != len(points) or len(key) != len(points):
        raise InputError(f"rim seed and key must have one flag per rim point ({len(points)}), got {len(seed)} and {len(key)}")
    segments = np.stack([points[:-1], points[1:]], axis=1) if len(points) > 1 else np.zeros((0, 2, 3))
    core = np.asarray(rim.get("core", np.zeros((0, 3))), dtype=float).reshape(-1, 3)
    return {"segments": segments, "seeds": np.vstack([points[seed], core]), "keys": points[key]}


def search_band(rim: Mapping[str, Any] | None, *, band_height_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The current search area: a vertical band of height b over the rim's seed stretches (Eq. 3, 6).

    Each pair of consecutive seed points of the rim spans a quad from the rim up ``band_height_m``.
    Returns (V, 3) vertices and (F, 3) faces (both empty when no two seed points are adjacent).
    """
    if not rim:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    points = np.asarray(rim["points"], dtype=float).reshape(-1, 3)
    seed = np.asarray(rim.get("seed", np.zeros(len(points), bool)), dtype=bool).reshape(-1)
    pairs = np.flatnonzero(seed[:-1] & seed[1:]) if len(points) > 1 else np.zeros(0, np.int64)
    if len(pairs) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    up = np.array([0.0, 0.0, band_height_m])
    a, b = points[pairs], points[pairs + 1]
    vertices = np.concatenate([a, b, b + up, a + up])
    n = len(pairs)
    i = np.arange(n)
    faces = np.concatenate([np.stack([i, i + n, i + 2 * n], 1), np.stack([i, i + 2 * n, i + 3 * n], 1)])
    return vertices, faces


# --- candidates --------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class CandidateView:
    """The candidates of one planner iteration, as arrays (K candidates)."""

    iteration: int
    step: int
    stone_ids: tuple[str, ...]
    T_world_stone: np.ndarray
    """(K, 4, 4) candidate poses."""
    rejection: tuple[str, ...]
    """(K,) one of REJECTIONS each ("chosen" for the chosen subset)."""
    fitness: np.ndarray
    """(K,) v_i of Eq. 10."""
    probability: np.ndarray
    """(K,) classifier placeability probability."""
    n_place: np.ndarray
    """(K, 3) approach direction, NaN where none was computed."""
    timings_s: dict
    counts: dict

    @classmethod
    def from_iteration(cls, record: Mapping[str, Any]) -> CandidateView:
        """From one entry of ``Inventory.iterations(build_id)``; checks shapes and reasons."""
        c = record.get("candidates") or {}
        ids = tuple(str(s) for s in c.get("stone_id", ()))
        k = len(ids)
        poses = np.asarray(c.get("T_world_stone", np.zeros((k, 4, 4))), dtype=float).reshape(-1, 4, 4)
        rejection = tuple(str(r) for r in c.get("rejection", ()))
        fitness = np.asarray(c.get("fitness", np.full(k, np.nan)), dtype=float).reshape(-1)
        probability = np.asarray(c.get("probability", np.ones(k)), dtype=float).reshape(-1)
        n_place = np.asarray(c.get("n_place", np.full((k, 3), np.nan)), dtype=float).reshape(-1, 3)
        for name, array in (("T_world_stone", poses), ("rejection", rejection), ("fitness", fitness),
                            ("probability", probability), ("n_place", n_place)):
            if len(array) != k:
                raise InputError(f"iteration {record.get('iteration')!r}: candidates {name} has {len(array)} entries for {k} stone ids")
        unknown = sorted(set(rejection) - set(REJECTIONS))
        if unknown:
            raise InputError(f"iteration {record.get('iteration')!r}: unknown rejection reasons {unknown}; known: {REJECTIONS}")
        return cls(iteration=int(record.get("iteration", 0)), step=int(record.get("step", 0)), stone_ids=ids,
                   T_world_stone=poses, rejection=rejection, fitness=fitness, probability=probability, n_place=n_place,
                   timings_s=dict(record.get("timings_s") or {}), counts=dict(record.get("counts") or {}))

    def __len__(self) -> int:
        return len(self.stone_ids)

    def select(self, *, reasons: Iterable[str] | None = None, stages: Iterable[str] | None = None,
               limit_per_reason: int | None = None) -> np.ndarray:
        """Indices of the candidates whose reason is in ``reasons`` and whose rejecting stage is in
        ``stages`` (None: any), fittest first within each reason, at most ``limit_per_reason`` each."""
        reasons = set(REJECTIONS if reasons is None else reasons)
        unknown = sorted(reasons - set(REJECTIONS))
        if unknown:
            raise InputError(f"reasons must be among {REJECTIONS}, got {unknown}")
        if stages is not None:
            stages = set(stages)
            known = set(REJECTION_STAGE.values()) - {""}
            if stages - known:
                raise InputError(f"stages must be among {sorted(known)}, got {sorted(stages - known)}")
        rejection = np.array(self.rejection, dtype=object)
        picked: list[np.ndarray] = []
        for reason in REJECTIONS:
            if reason not in reasons:
                continue
            if stages is not None and reason != "chosen" and REJECTION_STAGE[reason] not in stages:
                continue
            index = np.flatnonzero(rejection == reason)
            fitness = np.where(np.isfinite(self.fitness[index]), self.fitness[index], -np.inf)
            index = index[np.argsort(-fitness, kind="stable")]
            picked.append(index if limit_per_reason is None else index[:limit_per_reason])
        return np.concatenate(picked) if picked else np.zeros(0, np.int64)

    def reason_counts(self) -> dict[str, int]:
        """How many candidates each reason holds (every reason of REJECTIONS, zeros included)."""
        counts = {reason: 0 for reason in REJECTIONS}
        for reason in self.rejection:
            counts[reason] += 1
        return counts

    def table(self, index: Sequence[int]) -> list[dict[str, Any]]:
        """Rows for the GUI: stone, reason, stage, fitness, probability, position, for ``index``."""
        return [{"stone_id": self.stone_ids[i], "rejection": self.rejection[i], "stage": REJECTION_STAGE[self.rejection[i]],
                 "fitness": float(self.fitness[i]), "probability": float(self.probability[i]),
                 "position_m": self.T_world_stone[i, :3, 3].tolist()} for i in index]


def approach_segments(view: CandidateView, index: Sequence[int], *, length_m: float) -> np.ndarray:
    """(M, 2, 3) line segments from each candidate's position along its n_place (finite ones only)."""
    index = np.asarray(index, dtype=np.int64)
    if len(index) == 0:
        return np.zeros((0, 2, 3))
    n = view.n_place[index]
    keep = np.all(np.isfinite(n), axis=1)
    start = view.T_world_stone[index[keep], :3, 3]
    return np.stack([start, start + length_m * n[keep]], axis=1)


def twin_fingerprint(twin: Any) -> tuple:
    """A cheap summary that changes whenever the loop writes: stone statuses, placement statuses
    and the length of each build's event log (the loop logs every iteration and placement)."""
    stones = tuple((s["id"], s["status"]) for s in twin.list())
    records: list[tuple] = []
    for build in builds_of(twin):
        build_id = build["id"]
        placements = twin.placements(build_id)
        records.append((build_id, tuple(p.status for p in placements), len(twin.events(build_id))))
    return stones, tuple(records)


__all__ = [
    "PLACEMENT_STATUSES",
    "REJECTIONS",
    "REJECTION_COLOURS",
    "REJECTION_STAGE",
    "SECOND_PASSES",
    "STATUS_COLOURS",
    "CandidateView",
    "StoneState",
    "TwinReader",
    "ViewerConfig",
    "approach_segments",
    "build_label",
    "builds_of",
    "error_bin",
    "error_colour",
    "ground_of",
    "has_construction_records",
    "merge_meshes",
    "open_twin",
    "read_only_url",
    "rim_segments",
    "search_band",
    "status_colour",
    "stone_groups",
    "timeline_steps",
    "twin_fingerprint",
    "wall_state",
    "wall_target_of",
]
