"""Labels by masonry rules and look-ahead; the dataset files; training and evaluation."""

from dataclasses import replace

import numpy as np
import pytest
import trimesh

from drystone.errors import InputError
from drystone.geometry.transforms import make_transform
from drystone.planning import training
from drystone.planning.classifier import FeatureConfig
from drystone.planning.labels import (
    LabelConfig,
    face_gaps_m,
    gaps_ok,
    joint_lap_m,
    label_candidates,
    top_outward_slope_deg,
    wall_frame,
)
from drystone.planning.scene import Scene
from drystone.planning.training import (
    Dataset,
    DatasetConfig,
    TrainingConfig,
    evaluate_predictions,
    generate_dataset,
    read_dataset,
    read_labels_csv,
    train_classifier,
)
from drystone.planning.wall import WallDesign, wall_from_design
from drystone.sim.physics import FakePhysicsWorld
from drystone.stones.digitize import stone_from_mesh


@pytest.fixture(scope="module")
def wall():
    # Along +x from 0 to 4 m, 1.4 m thick, no batter: the faces are y = -0.7 and y = +0.7.
    return wall_from_design(WallDesign(name="test", path_xy_m=((0.0, 0.0), (4.0, 0.0)), height_m=2.0,
                                       mean_thickness_m=1.4, rake_deg=(0.0, 0.0)))


def rotation_x(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def box_world(extents, centre, R=None) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents, transform=make_transform(np.eye(3) if R is None else R, centre))


@pytest.fixture(scope="module")
def stones():
    made = {}
    for name, extents in (("slab", (0.8, 0.5, 0.3)), ("long", (1.0, 0.5, 0.3))):
        mesh = trimesh.creation.box(extents=extents)
        made[name] = stone_from_mesh(mesh.vertices, mesh.faces, stone_id=name).stone
    return made


# --- the rules, on constructed cases -----------------------------------------------------------------


def test_wall_frame_of_a_straight_wall(wall):
    frame = wall_frame(wall, np.array([[2.0, 0.4, 0.3]]))
    np.testing.assert_allclose(np.abs(frame.outward[0]), [0, 1, 0], atol=1e-9)
    np.testing.assert_allclose(frame.half_thickness_m[0], [0.7, 0.7], atol=1e-9)
    np.testing.assert_allclose(np.sort(np.abs(frame.along_ends_m[0])), [2.0, 2.0], atol=1e-9)


@pytest.mark.parametrize("tilt_deg", [-10.0, 10.0, 0.0])
def test_top_slope_is_the_tilt_toward_the_face(tilt_deg):
    # Turning a box about the wall's axis by a tilts its top normal to (0, -sin a, cos a):
    # a = -10 deg slopes it 10 deg down toward the +y face.
    box = box_world((0.8, 0.5, 0.3), (2.0, 0.4, 0.3), rotation_x(tilt_deg))
    slope = top_outward_slope_deg(box.vertices, box.faces, np.array([0.0, 1.0, 0.0]))
    assert slope == pytest.approx(-tilt_deg, abs=1e-6)


def test_a_stone_whose_top_slopes_outward_is_not_placeable(wall, stones):
    scene = Scene.flat_ground((-2.0, -3.0), (6.0, 3.0))
    outward = make_transform(rotation_x(-10.0), [2.0, 0.4, 0.2])  # on the +y side, top falls toward +y
    inward = make_transform(rotation_x(10.0), [2.0, 0.4, 0.2])
    labels = label_candidates(wall, scene, [stones["slab"]], np.array([0, 0]), np.stack([outward, inward]))
    assert labels.outward_slope_deg[0] == pytest.approx(10.0, abs=1e-6)
    assert labels.reasons(0) == ["top slope"] and not labels.placeable[0]
    assert labels.placeable[1]
    # The same outward tilt on the -y side slopes inward there.
    mirrored = make_transform(rotation_x(-10.0), [2.0, -0.4, 0.2])
    assert label_candidates(wall, scene, [stones["slab"]], np.array([0]), mirrored[None]).placeable[0]


