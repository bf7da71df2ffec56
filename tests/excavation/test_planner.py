"""The excavation planner on simulated soil: a pit dug to depth, spoil off the design, bases on the path."""

import dataclasses

import numpy as np
import pytest

from drystone.errors import InputError
from drystone.excavation.design import apply_design, design_from_dict, path_frame
from drystone.excavation.heightmap import HeightMap
from drystone.excavation.machine import MachineConfig
from drystone.excavation.planner import (
    ExcavationPlanner,
    PlannerConfig,
    excavate,
    force_limited_blade,
    plan_air_motion,
    terrain_distance_field,
)
from drystone.sim.soil import SoilSite

CELL = 0.1
LEVEL = 100.0


def _field(extent=(-4.0, 0.0, 14.0, 12.0)) -> HeightMap:
    xmin, ymin, xmax, ymax = extent
    shape = (int(round((ymax - ymin) / CELL)), int(round((xmax - xmin) / CELL)))
    return HeightMap(heights_m=np.full(shape, LEVEL), cell_size_m=CELL, origin_m=np.array([xmin + CELL / 2, ymin + CELL / 2]))


def _pit(survey, area, depth):
    spec = design_from_dict({"units": "m", "mode": "cut_only", "design_line": {"points": [[3.0, 4.5], [9.0, 4.5]]},
                             "operator": [{"kind": "level", "area": area, "level": LEVEL - depth}]})
    return apply_design(spec, survey)


