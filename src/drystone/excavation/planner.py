"""The excavation planner: from the difference map to the next dig-and-dump cycle, repeated.

Paper, "Robotic landscaping" and Fig. 4. The planner is initialised with the designed height map
and a design line "aligned with the general shape of the embankment, tangential to the digging
direction". Each cycle:

1. the difference map (measured minus designed, Fig. 4F) gives the cells still above the design
   by more than the error threshold;
2. the next excavation point is chosen from it, working along the design line, strip after strip
   (a strip is a bucket width along the line), each strip dug orthogonally to the embankment from
   the far end towards the machine; upper levels first where the reach is short ("the
   embankment was split into two levels: where the upper part was first excavated");
3. the base position is the orthogonal projection of the excavation point onto the driving path,
   offset from the design line (Fig. 4G, H);
4. the dig trajectory is force limited, not position defined: the planner gives the surface the
   bucket edge must not go below (the design, followed station by station with the blade parallel
   to the hard edges of the steps) and a force limit; the controller (`force_limited_blade`)
   makes the pass shallower wherever the soil resists more (ref. 67);
5. rough passes are angled cuts (Fig. 4C): the blade is yawed so that the soil it sheds falls
   on the side not yet dug, not on the finished surface; finishing passes keep the blade parallel
   to the step edges, "thus conveniently enabling excavation with the necessary precision";
6. the spoil is dumped to the machine's side, off the designed area (Fig. 4I);
7. the air motions to the dig point and to the dump point keep clear of the ground through the
   terrain's signed distance field.

The loop (`excavate`) repeats with a fresh measured map until no cell is above the design by
more than the threshold or nothing more can be reached. Spill lands beside each cut, some of it on surface
already finished (a strip given up, or the foot of a finished upper level, up the slope from the lower lane's
farthest cuts, where nothing digs again); once every lane is done the site is surveyed and every strip still
above the threshold, and every cell that rose since it was left, is dug again from its own lane (a clean-up
round, `PlannerConfig.cleanup_rounds`). The site (a real machine, or the soil
simulator `drystone.sim.soil.SoilSite`) is a small interface: ``measure`` and ``execute``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from scipy import ndimage

from drystone.errors import InputError
from drystone.excavation.design import Design, path_frame
from drystone.excavation.heightmap import HeightMap, check_same_grid
from drystone.excavation.machine import MachineConfig
from drystone.geometry.distance_field import DistanceField


@dataclass(frozen=True, kw_only=True)
class PlannerConfig:
    """Planner settings (metres unless named otherwise)."""

    tolerance_m: float = 0.03
    """Error threshold: a cell is done when at most this far above the design (the paper's RMSE, 0.030 m)."""
    min_target_cells: int = 8
    """Fewer target cells than this in a strip are noise, not work (0.08 m^2 at 0.1 m cells)."""
    median_filter_cells: int = 3
    """Length of the median filter on the difference map, against LiDAR noise. It runs along the
    dig direction only: a ridge one cell wide left between two passes runs that way and survives."""
    strip_overlap: float = 0.15
    """Overlap of neighbouring strips, as a fraction of the bucket width."""
    driving_offset_m: float | None = None
    """Offset of the driving path from the design area (default: the machine's minimum reach)."""
    lane_overlap_m: float = 0.5
    """Overlap of the bands reached from neighbouring driving lanes (upper levels)."""
    rough_margin_m: float = 0.08
    """A strip still more than this above the design gets angled (rough) cuts."""
    cut_angle_deg: float = 12.0
    """Yaw of the blade in angled cuts (Fig. 4C; the angle is not given in the paper, assumed)."""
    finish_offset_m: float = 0.0
    """Height above the design the blade aims at (raise it to trade overdig for leftover)."""
    blade_samples: int = 11
    """Points across the blade at which the design is sampled to fit the blade line (one per 0.1 m cell)."""
    dump_clearance_m: float = 2.5
    """Least distance from a dump point to the designed area (a heap's foot spreads about 1.8 m)."""
    max_heap_height_m: float = 1.2
    """Dump elsewhere once a heap is this high above the survey."""
    max_failed_attempts: int = 6
    """Give up on a strip after this many passes in a row that remove almost nothing."""
    min_progress_m3: float = 0.003
    """A pass that removes less than this makes no progress."""
    cleanup_rounds: int = 2
    """Clean-up rounds once every lane is done: a full survey, then every strip still above the threshold is tried
    again from its own lane, upper levels first. They catch soil that fell back onto finished surface after it was
    left (spill of later cuts beside it, or from the lower lane's farthest cuts onto the foot of a finished upper
    level) and cells the cabin LiDAR saw wrongly (occluded since the last pass)."""
    spill_rise_m: float = 0.05
    """A cell that rose by more than this since its strip was left has had soil fall on it (the cabin LiDAR's
    noise is 0.01 m per cell, so this is over three standard deviations of a difference of two scans); assumed."""
    min_spilled_cells: int = 3
    """Cells risen that much in a strip that make it work in a clean-up round. Spill at the foot of a finished level
    lies in slivers one or two cells deep, which the median filter along the dig direction takes for noise: they
    are dug from the unfiltered map."""
    max_cycles: int = 5000
    field_spacing_m: float = 0.4
    """Node spacing of the terrain distance field for air motions."""
    air_waypoints: int = 24

    def __post_init__(self) -> None:
        if not self.tolerance_m > 0:
            raise ValueError(f"tolerance_m must be positive, got {self.tolerance_m}")
        if not 0 <= self.strip_overlap < 0.9:
            raise ValueError(f"strip_overlap must be in [0, 0.9), got {self.strip_overlap}")
        if not self.spill_rise_m > 0:
            raise ValueError(f"spill_rise_m must be positive, got {self.spill_rise_m}")
        if self.min_spilled_cells < 1:
            raise ValueError(f"min_spilled_cells must be >= 1, got {self.min_spilled_cells}")
        if self.cleanup_rounds < 0:
            raise ValueError(f"cleanup_rounds must be >= 0, got {self.cleanup_rounds}")
        if self.max_cycles < 1:
            raise ValueError(f"max_cycles must be >= 1, got {self.max_cycles}")


# --- records ---------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class DigTrajectory:
    """A force-limited dig: stations from the far end towards the machine."""

    stations_xy_m: np.ndarray
    """(K, 2) centre of the cutting edge at each station, far to near, metres."""
    floor_m: np.ndarray
    """(K,) height of the edge's centre below which it never goes (design-following), metres."""
    tilt: np.ndarray
    """(K,) slope of the edge along ``blade_direction`` (dz per metre), fitted to the design."""
    blade_direction: np.ndarray
    """(2,) unit vector along the cutting edge."""
    width_m: float
    max_force_kN: float
    max_depth_m: float
    capacity_m3: float
    """Loose volume the bucket holds."""
    yaw_deg: float
    """Angle of the edge from perpendicular to the motion (0: parallel to the step edges)."""

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(self.stations_xy_m[-1] - self.stations_xy_m[0]))


