"""The site LiDAR returns points on what it sees, and the execution error backs a stone off until it is clear."""

import numpy as np
import pytest
import trimesh

from drystone.errors import InputError
from drystone.geometry.distance_field import distance_field_from_mesh
from drystone.geometry.transforms import make_transform, pose_error
from drystone.sim.execution import ExecutionErrorConfig, back_off, perturbed_pose
from drystone.sim.lidar import LidarScene, SiteLidarConfig, scan_region, sensor_positions


def _ground(size=4.0):
    v = np.array([[-size, -size, 0.0], [size, -size, 0.0], [size, size, 0.0], [-size, size, 0.0]])
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def test_scan_points_lie_on_the_surfaces_they_hit_within_the_range_noise():
    box = trimesh.creation.box(extents=(0.6, 0.4, 0.3))
    box.apply_translation([0.0, 0.0, 0.15])
    config = SiteLidarConfig(rays_per_sensor=4000, range_noise_m=0.01)
    sensors = sensor_positions(np.array([0.0, 0.0, 0.15]), across=np.array([0.0, 1.0, 0.0]), config=config)
    scan = scan_region([_ground(), (box.vertices, box.faces)], sensors, np.array([0.0, 0.0, 0.15]), 0.6,
                       rng=np.random.default_rng(1), config=config)
    on_box = scan.mesh_index == 1
    assert on_box.sum() > 1000 and (~on_box).sum() > 100
    _, distance, _ = trimesh.proximity.closest_point(box, scan.points[on_box][:500])
    assert np.sqrt(np.mean(distance**2)) == pytest.approx(0.01, rel=0.35)
    assert np.abs(scan.points[~on_box][:, 2]).max() < 0.06
    # Nothing is seen under the box: its bottom face touches the ground.
    assert scan.points[on_box][:, 2].min() > -0.05


def test_a_scene_scanned_twice_gives_what_two_fresh_scans_give():
    """`LidarScene`: the loop maps several stones of one wall with one built scene; each scan is the
    one `scan_region` would have made of it."""
    box = trimesh.creation.box(extents=(0.6, 0.4, 0.3))
    box.apply_translation([0.0, 0.0, 0.15])
    other = trimesh.creation.box(extents=(0.3, 0.3, 0.3))
    other.apply_translation([1.5, 0.0, 0.15])
    meshes = [_ground(), (box.vertices, box.faces), (other.vertices, other.faces)]
    config = SiteLidarConfig(rays_per_sensor=2000)
    scene = LidarScene(meshes)
    for centre in ([0.0, 0.0, 0.15], [1.5, 0.0, 0.15]):
        sensors = sensor_positions(np.array(centre), across=np.array([0.0, 1.0, 0.0]), config=config)
        reused = scene.scan(sensors, np.array(centre), 0.5, rng=np.random.default_rng(3), config=config)
        fresh = scan_region(meshes, sensors, np.array(centre), 0.5, rng=np.random.default_rng(3), config=config)
        np.testing.assert_array_equal(reused.points, fresh.points)
        np.testing.assert_array_equal(reused.mesh_index, fresh.mesh_index)
    with pytest.raises(InputError):
        LidarScene([])


def test_sensors_need_a_horizontal_direction():
    with pytest.raises(InputError):
        sensor_positions(np.zeros(3), across=np.array([0.0, 0.0, 1.0]))


def test_perturbed_poses_have_the_configured_spread():
    rng = np.random.default_rng(2)
    config = ExecutionErrorConfig(position_sigma_m=0.05, vertical_sigma_m=0.0, rotation_sigma_deg=5.0)
    errors = np.array([pose_error(perturbed_pose(np.eye(4), rng=rng, config=config), np.eye(4)) for _ in range(2000)])
    # Horizontal 2D Gaussian: the median distance is sigma * sqrt(2 ln 2).
    assert np.median(errors[:, 0]) == pytest.approx(0.05 * np.sqrt(2 * np.log(2)), rel=0.08)
    # |angle| of N(0, 5 deg): mean of sin(|theta|) ~ sin(5 deg) * sqrt(2 / pi).
    assert np.mean(errors[:, 1]) == pytest.approx(np.sin(np.deg2rad(5.0)) * np.sqrt(2 / np.pi), rel=0.08)


