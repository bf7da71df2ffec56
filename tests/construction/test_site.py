"""The site: generated batches are reproducible, imported meshes become site stones, stones are stored and refined."""

import numpy as np
import pytest
import trimesh

from drystone.construction.site import (
    imported_site,
    site_batch,
    stock_slot,
    store_stones,
)
from drystone.errors import InputError
from drystone.planning.scene import Scene
from drystone.planning.wall import example_wall
from drystone.sim.physics import HeightField
from drystone.sim.stones import StoneGeneratorConfig


def test_a_site_batch_is_the_same_every_time_and_batches_differ():
    config = StoneGeneratorConfig(intermediate_axis_range_m=(0.3, 0.4), grid_nodes_longest_axis=24, target_faces=600)
    first, again, second = (site_batch(b, seed=7, config=config) for b in (0, 0, 1))
    np.testing.assert_array_equal(first[3].vertices, again[3].vertices)
    assert not np.array_equal(first[0].vertices, second[0].vertices)


def test_imported_meshes_become_centred_site_stones(tmp_path, shared_data):
    folder = tmp_path / "site"
    folder.mkdir()
    for name in ("stone_000.obj", "stone_001.obj"):
        (folder / name).write_bytes((shared_data / "stones-stonepacking3d" / name).read_bytes())
    stones = imported_site(folder, units="cm", scale=5.0)
    assert len(stones) == 2 and stones[0].source["source"].endswith("stone_000.obj")
    raw = trimesh.load(folder / "stone_000.obj", force="mesh")
    assert stones[0].mesh.volume == pytest.approx(raw.volume * 0.01**3 * 5.0**3, rel=1e-6)
    np.testing.assert_allclose(stones[0].mesh.center_mass, 0.0, atol=1e-9)
    with pytest.raises(InputError, match="no meshes"):
        imported_site(tmp_path / "site" / "..", units="cm")


def test_a_stored_stone_rests_in_its_slot_and_its_refined_pose_is_close_to_the_truth():
    wall = example_wall("demo")
    scene = Scene.flat_ground((-4.0, -8.0), (8.0, 4.0), cell_m=0.5)
    ground = HeightField.from_mesh(scene.ground_vertices, scene.ground_faces)
    config = StoneGeneratorConfig(intermediate_axis_range_m=(0.35, 0.4), grid_nodes_longest_axis=32, target_faces=1500)
    (site_stone,) = site_batch(0, seed=1, config=config)[:1]
    (stored,) = store_stones([(0, "s-000", site_stone)], wall=wall, ground=ground,
                             ground_mesh=(scene.ground_vertices, scene.ground_faces), seed=1, workers=1, simulated_scan=False)
    np.testing.assert_allclose(stored.T_stored_settled[:2, 3], stock_slot(0, wall), atol=0.1)
    lowest = (stored.stone.low_vertices @ stored.T_stored_settled[:3, :3].T + stored.T_stored_settled[:3, 3])[:, 2].min()
    assert lowest == pytest.approx(0.0, abs=0.01)  # resting on the ground
    assert stored.digitization["refined"] and stored.digitization["refinement_error"][0] < 0.01


def test_a_scan_that_cannot_be_digitized_goes_back_to_the_site_and_the_others_are_stored():
    from drystone.stones.digitize import DigitizeConfig

    wall = example_wall("demo")
    scene = Scene.flat_ground((-4.0, -8.0), (8.0, 4.0), cell_m=0.5)
    ground = HeightField.from_mesh(scene.ground_vertices, scene.ground_faces)
    config = StoneGeneratorConfig(intermediate_axis_range_m=(0.35, 0.4), grid_nodes_longest_axis=24, target_faces=800)
    small, = site_batch(0, seed=1, config=config)[:1]
    large = type(small)(vertices=small.vertices * 5.0, faces=small.faces, density_kg_m3=small.density_kg_m3, source=small.source)
    # a stone over 1.5 m is implausible for this digitizer: its "scan" fails, the build goes on
    not_picked = []
    stored = store_stones([(0, "s-000", large), (1, "s-001", small)], wall=wall, ground=ground,
                          ground_mesh=(scene.ground_vertices, scene.ground_faces), seed=1, workers=1,
                          simulated_scan=False, digitize=DigitizeConfig(plausible_size_m=(0.03, 1.5)),
                          on_not_picked=lambda index, detail: not_picked.append((index, detail)))
    assert [s.site_index for s in stored] == [1]
    assert [index for index, _ in not_picked] == [0]
    assert "could not be digitized" in not_picked[0][1]["reason"]