@dataclass(frozen=True, kw_only=True)
class AirMotion:
    """A bucket path through the air."""

    waypoints_m: np.ndarray
    """(P, 3) positions, metres."""
    clearance_m: np.ndarray
    """(P,) signed distance to the ground at each waypoint (terrain distance field), metres."""
    required_m: np.ndarray
    """(P,) clearance that was asked for (lower at the two ends, which touch the ground)."""


@dataclass(frozen=True, kw_only=True)
class Cycle:
    """One dig-and-dump cycle as planned."""

    index: int
    lane: int
    strip: int
    base_xy_m: np.ndarray
    """(2,) base position, on the lane's driving path."""
    heading: np.ndarray
    """(2,) unit direction the cabin faces when digging (towards the embankment)."""
    dig: DigTrajectory
    dump_xy_m: np.ndarray
    """(2,) where the bucket is emptied."""
    to_dig: AirMotion
    to_dump: AirMotion
    base_move_m: float
    """Distance the base walked since the previous cycle."""
    rough: bool


@dataclass(frozen=True, kw_only=True)
class CycleOutcome:
    """What the site reports after executing a cycle."""

    removed_m3: float
    """Bank (in-place) volume cut."""
    dumped_m3: float
    """Loose volume dumped."""
    spilled_m3: float
    """Loose volume that fell off at the cut edges."""
    dug_length_m: float
    stop: str
    """"full" (bucket capacity reached) or "end" (end of the trajectory)."""
    time_s: dict
    """Seconds by phase: dig, swing, dump, return, reposition."""


class Site(Protocol):
    """A machine on a site: the real one, or `drystone.sim.soil.SoilSite`."""

    def measure(self, base_xy_m: np.ndarray | None) -> HeightMap:
        """A LiDAR map from the base (None: a full survey); no-data where nothing was seen."""

    def execute(self, cycle: Cycle) -> CycleOutcome:
        """Dig, swing, dump, return."""


# --- the force-limited controller ------------------------------------------------------------------------------------


SPECIFIC_CUTTING_RESISTANCE_KN_M2 = 100.0
"""Cutting resistance of soft soil per unit edge width and depth (sand, silt; Balovnev-type value), assumed."""


def force_limited_blade(
    floor_m: np.ndarray, surface_m: np.ndarray, resistance: np.ndarray, *, width_m: float, max_force_kN: float, max_depth_m: float
) -> np.ndarray:
    """(K,) edge heights of a force-limited pass (ref. 67: force-torque defined digging).

    floor_m: (K,) lowest allowed edge height; surface_m: (K,) mean ground height under the edge;
    resistance: (K,) relative soil resistance felt (1 soft, about 2.5 compacted, 6 frozen, more on
    cobbles). The cut depth is what the force limit allows, F / (k r w), at most ``max_depth_m``,
    and never below the floor: hard patches get shallower passes, nothing is estimated in advance.
    """
    allowed = np.minimum(max_force_kN / (SPECIFIC_CUTTING_RESISTANCE_KN_M2 * np.maximum(resistance, 1e-6) * width_m), max_depth_m)
    return np.maximum(floor_m, surface_m - allowed)