@pytest.mark.parametrize("depth_m, placeable", [(0.6, True), (1.1, False), (1.25, False), (1.35, True), (1.4, True)])
def test_room_for_adjacent_stones_unless_a_through_stone(wall, depth_m, placeable):
    # Set on the +y face (y = 0.7). Reaching to within 0.1-0.3 m of the -y face leaves a sliver no
    # stone fills (1.1 m, 1.25 m); a through-stone reaching that face (to 0.1 m) leaves none.
    box = box_world((0.8, depth_m, 0.3), (2.0, 0.7 - depth_m / 2, 0.15))
    frame = wall_frame(wall, np.array([[2.0, 0.7 - depth_m / 2, 0.15]]))
    gap_minus, gap_plus = face_gaps_m(box.vertices, frame)
    assert gap_plus == pytest.approx(0.0, abs=1e-9) and gap_minus == pytest.approx(1.4 - depth_m, abs=1e-9)
    assert gaps_ok(gap_minus, gap_plus) is placeable


def test_a_candidate_over_a_running_joint_is_rejected(wall, stones):
    # A course of two 1.0 m stones on the +y side with a joint at x = 1.5 (a 5 cm gap to 1.55).
    scene = Scene.flat_ground((-2.0, -3.0), (6.0, 3.0))
    scene = scene.with_stone(stones["long"], make_transform(t=[1.0, 0.4, 0.15]))
    scene = scene.with_stone(stones["long"], make_transform(t=[2.05, 0.4, 0.15]))
    over_joint = make_transform(t=[1.15, 0.4, 0.45])  # 0.8 m slab on x in [0.75, 1.55]: its end on the joint
    lapping = make_transform(t=[1.5, 0.4, 0.45])  # x in [1.1, 1.9]: laps the joint by 0.35-0.4 m
    labels = label_candidates(wall, scene, [stones["slab"]], np.array([0, 0]), np.stack([over_joint, lapping]))
    assert labels.lap_m[0] == pytest.approx(0.0, abs=1e-6) and labels.reasons(0) == ["running joint"]
    assert labels.lap_m[1] == pytest.approx(0.35, abs=1e-6) and labels.placeable[1]
    # On the ground there is no joint below.
    on_ground = label_candidates(wall, Scene.flat_ground((-2.0, -3.0), (6.0, 3.0)), [stones["slab"]], np.array([0]),
                                 over_joint[None])
    assert on_ground.lap_m[0] == np.inf and on_ground.placeable[0]


def test_joint_at_the_wall_end_is_no_joint(wall):
    below = box_world((1.0, 0.5, 0.3), (0.5, 0.4, 0.15)).vertices  # its left end is the wall's end, x = 0
    candidate = box_world((0.8, 0.5, 0.3), (0.4, 0.4, 0.45))  # x in [0, 0.8]
    frame = wall_frame(wall, np.array([[0.4, 0.4, 0.45]]))
    assert joint_lap_m(candidate.vertices, [below], frame) == pytest.approx(0.2)


def test_look_ahead_rejects_a_candidate_that_blocks_all_placements_around_it(wall, stones):
    scene = Scene.flat_ground((-2.0, -3.0), (6.0, 3.0))
    inventory = [stones["slab"], stones["long"]]
    poses = np.stack([make_transform(t=[1.0, 0.4, 0.15]), make_transform(t=[1.3, 0.4, 0.15]),  # overlapping
                      make_transform(t=[3.0, 0.4, 0.15])])  # far from both
    world = FakePhysicsWorld()
    labels = label_candidates(wall, scene, inventory, np.array([0, 1, 0]), poses, world=world,
                              parts=lambda stone: (stone.low_vertices,))
    # 0 and 1 are each other's only neighbours and intersect: each blocks the other.
    assert labels.reasons(0) == ["look-ahead"] and labels.reasons(1) == ["look-ahead"]
    assert labels.neighbours.tolist() == [1, 1, 0] and labels.placeable[2] and not world.settled
    apart = np.stack([make_transform(t=[1.0, 0.4, 0.15]), make_transform(t=[1.95, 0.4, 0.15])])
    labels = label_candidates(wall, scene, inventory, np.array([0, 1]), apart, world=world,
                              parts=lambda stone: (stone.low_vertices,))
    assert labels.placeable.all() and len(world.settled) == 2  # each pair released together once


class FlakyWorld:
    """A physics world whose first ``failures`` settles move (past the thresholds), the rest rest."""

    def __init__(self, failures: int) -> None:
        self.failures, self.settled = failures, []
        self.config = FakePhysicsWorld().config

    def settle(self, bodies):
        result = FakePhysicsWorld().settle(bodies)
        self.settled.append(bodies)
        if len(self.settled) <= self.failures:
            return replace(result, translations_m=np.full(len(bodies), 1.0))
        return result


