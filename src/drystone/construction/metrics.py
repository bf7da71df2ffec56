"""Wall metrics: what a built wall achieved against its design, as the paper reports it.

Paper, Results ("Robotic stone wall assembly", "Multiscalar construction", "Construction speed")
and Materials and Methods ("Pose error", Eq. 12-14). Per wall:

- stones placed, and the height reached against the design height;
- the void ratio inside the designed volume M_b: "considering stone that occupies the enclosed
  mesh volume of the designed wall (excluding any stone mass that protrudes beyond the wall
  surface)" (42.2 % freestanding, 40.2 % retaining);
- placement errors by Eq. 12: the median positional error between planned and as-built poses
  (0.108 m freestanding, 0.115 m retaining) and the mean pose error
  ((0.128 +- 0.088, 0.218 +- 0.172) and (0.135 +- 0.089, 0.089 +- 0.111));
- event counts (stones that fell or were removed: 6 and about 25 such events), and compute time
  per planner iteration and per placed stone.

Everything here is a pure function of the design (`WallTarget`), the stones (`Stone` by id), the
loop's records (`PlacementRecord`, `EventRecord`) and timings. SI units: metres, cubic metres,
kilograms, seconds.

The void ratio
--------------
``void_ratio = 1 - V(stone n M_b) / V(M_b)``: the share of the designed volume that no stone
occupies. Both volumes are measured on one regular grid of cell centres (spacing ``cell_m``) that
fills the bounding box of M_b: a centre inside M_b (fast winding number > 0.5, libigl) is a cell
of the design, and it is stone when it is also inside at least one stone mesh at its pose (so
stones that interpenetrate are not counted twice, and stone outside M_b is not counted at all).
The ratio of two counts on the same grid is unbiased for surfaces that are not aligned with the
grid; its error comes from the cells a surface cuts and shrinks with ``cell_m``. Measured against
the exact intersection (manifold3d) for a 0.8 x 0.7 x 0.6 m box at ten random orientations in a
2 m^3 box design: largest void-ratio error 0.003 at 0.1 m cells, 0.0004 at the default 0.05 m,
0.0001 at 0.025 m. Sampling the 68 m^3 freestanding design at 0.05 m takes 544,000 points (1.5 s
on one core here).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drystone.twin.records import EventRecord, PlacementRecord
from drystone.errors import InputError
from drystone.geometry.transforms import pose_error, transform_points
from drystone.planning.wall import WallTarget
from drystone.stones.record import Stone

METRICS_SCHEMA_VERSION = 1

DEFAULT_CELL_M = 0.05
"""Grid spacing of the void-ratio sampling, metres (about a tenth of a small boulder's size)."""

MAX_SAMPLES = 20_000_000
"""Largest number of grid points a void-ratio measurement may use (memory guard: about 0.5 GB)."""

_CHUNK_POINTS = 2_000_000

IN_WALL_STATUSES = ("placed", "refined")
"""Statuses of a placement whose stone is part of the final wall."""

POSE_SOURCES = ("believed", "settled", "refined", "executed", "planned")
"""Which pose of a record places its stone for the geometric metrics: ``believed`` is what the
twin has (`PlacementRecord.T_believed`: refined, else settled, ...), as the paper measured its
walls from the refined as-built model; ``settled`` is the simulation's truth."""

ERROR_PAIRS = {
    "planned_vs_refined": ("T_planned", "T_refined"),
    "planned_vs_settled": ("T_planned", "T_settled"),
    "settled_vs_refined": ("T_settled", "T_refined"),
}
"""Pose pairs compared by Eq. 12. ``planned_vs_refined`` is what the paper reports (planned
against the as-built pose refined from the laser map); ``planned_vs_settled`` is the same against
the simulation's truth; ``settled_vs_refined`` is the refinement's own error (simulation only)."""


def _nan_to_none(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _nan_to_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_nan_to_none(v) for v in value]
    if isinstance(value, np.ndarray):
        return _nan_to_none(value.tolist())
    if isinstance(value, np.generic):
        return _nan_to_none(value.item())
    return value


# ---------------------------------------------------------------------------------------------
# Records


@dataclass(frozen=True, kw_only=True)
class PoseErrorStats:
    """Eq. 12 pose errors over a set of placements: position |t_a - t_b| and orientation sin(theta)."""

    pair: str
    """Which poses were compared (a key of ERROR_PAIRS)."""
    n: int
    """Placements that had both poses."""
    position_median_m: float
    """Median positional error (the paper's 0.108 m)."""
    position_mean_m: float
    """Mean positional error (the paper's 0.128 m)."""
    position_std_m: float
    """Standard deviation of the positional error (the paper's 0.088 m)."""
    orientation_mean: float
    """Mean orientation error sin(theta), Eq. 13 (the paper's 0.218)."""
    orientation_std: float
    """Standard deviation of sin(theta) (the paper's 0.172)."""
    positions_m: np.ndarray = field(repr=False)
    """(n,) the positional errors, in record order."""
    orientations: np.ndarray = field(repr=False)
    """(n,) the orientation errors sin(theta), in record order."""

    def to_dict(self, *, samples: bool = True) -> dict[str, Any]:
        """JSON-ready; NaN (no placements) becomes None."""
        data = {
            "pair": self.pair, "n": self.n, "position_median_m": self.position_median_m,
            "position_mean_m": self.position_mean_m, "position_std_m": self.position_std_m,
            "orientation_mean": self.orientation_mean, "orientation_std": self.orientation_std,
        }
        if samples:
            data["positions_m"] = self.positions_m.tolist()
            data["orientations"] = self.orientations.tolist()
        return _nan_to_none(data)


@dataclass(frozen=True, kw_only=True)
class WallHistory:
    """The wall after each placement step: what was in it, how high and how full.

    Each stone is at its final recorded pose (a record keeps only the latest poses of its
    placement), so the history shows when stones arrived and left, not how they moved since.
    """

    steps: np.ndarray
    """(S,) int64 placement steps, increasing (PlacementRecord.step)."""
    stones_in_wall: np.ndarray
    """(S,) int64 stones in the wall after that step (removed ones taken out)."""
    height_m: np.ndarray
    """(S,) height reached above the foundation after that step."""
    void_ratio: np.ndarray
    """(S,) void ratio of the whole designed volume after that step."""
    void_ratio_below_height: np.ndarray
    """(S,) void ratio of the designed volume below the height reached at that step."""

    def to_dict(self) -> dict[str, Any]:
        return _nan_to_none({
            "steps": self.steps.tolist(), "stones_in_wall": self.stones_in_wall.tolist(), "height_m": self.height_m.tolist(),
            "void_ratio": self.void_ratio.tolist(), "void_ratio_below_height": self.void_ratio_below_height.tolist(),
        })


@dataclass(frozen=True, kw_only=True)
class WallMetrics:
    """Every per-wall figure of the paper's Results, for one run."""

    wall_name: str
    """Name of the design."""
    design_height_m: float
    """Top of M_b above the foundation."""
    design_length_m: float
    """Length of the wall along its bottom edge (plan)."""
    designed_volume_m3: float
    """Exact enclosed volume of M_b (from the mesh)."""
    stones_placed: int
    """Stones in the final wall (status placed or refined)."""
    placements: int
    """Placements made, including those later removed."""
    stones_removed: int
    """Placements taken out of the wall again (status removed)."""
    height_reached_m: float
    """Highest point of a stone in the wall above the foundation (0 for an empty wall)."""
    height_fraction: float
    """height_reached_m / design_height_m."""
    void_ratio: float
    """1 - V(stone n M_b) / V(M_b) over the whole designed volume (module docstring)."""
    void_ratio_below_height: float
    """The same over M_b n {z <= foundation + height reached}: the fill of what was built so far."""
    stone_volume_in_design_m3: float
    """V(stone n M_b), from the sampling."""
    stone_volume_m3: float
    """Total volume of the stones in the wall (mass properties), inside M_b or not."""
    stone_mass_kg: float
    """Total mass of the stones in the wall."""
    cell_m: float
    """Grid spacing of the void-ratio sampling."""
    pose_source: str
    """Which pose placed the stones for the geometric figures (one of POSE_SOURCES)."""
    errors: dict[str, PoseErrorStats]
    """Eq. 12 errors per pair of ERROR_PAIRS, over the placements in the final wall."""
    event_counts: dict[str, int]
    """Events of the log by kind (EVENT_KINDS)."""
    removal_events: int
    """Stones that fell or were removed (the paper's "6 and about 25 such events"): distinct
    (stone, step) pairs among "fell" and "removed" events."""
    iterations: int
    """Planner iterations timed."""
    compute_s_total: float
    """Planner compute (wall-clock) time over all iterations."""
    compute_s_per_iteration: float
    """Mean compute time per planner iteration (NaN without timings)."""
    compute_s_per_placed_stone: float
    """Compute time divided by the stones in the final wall (NaN for an empty wall)."""
    history: WallHistory
    """The wall after each placement step."""

    def to_dict(self, *, samples: bool = True) -> dict[str, Any]:
        """JSON-ready (NaN becomes None); ``samples`` keeps the per-stone error arrays."""
        data = {
            "schema_version": METRICS_SCHEMA_VERSION, "wall_name": self.wall_name, "design_height_m": self.design_height_m,
            "design_length_m": self.design_length_m, "designed_volume_m3": self.designed_volume_m3,
            "stones_placed": self.stones_placed, "placements": self.placements, "stones_removed": self.stones_removed,
            "height_reached_m": self.height_reached_m, "height_fraction": self.height_fraction, "void_ratio": self.void_ratio,
            "void_ratio_below_height": self.void_ratio_below_height,
            "stone_volume_in_design_m3": self.stone_volume_in_design_m3, "stone_volume_m3": self.stone_volume_m3,
            "stone_mass_kg": self.stone_mass_kg, "cell_m": self.cell_m, "pose_source": self.pose_source,
            "errors": {name: stats.to_dict(samples=samples) for name, stats in self.errors.items()},
            "event_counts": dict(self.event_counts), "removal_events": self.removal_events, "iterations": self.iterations,
            "compute_s_total": self.compute_s_total, "compute_s_per_iteration": self.compute_s_per_iteration,
            "compute_s_per_placed_stone": self.compute_s_per_placed_stone, "history": self.history.to_dict(),
        }
        return _nan_to_none(data)


# ---------------------------------------------------------------------------------------------
# Pose errors (Eq. 12-14)


def pose_error_stats(pairs: Sequence[tuple[np.ndarray, np.ndarray]], *, name: str = "") -> PoseErrorStats:
    """Eq. 12 statistics over ``(T_world_a, T_world_b)`` pairs: median and mean +- std (population)."""
    errors = np.array([pose_error(np.asarray(a, float), np.asarray(b, float)) for a, b in pairs], dtype=float).reshape(-1, 2)
    positions, orientations = errors[:, 0], errors[:, 1]
    if len(errors) == 0:
        nan = float("nan")
        return PoseErrorStats(pair=name, n=0, position_median_m=nan, position_mean_m=nan, position_std_m=nan,
                              orientation_mean=nan, orientation_std=nan, positions_m=positions, orientations=orientations)
    return PoseErrorStats(
        pair=name, n=len(errors), position_median_m=float(np.median(positions)), position_mean_m=float(positions.mean()),
        position_std_m=float(positions.std()), orientation_mean=float(orientations.mean()),
        orientation_std=float(orientations.std()), positions_m=positions, orientations=orientations,
    )


def placement_errors(records: Sequence[PlacementRecord], *, include_removed: bool = False) -> dict[str, PoseErrorStats]:
    """Eq. 12 errors for each pair of ERROR_PAIRS over the placements that have both poses.

    Removed placements are left out unless ``include_removed`` (the paper measured the final wall).
    """
    chosen = [r for r in _check_records(records) if include_removed or r.status in IN_WALL_STATUSES]
    result = {}
    for name, (a, b) in ERROR_PAIRS.items():
        pairs = [(getattr(r, a), getattr(r, b)) for r in chosen if getattr(r, a) is not None and getattr(r, b) is not None]
        result[name] = pose_error_stats(pairs, name=name)
    return result


# ---------------------------------------------------------------------------------------------
# Geometry: height and void ratio


def _check_records(records: Sequence[PlacementRecord]) -> list[PlacementRecord]:
    records = list(records)
    for index, record in enumerate(records):
        if not isinstance(record, PlacementRecord):
            raise InputError(f"records[{index}] must be a PlacementRecord, got {type(record).__name__}")
    return records


def _check_cell(cell_m: float) -> float:
    if not (isinstance(cell_m, (int, float)) and math.isfinite(cell_m) and cell_m > 0):
        raise InputError(f"cell_m must be a positive number of metres, got {cell_m!r}")
    return float(cell_m)


def design_height_m(wall: WallTarget) -> float:
    """Top of the designed volume M_b above the foundation, metres."""
    return float(wall.volume_vertices[:, 2].max() - wall.foundation_z_m)


def design_length_m(wall: WallTarget) -> float:
    """Plan length of the wall's bottom edge (V_nb), metres."""
    border = wall.bottom_border()
    return float(np.linalg.norm(np.diff(border[:, :2], axis=0), axis=1).sum())


def wall_profile(wall: WallTarget) -> tuple[np.ndarray, np.ndarray]:
    """Plan length and local height of each stretch of the wall: ``(lengths_m (K-1,), heights_m (K-1,))``.

    The stations are the bottom-border vertices of M_c; a station's height is the highest centre
    vertex above it (within a quarter of the shortest stretch in plan) minus the foundation, and a
    stretch's height is the mean of its two stations'. For sizing an equivalent concrete wall.
    """
    border_index = wall.bottom_border_indices()
    border = wall.centre_vertices[border_index]
    lengths = np.linalg.norm(np.diff(border[:, :2], axis=0), axis=1)
    tolerance = 0.25 * float(lengths[lengths > 0].min()) if np.any(lengths > 0) else 1e-6
    from scipy.spatial import cKDTree

    tree = cKDTree(wall.centre_vertices[:, :2])
    heights = np.empty(len(border))
    for i, point in enumerate(border):
        near = tree.query_ball_point(point[:2], tolerance)
        heights[i] = wall.centre_vertices[near, 2].max() - wall.foundation_z_m
    return lengths, 0.5 * (heights[1:] + heights[:-1])


def sample_design_volume(wall: WallTarget, *, cell_m: float = DEFAULT_CELL_M) -> np.ndarray:
    """(N, 3) centres of the grid cells of spacing ``cell_m`` whose centre lies inside M_b (world frame), sorted by x."""
    import igl

    cell_m = _check_cell(cell_m)
    vertices = np.ascontiguousarray(wall.volume_vertices, dtype=float)
    faces = np.ascontiguousarray(wall.volume_faces, dtype=np.int64)
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    counts = np.maximum(np.ceil((high - low) / cell_m).astype(int), 1)
    if int(np.prod(counts)) > MAX_SAMPLES:
        raise InputError(
            f"cell_m {cell_m} m gives {int(np.prod(counts)):,} samples over the design's {np.round(high - low, 2).tolist()} m "
            f"bounding box, more than {MAX_SAMPLES:,}; use a larger cell_m"
        )
    # Cells centred in the box: the grid overhangs both ends equally.
    start = 0.5 * (low + high) - 0.5 * cell_m * (counts - 1)
    axes = [start[k] + cell_m * np.arange(counts[k]) for k in range(3)]
    yy, zz = np.meshgrid(axes[1], axes[2], indexing="ij")
    yz = np.column_stack([yy.ravel(), zz.ravel()])
    per_chunk = max(1, _CHUNK_POINTS // len(yz))  # slabs of constant x, a few million points at a time
    inside = []
    for first in range(0, counts[0], per_chunk):
        xs = axes[0][first:first + per_chunk]
        chunk = np.column_stack([np.repeat(xs, len(yz)), np.tile(yz, (len(xs), 1))])
        wn = igl.fast_winding_number(vertices, faces, chunk)
        inside.append(chunk[wn > 0.5])
    return np.concatenate(inside)


def points_inside_mesh(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,) bool: which points lie inside the closed mesh (fast winding number > 0.5), AABB-culled."""
    import igl

    points = np.asarray(points, dtype=float)
    vertices = np.ascontiguousarray(vertices, dtype=float)
    result = np.zeros(len(points), dtype=bool)
    if len(points) == 0 or len(vertices) == 0:
        return result
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    candidate = np.flatnonzero(np.all((points >= low) & (points <= high), axis=1))
    if len(candidate):
        wn = igl.fast_winding_number(vertices, np.ascontiguousarray(faces, dtype=np.int64), np.ascontiguousarray(points[candidate]))
        result[candidate[wn > 0.5]] = True
    return result


def _inside_x_sorted(samples: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Indices of ``samples`` (sorted by x, as `sample_design_volume` makes them) inside the mesh."""
    if len(vertices) == 0:
        return np.zeros(0, dtype=np.int64)
    first = int(np.searchsorted(samples[:, 0], vertices[:, 0].min(), side="left"))
    last = int(np.searchsorted(samples[:, 0], vertices[:, 0].max(), side="right"))
    return first + np.flatnonzero(points_inside_mesh(samples[first:last], vertices, faces))


def void_ratio(
    wall: WallTarget,
    meshes_world: Sequence[tuple[np.ndarray, np.ndarray]],
    *,
    cell_m: float = DEFAULT_CELL_M,
    below_z_m: float | None = None,
) -> float:
    """Share of the designed volume M_b that no stone occupies (module docstring for the sampling).

    meshes_world: ``(vertices (V, 3) metres world frame, faces (F, 3))`` of each stone at its pose.
    below_z_m: measure only M_b n {z <= below_z_m} (world z); None for all of M_b.
    Returns NaN if no cell centre of the (clipped) design lies inside it.
    """
    samples = sample_design_volume(wall, cell_m=cell_m)
    if below_z_m is not None:
        samples = samples[samples[:, 2] <= below_z_m]
    if len(samples) == 0:
        return float("nan")
    occupied = np.zeros(len(samples), dtype=bool)
    for vertices, faces in meshes_world:
        occupied[_inside_x_sorted(samples, np.asarray(vertices, dtype=float), faces)] = True
    return float(1.0 - occupied.mean())


def height_reached_m(wall: WallTarget, meshes_world: Sequence[tuple[np.ndarray, np.ndarray]]) -> float:
    """Highest stone vertex above the foundation, metres; 0 for no stones."""
    tops = [float(np.max(v[:, 2])) for v, _ in meshes_world if len(v)]
    return max(max(tops) - wall.foundation_z_m, 0.0) if tops else 0.0


# ---------------------------------------------------------------------------------------------
# The whole wall


def _pose_of(record: PlacementRecord, source: str) -> np.ndarray | None:
    if source == "believed":
        return record.T_believed
    return getattr(record, f"T_{source}")


def _removal_steps(records: Sequence[PlacementRecord], events: Sequence[EventRecord]) -> dict[int, int]:
    """For each removed record (by index): the step of the placement during which it left the wall.

    The loop logs a fall or removal at the step of the placement it happened in (the stone's own
    step when it fell on release, a later step when a later placement knocked it off). The first
    "removed" or "fell" event for the stone at or after its own step counts; without one, the
    stone leaves at its own step (it never appears in a snapshot).
    """
    leaving = sorted((e.step, e.stone_id) for e in events if e.kind in ("removed", "fell"))
    result = {}
    for index, record in enumerate(records):
        if record.status != "removed":
            continue
        steps = [step for step, stone_id in leaving if stone_id == record.stone_id and step >= record.step]
        result[index] = steps[0] if steps else record.step
    return result


def iteration_compute_s(event: EventRecord) -> float | None:
    """Planner compute seconds of an "iteration" event: ``detail["compute_s"]``, else the sum of
    ``detail["timings_s"]`` (the loop's per-stage timings); None if it has neither."""
    if "compute_s" in event.detail:
        return float(event.detail["compute_s"])
    stages = event.detail.get("timings_s")
    if isinstance(stages, Mapping):
        return float(sum(float(v) for v in stages.values()))
    return None


def _compute_times(events: Sequence[EventRecord], timings: Sequence[float] | None) -> np.ndarray:
    if timings is not None:
        values = np.asarray(list(timings), dtype=float).reshape(-1)
        if not np.all(np.isfinite(values)) or np.any(values < 0):
            raise InputError(f"timings must be finite non-negative seconds per planner iteration, got {values.tolist()[:8]}")
        return values
    values = [iteration_compute_s(e) for e in events if e.kind == "iteration"]
    return np.array([v for v in values if v is not None], dtype=float)


def wall_metrics(
    wall: WallTarget,
    stones: Mapping[str, Stone],
    records: Sequence[PlacementRecord],
    events: Sequence[EventRecord] = (),
    *,
    timings: Sequence[float] | None = None,
    cell_m: float = DEFAULT_CELL_M,
    pose_source: str = "believed",
    full_meshes: bool = True,
) -> WallMetrics:
    """All per-wall figures (`WallMetrics`) of one run.

    stones: the `Stone` of every stone id the records name.
    records: every placement of the run, in any order (removed ones included).
    events: the loop's event log (counts, removal steps and, without ``timings``, the planner's
        compute time of each "iteration" event, `iteration_compute_s`).
    timings: planner compute seconds per iteration, overriding the events.
    pose_source: which pose places the stones (POSE_SOURCES).
    full_meshes: the full-resolution stone meshes (True) or the low-resolution ones (faster).
    """
    # Placements that reached the wall (a "planned" record never left the planner).
    records = sorted((r for r in _check_records(records) if r.status != "planned"), key=lambda r: r.step)
    events = list(events)
    for index, event in enumerate(events):
        if not isinstance(event, EventRecord):
            raise InputError(f"events[{index}] must be an EventRecord, got {type(event).__name__}")
    if pose_source not in POSE_SOURCES:
        raise InputError(f"pose_source must be one of {POSE_SOURCES}, got {pose_source!r}")
    missing = sorted({r.stone_id for r in records} - set(stones))
    if missing:
        raise InputError(f"stones has no Stone for the recorded ids {missing[:5]}{' ...' if len(missing) > 5 else ''}")
    cell_m = _check_cell(cell_m)

    samples = sample_design_volume(wall, cell_m=cell_m)
    cell_volume = cell_m**3
    foundation = wall.foundation_z_m

    # Which design cells and what top height each placement occupies, at the chosen pose.
    cells, tops = [], []
    for record in records:
        T = _pose_of(record, pose_source)
        stone = stones[record.stone_id]
        if T is None:
            cells.append(np.zeros(0, dtype=np.int64))
            tops.append(-np.inf)
            continue
        vertices = stone.vertices if full_meshes else stone.low_vertices
        faces = stone.faces if full_meshes else stone.low_faces
        vertices_world = transform_points(np.asarray(T, dtype=float), vertices)
        cells.append(_inside_x_sorted(samples, vertices_world, faces))
        tops.append(float(vertices_world[:, 2].max()))

    # History: walk the steps; a removed placement is gone from the snapshot of its removal step on.
    removal = _removal_steps(records, events)
    coverage = np.zeros(len(samples), dtype=np.int32)
    n_occupied = 0
    in_wall: set[int] = set()
    leaving = sorted((step, index) for index, step in removal.items())
    hist_steps, hist_count, hist_height, hist_void, hist_void_below = [], [], [], [], []
    samples_z = samples[:, 2]
    for index, record in enumerate(records):
        in_wall.add(index)
        coverage_new = cells[index]
        n_occupied += int(np.count_nonzero(coverage[coverage_new] == 0))
        coverage[coverage_new] += 1
        while leaving and leaving[0][0] <= record.step:
            _, gone = leaving.pop(0)
            if gone in in_wall:
                in_wall.discard(gone)
                coverage[cells[gone]] -= 1
                n_occupied -= int(np.count_nonzero(coverage[cells[gone]] == 0))
        if index + 1 < len(records) and records[index + 1].step == record.step:
            continue  # several records at one step: one snapshot after all of them
        height = max([tops[i] - foundation for i in in_wall] + [0.0])
        below = samples_z <= foundation + height
        n_below = int(np.count_nonzero(below))
        hist_steps.append(record.step)
        hist_count.append(len(in_wall))
        hist_height.append(height)
        hist_void.append(1.0 - n_occupied / len(samples) if len(samples) else float("nan"))
        hist_void_below.append(1.0 - np.count_nonzero((coverage > 0) & below) / n_below if n_below else float("nan"))

    final = [i for i, r in enumerate(records) if r.status in IN_WALL_STATUSES]
    occupied = np.zeros(len(samples), dtype=bool)
    for i in final:
        occupied[cells[i]] = True
    height = max([tops[i] - foundation for i in final if np.isfinite(tops[i])] + [0.0])
    below = samples_z <= foundation + height
    design_height = design_height_m(wall)
    designed_volume = float(abs(wall.to_trimesh().volume))
    n_below = int(np.count_nonzero(below))

    kinds: dict[str, int] = {}
    for event in events:
        kinds[event.kind] = kinds.get(event.kind, 0) + 1
    removal_events = len({(e.stone_id, e.step) for e in events if e.kind in ("fell", "removed")})
    compute = _compute_times(events, timings)
    nan = float("nan")
    return WallMetrics(
        wall_name=wall.name,
        design_height_m=design_height,
        design_length_m=design_length_m(wall),
        designed_volume_m3=designed_volume,
        stones_placed=len(final),
        placements=sum(r.status in IN_WALL_STATUSES + ("removed",) for r in records),
        stones_removed=sum(r.status == "removed" for r in records),
        height_reached_m=height,
        height_fraction=height / design_height if design_height > 0 else nan,
        void_ratio=float(1.0 - occupied.mean()) if len(samples) else nan,
        void_ratio_below_height=float(1.0 - np.count_nonzero(occupied & below) / n_below) if n_below else nan,
        stone_volume_in_design_m3=float(np.count_nonzero(occupied) * cell_volume),
        stone_volume_m3=float(sum(stones[records[i].stone_id].mass.volume_m3 for i in final)),
        stone_mass_kg=float(sum(stones[records[i].stone_id].mass.mass_kg for i in final)),
        cell_m=cell_m,
        pose_source=pose_source,
        errors=placement_errors(records),
        event_counts=kinds,
        removal_events=removal_events,
        iterations=len(compute),
        compute_s_total=float(compute.sum()),
        compute_s_per_iteration=float(compute.mean()) if len(compute) else nan,
        compute_s_per_placed_stone=float(compute.sum() / len(final)) if final and len(compute) else nan,
        history=WallHistory(
            steps=np.array(hist_steps, dtype=np.int64), stones_in_wall=np.array(hist_count, dtype=np.int64),
            height_m=np.array(hist_height, dtype=float), void_ratio=np.array(hist_void, dtype=float),
            void_ratio_below_height=np.array(hist_void_below, dtype=float),
        ),
    )


__all__ = [
    "DEFAULT_CELL_M", "ERROR_PAIRS", "IN_WALL_STATUSES", "POSE_SOURCES", "PoseErrorStats", "WallHistory", "WallMetrics",
    "design_height_m", "design_length_m", "height_reached_m", "iteration_compute_s", "placement_errors", "points_inside_mesh", "pose_error_stats",
    "sample_design_volume", "void_ratio", "wall_metrics", "wall_profile",
]
