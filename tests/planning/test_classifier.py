"""The placeability classifier: SDF features against closed-form distances, the network, model files."""

import numpy as np
import pytest
import trimesh

from drystone.errors import InputError
from drystone.geometry.transforms import make_transform
from drystone.planning.classifier import (
    FeatureConfig,
    SDFClassifier,
    build_network,
    candidate_boxes,
    candidate_features,
    canonical_orientation,
    default_model_path,
    field_values,
    lattice_values,
    load_classifier,
)
from drystone.planning.labels import RULES
from drystone.planning.registration import search_space
from drystone.planning.scene import Scene
from drystone.planning.wall import WallDesign, wall_from_design
from drystone.stones.digitize import stone_from_mesh

torch = pytest.importorskip("torch", reason="the classifier needs PyTorch (drystone[classifier])")
torch.set_num_threads(1)

LENGTH, THICKNESS, HEIGHT = 3.0, 1.4, 1.5


def box_sdf(points: np.ndarray, half: np.ndarray, centre=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Closed-form signed distance to an axis-aligned box (negative inside)."""
    q = np.abs(points - np.asarray(centre)) - half
    return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)


@pytest.fixture(scope="module")
def box_stone():
    mesh = trimesh.creation.box(extents=[0.8, 0.5, 0.3])
    return stone_from_mesh(mesh.vertices, mesh.faces, stone_id="box").stone


@pytest.fixture(scope="module")
def space():
    # No batter: M_b is the box [0, 3] x [-0.7, 0.7] x [0, 1.5]; the ground is the plane z = 0.
    wall = wall_from_design(WallDesign(name="box", path_xy_m=((0.0, 0.0), (LENGTH, 0.0)), height_m=HEIGHT,
                                       mean_thickness_m=THICKNESS, rake_deg=(0.0, 0.0)))
    return search_space(wall, Scene.flat_ground((-2.0, -3.0), (5.0, 3.0)))


def tilted_pose() -> np.ndarray:
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    R_z = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    c, s = np.cos(np.radians(10)), np.sin(np.radians(10))
    R_x = np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])
    return make_transform(R_z @ R_x, [1.4, 0.2, 0.3])


def grid_points(lower: np.ndarray, upper: np.ndarray, n: int) -> np.ndarray:
    unit = np.linspace(0.0, 1.0, n)
    return lower + np.stack(np.meshgrid(unit, unit, unit, indexing="ij"), axis=-1).reshape(-1, 3) * (upper - lower)


def test_box_has_one_metre_clearance_around_the_candidates_bounding_box(box_stone):
    T = tilted_pose()
    lower, upper = candidate_boxes([box_stone], np.array([0]), T[None])
    corners = box_stone.low_vertices @ T[:3, :3].T + T[:3, 3]
    aabb_lower, aabb_upper = corners.min(axis=0), corners.max(axis=0)
    # Centred on O_i; on each axis the side nearer to the bounding box has exactly 1 m clearance.
    np.testing.assert_allclose(0.5 * (lower[0] + upper[0]), T[:3, 3], atol=1e-12)
    clearance = np.minimum(aabb_lower - lower[0], upper[0] - aabb_upper)
    np.testing.assert_allclose(clearance, 1.0, atol=1e-9)
    assert np.all(aabb_lower - lower[0] >= 1.0 - 1e-9) and np.all(upper[0] - aabb_upper >= 1.0 - 1e-9)


def test_features_equal_closed_form_distances_within_grid_error(box_stone, space):
    T = tilted_pose()
    config = FeatureConfig(clip_m=5.0)  # nothing clipped in this check
    features = candidate_features([box_stone], np.array([0]), T[None], space, config=config)
    assert features.shape == (1, 3, 32, 32, 32) and features.dtype == np.float32
    lower, upper = candidate_boxes([box_stone], np.array([0]), T[None])
    points = grid_points(lower[0], upper[0], 32)

    # Channel 0: the stone (its own field, from digitization), compared where that field has nodes.
    points_stone = (points - T[:3, 3]) @ T[:3, :3]
    field = box_stone.distance_field
    inside_field = np.all((points_stone >= field.origin) & (points_stone <= field.upper), axis=1)
    half = 0.5 * np.ptp(box_stone.vertices, axis=0)
    truth = box_sdf(points_stone, half)
    error = np.abs(features[0, 0].reshape(-1) - truth)[inside_field]
    assert inside_field.sum() > 1000 and error.max() < field.spacing_m

    # Channels 1 and 2 where the iteration's fields have nodes: M_b a box, M_r the plane z = 0.
    inside_space = np.all((points >= space.wall.origin) & (points <= space.wall.upper), axis=1)
    wall_truth = box_sdf(points, np.array([LENGTH, THICKNESS, HEIGHT]) / 2, np.array([LENGTH, 0.0, HEIGHT]) / 2)
    wall_error = np.abs(features[0, 1].reshape(-1) - wall_truth)[inside_space]
    assert inside_space.sum() > 1000 and wall_error.max() < space.wall.spacing_m
    rigid_error = np.abs(features[0, 2].reshape(-1) - points[:, 2])[inside_space]
    assert rigid_error.max() < 1e-3


def test_fast_field_values_equal_the_fields_own_interpolation(box_stone):
    field = box_stone.distance_field
    rng = np.random.default_rng(0)
    points = rng.uniform(field.origin - 0.5, field.upper + 0.5, size=(5000, 3))  # inside and outside the grid
    np.testing.assert_allclose(field_values(field, points), field.sample(points)[0], atol=1e-6)


def test_separable_lattice_lookup_equals_pointwise_interpolation(space):
    axes = [np.linspace(-1.0, 3.7, 32), np.linspace(-1.5, 0.9, 32), np.linspace(-0.8, 2.4, 32)]  # partly off the grid
    points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    expected = space.wall.sample(points)[0].reshape(32, 32, 32)
    np.testing.assert_allclose(lattice_values(space.wall, axes), expected, atol=1e-5)


def test_features_are_clipped_and_follow_the_stone(box_stone, space):
    T = tilted_pose()
    features = candidate_features([box_stone], np.array([0]), T[None], space)
    assert features.min() >= -1.0 and features.max() <= 1.0
    # The node nearest the box centre is inside the stone; the corner nodes are a metre clear of it.
    assert features[0, 0, 16, 16, 16] < 0 and features[0, 0, 0, 0, 0] == pytest.approx(1.0)
    moved = T.copy()
    moved[2, 3] += 0.5
    up = candidate_features([box_stone], np.array([0]), moved[None], space)
    # Raising the candidate raises its box with it: the stone channel is unchanged, the ground is 0.5 m further.
    np.testing.assert_allclose(up[0, 0], features[0, 0], atol=1e-4)
    lower, upper = candidate_boxes([box_stone], np.array([0]), T[None])
    nodes = grid_points(lower[0], upper[0], 32).reshape(32, 32, 32, 3)
    in_grid = np.all((nodes >= space.rigid.origin) & (nodes + [0, 0, 0.5] <= space.rigid.upper), axis=-1)
    near_ground = in_grid & (np.abs(features[0, 2]) < 0.4) & (np.abs(up[0, 2]) < 0.9)
    assert near_ground.sum() > 1000
    np.testing.assert_allclose((up[0, 2] - features[0, 2])[near_ground], 0.5, atol=1e-3)


def test_canonical_orientation_puts_the_nearer_face_at_plus_y(box_stone, space):
    # Mirror-image candidates on the two faces of a wall symmetric about y = 0.
    poses = np.stack([make_transform(t=[1.4, -0.35, 0.15]), make_transform(t=[1.4, 0.35, 0.15])])
    features = candidate_features([box_stone], np.array([0, 0]), poses, space)
    canonical = canonical_orientation(features)
    np.testing.assert_array_equal(canonical[1], features[1])  # already with its face toward +y
    np.testing.assert_allclose(canonical[0], canonical[1], atol=0.02)
    # A wall along y (the grid turned by 90 deg) comes out the same.
    turned = canonical_orientation(features.transpose(0, 1, 3, 2, 4)[:, :, ::-1])
    np.testing.assert_allclose(turned, canonical, atol=0.02)


def test_bad_candidates_are_refused(box_stone, space):
    with pytest.raises(InputError, match="T_world_stone must be"):
        candidate_features([box_stone], np.array([0]), np.eye(4), space)
    with pytest.raises(InputError, match="stone_index must lie in"):
        candidate_features([box_stone], np.array([1]), np.eye(4)[None], space)
    with pytest.raises(InputError, match="grid_points must be a multiple of 16"):
        FeatureConfig(grid_points=30)


def test_network_is_small_and_maps_sdfs_to_logits():
    network = build_network(width=8)
    assert sum(p.numel() for p in network.parameters()) < 200_000  # under 1 MB of float32 weights
    # Column 0 placeability, then one per labelling rule.
    assert network.eval()(torch.zeros(4, 3, 32, 32, 32)).shape == (4, 1 + len(RULES))


def test_saved_model_round_trips(tmp_path, box_stone, space):
    torch.manual_seed(1)
    classifier = SDFClassifier(build_network(width=8), metadata={"note": "untrained"})
    path = tmp_path / "model.pt"
    classifier.save(path)
    loaded = load_classifier(path)
    poses = np.stack([tilted_pose(), make_transform(t=[1.0, -0.3, 0.15])])
    p = loaded([box_stone], np.array([0, 0]), poses, space)
    assert p.shape == (2,) and np.all((p >= 0) & (p <= 1))
    np.testing.assert_allclose(p, classifier([box_stone], np.array([0, 0]), poses, space), atol=1e-6)
    assert loaded.metadata == {"note": "untrained"}


def test_model_file_of_the_wrong_shape_gives_a_clear_error(tmp_path):
    path = tmp_path / "model.pt"
    SDFClassifier(build_network(width=8)).save(path)
    blob = torch.load(path, weights_only=True)
    blob["state_dict"]["0.weight"] = torch.zeros(8, 4, 3, 3, 3)  # a network with 4 input channels
    torch.save(blob, path)
    with pytest.raises(InputError, match=r"weight '0.weight' has shape \(8, 4, 3, 3, 3\), expected \(8, 3, 3, 3, 3\)"):
        load_classifier(path)
    blob["width"] = 16
    torch.save(blob, path)
    with pytest.raises(InputError, match="does not match the placeability network of width 16"):
        load_classifier(path)
    torch.save({"state_dict": {}}, path)
    with pytest.raises(InputError, match="is not a drystone placeability model: format None"):
        load_classifier(path)
    path.write_text("not a model")
    with pytest.raises(InputError, match="is not a drystone placeability model"):
        load_classifier(path)
    with pytest.raises(InputError, match="does not exist"):
        load_classifier(tmp_path / "missing.pt")


def test_shipped_model_loads_by_default_and_is_small(box_stone, space):
    path = default_model_path()
    if not path.exists():
        pytest.fail(f"the shipped model {path} is missing")
    assert path.stat().st_size < 3_000_000
    classifier = load_classifier()
    p = classifier([box_stone], np.array([0]), tilted_pose()[None], space)
    assert p.shape == (1,) and 0.0 <= p[0] <= 1.0