def test_look_ahead_fails_only_when_the_failure_repeats_at_a_perturbed_pose(wall, stones):
    inventory = [stones["slab"], stones["long"]]
    apart = np.stack([make_transform(t=[1.0, 0.4, 0.15]), make_transform(t=[1.95, 0.4, 0.15])])
    scene = Scene.flat_ground((-2.0, -3.0), (6.0, 3.0))
    parts = lambda stone: (stone.low_vertices,)  # noqa: E731

    def label(world, trials):
        return label_candidates(wall, scene, inventory, np.array([0, 1]), apart, world=world, parts=parts,
                                config=LabelConfig(lookahead_trials=trials, lookahead_pairs=1), rng=np.random.default_rng(3))
    # The pair moves on its first release only: one trial calls both candidates unplaceable, two do not.
    assert label(FlakyWorld(2), 1).reasons(0) == ["look-ahead"]
    twice = FlakyWorld(2)
    labels = label(twice, 2)
    assert labels.placeable.all() and len(twice.settled) == 4
    moved = [bodies[0].T_world_body for bodies in twice.settled[2:]]
    assert not np.allclose(moved[0], apart[0]) and np.allclose(moved[0][:3, 3], apart[0][:3, 3], atol=0.02)
    # A pair that moves every time fails both trials.
    assert label(FlakyWorld(10), 2).reasons(1) == ["look-ahead"]


def test_label_config_is_checked():
    with pytest.raises(InputError, match="face_tolerance_m"):
        LabelConfig(face_tolerance_m=0.4, min_gap_m=0.3)
    with pytest.raises(InputError, match="lookahead_trials"):
        LabelConfig(lookahead_trials=0)


# --- dataset files, user labels -------------------------------------------------------------------------


def fake_wall(index, *, config, features, labels, parts=None):
    n = features.grid_points
    count = 3 + index
    return {"version": np.array(training.DATASET_VERSION), "features": np.full((count, 3, n, n, n), index, np.float16),
            "labels": (np.arange(count) % 2).astype(np.int8),
            "candidate_ids": np.array([f"w{index:04d}-i0-c{k:04d}" for k in range(count)]),
            "stone_ids": np.array([f"g{index:04d}-{k}" for k in range(count)]), "failed": np.zeros((count, 4), bool),
            "group": np.array(index)}


