"""What the viewer computes from the twin: wall state on the timeline, colours, candidates, the wall."""

from __future__ import annotations

import numpy as np
import pytest

from drystone.errors import InputError, StorageError
from drystone.geometry.transforms import make_transform
from drystone.twin.database import Inventory
from drystone.twin.records import PLACEMENT_STATUSES, EventRecord, PlacementRecord
from drystone.viewer.state import (
    REJECTION_STAGE,
    REJECTIONS,
    CandidateView,
    ViewerConfig,
    approach_segments,
    build_label,
    error_bin,
    error_colour,
    merge_meshes,
    open_twin,
    read_only_url,
    rim_segments,
    search_band,
    stone_groups,
    timeline_steps,
    twin_fingerprint,
    wall_state,
    wall_target_of,
)

from .conftest import COURSE, WALL_TOML


def test_mirrored_names_match_the_planner_and_the_records():
    from drystone.planning.planner import REJECTIONS as planner_rejections
    from drystone.planning.planner import STAGES
    from drystone.viewer import state

    assert state.REJECTIONS == planner_rejections
    assert state.PLACEMENT_STATUSES == PLACEMENT_STATUSES
    assert set(REJECTION_STAGE) == set(REJECTIONS)
    assert set(REJECTION_STAGE.values()) - {""} <= set(STAGES)


def _record(step, status, *, error_m=0.0, stone_id=None):
    T_planned = make_transform(t=np.array([float(step), 0.0, 0.1]))
    T_built = T_planned.copy()
    T_built[:3, 3] += [0.0, error_m, 0.0]
    built = status != "planned"
    return PlacementRecord(step=step, iteration=0, stone_id=stone_id or f"s{step}", status=status, T_planned=T_planned,
                           T_executed=T_built if built else None, T_settled=T_built if built else None,
                           T_refined=T_built if status in ("refined", "removed") else None, fitness=0.5)


def test_wall_state_errors_are_the_distance_between_planned_and_believed_poses():
    placements = [_record(0, "refined", error_m=0.03), _record(1, "placed", error_m=0.2), _record(2, "planned")]
    states = wall_state(placements)
    assert [s.status for s in states] == ["refined", "placed", "planned"]
    assert states[0].position_error_m == pytest.approx(0.03)
    assert states[1].position_error_m == pytest.approx(0.2)
    assert states[0].orientation_error == pytest.approx(0.0, abs=1e-12)
    assert np.isnan(states[2].position_error_m)
    np.testing.assert_allclose(states[1].T_world_stone[:3, 3], [1.0, 0.2, 0.1])


def test_wall_state_steps_through_the_timeline_and_removal():
    placements = [_record(0, "refined"), _record(1, "removed", error_m=0.4), _record(2, "refined")]
    events = [EventRecord(step=3, kind="fell", stone_id="s1")]  # fell after the third placement
    assert timeline_steps(placements) == 3
    assert [s.stone_id for s in wall_state(placements, events, step=0)] == []
    assert [s.stone_id for s in wall_state(placements, events, step=2)] == ["s0", "s1"]
    assert wall_state(placements, events, step=2)[1].status == "refined"  # not yet fallen
    assert wall_state(placements, events, step=3)[1].status == "removed"
    assert wall_state(placements, events)[1].status == "removed"
    with pytest.raises(InputError, match="step must be"):
        wall_state(placements, step=-1)
    with pytest.raises(InputError, match="unknown status"):
        wall_state([_record(0, "settling")])


def test_error_colour_scale():
    config = ViewerConfig(error_range_m=0.2, error_bins=4)
    assert error_bin(0.0, config=config) == 0
    assert error_bin(0.049, config=config) == 0
    assert error_bin(0.051, config=config) == 1
    assert error_bin(0.2, config=config) == 3
    assert error_bin(5.0, config=config) == 3
    assert error_bin(float("nan"), config=config) == -1
    red = [error_colour(k, config=config)[0] for k in range(4)]
    green = [error_colour(k, config=config)[1] for k in range(4)]
    assert red == sorted(red) and green == sorted(green, reverse=True)  # green (small) to red (large)