def test_back_off_lifts_a_stone_out_of_the_one_below_until_it_is_clear():
    below = trimesh.creation.box(extents=(0.5, 0.5, 0.2))
    field = distance_field_from_mesh(below.vertices, below.faces, spacing_m=0.02, margin_m=0.1)
    T_below = make_transform(None, [0.0, 0.0, 0.1])
    stone = trimesh.creation.box(extents=(0.3, 0.3, 0.2)).subdivide()
    T = make_transform(None, [0.0, 0.0, 0.25])  # 5 cm into the box below
    T_clear, moved = back_off(stone.vertices, T, np.array([0.0, 0.0, 1.0]), [(field, T_below)],
                              lambda xy: np.zeros(len(xy)), config=ExecutionErrorConfig(clearance_m=0.005))
    assert moved == pytest.approx(0.055, abs=0.015)
    assert T_clear[2, 3] - 0.1 >= 0.2 + 0.005 - 0.02  # bottom above the top of the box, within the grid error


def test_back_off_skips_only_obstacles_it_cannot_reach(monkeypatch):
    from drystone.geometry.transforms import rotation_about_axis
    from drystone.sim import execution

    box = trimesh.creation.box(extents=(0.5, 0.5, 0.2))
    field = distance_field_from_mesh(box.vertices, box.faces, spacing_m=0.02, margin_m=0.1)
    tilted = rotation_about_axis(np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0), 0.6)
    obstacles = [(field, make_transform(None, [0.0, 0.0, 0.1])),   # the stone starts 5 cm into this one
                 (field, make_transform(tilted, [0.1, 0.0, 0.48])),  # and its way up runs into this one
                 (field, make_transform(tilted, [2.0, 0.5, 0.3])), (field, make_transform(None, [-1.5, -1.5, 0.1]))]
    stone = trimesh.creation.box(extents=(0.3, 0.3, 0.2)).subdivide()
    T = make_transform(None, [0.0, 0.0, 0.25])
    config = ExecutionErrorConfig(clearance_m=0.005, max_backoff_m=1.0)
    kept = execution._reachable(stone.vertices + T[:3, 3], np.array([0.0, 0.0, 1.01]), obstacles, config.clearance_m)
    assert len(kept) == 2
    T_pruned, moved_pruned = back_off(stone.vertices, T, np.array([0.0, 0.0, 1.0]), obstacles, lambda xy: np.zeros(len(xy)),
                                      config=config)
    monkeypatch.setattr(execution, "_reachable", lambda points, sweep, obstacles, clearance: list(obstacles))
    T_all, moved_all = back_off(stone.vertices, T, np.array([0.0, 0.0, 1.0]), obstacles, lambda xy: np.zeros(len(xy)),
                                config=config)
    assert moved_pruned == moved_all and np.array_equal(T_pruned, T_all)
    assert moved_all > 0.3  # it had to pass the second box, not only leave the first


def test_back_off_stops_at_the_first_centimetre_step_that_clears():
    from drystone.geometry.distance_field import sample_together
    from drystone.geometry.transforms import invert_transform, random_rotation, transform_points

    rng = np.random.default_rng(3)
    box = trimesh.creation.box(extents=(0.6, 0.4, 0.3))
    field = distance_field_from_mesh(box.vertices, box.faces)
    obstacles = [(field, make_transform(random_rotation(rng), rng.uniform([-0.6, -0.6, 0.0], [0.6, 0.6, 0.8]))) for _ in range(6)]
    ground = lambda xy: 0.05 * np.sin(xy[:, 0])  # noqa: E731
    config = ExecutionErrorConfig(clearance_m=0.005, max_backoff_m=0.6)
    stone = box.subdivide().vertices

    def clearance(T):
        world = transform_points(T, stone)
        worst = np.min(world[:, 2] - ground(world[:, :2]))
        for f, T_obstacle in obstacles:
            (distance, _), = sample_together((f,), transform_points(invert_transform(T_obstacle), world))
            worst = min(worst, distance.min())
        return worst

    lengths = []
    for _ in range(40):
        T = make_transform(random_rotation(rng), rng.uniform([-0.6, -0.6, 0.0], [0.6, 0.6, 0.6]))
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        T_clear, moved = back_off(stone, T, direction, obstacles, ground, config=config)
        steps = round(moved / 0.01)
        assert np.allclose(T_clear[:3, 3], T[:3, 3] + steps * 0.01 * direction, atol=1e-9)
        if moved < config.max_backoff_m - 1e-9:
            assert clearance(T_clear) >= config.clearance_m
        for k in range(steps):  # no earlier step was clear
            T_k = T.copy()
            T_k[:3, 3] += k * 0.01 * direction
            assert clearance(T_k) < config.clearance_m
        lengths.append(steps)
    assert max(lengths) > 8 and min(lengths) == 0  # beyond one batch of tries, and some start clear
