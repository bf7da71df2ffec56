"""Wall metrics: void ratio inside M_b, height reached, Eq. 12 errors, history, counts and timings."""

from __future__ import annotations

import json

import numpy as np
import pytest

from drystone.construction.metrics import (
    design_height_m,
    design_length_m,
    placement_errors,
    pose_error_stats,
    sample_design_volume,
    void_ratio,
    wall_metrics,
    wall_profile,
)
from drystone.errors import InputError
from drystone.geometry.transforms import make_transform, rotation_about_axis
from drystone.planning.wall import WallDesign, example_wall, wall_from_design
from drystone.stones.record import (
    Stone,
)
from drystone.twin.records import EventRecord, PlacementRecord

DENSITY = 2650.0


@pytest.fixture(scope="module")
def box_wall():
    """A box-shaped design: 2 m along x, 1 m thick (y in [-0.5, 0.5]), 1 m high, vertical faces."""
    return wall_from_design(WallDesign(name="box", path_xy_m=((0.0, 0.0), (2.0, 0.0)), height_m=1.0, mean_thickness_m=1.0,
                                       rake_deg=(0.0, 0.0), segment_length_m=0.5, layer_height_m=0.5))


def at(x: float, y: float, z: float, *, yaw_rad: float = 0.0, axis=(0.0, 0.0, 1.0)) -> np.ndarray:
    return make_transform(rotation_about_axis(np.array(axis), yaw_rad), np.array([x, y, z]))


def record(step: int, stone_id: str, T: np.ndarray, *, status: str = "refined", T_planned=None, T_settled=None) -> PlacementRecord:
    return PlacementRecord(step=step, iteration=step, stone_id=stone_id, status=status,
                           T_planned=T if T_planned is None else T_planned, T_executed=T,
                           T_settled=T if T_settled is None else T_settled, T_refined=T if status == "refined" else None)


def world_mesh(stone: Stone, T: np.ndarray):
    return stone.vertices @ T[:3, :3].T + T[:3, 3], stone.faces


def test_box_design_half_filled_by_one_box_has_void_ratio_one_half(box_wall, make_stone):
    stone = make_stone("half", extents_m=(1.0, 1.0, 1.0), n_edges=0)
    assert void_ratio(box_wall, [world_mesh(stone, at(0.5, 0.0, 0.5))]) == pytest.approx(0.5, abs=0.005)
    assert void_ratio(box_wall, []) == 1.0


def test_tilted_box_void_ratio_matches_its_volume_within_sampling_tolerance(box_wall, make_stone):
    stone = make_stone("tilted", extents_m=(0.8, 0.7, 0.6), n_edges=0)
    T = at(1.0, 0.0, 0.5, yaw_rad=0.4, axis=(0.3, 0.5, 1.0))  # fully inside M_b, not grid-aligned
    expected = 1.0 - 0.8 * 0.7 * 0.6 / 2.0
    assert void_ratio(box_wall, [world_mesh(stone, T)], cell_m=0.05) == pytest.approx(expected, abs=0.005)


def test_stone_protruding_beyond_the_design_counts_only_inside(box_wall, make_stone):
    stone = make_stone("out", extents_m=(1.0, 1.0, 1.0), n_edges=0)
    # Half of this cube sticks out beyond the +y face: only 0.5 m^3 of its 1 m^3 is inside M_b.
    assert void_ratio(box_wall, [world_mesh(stone, at(0.5, 0.5, 0.5))]) == pytest.approx(0.75, abs=0.005)


def test_interpenetrating_stones_are_not_counted_twice(box_wall, make_stone):
    stone = make_stone("a", extents_m=(1.0, 1.0, 1.0), n_edges=0)
    same = [world_mesh(stone, at(0.5, 0.0, 0.5))] * 2
    assert void_ratio(box_wall, same) == pytest.approx(0.5, abs=0.005)


def test_void_ratio_below_a_height_uses_only_that_part_of_the_design(box_wall, make_stone):
    slab = make_stone("slab", extents_m=(2.0, 1.0, 0.5), n_edges=0)
    meshes = [world_mesh(slab, at(1.0, 0.0, 0.25))]
    assert void_ratio(box_wall, meshes, below_z_m=0.5) == pytest.approx(0.0, abs=0.005)
    assert void_ratio(box_wall, meshes) == pytest.approx(0.5, abs=0.005)