class RecordingSite(SoilSite):
    """The soil simulator, keeping every cycle it executed."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.cycles = []

    def execute(self, cycle):
        self.cycles.append(cycle)
        return super().execute(cycle)


@pytest.fixture(scope="module")
def dug_pit():
    survey = _field()
    design = _pit(survey, [[4, 5], [8, 5], [8, 7], [4, 7]], 0.5)
    site = RecordingSite(survey, seed=3)
    result = excavate(site, design, survey=survey, config=PlannerConfig(max_cycles=200))
    return survey, design, site, result


def test_a_pit_in_a_flat_field_is_dug_to_depth(dug_pit):
    survey, design, site, result = dug_pit
    assert result.ok, result.reason
    truth = site.truth()
    x, y = truth.cell_centres()
    floor = (x > 4.2) & (x < 7.8) & (y > 5.2) & (y < 6.8)
    error = truth.heights_m[floor] - (LEVEL - 0.5)
    assert np.mean(np.abs(error)) < 0.03
    assert np.quantile(error, 0.98) <= PlannerConfig().tolerance_m + 0.03  # left above: within the threshold (+ noise)
    assert np.quantile(error, 0.02) > -0.05  # overdig only by the edge's tracking noise
    removed = result.volume_removed_m3
    designed = float(np.sum(survey.heights_m - design.heights.heights_m) * survey.cell_area_m2)
    assert removed == pytest.approx(designed, rel=0.2)


def test_spoil_never_lands_on_the_design_area(dug_pit):
    _, design, site, _ = dug_pit
    assert site.spoil.any()
    assert not np.any(site.spoil & design.area)


def test_bases_lie_on_the_driving_path_and_dig_points_within_reach(dug_pit):
    survey, design, site, result = dug_pit
    machine = MachineConfig()
    planner = ExcavationPlanner(design, machine=machine, config=PlannerConfig(), survey=survey)
    assert len(site.cycles) == result.cycles > 5
    for cycle in site.cycles:
        on_path = path_frame(cycle.base_xy_m[None], planner.lane_paths[cycle.lane], extend=True)
        assert abs(on_path.d_m[0]) < 1e-9
        reach = np.linalg.norm(cycle.dig.stations_xy_m - cycle.base_xy_m, axis=1)
        assert reach.min() >= machine.reach_min_m - 1e-9 and reach.max() <= machine.reach_max_m + 1e-9
        # The dump point is to the machine's left (the paper's side), the cabin facing the embankment.
        to_dump = cycle.dump_xy_m - cycle.base_xy_m
        assert cycle.heading[0] * to_dump[1] - cycle.heading[1] * to_dump[0] > 0
        for motion in (cycle.to_dig, cycle.to_dump):
            assert np.all(motion.clearance_m >= motion.required_m - 1e-6)


def test_upper_levels_are_dug_first():
    survey = _field(extent=(-4.0, 0.0, 14.0, 18.0))
    design = _pit(survey, [[4, 5], [7, 5], [7, 13.5], [4, 13.5]], 0.15)
    site = SoilSite(survey, seed=5)
    result = excavate(site, design, survey=survey, config=PlannerConfig(max_cycles=150))
    lanes = [entry["lane"] for entry in result.log]
    assert len(result.lanes_d_m) == 2 and lanes[0] == 1
    assert all(a >= b for a, b in zip(lanes, lanes[1:]))  # never back up once the upper level is done
    assert result.ok, result.reason


def test_spill_on_a_finished_upper_level_is_dug_again_from_its_lane():
    # The upper level is dug first; the lower lane's farthest cuts end at its maximum reach, at the upper level's
    # edge, and their spill can land up the slope on it. Once every lane is done the planner compares the map with
    # what it left and digs the raised cells again, from the upper lane (the lower one cannot reach them), even a
    # sliver one cell deep that the median filter against LiDAR noise would hide.
    survey = _field(extent=(-4.0, 0.0, 14.0, 18.0))
    design = _pit(survey, [[4, 5], [7, 5], [7, 13.5], [4, 13.5]], 0.15)
    machine, config = MachineConfig(), PlannerConfig()
    planner = ExcavationPlanner(design, machine=machine, config=config, survey=survey)
    assert len(planner.lane_d_m) == 2
    finished = design.heights
    assert planner.plan_cycle(finished, 0) is None and planner.stop_reason == "within tolerance"
    x, _ = survey.cell_centres()
    edge_d = planner.lane_d_m[0] + machine.reach_max_m  # where the upper lane's band begins
    spilled = (planner.cell_lane == 1) & (planner.d_m < edge_d + 0.1) & (x > 5.0) & (x < 5.6)
    assert spilled.sum() >= config.min_spilled_cells
    after = finished.with_heights(finished.heights_m + 0.2 * spilled)
    assert not np.any(planner.excess(after) > config.tolerance_m)  # the filtered map does not show it
    assert planner.plan_cycle(after, 1) is None  # a finished level is not reopened from below
    assert planner.can_clean_up
    planner.reopen(after)
    cycle = planner.plan_cycle(after, 1)
    assert cycle is not None and cycle.lane == 1
    on_path = path_frame(cycle.base_xy_m[None], planner.lane_paths[1], extend=True)
    assert abs(on_path.d_m[0]) < 1e-9
    reach = np.linalg.norm(cycle.dig.stations_xy_m - cycle.base_xy_m, axis=1)
    assert reach.min() >= machine.reach_min_m - 1e-9 and reach.max() <= machine.reach_max_m + 1e-9
    # The pass sweeps the raised cells: the blade (1 m) over them from beyond their far edge to their near edge.
    frame = path_frame(cycle.dig.stations_xy_m, planner.line_m, extend=True)
    assert frame.d_m.max() >= planner.d_m[spilled].max() - 0.05 and frame.d_m.min() <= planner.d_m[spilled].min() + 0.05
    assert np.all(np.abs(frame.s_m - planner.s_m[spilled].mean()) < machine.bucket_width_m / 2)
    none = ExcavationPlanner(design, machine=machine, config=dataclasses.replace(config, cleanup_rounds=0), survey=survey)
    assert not none.can_clean_up


def test_force_limit_makes_hard_soil_passes_shallower():
    floor = np.full(3, 9.0)
    surface = np.full(3, 10.0)
    edge = force_limited_blade(floor, surface, np.array([1.0, 2.5, 6.0]), width_m=1.0, max_force_kN=40.0, max_depth_m=0.45)
    np.testing.assert_allclose(10.0 - edge, [0.40, 0.16, 0.40 / 6])
    assert force_limited_blade(np.array([9.9]), np.array([10.0]), np.array([1.0]), width_m=1.0, max_force_kN=40.0,
                               max_depth_m=0.45)[0] == 9.9  # never below the design


def test_air_motion_clears_a_wall():
    survey = _field()
    heights = survey.heights_m.copy()
    x, y = survey.cell_centres()
    heights[(np.abs(x - 5.0) < 0.5)] += 2.0  # a 2 m wall across the swing
    terrain = survey.with_heights(heights)
    base = np.array([5.0, 1.0])
    field = terrain_distance_field(terrain, base, radius_m=9.0, spacing_m=0.4)
    motion = plan_air_motion(np.array([2.0, 5.0, LEVEL + 0.1]), np.array([8.0, 5.0, LEVEL + 0.1]), base, field, clearance_m=0.5)
    assert np.all(motion.clearance_m >= motion.required_m - 1e-6)
    over_wall = np.abs(motion.waypoints_m[:, 0] - 5.0) < 0.5
    assert np.all(motion.waypoints_m[over_wall, 2] >= LEVEL + 2.0 + 0.5 - 0.4)


def test_bad_input_is_refused():
    survey = _field()
    design = _pit(survey, [[4, 5], [8, 5], [8, 7], [4, 7]], 0.5)
    other = HeightMap(heights_m=np.full((50, 50), LEVEL), cell_size_m=0.2, origin_m=np.zeros(2))
    with pytest.raises(InputError, match="different grids"):
        excavate(SoilSite(survey, seed=0), design, survey=other)
    empty = dataclasses.replace(design, area=np.zeros_like(design.area))
    with pytest.raises(InputError, match="designed area is empty"):
        ExcavationPlanner(empty, machine=MachineConfig(), config=PlannerConfig(), survey=survey)
    with pytest.raises(ValueError, match="reach_min_m < reach_max_m"):
        MachineConfig(reach_min_m=5.0, reach_max_m=4.0)
