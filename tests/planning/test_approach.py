"""The placement direction n_place (paper, "Pick and place")."""

import numpy as np
import pytest
import trimesh

from drystone.errors import InputError
from drystone.geometry.transforms import make_transform
from drystone.planning.approach import (
    ApproachConfig,
    approach_direction,
    approach_directions,
    fibonacci_sphere,
)
from drystone.planning.scene import Scene
from drystone.stones.digitize import stone_from_mesh


@pytest.fixture(scope="module")
def box():
    mesh = trimesh.creation.box(extents=[0.6, 0.5, 0.3])
    return stone_from_mesh(mesh.vertices, mesh.faces, stone_id="box").stone


def _angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


def _with_blocks(scene, blocks):
    """Scene mesh plus axis-aligned boxes given as (centre, extents)."""
    vertices, faces, _ = scene.rigid_mesh()
    vertices, faces = [vertices], [faces]
    offset = len(vertices[0])
    for centre, extents in blocks:
        block = trimesh.creation.box(extents=extents, transform=make_transform(t=centre))
        vertices.append(block.vertices)
        faces.append(block.faces + offset)
        offset += len(block.vertices)
    return np.vstack(vertices), np.vstack(faces)


SCENE = Scene.flat_ground((-3.0, -3.0), (3.0, 3.0))
POSE = make_transform(t=[0.0, 0.0, 0.15])  # resting on the ground


def test_fibonacci_sphere_is_unit_and_balanced():
    d = fibonacci_sphere(400)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    assert np.linalg.norm(d.mean(axis=0)) < 1e-2


def test_box_on_open_ground_comes_straight_down(box):
    vertices, faces, _ = SCENE.rigid_mesh()
    result = approach_direction(box, POSE, vertices, faces)
    assert result.ok and result.reason == ""
    assert _angle_deg(result.n_place, [0.0, 0.0, 1.0]) < 3.0
    assert result.free_fraction > 0.95 and np.isinf(result.clearance_m)
    assert np.isclose(np.linalg.norm(result.n_place), 1.0)
    # Rays below the horizon, when considered, hit the ground: the answer is the same.
    everywhere = approach_direction(box, POSE, vertices, faces, config=ApproachConfig(upward_only=False))
    assert everywhere.ok and _angle_deg(everywhere.n_place, [0.0, 0.0, 1.0]) < 3.0
    # Half the sphere, and a little more: rays just below the horizon pass under the 3 m ground's edge.
    assert 0.45 < everywhere.free_fraction < 0.6


def test_box_against_a_tall_wall_leans_away_from_it(box):
    # A 2 m tall block touching the box's +x face.
    vertices, faces = _with_blocks(SCENE, [((0.55, 0.0, 1.0), (0.5, 3.0, 2.0))])
    result = approach_direction(box, POSE, vertices, faces)
    assert result.ok
    assert result.n_place[0] < -0.1 and result.n_place[2] > 0.5
    assert abs(result.n_place[1]) < 0.05
    assert result.free_fraction < 0.9
    assert result.clearance_m >= 1.0 and result.margin_rad > 0.0


def test_enclosed_box_has_no_approach(box):
    # Walls on all four sides and a roof 0.5 m above the box.
    blocks = [((0.6, 0.0, 0.5), (0.2, 1.4, 1.0)), ((-0.6, 0.0, 0.5), (0.2, 1.4, 1.0)),
              ((0.0, 0.6, 0.5), (1.4, 0.2, 1.0)), ((0.0, -0.6, 0.5), (1.4, 0.2, 1.0)),
              ((0.0, 0.0, 0.9), (1.4, 1.4, 0.2))]
    vertices, faces = _with_blocks(SCENE, blocks)
    result = approach_direction(box, POSE, vertices, faces)
    assert not result.ok
    assert "no free ray" in result.reason
    assert result.free_fraction == 0.0 and np.all(np.isnan(result.n_place))


def test_two_free_cones_take_a_free_ray_not_their_blocked_mean(box):
    # A roof straight above, open on +x and -x: the mean of the free rays points up into the roof.
    blocks = [((0.0, 0.0, 1.0), (0.8, 6.0, 0.1))]
    vertices, faces = _with_blocks(SCENE, blocks)
    result = approach_direction(box, POSE, vertices, faces)
    assert result.ok
    index = int(np.argmin(np.linalg.norm(result.ray_directions - result.n_place, axis=1)))
    assert result.ray_free[index]
    assert abs(result.n_place[0]) > 0.5 and result.n_place[2] > 0.3  # out from under the roof, not along the ground


def test_chosen_placements_block_each_other(box):
    # Two boxes side by side along x, both among the chosen: each leans away from the other.
    poses = np.array([make_transform(t=[-0.31, 0.0, 0.15]), make_transform(t=[0.31, 0.0, 0.15])])
    tall = Scene.flat_ground((-3.0, -3.0), (3.0, 3.0))
    left, right = approach_directions(tall, [box, box], poses)
    assert left.ok and right.ok
    # A 0.3 m box is too low to push the direction far; the rays that graze it are blocked.
    assert left.free_fraction < 1.0 and right.free_fraction < 1.0
    assert left.n_place[0] <= 0.0 <= right.n_place[0]


def test_input_is_checked(box):
    vertices, faces, _ = SCENE.rigid_mesh()
    with pytest.raises(ValueError, match="T_world_stone must be"):
        approach_direction(box, np.eye(3), vertices, faces)
    with pytest.raises(InputError, match=r"obstacles_vertices must be \(V, 3\)"):
        approach_direction(box, POSE, vertices[:, :2], faces)
    with pytest.raises(InputError, match="obstacles_faces must index"):
        approach_direction(box, POSE, vertices, faces + len(vertices))
    with pytest.raises(InputError, match="ray_count must be"):
        ApproachConfig(ray_count=2)