def test_design_sampling_measures_the_freestanding_volume():
    wall = example_wall("freestanding")
    samples = sample_design_volume(wall, cell_m=0.1)
    # 10 m x 1.7 m mean thickness x 4 m = 68 m^3 (paper, Fig. 3A-B).
    assert len(samples) * 0.1**3 == pytest.approx(68.0, rel=0.01)
    assert design_height_m(wall) == pytest.approx(4.0)
    assert design_length_m(wall) == pytest.approx(10.0)
    lengths, heights = wall_profile(wall)
    assert lengths.sum() == pytest.approx(10.0) and np.allclose(heights, 4.0)


def test_retaining_profile_follows_its_rising_height():
    lengths, heights = wall_profile(example_wall("retaining_curved"))
    assert lengths.sum() == pytest.approx(13.96, abs=0.02)  # a 40 deg arc of radius 20 m
    assert heights[0] == pytest.approx(3.0, abs=0.05) and heights[-1] == pytest.approx(4.5, abs=0.05)
    assert np.all(np.diff(heights) >= -1e-9)


def test_pose_error_of_identical_poses_is_zero_and_a_known_offset_is_measured():
    T = at(1.0, 2.0, 3.0, yaw_rad=0.7)
    stats = pose_error_stats([(T, T), (T, T)])
    assert stats.n == 2 and stats.position_median_m == 0.0 and stats.orientation_mean == pytest.approx(0.0, abs=1e-12)
    # 0.1 m and 0.3 m shifts, and a 30 deg turn: sin(30 deg) = 0.5 by Eq. 13-14.
    shifted = [(T, T @ at(0.1, 0.0, 0.0)), (T, T @ at(0.0, 0.3, 0.0, yaw_rad=np.radians(30)))]
    stats = pose_error_stats(shifted)
    assert stats.position_median_m == pytest.approx(0.2)
    assert stats.position_mean_m == pytest.approx(0.2) and stats.position_std_m == pytest.approx(0.1)
    assert stats.orientation_mean == pytest.approx(0.25) and stats.orientation_std == pytest.approx(0.25)
    empty = pose_error_stats([])
    assert empty.n == 0 and np.isnan(empty.position_median_m)


def test_placement_errors_compare_planned_settled_and_refined_and_skip_removed():
    planned = at(0.0, 0.0, 0.0)
    settled = at(0.1, 0.0, 0.0)
    refined = at(0.1, 0.02, 0.0)
    kept = PlacementRecord(step=0, iteration=0, stone_id="a", status="refined", T_planned=planned, T_settled=settled, T_refined=refined)
    gone = PlacementRecord(step=1, iteration=0, stone_id="b", status="removed", T_planned=planned, T_settled=at(5.0, 0, 0))
    errors = placement_errors([kept, gone])
    assert errors["planned_vs_settled"].n == 1 and errors["planned_vs_settled"].position_median_m == pytest.approx(0.1)
    assert errors["settled_vs_refined"].position_median_m == pytest.approx(0.02)
    assert errors["planned_vs_refined"].position_median_m == pytest.approx(np.hypot(0.1, 0.02))
    assert placement_errors([kept, gone], include_removed=True)["planned_vs_settled"].n == 2