# --- geometry helpers ------------------------------------------------------------------------------------------------


def _offset_polyline(line_xy: np.ndarray, offset_m: float) -> np.ndarray:
    """The polyline shifted by ``offset_m`` along its left vertex normals (mitred)."""
    tangents = np.diff(line_xy, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    normals = np.column_stack([-tangents[:, 1], tangents[:, 0]])
    vertex = np.vstack([normals[:1], normals[:-1] + normals[1:], normals[-1:]])
    vertex /= np.linalg.norm(vertex, axis=1, keepdims=True)
    cosine = np.ones(len(line_xy))
    cosine[1:-1] = np.clip(np.einsum("ij,ij->i", vertex[1:-1], normals[1:]), 0.5, 1.0)
    return line_xy + offset_m * vertex / cosine[:, None]


def _point_on_line(line_xy: np.ndarray, s_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Point, unit tangent and left normal at arc length ``s_m`` (ends extended)."""
    lengths = np.linalg.norm(np.diff(line_xy, axis=0), axis=1)
    cumulative = np.concatenate([[0.0], np.cumsum(lengths)])
    k = int(np.clip(np.searchsorted(cumulative, s_m) - 1, 0, len(lengths) - 1))
    tangent = (line_xy[k + 1] - line_xy[k]) / lengths[k]
    point = line_xy[k] + (s_m - cumulative[k]) * tangent
    return point, tangent, np.array([-tangent[1], tangent[0]])


def smooth_line(line_xy: np.ndarray, *, iterations: int = 4) -> np.ndarray:
    """Chaikin corner cutting, end points kept: each corner's turn is split into 2**iterations.

    Strips are laid out along the design line and dug orthogonally to it; at a polyline corner
    the orthogonals of neighbouring strips would fan apart (by distance x turn angle), leaving
    unswept ridges far up the slope.
    """
    line = np.asarray(line_xy, dtype=float)
    for _ in range(iterations):
        q = 0.75 * line[:-1] + 0.25 * line[1:]
        r = 0.25 * line[:-1] + 0.75 * line[1:]
        line = np.vstack([line[:1], np.column_stack([q, r]).reshape(-1, 2)[1:-1], line[-1:]])
    return line


def difference_map(measured: HeightMap, design: Design) -> np.ndarray:
    """(ny, nx) measured minus designed heights (Fig. 4F), metres; NaN off the designed area."""
    check_same_grid(measured, design.heights, names=("the measured map", "the design"))
    return np.where(design.area, measured.heights_m - design.heights.heights_m, np.nan)


def fuse_scan(previous: HeightMap, scan: HeightMap) -> HeightMap:
    """The map updated with a scan: new heights where the scan saw the ground, old ones elsewhere."""
    check_same_grid(previous, scan, names=("the map", "the scan"))
    return previous.with_heights(np.where(scan.no_data, previous.heights_m, scan.heights_m))


def terrain_distance_field(heightmap: HeightMap, centre_xy_m: np.ndarray, *, radius_m: float, spacing_m: float,
                           height_above_m: float = 4.0) -> DistanceField:
    """Signed distance to the ground (negative below it) on a grid around ``centre_xy_m``.

    Heights are max-pooled onto the coarser grid and the distance is taken node to node minus one
    spacing, so the field never overstates the clearance.
    """
    x, y = heightmap.cell_centres()
    near = (np.abs(x - centre_xy_m[0]) <= radius_m) & (np.abs(y - centre_xy_m[1]) <= radius_m) & heightmap.valid
    if not near.any():
        raise InputError(f"no valid height within {radius_m} m of {np.round(centre_xy_m, 2).tolist()}")
    lower_xy = np.asarray(centre_xy_m, dtype=float) - radius_m
    n_xy = int(np.ceil(2 * radius_m / spacing_m)) + 1
    z_low = float(np.nanmin(heightmap.heights_m[near])) - 2 * spacing_m
    z_high = float(np.nanmax(heightmap.heights_m[near])) + height_above_m
    n_z = int(np.ceil((z_high - z_low) / spacing_m)) + 1
    pooled = np.full((n_xy, n_xy), -np.inf)
    i = np.clip(np.rint((x[near] - lower_xy[0]) / spacing_m), 0, n_xy - 1).astype(np.int64)
    j = np.clip(np.rint((y[near] - lower_xy[1]) / spacing_m), 0, n_xy - 1).astype(np.int64)
    np.maximum.at(pooled, (i, j), heightmap.heights_m[near])
    pooled = ndimage.maximum_filter(pooled, size=3, mode="nearest")  # neighbours' cells reach into a node's box
    pooled[~np.isfinite(pooled)] = z_low
    z = z_low + spacing_m * np.arange(n_z)
    solid = z[None, None, :] <= pooled[:, :, None]
    outside = ndimage.distance_transform_edt(~solid) * spacing_m - spacing_m
    inside = ndimage.distance_transform_edt(solid) * spacing_m
    values = np.where(solid, -inside, np.maximum(outside, 0.0))
    return DistanceField(origin=np.array([lower_xy[0], lower_xy[1], z_low]), spacing_m=spacing_m, values=values)


def plan_air_motion(start_m: np.ndarray, goal_m: np.ndarray, base_xy_m: np.ndarray, terrain: DistanceField, *,
                    clearance_m: float, waypoints: int = 24, lift_m: float = 1.0) -> AirMotion:
    """A swing about the base from ``start_m`` to ``goal_m`` (both (3,)) that keeps ``clearance_m``.

    The path interpolates angle, radius and height about the base, lifted by ``lift_m``; each
    waypoint closer to the ground than required is raised by the shortfall until none is. The
    first and last tenth ramp the requirement to zero (the bucket leaves and meets the ground).
    """
    start_m, goal_m, base_xy_m = (np.asarray(v, dtype=float) for v in (start_m, goal_m, base_xy_m))
    t = np.linspace(0.0, 1.0, waypoints)
    a0, a1 = (math.atan2(p[1] - base_xy_m[1], p[0] - base_xy_m[0]) for p in (start_m, goal_m))
    sweep = (a1 - a0 + math.pi) % (2 * math.pi) - math.pi
    r0, r1 = (float(np.linalg.norm(p[:2] - base_xy_m)) for p in (start_m, goal_m))
    angle, radius = a0 + t * sweep, r0 + t * (r1 - r0)
    z = start_m[2] + t * (goal_m[2] - start_m[2]) + lift_m * np.sin(np.pi * t)
    points = np.column_stack([base_xy_m[0] + radius * np.cos(angle), base_xy_m[1] + radius * np.sin(angle), z])
    required = clearance_m * np.clip(np.minimum(t, 1 - t) / 0.1, 0, 1)
    for _ in range(40):  # beside an obstacle the distance grows slower than the lift: overshoot a little
        distance, _ = terrain.sample(points)
        short = required - distance
        if not np.any(short > 1e-6):
            break
        points[:, 2] += np.where(short > 1e-6, 1.5 * short + 0.02, 0.0)
    distance, _ = terrain.sample(points)
    return AirMotion(waypoints_m=points, clearance_m=distance, required_m=required)


# --- the planner resource --------------------------------------------------------------------------------------------


class ExcavationPlanner:
    """Plans one cycle at a time against the latest measured map; remembers lanes and stuck strips."""

    def __init__(self, design: Design, *, machine: MachineConfig, config: PlannerConfig, survey: HeightMap) -> None:
        check_same_grid(survey, design.heights, names=("the survey", "the design"))
        if not design.area.any():
            raise InputError("the design changes nothing: its designed area is empty")
        self.design, self.machine, self.config, self.survey = design, machine, config, survey
        grid = design.heights
        x, y = grid.cell_centres()
        self.line_m = smooth_line(design.design_line_m) if len(design.design_line_m) > 2 else design.design_line_m
        """(M', 2) the design line with its corners cut: strips and lanes are laid out along it."""
        frame = path_frame(np.column_stack([x.ravel(), y.ravel()]), self.line_m, extend=True)
        self.s_m = frame.s_m.reshape(grid.shape)
        self.d_m = frame.d_m.reshape(grid.shape)
        area = design.area & grid.valid
        d_area, s_area = self.d_m[area], self.s_m[area]
        # Fig. 4G/H: the driving path is offset from the design line, off the designed area.
        offset = config.driving_offset_m if config.driving_offset_m is not None else machine.reach_min_m
        if offset < machine.base_width_m / 2:
            raise InputError(f"driving_offset_m {offset} puts the base ({machine.base_width_m} m wide) on the design")
        band = machine.reach_max_m - machine.reach_min_m - config.lane_overlap_m
        if band <= 0:
            raise InputError(f"the reach {machine.reach_min_m}..{machine.reach_max_m} m leaves no band to dig from a lane")
        lane_d = [float(d_area.min()) - offset]
        while lane_d[-1] + machine.reach_max_m < float(d_area.max()):
            lane_d.append(lane_d[-1] + band)
        self.lane_d_m = np.array(lane_d)
        """(L,) offset of each driving lane from the design line; lane 0 is off the designed area."""
        self.lane_paths = [_offset_polyline(self.line_m, d) for d in lane_d]
        lane = np.searchsorted(self.lane_d_m + machine.reach_max_m, self.d_m)
        self.cell_lane = np.where(area, np.minimum(lane, len(lane_d) - 1), -1)
        self.pitch_m = machine.bucket_width_m * (1 - config.strip_overlap)
        self.s_low_m = float(s_area.min())
        self.cell_strip = np.where(area, np.floor((self.s_m - self.s_low_m) / self.pitch_m).astype(np.int64), -1)
        self.n_strips = int(self.cell_strip.max()) + 1
        self.area = area
        # Spoil may go where no upper-lane surface will be: off the area, or (from an upper lane) on the
        # lower levels that are dug later (paper: the earth was dumped "for later removal").
        self.protected_distance = [ndimage.distance_transform_edt(~(area & (self.cell_lane >= k))) * grid.cell_size_m
                                   for k in range(len(lane_d))]
        self.area_distance = self.protected_distance[0]
        chord = self.line_m[-1] - self.line_m[0]
        self.dig_axis = 0 if abs(chord[0]) >= abs(chord[1]) else 1
        """Grid axis (0: rows, y) closest to the dig direction, orthogonal to the design line."""
        self.closed_lanes: set[int] = set()
        self.left_excess_m = np.full(grid.shape, np.inf)
        """(ny, nx) the measured excess of each cell when its strip was last given up or its lane closed (inf: not
        yet left); soil that lands there later (spill) is seen against it, and the strip re-planned."""
        self.spilled = np.zeros(grid.shape, dtype=bool)
        """(ny, nx) cells found risen since their strip was left: dug while above the threshold, unfiltered."""
        self.cleanups = 0
        self.stuck_strips = 0
        self.failed: dict[tuple[int, int], int] = {}
        self.base_xy_m: np.ndarray | None = None
        self.last_dump_m: np.ndarray | None = None
        self.stop_reason = ""

    # The difference map, filtered, restricted to the area: what is still to dig.
    def excess(self, measured: HeightMap) -> np.ndarray:
        check_same_grid(measured, self.design.heights, names=("the measured map", "the design"))
        difference = np.nan_to_num(measured.heights_m - self.design.heights.heights_m, nan=0.0)
        if self.config.median_filter_cells > 1:
            size = (self.config.median_filter_cells, 1) if self.dig_axis == 0 else (1, self.config.median_filter_cells)
            difference = ndimage.median_filter(difference, size=size, mode="nearest")
        return np.where(self.area, difference, 0.0)

    def plan_cycle(self, measured: HeightMap, index: int) -> Cycle | None:
        """The next cycle, or None (``stop_reason`` says why) when nothing more is to be done."""
        config, machine = self.config, self.machine
        excess = self.excess(measured)
        raw = np.where(self.area, np.nan_to_num(measured.heights_m - self.design.heights.heights_m, nan=0.0), 0.0)
        target = (excess > config.tolerance_m) | (self.spilled & (raw > config.tolerance_m))
        choice = self._choose_strip(raw, target)
        if choice is None:
            busy = np.unique(np.column_stack([self.cell_lane[target], self.cell_strip[target]]), axis=0, return_counts=True)
            self.stuck_strips = int(np.sum(busy[1] >= config.min_target_cells))
            self.stop_reason = ("within tolerance" if not self.stuck_strips else
                                f"nothing more can be reached ({self.stuck_strips} strips still above the threshold gave no progress)")
            return None
        lane, strip = choice
        cells = target & (self.cell_lane == lane) & (self.cell_strip == strip)
        d_far = float(self.d_m[cells].max()) + measured.cell_size_m / 2
        d_near = max(float(self.d_m[cells].min()) - measured.cell_size_m / 2, self.lane_d_m[lane] + machine.reach_min_m)
        # Rough passes are angled; once a strip stalls, passes align with the step edges (they finish it).
        rough = bool(excess[cells].max() > config.rough_margin_m) and self.failed.get((lane, strip), 0) == 0
        s_centre = self.s_low_m + (strip + 0.5) * self.pitch_m
        point, tangent, normal = _point_on_line(self.line_m, s_centre)
        far_xy = point + d_far * normal
        s_range = (self.s_low_m + strip * self.pitch_m, self.s_low_m + (strip + 1) * self.pitch_m)
        far_xy = far_xy + self._aligned_shift(far_xy, tangent, normal, d_far - d_near, rough, measured, s_range) * tangent
        # Fig. 4G: the base is the orthogonal projection of the excavation point onto the driving path.
        lane_frame = path_frame(far_xy[None], self.lane_paths[lane], extend=True)
        base = lane_frame.closest_xy_m[0]
        heading = far_xy - base
        heading /= np.linalg.norm(heading)
        dig = self._dig_trajectory(far_xy, base, heading, tangent, d_far - d_near, rough, measured)
        dump = self._dump_point(base, heading, lane, measured)
        if dump is None:
            self.stop_reason = (f"no room left to dump spoil beside the base at {np.round(base, 2).tolist()} (heaps under "
                                f"{config.max_heap_height_m} m, {config.dump_clearance_m} m off the design): clear the heaps")
            return None
        field = terrain_distance_field(measured, base, radius_m=machine.reach_max_m + 1.5, spacing_m=config.field_spacing_m)
        dig_start = np.append(dig.stations_xy_m[0], measured.sample(dig.stations_xy_m[:1])[0] + 0.05)
        dig_end = np.append(dig.stations_xy_m[-1], dig.floor_m[-1] + 0.3)
        dump_z = float(measured.sample(dump[None])[0]) + machine.air_clearance_m + 0.5
        start = self.last_dump_m if self.last_dump_m is not None and np.linalg.norm(self.last_dump_m[:2] - base) < machine.reach_max_m + 1 \
            else np.append(base + machine.dump_radius_m * heading, dig_start[2] + 2.0)
        to_dig = plan_air_motion(start, dig_start, base, field, clearance_m=machine.air_clearance_m, waypoints=config.air_waypoints)
        to_dump = plan_air_motion(dig_end, np.append(dump, dump_z), base, field, clearance_m=machine.air_clearance_m,
                                  waypoints=config.air_waypoints)
        moved = 0.0 if self.base_xy_m is None else float(np.linalg.norm(base - self.base_xy_m))
        self.base_xy_m = base
        self.last_dump_m = np.append(dump, dump_z)
        return Cycle(index=index, lane=lane, strip=strip, base_xy_m=base, heading=heading, dig=dig, dump_xy_m=dump,
                     to_dig=to_dig, to_dump=to_dump, base_move_m=moved, rough=rough)

    def _choose_strip(self, excess: np.ndarray, target: np.ndarray) -> tuple[int, int] | None:
        """(lane, strip) to dig next: the upper levels first, strips in order along the design line; None when done.

        ``excess``: (ny, nx) measured minus designed heights, unfiltered; ``target``: (ny, nx) cells to dig."""
        config = self.config
        blocked = {key for key, count in self.failed.items() if count >= config.max_failed_attempts}
        for lane in range(len(self.lane_d_m) - 1, -1, -1):
            if lane in self.closed_lanes:
                continue
            here = target & (self.cell_lane == lane)
            counts = np.bincount(self.cell_strip[here], minlength=self.n_strips)
            spilled = np.bincount(self.cell_strip[here & self.spilled], minlength=self.n_strips)
            busy = np.flatnonzero((counts >= config.min_target_cells) | (spilled >= config.min_spilled_cells))
            for j in busy:
                if (lane, j) in blocked:  # given up on: remember what was left, to see soil that falls there later
                    left = (self.cell_lane == lane) & (self.cell_strip == j) & np.isinf(self.left_excess_m)
                    self.left_excess_m[left] = excess[left]
            open_strips = [j for j in busy if (lane, j) not in blocked]
            if open_strips:
                return lane, int(open_strips[0])
            self.closed_lanes.add(lane)  # a finished level is not reopened from below while work remains there
            left = (self.cell_lane == lane) & np.isinf(self.left_excess_m)
            self.left_excess_m[left] = excess[left]
        return None

    @property
    def can_clean_up(self) -> bool:
        """True while clean-up rounds are left (the loop surveys the site and calls `reopen` when the planner stops)."""
        return self.cleanups < self.config.cleanup_rounds

    def reopen(self, measured: HeightMap) -> None:
        """Begin a clean-up round on ``measured`` (a fresh full survey): every lane and strip may be dug again.

        Spill lands beside each cut; where that is a strip already finished or given up (or, at the foot of a
        finished upper level, up the slope from the lower lane's farthest cuts) nothing would dig it again. Cells
        that rose by more than ``spill_rise_m`` since their strip was left are marked as spilled: they are dug
        while above the threshold on the unfiltered map, as slivers one or two cells deep do not survive the
        median filter.
        """
        config = self.config
        raw = np.where(self.area, np.nan_to_num(measured.heights_m - self.design.heights.heights_m, nan=0.0), 0.0)
        self.spilled |= (raw > config.tolerance_m) & (raw - self.left_excess_m > config.spill_rise_m)
        self.left_excess_m[:] = np.inf
        self.closed_lanes.clear()
        self.failed.clear()
        self.cleanups += 1
        self.stop_reason = ""

    def _blade(self, tangent, heading, rough) -> tuple[np.ndarray, float]:
        # Angled cut: yaw the edge so that its trailing end, where shed soil falls, points along +s (not yet dug).
        yaw = math.radians(self.config.cut_angle_deg) if rough else 0.0
        return math.cos(yaw) * np.asarray(tangent) + math.sin(yaw) * np.asarray(heading), yaw

    def _blade_fit(self, stations, blade, measured=None, s_range=None):
        """Floor (K,) and tilt (K,) of a straight edge that never goes below the design, and the
        excess it can take (with ``measured``: sum over the edge samples of the height above it,
        only at samples within ``s_range`` along the design line when given: the strip's own soil).

        The edge line at each station is the lowest of a few supporting lines (the tilts of
        neighbouring sample pairs and the least-squares tilt, each raised onto the design) where
        the gap to the design is weighted by the material still there: on one plane it is that
        plane; across a bend it lies on the side that still needs digging.
        """
        config, machine = self.config, self.machine
        offsets = np.linspace(-machine.bucket_width_m / 2, machine.bucket_width_m / 2, config.blade_samples)
        samples = (stations[:, None, :] + offsets[None, :, None] * blade[None, None, :]).reshape(-1, 2)
        z = self.design.heights.sample(samples).reshape(len(stations), len(offsets))
        z = np.where(np.isnan(z), np.nanmax(z) if np.isfinite(np.nanmax(z)) else 0.0, z)
        step = offsets[1] - offsets[0]
        least_squares = (z - z.mean(axis=1, keepdims=True)) @ offsets / (offsets @ offsets)
        tilts = np.concatenate([np.diff(z, axis=1) / step, least_squares[:, None]], axis=1)  # (K, C)
        lines = tilts[:, :, None] * offsets[None, None, :]
        intercept = np.max(z[:, None, :] - lines, axis=2)  # raised onto the design: never below it
        edges = intercept[:, :, None] + lines + config.finish_offset_m  # (K, C, L)
        if measured is not None:
            height = np.nan_to_num(measured.sample(samples).reshape(z.shape), nan=0.0)
            weight = 1e-3 + (height > z + config.tolerance_m)  # only where soil is left to take
        else:
            weight = np.ones_like(z)
        gap = np.sum((edges - z[:, None, :]) * weight[:, None, :], axis=2)
        best = np.argmin(gap, axis=1)
        rows = np.arange(len(z))
        tilt, edge = tilts[rows, best], edges[rows, best]
        floor = edge[:, len(offsets) // 2] if len(offsets) % 2 else intercept[rows, best] + config.finish_offset_m
        if measured is None:
            return floor, tilt, 0.0
        above = np.clip(height - edge - config.tolerance_m, 0, None)
        if s_range is not None:
            i, j = self.design.heights.cell_index(samples)
            s = self.s_m[i, j].reshape(z.shape)
            above = np.where((s >= s_range[0]) & (s <= s_range[1]), above, 0.0)
        return floor, tilt, float(above.sum())

    def _aligned_shift(self, far_xy, tangent, normal, length_m, rough, measured, s_range) -> float:
        """Lateral shift of the cut (along the design line) that lets the straight edge take the most.

        Where the design bends across the edge (a hard edge not parallel to it) a centred edge
        rides on the bend and leaves soil; shifted so that one of its ends sits on the edge, it
        lies on one plane (paper: the bucket "implicitly aligned to those edges").
        """
        blade, _ = self._blade(tangent, normal, rough)
        count = max(int(np.ceil(length_m / measured.cell_size_m)) + 1, 2)
        shifts = np.linspace(-1.0, 1.0, 41) * self.machine.bucket_width_m  # 5 cm steps: an end can meet an edge
        gains = []
        for shift in shifts:
            stations = far_xy[None] + shift * tangent[None] - np.linspace(0.0, length_m, count)[:, None] * normal[None]
            gains.append(self._blade_fit(stations, blade, measured, s_range)[2])
        gains = np.array(gains)
        best = np.flatnonzero(gains >= gains.max() * (1 - 1e-6) - 1e-12)
        return float(shifts[best[np.argmin(np.abs(shifts[best]))]])

    def _dig_trajectory(self, far_xy, base, heading, tangent, length_m, rough, measured) -> DigTrajectory:
        machine = self.machine
        spacing = measured.cell_size_m
        count = max(int(np.ceil(length_m / spacing)) + 1, 2)
        stations = far_xy[None] - np.linspace(0.0, length_m, count)[:, None] * heading[None]
        reach = np.linalg.norm(stations - base, axis=1)
        stations = stations[(reach >= machine.reach_min_m - 1e-9) & (reach <= machine.reach_max_m + 1e-9)]
        if len(stations) < 2:
            stations = np.vstack([stations, stations]) if len(stations) else np.vstack([base + machine.reach_min_m * heading] * 2)
        blade, yaw = self._blade(tangent, heading, rough)
        floor, tilt, _ = self._blade_fit(stations, blade, measured)
        return DigTrajectory(stations_xy_m=stations, floor_m=floor, tilt=tilt, blade_direction=blade,
                             width_m=machine.bucket_width_m, max_force_kN=machine.max_dig_force_kN,
                             max_depth_m=machine.max_cut_depth_m, capacity_m3=machine.bucket_volume_m3,
                             yaw_deg=math.degrees(yaw))

    def _dump_point(self, base, heading, lane, measured) -> np.ndarray | None:
        """Fig. 4I: dump to the machine's side, off the designed area, spreading the heaps."""
        config, machine = self.config, self.machine
        grid = self.design.heights
        side = 1.0 if machine.dump_side == "left" else -1.0
        left = side * np.array([-heading[1], heading[0]])
        angles = np.radians([90, 105, 120, 135, 150, 75, 60, 165, 45, 180])
        radii = np.unique(np.clip(np.concatenate([[machine.dump_radius_m], np.arange(machine.reach_min_m + 0.5, machine.reach_max_m, 0.75)]),
                                  machine.reach_min_m, machine.reach_max_m))
        candidates = np.array([base + r * (math.cos(a) * heading + math.sin(a) * left) for r in radii for a in angles])
        order = np.arange(len(candidates))
        inside = grid.contains(candidates)
        i, j = grid.cell_index(candidates)
        off_area = self.area_distance[i, j] >= config.dump_clearance_m
        allowed = self.protected_distance[lane][i, j] >= config.dump_clearance_m
        heap = np.nan_to_num(measured.heights_m[i, j] - self.survey.heights_m[i, j], nan=0.0)
        feasible = inside & allowed & (heap < config.max_heap_height_m)  # a higher heap would spread past the clearance
        if not feasible.any():
            return None
        score = np.where(feasible, 0.0, np.inf) + np.where(off_area, 0.0, 100.0) + np.floor(np.clip(heap, 0, None) / 0.3) + order * 1e-3
        return candidates[int(np.argmin(score))]

    def record(self, cycle: Cycle, outcome: CycleOutcome) -> None:
        key = (cycle.lane, cycle.strip)
        if outcome.removed_m3 < self.config.min_progress_m3:
            self.failed[key] = self.failed.get(key, 0) + 1
        else:
            self.failed.pop(key, None)


# --- the loop --------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class ExcavationResult:
    """The outcome of `excavate`."""

    final: HeightMap
    """The last measured map (a full survey)."""
    design: Design
    log: tuple[dict, ...]
    """One entry per cycle: lane, strip, base, volumes, times, error after the cycle, planning time."""
    snapshots: dict = field(default_factory=dict)
    """Difference maps (ny, nx) "before", "during" (half the volume removed) and "after"."""
    ok: bool = False
    """True when the terrain ended within the error threshold."""
    reason: str = ""
    lanes_d_m: np.ndarray = field(default_factory=lambda: np.empty(0))

    @property
    def cycles(self) -> int:
        return len(self.log)

    @property
    def volume_removed_m3(self) -> float:
        return float(sum(entry["removed_m3"] for entry in self.log))

    @property
    def active_time_s(self) -> float:
        return float(sum(entry["time_s"] for entry in self.log))


def excavate(
    site: Site,
    design: Design,
    *,
    survey: HeightMap,
    machine: MachineConfig | None = None,
    config: PlannerConfig | None = None,
    progress: Callable[[dict], None] | None = None,
) -> ExcavationResult:
    """Dig until the terrain is within the threshold of the design or nothing more can be reached.

    ``survey`` is the initial measured map (on the design's grid); after each cycle the site
    measures again from the base and the scan is fused into the map. ``progress`` gets each log
    entry.
    """
    machine, config = machine or MachineConfig(), config or PlannerConfig()
    planner = ExcavationPlanner(design, machine=machine, config=config, survey=survey)
    measured = survey
    area = planner.area
    before = difference_map(measured, design)
    snapshots = {"before": before}
    initial_excess = float(np.sum(np.clip(before[area], 0, None)) * survey.cell_area_m2)
    log: list[dict] = []
    removed = 0.0
    reason = f"stopped after max_cycles = {config.max_cycles}"
    for index in range(config.max_cycles):
        start = time.perf_counter()
        cycle = planner.plan_cycle(measured, index)
        planning_s = time.perf_counter() - start
        if cycle is None and planner.can_clean_up:
            measured = fuse_scan(measured, site.measure(None))  # survey the whole site before the clean-up round
            start = time.perf_counter()
            planner.reopen(measured)
            cycle = planner.plan_cycle(measured, index)
            planning_s += time.perf_counter() - start
        if cycle is None:
            reason = planner.stop_reason
            break
        outcome = site.execute(cycle)
        planner.record(cycle, outcome)
        measured = fuse_scan(measured, site.measure(cycle.base_xy_m))
        removed += outcome.removed_m3
        error = difference_map(measured, design)[area]
        entry = {"cycle": index, "lane": cycle.lane, "strip": cycle.strip, "rough": cycle.rough,
                 "base_x_m": float(cycle.base_xy_m[0]), "base_y_m": float(cycle.base_xy_m[1]),
                 "dump_x_m": float(cycle.dump_xy_m[0]), "dump_y_m": float(cycle.dump_xy_m[1]),
                 "stations": len(cycle.dig.stations_xy_m), "yaw_deg": cycle.dig.yaw_deg,
                 "removed_m3": outcome.removed_m3, "dumped_m3": outcome.dumped_m3, "spilled_m3": outcome.spilled_m3,
                 "stop": outcome.stop, "time_s": float(sum(outcome.time_s.values())),
                 **{f"{k}_s": float(v) for k, v in outcome.time_s.items()},
                 "volume_removed_m3": removed, "mean_abs_error_m": float(np.mean(np.abs(error))),
                 "above_tolerance_m2": float(np.sum(error > config.tolerance_m) * survey.cell_area_m2),
                 "planning_s": planning_s}
        log.append(entry)
        if "during" not in snapshots and removed >= 0.5 * initial_excess:
            snapshots["during"] = difference_map(measured, design)
        if progress is not None:
            progress(entry)
    final = fuse_scan(measured, site.measure(None))
    snapshots.setdefault("during", difference_map(measured, design))
    snapshots["after"] = difference_map(final, design)
    return ExcavationResult(final=final, design=design, log=tuple(log), snapshots=snapshots,
                            ok=reason == "within tolerance", reason=reason, lanes_d_m=planner.lane_d_m)