def test_dataset_generation_resumes_and_refuses_other_settings(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(training, "generate_wall", lambda index, **kw: calls.append(index) or fake_wall(index, **kw))
    features = FeatureConfig(grid_points=16)
    progress = []
    generate_dataset(tmp_path, config=DatasetConfig(walls=2), features=features, progress=lambda *a: progress.append(a))
    assert calls == [0, 1] and progress == [(1, 2, 3), (2, 2, 7)]
    (tmp_path / "wall-0001.npz").unlink()  # as if interrupted during wall 1
    generate_dataset(tmp_path, config=DatasetConfig(walls=2), features=features)
    assert calls == [0, 1, 1]
    generate_dataset(tmp_path, config=DatasetConfig(walls=3), features=features)  # more walls extend it
    assert calls == [0, 1, 1, 2]
    with pytest.raises(InputError, match="other settings"):
        generate_dataset(tmp_path, config=DatasetConfig(walls=2, seeds=10), features=features)
    dataset = read_dataset(tmp_path)
    assert len(dataset) == 12 and dataset.groups.tolist() == [0] * 3 + [1] * 4 + [2] * 5
    train, test = dataset.split(training.held_out_walls(dataset, fraction=0.3))
    assert set(train.stone_ids).isdisjoint(test.stone_ids) and len(test) == 5


def test_user_labels_replace_the_rule_labels(tmp_path):
    path = tmp_path / "labels.csv"
    path.write_text("candidate_id,label\nw0000-i0-c0001,0\nw0000-i0-c0002,1\n")
    labels = read_labels_csv(path)
    assert labels == {"w0000-i0-c0001": 0, "w0000-i0-c0002": 1}
    arrays = fake_wall(0, config=None, features=FeatureConfig(grid_points=16), labels=None)
    dataset = Dataset(features=arrays["features"], labels=arrays["labels"], candidate_ids=arrays["candidate_ids"],
                      stone_ids=arrays["stone_ids"], groups=np.zeros(3, np.int64), failed=arrays["failed"])
    relabelled = dataset.with_labels(labels)
    assert relabelled.candidate_ids.tolist() == ["w0000-i0-c0001", "w0000-i0-c0002"] and relabelled.labels.tolist() == [0, 1]
    path.write_text("w0000-i0-c0001,yes\n")
    with pytest.raises(InputError, match="line 1: expected"):
        read_labels_csv(path)


# --- evaluation and training -------------------------------------------------------------------------------


def test_precision_and_recall_by_their_definitions():
    labels = np.array([1, 1, 1, 0, 0, 0, 0, 1])
    probabilities = np.array([0.9, 0.8, 0.2, 0.7, 0.1, 0.3, 0.4, 0.6])
    e = evaluate_predictions(labels, probabilities)
    # TP = 3 (0, 1, 7), FN = 1 (2), FP = 1 (3), TN = 3.
    assert e.confusion.tolist() == [[3, 1], [1, 3]]
    assert (e.accuracy, e.precision, e.recall) == (0.75, 0.75, 0.75)
    assert evaluate_predictions(labels, probabilities, threshold=0.65).precision == pytest.approx(2 / 3)


def synthetic(count: int, rng: np.random.Generator) -> Dataset:
    """Placeable when the stone (channel 0 < 0) sits on the ground (channel 2 = z), not floating."""
    n = 16
    z = np.linspace(-0.5, 1.0, n)[None, None, :]
    features = np.empty((count, 3, n, n, n), np.float32)
    labels = rng.integers(0, 2, count).astype(np.int8)
    for k in range(count):
        bottom = 0.0 if labels[k] else rng.uniform(0.3, 0.6)
        centre = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), bottom + 0.15])
        axis = np.linspace(-0.75, 0.75, n)
        grid = np.stack(np.meshgrid(axis, axis, z[0, 0], indexing="ij"), axis=-1)
        features[k, 0] = np.abs(grid - centre).max(axis=-1) - 0.15
        features[k, 1] = -0.3
        features[k, 2] = np.broadcast_to(z, (n, n, n))
    features += rng.normal(0, 0.02, features.shape).astype(np.float32)
    return Dataset(features=features, labels=labels, candidate_ids=np.array([str(k) for k in range(count)]),
                   stone_ids=np.array(["s"] * count), groups=np.zeros(count, np.int64), failed=np.zeros((count, 4), bool))


def test_training_learns_a_separable_rule():
    pytest.importorskip("torch", reason="training needs PyTorch (drystone[classifier])")
    rng = np.random.default_rng(0)
    train, test = synthetic(96, rng), synthetic(48, rng)
    history = []
    classifier, records = train_classifier(train, validation=test, config=TrainingConfig(epochs=8, batch_size=16),
                                           features=FeatureConfig(grid_points=16),
                                           progress=lambda *a: history.append(a))
    assert len(records) == 8 and len(history) == 8 and records[-1]["loss"] < records[0]["loss"]
    assert training.evaluate_classifier(classifier, test).accuracy >= 0.9
    # Early stopping keeps the epoch of the best validation accuracy.
    assert classifier.metadata["best_epoch"] == 1 + int(np.argmax([r["accuracy"] for r in records]))
    with pytest.raises(InputError, match="both labels"):
        train_classifier(train.subset(train.labels == 1), features=FeatureConfig(grid_points=16))


def test_shift_augmentation_moves_the_scene_by_whole_cells_with_edges_repeated():
    torch = pytest.importorskip("torch", reason="training needs PyTorch (drystone[classifier])")
    n = 12
    z = torch.arange(n, dtype=torch.float32)
    # Signed distance to a horizontal plane at node 5.5, on all three channels.
    plane = (z - 5.5).view(1, 1, 1, 1, n).expand(4, 3, n, n, n).contiguous()
    generator = torch.Generator().manual_seed(3)
    for _ in range(10):
        moved = training._augment(torch, plane, generator, shift_cells=2)
        assert moved.shape == plane.shape
        column = moved[0, 0, 0, 0]
        offset = float(column[5] - plane[0, 0, 0, 0, 5])
        assert offset in (-2.0, -1.0, 0.0, 1.0, 2.0)
        # Inside, the same plane moved by whole cells; at the edge the last value is repeated.
        inside = column[2:n - 2] - plane[0, 0, 0, 0, 2:n - 2]
        assert torch.all(inside == offset)
        assert torch.all(moved == column)  # the plane stays horizontal, the same on every channel
    with pytest.raises(InputError, match="shift_cells"):
        TrainingConfig(shift_cells=-1)
