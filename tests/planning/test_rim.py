import numpy as np
import pytest
import trimesh

from drystone.errors import InputError
from drystone.geometry.transforms import make_transform
from drystone.planning.rim import RimConfig, find_rim, key_masks
from drystone.planning.scene import Scene
from drystone.planning.wall import example_wall
from drystone.stones.digitize import stone_from_mesh


@pytest.fixture(scope="module")
def wall():
    return example_wall("freestanding")


@pytest.fixture(scope="module")
def ground():
    return Scene.flat_ground((-3.0, -4.0), (13.0, 4.0), z_m=0.0)


@pytest.fixture(scope="module")
def block():
    box = trimesh.creation.box(extents=[1.2, 0.8, 0.5])
    return stone_from_mesh(box.vertices, box.faces, stone_id="block").stone


def test_rim_on_flat_ground_is_the_footprint_at_ground_height(wall, ground):
    rim = find_rim(wall, ground)
    assert rim.ok
    np.testing.assert_allclose(rim.points[:, 2], 0.0, atol=1e-6)
    # On the perimeter of the footprint: x in [0, 10], |y| = half the base thickness, or an end.
    half = 0.5 * (1.7 + 4.0 * np.tan(np.radians(3.0)))
    x, y = rim.points[:, 0], rim.points[:, 1]
    on_side = np.isclose(np.abs(y), half, atol=1e-6) & (x > -1e-6) & (x < 10 + 1e-6)
    on_end = (np.isclose(x, 0.0, atol=1e-6) | np.isclose(x, 10.0, atol=1e-6)) & (np.abs(y) <= half + 1e-6)
    assert np.all(on_side | on_end)
    length = np.linalg.norm(np.diff(np.vstack([rim.points, rim.points[:1]]), axis=0), axis=1).sum()
    assert length == pytest.approx(2 * 10 + 4 * half, rel=0.01)
    # Counter-clockwise from above.
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0