def test_stones_stored_by_two_workers_are_the_ones_stored_in_turn_reported_in_site_order():
    """Each stone lies alone on the site and depends only on its index and the seed: two worker
    processes store the same stones, poses equal to the last digit, reported in input order."""
    from drystone.stones.digitize import DigitizeConfig

    wall = example_wall("demo")
    scene = Scene.flat_ground((-4.0, -8.0), (12.0, 4.0), cell_m=0.5)
    ground = HeightField.from_mesh(scene.ground_vertices, scene.ground_faces)
    config = StoneGeneratorConfig(intermediate_axis_range_m=(0.35, 0.4), grid_nodes_longest_axis=24, target_faces=800)
    batch = site_batch(0, seed=2, config=config)[:3]
    large = type(batch[0])(vertices=batch[0].vertices * 5.0, faces=batch[0].faces, density_kg_m3=batch[0].density_kg_m3,
                           source=batch[0].source)
    jobs = [(0, "s-000", batch[0]), (1, "s-001", large), (2, "s-002", batch[1]), (3, "s-003", batch[2])]
    runs = []
    for workers in (1, 2):
        events = []
        stored = store_stones(jobs, wall=wall, ground=ground, ground_mesh=(scene.ground_vertices, scene.ground_faces), seed=2,
                              workers=workers, simulated_scan=False, digitize=DigitizeConfig(plausible_size_m=(0.03, 1.5)),
                              on_stored=lambda item: events.append(("stored", item.site_index)),
                              on_not_picked=lambda index, detail: events.append(("not picked", index)))
        runs.append((stored, events))
    (one, one_events), (two, two_events) = runs
    assert one_events == two_events == [("stored", 0), ("not picked", 1), ("stored", 2), ("stored", 3)]
    for a, b in zip(one, two):
        assert a.stone.id == b.stone.id
        np.testing.assert_array_equal(a.stone.vertices, b.stone.vertices)
        for name in ("T_site", "T_stored_settled", "T_stored_refined"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_picks_planned_by_two_workers_are_the_ones_planned_in_turn():
    """With grasp planning, each worker makes its own finder from the (picklable) factory; the
    picks, stored poses and digitized stones are those of one process."""
    import pickle
    from functools import partial

    from drystone.construction.finding import true_segment_finder
    from drystone.construction.handling import HandlingConfig
    from drystone.sim.lidar import SiteLidarConfig

    wall = example_wall("demo")
    scene = Scene.flat_ground((-4.0, -8.0), (12.0, 4.0), cell_m=0.5)
    ground = HeightField.from_mesh(scene.ground_vertices, scene.ground_faces)
    config = StoneGeneratorConfig(intermediate_axis_range_m=(0.35, 0.4), grid_nodes_longest_axis=24, target_faces=800)
    jobs = [(k, f"s-{k:03d}", g) for k, g in enumerate(site_batch(0, seed=4, config=config)[:2])]
    factory = pickle.loads(pickle.dumps(partial(true_segment_finder, SiteLidarConfig())))
    runs = [store_stones(jobs, wall=wall, ground=ground, ground_mesh=(scene.ground_vertices, scene.ground_faces), seed=4,
                         workers=workers, simulated_scan=False, handling=HandlingConfig(), finder_factory=factory)
            for workers in (1, 2)]
    assert [s.site_index for s in runs[0]] == [s.site_index for s in runs[1]] and runs[0]
    for a, b in zip(*runs):
        assert a.stone.provenance["site_pick"]["ok"] and "map segment" in a.stone.provenance["grasp"]
        assert {k: v for k, v in a.stone.provenance["site_pick"].items() if k != "planning_time_s"} == \
            {k: v for k, v in b.stone.provenance["site_pick"].items() if k != "planning_time_s"}
        for name in ("T_site", "T_stored_settled", "T_stored_refined"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