def test_wall_metrics_of_a_small_build_with_a_removal(box_wall, make_stone):
    stones = {"a": make_stone("a", extents_m=(1.0, 1.0, 0.5), n_edges=0), "b": make_stone("b", extents_m=(1.0, 1.0, 0.5), n_edges=0), "c": make_stone("c", extents_m=(0.5, 0.5, 0.5), n_edges=0)}
    records = [
        record(0, "a", at(0.5, 0.0, 0.25)),
        record(1, "c", at(1.5, 0.0, 0.75), status="removed"),  # knocked off by the placement of step 2
        record(2, "b", at(1.5, 0.0, 0.25), T_planned=at(1.5, 0.1, 0.25)),
    ]
    # As the loop logs them: a fall at the step of the placement it happened in; compute per stage.
    events = [EventRecord(step=0, kind="iteration", detail={"timings_s": {"seeding": 0.5, "registration": 1.5}}),
              EventRecord(step=1, kind="iteration", detail={"compute_s": 4.0}),
              EventRecord(step=2, kind="fell", stone_id="c"), EventRecord(step=2, kind="removed", stone_id="c")]
    m = wall_metrics(box_wall, stones, records, events)
    # "fell" and "removed" for one stone at one step are one removal event.
    assert (m.stones_placed, m.placements, m.stones_removed, m.removal_events) == (2, 3, 1, 1)
    assert m.event_counts == {"iteration": 2, "fell": 1, "removed": 1}
    assert m.height_reached_m == pytest.approx(0.5)
    assert m.height_fraction == pytest.approx(0.5)
    assert m.void_ratio == pytest.approx(0.5, abs=0.005)
    assert m.void_ratio_below_height == pytest.approx(0.0, abs=0.005)
    assert m.designed_volume_m3 == pytest.approx(2.0)
    assert m.stone_volume_m3 == pytest.approx(1.0) and m.stone_mass_kg == pytest.approx(DENSITY)
    assert m.stone_volume_in_design_m3 == pytest.approx(1.0, rel=0.01)
    assert m.compute_s_total == 6.0 and m.compute_s_per_iteration == 3.0 and m.compute_s_per_placed_stone == 3.0
    assert m.errors["planned_vs_settled"].position_median_m == pytest.approx(0.05)  # 0 and 0.1
    # History: the removed cube is in the wall at step 1 (its top is 1 m) and gone at step 2.
    assert m.history.steps.tolist() == [0, 1, 2]
    assert m.history.stones_in_wall.tolist() == [1, 2, 2]
    np.testing.assert_allclose(m.history.height_m, [0.5, 1.0, 0.5])
    np.testing.assert_allclose(m.history.void_ratio, [0.75, 0.6875, 0.5], atol=0.005)
    document = json.loads(json.dumps(m.to_dict(), allow_nan=False))
    assert document["void_ratio"] == pytest.approx(m.void_ratio) and document["history"]["steps"] == [0, 1, 2]


def test_a_stone_that_falls_on_release_never_counts(box_wall, make_stone):
    stones = {"a": make_stone("a", extents_m=(1.0, 1.0, 0.5), n_edges=0), "b": make_stone("b", extents_m=(1.0, 1.0, 0.5), n_edges=0)}
    records = [record(0, "a", at(0.5, 0.0, 0.25)), record(1, "b", at(1.5, 0.0, 0.9), status="removed")]
    events = [EventRecord(step=1, kind="fell", stone_id="b"), EventRecord(step=1, kind="removed", stone_id="b")]
    m = wall_metrics(box_wall, stones, records, events)
    assert m.history.stones_in_wall.tolist() == [1, 1]
    np.testing.assert_allclose(m.history.height_m, [0.5, 0.5])
    np.testing.assert_allclose(m.history.void_ratio, [0.75, 0.75], atol=0.005)


def test_timings_override_events_and_settled_poses_can_be_chosen(box_wall, make_stone):
    stones = {"a": make_stone("a", extents_m=(1.0, 1.0, 0.5), n_edges=0)}
    rec = PlacementRecord(step=0, iteration=0, stone_id="a", status="refined", T_planned=at(0.5, 0, 0.25),
                          T_settled=at(0.5, 0, 0.25), T_refined=at(0.5, 0, 0.45))  # the twin believes it 0.2 m higher
    assert wall_metrics(box_wall, stones, [rec], timings=[1.0, 2.0, 3.0]).compute_s_per_iteration == 2.0
    assert wall_metrics(box_wall, stones, [rec]).height_reached_m == pytest.approx(0.7)
    assert wall_metrics(box_wall, stones, [rec], pose_source="settled").height_reached_m == pytest.approx(0.5)


def test_bad_input_is_refused_with_a_clear_message(box_wall, make_stone):
    stones = {"a": make_stone("a", extents_m=(1.0, 1.0, 0.5), n_edges=0)}
    with pytest.raises(InputError, match="no Stone for the recorded ids"):
        wall_metrics(box_wall, {}, [record(0, "a", at(0.5, 0, 0.25))])
    with pytest.raises(InputError, match="pose_source must be one of"):
        wall_metrics(box_wall, stones, [], pose_source="guessed")
    with pytest.raises(InputError, match="cell_m must be a positive"):
        void_ratio(box_wall, [], cell_m=0.0)
    with pytest.raises(InputError, match="records\\[0\\] must be a PlacementRecord"):
        placement_errors([{"step": 0}])
    with pytest.raises(InputError, match="use a larger cell_m"):
        sample_design_volume(example_wall("freestanding"), cell_m=0.001)