def test_rim_frames_are_right_handed_with_the_outward_normal(wall, ground):
    rim = find_rim(wall, ground)
    R = rim.T_world_rim[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    # On the +y face the outward normal is +y (raked by 3 degrees); y of the frame points up.
    plus = (rim.points[:, 1] > 0.9) & (rim.points[:, 0] > 0.01) & (rim.points[:, 0] < 9.99)
    assert np.all(R[plus, 1, 2] > np.cos(np.radians(3.1)))
    assert np.all(R[:, 2, 1] > 0)
    np.testing.assert_allclose(rim.T_world_rim[:, :3, 3], rim.points)


def test_corners_at_the_ends_of_a_straight_wall(wall, ground):
    rim = find_rim(wall, ground)
    corners = rim.points[rim.is_corner]
    assert len(corners) >= 4
    assert np.all(np.isclose(corners[:, 0], 0.0, atol=0.25) | np.isclose(corners[:, 0], 10.0, atol=0.25))
    for x_end in (0.0, 10.0):
        for y_sign in (-1, 1):
            assert np.any(np.isclose(corners[:, 0], x_end, atol=0.25) & (np.sign(corners[:, 1]) == y_sign))
    # No joints on bare ground; seeds only near the corners (Eq. 6).
    assert not rim.is_joint.any()
    key = rim.points[rim.is_key]
    distance = np.min(np.linalg.norm(rim.points[rim.is_seed, None] - key[None], axis=2), axis=1)
    assert np.all(distance <= 0.75 + 1e-9)


def test_rim_rises_over_a_placed_block_with_joints_at_its_ends(wall, ground, block):
    T = make_transform(np.eye(3), [3.0, -0.5, 0.25])  # the block spans x 2.4-3.6 at the -y face
    scene = ground.with_stone(block, T)
    rim = find_rim(wall, scene)
    over = (rim.points[:, 0] > 2.7) & (rim.points[:, 0] < 3.3) & (rim.points[:, 1] < 0)
    assert np.all(rim.points[over, 2] > 0.45)
    assert np.all(rim.closest_object[over] == 1)
    joints = rim.points[rim.is_joint]
    for x_end in (2.4, 3.6):
        assert np.any(np.isclose(joints[:, 0], x_end, atol=0.3) & (joints[:, 1] < 0))
    # The other face is still at ground level.
    assert np.all(np.abs(rim.points[rim.points[:, 1] > 0.9, 2]) < 1e-6)


def test_low_band_follows_equation_3():
    # A rim rising linearly from 0 to 1.2 m: bands of 0.3 m, the lowest half (2 of 4) is low.
    z = np.linspace(0.0, 1.2, 121)
    points = np.column_stack([np.linspace(0, 12, 121), np.zeros(121), z])
    _, _, low, _, _ = key_masks(points, np.zeros(121, dtype=int), config=RimConfig())
    np.testing.assert_array_equal(low, z <= 0.6 + 1e-9)


def test_complete_wall_has_no_rim(wall):
    high = Scene.flat_ground((-3.0, -4.0), (13.0, 4.0), z_m=5.0)
    rim = find_rim(wall, high)
    assert not rim.ok and "complete" in rim.reason


@pytest.fixture(scope="module")
def faced(ground):
    """Two 6 m blocks 0.5 m high along both faces (x 2-8), an empty core between them."""
    bar = trimesh.creation.box(extents=[6.0, 0.6, 0.5])
    stone = stone_from_mesh(bar.vertices, bar.faces, stone_id="bar").stone
    scene = ground.with_stone(stone, make_transform(np.eye(3), [5.0, -0.62, 0.25]))
    return scene.with_stone(stone, make_transform(np.eye(3), [5.0, 0.62, 0.25]))


def test_core_frames_lie_in_the_hollow_between_the_faces_turned_to_the_nearer_face(wall, faced):
    config = RimConfig(core_frames=True)
    rim = find_rim(wall, faced, config=config)
    assert rim.ok and len(rim.core_points) == len(rim.T_world_core) > 0
    points, frames = rim.core_points, rim.T_world_core
    # In the hollow (its sides sloped by the top surface's smoothing), never on top of a bar.
    assert np.all(points[:, 2] <= 0.5 - config.core_hollow_m + 1e-6)
    assert np.median(points[:, 2]) < 0.01
    in_core = (points[:, 0] > 3.0) & (points[:, 0] < 7.0)
    assert np.all(np.abs(points[in_core, 1]) < 0.33)  # between the bars (inner sides at |y| = 0.32)
    assert in_core.sum() >= 20  # the 4 m x 0.6 m core on a 0.2 m grid
    half = 0.5 * (1.7 + 4.0 * np.tan(np.radians(3.0)))
    assert np.all(np.abs(points[:, 1]) <= half - config.core_margin_m + 1e-6)
    assert np.all((points[:, 0] >= config.core_margin_m - 1e-6) & (points[:, 0] <= 10.0 - config.core_margin_m + 1e-6))
    z, y = frames[:, :3, 2], frames[:, :3, 1]
    np.testing.assert_allclose(z[:, 2], 0.0, atol=1e-9)
    np.testing.assert_allclose(y, np.tile([0.0, 0.0, 1.0], (len(y), 1)), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(frames[:, :3, :3]), 1.0, atol=1e-9)
    off_centre = np.abs(points[:, 1]) > 0.05
    assert np.all(np.sign(z[off_centre, 1]) == np.sign(points[off_centre, 1]))  # outward, to the nearer face
    # The rim's own frames are the same with and without, and off by default there are none.
    plain = find_rim(wall, faced)
    assert len(plain.core_points) == 0
    np.testing.assert_allclose(plain.T_world_rim, rim.T_world_rim)
    assert len(rim.seed_frame_indices) == int(rim.is_seed.sum()) + len(points)
    np.testing.assert_allclose(rim.frames[rim.seed_frame_indices[-1]], frames[-1])


def test_no_core_frames_on_bare_ground_or_a_level_top(wall, ground):
    config = RimConfig(core_frames=True)
    assert len(find_rim(wall, ground, config=config).core_points) == 0
    slab = trimesh.creation.box(extents=[6.0, 2.4, 0.4])  # two over the whole footprint: a level top at 0.4 m
    slab = stone_from_mesh(slab.vertices, slab.faces, stone_id="slab").stone
    level = ground.with_stone(slab, make_transform(np.eye(3), [2.0, 0.0, 0.2]))
    level = level.with_stone(slab, make_transform(np.eye(3), [8.0, 0.0, 0.2]))
    rim = find_rim(wall, level, config=config)
    assert rim.ok and np.all(rim.points[:, 2] > 0.35) and len(rim.core_points) == 0
    with pytest.raises(InputError, match="core_spacing_m"):
        RimConfig(core_spacing_m=0.0)