def test_stone_groups_split_by_colour_and_size():
    config = ViewerConfig(stones_per_node=64)
    placements = [_record(k, "refined" if k < 130 else "removed") for k in range(133)]
    groups = stone_groups(wall_state(placements), colour_by="status", config=config)
    assert {name: len(g["stone_ids"]) for name, g in groups.items()} == {"refined-0": 64, "refined-1": 64, "refined-2": 2, "removed-0": 3}
    assert groups["removed-0"]["removed"] and not groups["refined-0"]["removed"]
    by_error = stone_groups(wall_state([_record(0, "refined", error_m=0.0), _record(1, "refined", error_m=1.0), _record(2, "planned")]),
                            colour_by="error", config=config)
    assert set(by_error) == {"error-0-0", f"error-{config.error_bins - 1}-0", "error-none-0"}
    with pytest.raises(InputError, match="colour_by"):
        stone_groups([], colour_by="mass")


def test_merge_meshes_places_each_mesh_at_its_pose(make_stone):
    stone = make_stone("m", extents_m=(0.4, 0.3, 0.12))
    poses = [make_transform(t=np.array([1.0, 0.0, 0.0])), make_transform(t=np.array([0.0, 2.0, 0.5]))]
    vertices, faces, owner = merge_meshes([(stone.low_vertices, stone.low_faces)] * 2, poses)
    n = len(stone.low_vertices)
    np.testing.assert_allclose(vertices[:n].min(axis=0), [0.8, -0.15, -0.06], atol=1e-6)
    np.testing.assert_allclose(vertices[n:].max(axis=0), [0.2, 2.15, 0.56], atol=1e-6)
    assert faces.max() == 2 * n - 1 and faces[len(stone.low_faces):].min() == n
    assert owner.tolist() == [0] * len(stone.low_faces) + [1] * len(stone.low_faces)


def test_wall_target_of_a_build_rebuilds_the_design():
    wall = wall_target_of({"id": "b", "wall_design_toml": WALL_TOML})
    lower, upper = wall.volume_vertices.min(axis=0), wall.volume_vertices.max(axis=0)
    np.testing.assert_allclose([lower[0], upper[0], lower[2], upper[2]], [0.0, 3.0, 0.0, 1.0], atol=1e-9)
    # 0.8 m at mid-height, 3 deg batter: half-thickness 0.4 + 0.5 tan(3 deg) at the foundation
    assert upper[1] == pytest.approx(0.4 + 0.5 * np.tan(np.radians(3.0)), abs=1e-6)
    assert wall_target_of({"id": "b", "wall_design_toml": ""}) is None
    assert wall_target_of({"id": "b", "wall_design_toml": 'centre_mesh = "wall.ply"\nmean_thickness = 1.0'}) is None
    with pytest.raises(InputError, match="not valid TOML"):
        wall_target_of({"id": "b", "wall_design_toml": "path_xy = [["})


def _iteration(**changes):
    candidates = {"stone_id": ["a", "b", "c", "d"], "T_world_stone": np.stack([np.eye(4)] * 4),
                  "rejection": ["chosen", "physics", "physics", "conflict"], "fitness": np.array([0.9, 0.2, 0.7, 0.8]),
                  "probability": np.array([1.0, 0.5, 0.6, 0.9]), "n_place": np.array([[0, 0, 1.0], [np.nan] * 3, [np.nan] * 3, [1.0, 0, 0]])}
    candidates.update(changes)
    return {"iteration": 2, "step": 7, "candidates": candidates}


def test_candidates_filter_by_reason_and_stage_fittest_first():
    view = CandidateView.from_iteration(_iteration())
    assert len(view) == 4 and view.iteration == 2 and view.step == 7
    assert view.select(reasons=["physics"]).tolist() == [2, 1]  # fitness 0.7 before 0.2
    assert view.select(reasons=["physics"], limit_per_reason=1).tolist() == [2]
    assert view.select(stages=["subset"]).tolist() == [0, 3]  # chosen always, plus what the subset stage rejected
    assert view.select(stages=["registration and physics"], reasons=["physics", "conflict"]).tolist() == [2, 1]
    assert view.reason_counts()["physics"] == 2 and view.reason_counts()["no approach"] == 0
    rows = view.table([3])
    assert rows[0]["stage"] == "subset" and rows[0]["probability"] == pytest.approx(0.9)
    segments = approach_segments(view, [0, 1, 3], length_m=0.5)
    np.testing.assert_allclose(segments, [[[0, 0, 0], [0, 0, 0.5]], [[0, 0, 0], [0.5, 0, 0]]])
    with pytest.raises(InputError, match="unknown rejection"):
        CandidateView.from_iteration(_iteration(rejection=["chosen", "physics", "physics", "lost"]))
    with pytest.raises(InputError, match="fitness has 3 entries for 4"):
        CandidateView.from_iteration(_iteration(fitness=np.zeros(3)))
    with pytest.raises(InputError, match="stages must be among"):
        view.select(stages=["landing"])


def test_rim_and_search_band():
    x = np.linspace(0, 2, 5)
    rim = {"points": np.stack([x, np.zeros(5), np.full(5, 0.4)], 1), "seed": np.array([1, 1, 1, 0, 1], bool),
           "key": np.array([1, 0, 0, 0, 0], bool)}
    parts = rim_segments(rim)
    assert parts["segments"].shape == (4, 2, 3) and len(parts["seeds"]) == 4 and len(parts["keys"]) == 1
    vertices, faces = search_band(rim, band_height_m=0.3)
    assert len(faces) == 4  # two seed stretches (0-1, 1-2), two triangles each
    assert vertices[:, 2].min() == pytest.approx(0.4) and vertices[:, 2].max() == pytest.approx(0.7)
    assert vertices[:, 0].max() == pytest.approx(1.0)  # the seed point at x = 2 has no seed neighbour
    assert rim_segments(None)["segments"].shape == (0, 2, 3)
    core = np.array([[1.0, 0.2, 0.1], [1.2, -0.2, 0.1]])  # core seed points (rim.core_frames) come after the rim's
    np.testing.assert_allclose(rim_segments({**rim, "core": core})["seeds"][-2:], core)
    with pytest.raises(InputError, match="one flag per rim point"):
        rim_segments({"points": rim["points"], "seed": np.ones(3, bool)})


def test_open_twin_reads_but_cannot_write(tmp_path, make_stone):
    path = tmp_path / "twin.db"
    with Inventory(path) as inventory:
        inventory.add(make_stone("r1"))
    assert read_only_url(f"sqlite:///{path}") == f"sqlite:///file:{path}?mode=ro&uri=true"
    assert read_only_url("postgresql://site/twin") == "postgresql://site/twin"
    twin = open_twin(path)
    try:
        assert [s["id"] for s in twin.list()] == ["r1"]
        assert twin.get("r1").id == "r1"
        with pytest.raises(StorageError, match="readonly"):
            twin.set_status("r1", "placed")
    finally:
        twin.close()
    with Inventory(path) as inventory:
        assert inventory.status("r1") == "in_inventory"
    with pytest.raises(StorageError, match="does not exist"):
        open_twin(tmp_path / "missing.db")
    assert not (tmp_path / "missing.db").exists()


def test_a_read_only_twin_sees_what_the_loop_writes(twin_path, writer):
    twin = open_twin(twin_path)
    try:
        (build,) = twin.builds()
        assert build_label(build) == f"{build['id']}: short"
        assert [p.status for p in twin.placements(build["id"])] == [status for _, status, _ in COURSE]
        (iteration,) = twin.iterations(build["id"])
        assert CandidateView.from_iteration(iteration).reason_counts()["chosen"] == 2
        before = twin_fingerprint(twin)
        assert twin_fingerprint(twin) == before
        writer.commit_step(build["id"], placements=[_record(5, "planned", stone_id="c0")],
                           events=[EventRecord(step=5, kind="placement", stone_id="c0")])
        assert twin_fingerprint(twin) != before
        assert len(twin.placements(build["id"])) == 6
    finally:
        twin.close()


def test_config_checks():
    with pytest.raises(InputError, match="poll_s must be a positive number"):
        ViewerConfig(poll_s=0.0)
    with pytest.raises(InputError, match="stones_per_node must be a positive integer"):
        ViewerConfig(stones_per_node=0)
