"""The 3D instance map: hidden point removal, label diffusion, association over views, self-point
removal and the instance metrics, on geometry built here with known answers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from drystone.errors import InputError
from drystone.geometry.camera import CameraIntrinsics, look_at, pixel_rays
from drystone.geometry.transforms import invert_transform, make_transform, rotation_about_axis, transform_points
from drystone.perception.diffusion import DiffusionConfig, diffuse_voxel_map
from drystone.perception.instances import InstanceMap, InstanceMapConfig
from drystone.perception.mapping import MappingConfig, VoxelMap, remove_self_points
from drystone.perception.splitting import MergeConfig
from drystone.perception.metrics import match_voxel_instances, truth_voxel_labels, visible_surface_fraction
from drystone.perception.pipeline import perceive
from drystone.perception.visibility import hidden_point_removal


def _unit_sphere(n: int, rng: np.random.Generator) -> np.ndarray:
    p = rng.normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


@pytest.mark.parametrize("kernel", ["exponential", "spherical"])
def test_hidden_point_removal_keeps_the_near_face_of_a_sphere_and_drops_the_far_one(kernel):
    rng = np.random.default_rng(0)
    radius, distance = 0.5, 2.0
    points = 0.5 * _unit_sphere(20_000, rng) + np.array([1.0, -2.0, 0.3])
    viewpoint = np.array([1.0, -2.0, 0.3 + distance])
    visible = hidden_point_removal(points, viewpoint, kernel=kernel)
    height = points[:, 2] - 0.3
    # From distance d a sphere of radius r shows the cap z > r^2 / d (0.125 here).
    assert visible[height > 0.25].mean() > 0.97
    assert visible[height < 0.0].mean() < 0.005
    assert visible[height < radius**2 / distance - 0.05].mean() < 0.05


def test_hidden_point_removal_rejects_bad_input():
    with pytest.raises(InputError, match="kernel must be one of"):
        hidden_point_removal(np.zeros((5, 3)), np.zeros(3), kernel="linear")
    with pytest.raises(InputError, match="gamma < 0"):
        hidden_point_removal(np.ones((5, 3)), np.zeros(3), parameter=0.5)
    with pytest.raises(InputError, match=r"points must be \(N, 3\)"):
        hidden_point_removal(np.ones((5, 2)), np.zeros(3))


def _rectangle(rng: np.random.Generator, n: int, origin, u, v) -> np.ndarray:
    a = rng.random((n, 2))
    return np.asarray(origin, float) + a[:, :1] * np.asarray(u, float) + a[:, 1:] * np.asarray(v, float)


def test_diffusion_does_not_cross_a_sharp_crease_between_two_touching_boxes():
    # Box A (top at 0.4 m, x in [0, 1]) touches box B (top at 1 m, x in [1, 2]); the camera-facing
    # step of B rises from A's top: a concave 90 degree crease at x = 1, z = 0.4.
    rng = np.random.default_rng(1)
    top_a = _rectangle(rng, 8000, [0, 0, 0.4], [1, 0, 0], [0, 0.5, 0])
    top_b = _rectangle(rng, 8000, [1, 0, 1.0], [1, 0, 0], [0, 0.5, 0])
    step_b = _rectangle(rng, 5000, [1, 0, 0.4], [0, 0, 0.6], [0, 0.5, 0])
    box_b = np.vstack([top_b, step_b])
    points = np.vstack([top_a, box_b])
    points = points + rng.normal(0.0, 0.01, points.shape)
    voxel_map = VoxelMap(MappingConfig(voxel_size_m=0.1))
    voxel_map.add_points(points, np.array([-3.0, 0.25, 4.0]))
    voxel_map.ensure_labels(3)
    # One seed of each label at the far ends; along the surface the seed of A is 0.9 m from the
    # crease, the seed of B 1.5 m, so an edge-blind diffusion splits the labels inside B.
    voxel_map.votes[np.unique(voxel_map.lookup(top_a[top_a[:, 0] < 0.1])), 1] = 5.0
    voxel_map.votes[np.unique(voxel_map.lookup(top_b[top_b[:, 0] > 1.9])), 2] = 5.0
    inside_a = np.unique(voxel_map.lookup(top_a[top_a[:, 0] < 0.85]))
    inside_b = np.unique(voxel_map.lookup(box_b[(box_b[:, 0] > 1.15) | (box_b[:, 2] > 0.55)]))

    result = diffuse_voxel_map(voxel_map, config=DiffusionConfig(iterations=3000))
    assert np.all(result.labels[inside_a] == 1)  # spread over the whole smooth top of A
    assert np.all(result.labels[inside_b] == 2)  # and not over the crease into B

    voxel_map.label_state[:] = 0.0
    blind = DiffusionConfig(iterations=3000, concave_normal_scale=1e3, convex_normal_scale=1e3)
    edge_blind = diffuse_voxel_map(voxel_map, config=blind)
    assert np.sum(edge_blind.labels[inside_b] == 1) >= 5  # without the normal term it would cross


def test_self_points_inside_the_inflated_body_boxes_are_removed():
    T_world_box = make_transform(rotation_about_axis(np.array([0.0, 0.0, 1.0]), np.pi / 4), np.array([2.0, 1.0, 1.0]))
    half = np.array([1.0, 0.2, 0.5])
    points_box = np.array([[0.0, 0.0, 0.0], [0.95, 0.15, 0.45], [1.05, 0.0, 0.0], [1.15, 0.0, 0.0],
                           [0.0, 0.0, 0.58], [0.0, 0.0, 0.65], [0.0, -0.27, 0.0], [0.0, -0.35, 0.0]])
    keep = remove_self_points(transform_points(T_world_box, points_box), [(T_world_box, half)], 0.1)
    np.testing.assert_array_equal(keep, [False, False, False, True, False, True, False, True])
    assert remove_self_points(np.zeros((3, 3)), [], 0.1).all()
    with pytest.raises(InputError, match="half_extents"):
        remove_self_points(np.zeros((3, 3)), [(np.eye(4), np.array([1.0, 2.0]))], 0.1)


def test_integrate_drops_the_machine_and_far_returns_and_accumulates_voxels():
    from drystone.sim.site_views import LidarSweep

    rng = np.random.default_rng(2)
    ground = _rectangle(rng, 200_000, [-5, -5, 0.05], [10, 0, 0], [0, 10, 0])  # mid-voxel height
    arm = _rectangle(rng, 2000, [1.0, -0.2, 0.5], [0, 0, 1.0], [0, 0.4, 0])  # a vertical plate
    far = _rectangle(rng, 500, [40, 0, 0], [1, 0, 0], [0, 1, 0])
    T_world_sensor = make_transform(rotation_about_axis(np.array([0.0, 0.0, 1.0]), 0.3), np.array([0.0, 0.0, 2.0]))
    world = np.vstack([ground, arm, far])
    truth = np.r_[np.full(len(ground), -1), np.full(len(arm), -2), np.full(len(far), -1)].astype(np.int32)
    boxes = [(make_transform(t=np.array([1.0, 0.0, 1.0])), np.array([0.05, 0.2, 0.5]))]
    sweep = LidarSweep(points_sensor=transform_points(invert_transform(T_world_sensor), world),
                       T_world_sensor=T_world_sensor, truth_instance=truth, self_boxes=boxes)
    voxel_map = VoxelMap(MappingConfig(voxel_size_m=0.1, crop_radius_m=15.0))
    result = voxel_map.integrate(sweep)
    assert result.removed_self == len(arm) and result.removed_far == len(far)
    np.testing.assert_allclose(result.points_world, ground, atol=1e-9)
    assert voxel_map.counts.sum() == len(ground)
    assert voxel_map.size == 100 * 100  # a 10 m x 10 m plane in 0.1 m voxels at z = 0
    np.testing.assert_allclose(voxel_map.means[:, 2], 0.05, atol=1e-9)
    normals, _ = voxel_map.normals()
    assert np.all(normals[:, 2] > 0.999)  # flat ground, normals up towards the sensor
    assert len(voxel_map.points) <= voxel_map.config.points_per_voxel * voxel_map.size
    old_to_new = voxel_map.crop(np.array([18.0, 0.0, 0.0]))
    kept = np.hypot(voxel_map.centres[:, 0] - 18.0, voxel_map.centres[:, 1]) <= 15.0
    assert old_to_new is not None and 0 < voxel_map.size < 100 * 100 and kept.all()
    np.testing.assert_array_equal(voxel_map.lookup(ground) >= 0,
                                  np.hypot((np.floor(ground[:, 0] / 0.1) + 0.5) * 0.1 - 18.0, (np.floor(ground[:, 1] / 0.1) + 0.5) * 0.1) <= 15.0)


def _scene():
    """A ground square and two stones: an icosphere and a box beside it, in one mesh with owners."""
    ground = trimesh.creation.box(extents=[8.0, 8.0, 0.2])
    ground.apply_translation([0.0, 0.0, -0.1])
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
    sphere.apply_translation([0.0, 0.0, 0.4])
    box = trimesh.creation.box(extents=[0.5, 0.6, 0.5])
    box.apply_translation([0.0, 0.9, 0.25])
    parts = [(ground, -1), (sphere, 0), (box, 1)]
    mesh = trimesh.util.concatenate([p for p, _ in parts])
    owner = np.concatenate([np.full(len(p.faces), o) for p, o in parts])
    return mesh, owner, [(np.asarray(sphere.vertices), np.asarray(sphere.faces)), (np.asarray(box.vertices), np.asarray(box.faces))]


def _cast(mesh, owner, origin, directions):
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    tri, ray, location = RayMeshIntersector(mesh).intersects_id(
        np.broadcast_to(origin, directions.shape), directions, multiple_hits=False, return_locations=True)
    return ray, location, owner[tri]


def _frame(mesh, owner, camera_eye, lidar_eye, target, rng):
    from drystone.sim.camera import CameraImage
    from drystone.sim.site_views import LidarSweep, SiteFrame

    intrinsics = CameraIntrinsics.from_fov(160, 120, 60.0)
    T_world_camera = look_at(camera_eye, target)
    origin, directions = pixel_rays(intrinsics, T_world_camera)
    ray, location, hit_owner = _cast(mesh, owner, origin, directions)
    instance = np.full(intrinsics.width * intrinsics.height, -1, dtype=np.int32)
    depth = np.full(instance.shape, np.inf, dtype=np.float32)
    instance[ray] = hit_owner
    depth[ray] = (location - origin) @ T_world_camera[:3, 2]
    image = CameraImage(rgb=np.zeros((intrinsics.height, intrinsics.width, 3), dtype=np.uint8),
                        instance=instance.reshape(intrinsics.height, intrinsics.width),
                        depth=depth.reshape(intrinsics.height, intrinsics.width),
                        T_world_camera=T_world_camera, intrinsics=intrinsics)
    # A LiDAR beside the camera: a dense cone of rays around the target.
    axis = np.asarray(target, float) - lidar_eye
    axis /= np.linalg.norm(axis)
    d = axis + 0.35 * rng.uniform(-1.0, 1.0, size=(60_000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    _, hits, hit_owner = _cast(mesh, owner, lidar_eye, d)
    hits = hits + rng.normal(0.0, 0.005, hits.shape)
    T_world_sensor = look_at(lidar_eye, target)
    sweep = LidarSweep(points_sensor=transform_points(invert_transform(T_world_sensor), hits), T_world_sensor=T_world_sensor,
                       truth_instance=hit_owner.astype(np.int32), self_boxes=[])
    return SiteFrame(image=image, T_world_camera=T_world_camera, sweeps=[sweep])


def test_a_stone_seen_from_two_poses_keeps_one_instance_id(tmp_path):
    rng = np.random.default_rng(3)
    mesh, owner, _ = _scene()
    target = np.array([0.0, 0.4, 0.3])
    frames = [_frame(mesh, owner, np.array([3.0, -1.0, 2.0]), np.array([3.0, -0.2, 2.8]), target, rng),
              _frame(mesh, owner, np.array([-1.0, -3.0, 2.2]), np.array([-0.3, -3.0, 3.0]), target, rng)]
    instance_map = perceive(frames, None, config=InstanceMapConfig(mapping=MappingConfig(voxel_size_m=0.05)))
    instances = instance_map.instances()
    steps = {"integrate", "project", "visibility", "associate", "vote", "reproject", "diffuse", "split", "segment", "total"}
    assert [set(report.seconds) for report in instance_map.reports] == [steps, steps]
    assert len(instances) == 2  # two stones, two ids, however many views
    points = np.vstack([transform_points(s.T_world_sensor, s.points_sensor) for f in frames for s in f.sweeps])
    truth = np.concatenate([s.truth_instance for f in frames for s in f.sweeps])
    voxel_truth = truth_voxel_labels(instance_map.voxel_map, points, truth)
    for instance in instances:
        assert [o.frame_index for o in instance.observations] == [0, 1]
        assert instance.observations[1].overlap_iou > 0.3
        stone_truth = voxel_truth[instance_map.voxel_labels == instance.id]
        assert np.mean(stone_truth == np.bincount(stone_truth[stone_truth >= 0]).argmax()) > 0.85
        assert len(instance.points) > 100 and 0.0 < instance.confidence <= 1.0
    assert {int(np.bincount(voxel_truth[instance_map.voxel_labels == i.id][voxel_truth[instance_map.voxel_labels == i.id] >= 0]).argmax())
            for i in instances} == {0, 1}
    ply = (tmp_path / "map.ply").read_bytes() if instance_map.to_ply(tmp_path / "map.ply") else b""
    header, body = ply.split(b"end_header\n", 1)
    count = len(instance_map.voxel_map.points)
    assert f"element vertex {count}".encode() in header and len(body) == count * (3 * 8 + 3)


def test_metrics_on_a_hand_made_case_with_a_known_answer():
    truth = np.r_[np.zeros(10), np.ones(10), np.full(10, 2), np.full(10, -1)].astype(int)  # voxels 30-39 terrain
    predicted = np.full(40, -1)
    predicted[0:8] = 1                                  # IoU 8/10 with stone 0
    predicted[10:15], predicted[30:35] = 2, 2           # IoU 5/15 with stone 1: no match
    predicted[20:30] = 3                                # IoU 1 with stone 2
    predicted[35:40] = 4                                # terrain: a false positive
    confidence = {1: 0.9, 2: 0.8, 3: 0.4, 4: 0.95}
    m = match_voxel_instances(predicted, confidence, truth, eligible=np.array([True, True, False]))
    assert m.precision == pytest.approx(0.5) and m.recall == pytest.approx(2 / 3)
    assert m.mean_iou == pytest.approx(0.9)
    # Ranked 4 (FP), 1 (TP), 2 (FP), 3 (TP): interpolated precision 1/2 at recalls 1/3 and 2/3.
    assert m.ap50 == pytest.approx(1 / 3)
    # Stone 2 not eligible: instance 3 is ignored; 4 (FP), 1 (TP), 2 (FP) over two stones.
    assert m.ap50_visible == pytest.approx(0.25) and m.recall_visible == pytest.approx(0.5)
    assert sorted(m.matches) == [(1, 0, pytest.approx(0.8)), (3, 2, pytest.approx(1.0))]


def test_visible_surface_fraction_of_a_cube_seen_from_above():
    rng = np.random.default_rng(4)
    cube = trimesh.creation.box(extents=[1.0, 1.0, 1.0])
    top = _rectangle(rng, 40_000, [-0.5, -0.5, 0.5], [1, 0, 0], [0, 1, 0])
    tolerance = 0.02
    fraction = visible_surface_fraction([(cube.vertices, cube.faces)], top, np.zeros(len(top), dtype=int),
                                        tolerance_m=tolerance, samples_per_m2=5000)
    # The top face plus side strips up to the tolerance below its rim.
    assert 1 / 6 - 0.01 < fraction[0] < (1 + 4 * tolerance) / 6 + 0.01


def test_returns_behind_the_machine_body_or_the_map_surface_are_hidden():
    from drystone.perception.visibility import hidden_by_boxes, splat_depth_image

    viewpoint = np.zeros(3)
    box = (make_transform(t=np.array([0.0, 0.0, 2.0])), np.array([0.5, 0.5, 0.1]))  # a plate 2 m ahead
    points = np.array([[0.0, 0.0, 5.0], [0.3, -0.3, 4.0], [2.0, 0.0, 5.0], [0.0, 0.0, 1.5], [0.9, 0.0, 3.0]])
    # Lines of sight: through the plate, through it, beside it, short of it, through its corner region
    # (x = 0.9 * 1.9 / 3 = 0.57 at the plate's near face: outside the half-width 0.5) -> visible.
    np.testing.assert_array_equal(hidden_by_boxes(points, viewpoint, [box]), [True, True, False, False, False])
    assert not hidden_by_boxes(points, np.array([0.0, 0.0, 2.0]), [box]).any()  # a camera inside the box

    intrinsics = CameraIntrinsics.from_fov(64, 48, 60.0)
    T_world_camera = look_at(np.array([0.0, 0.0, 3.0]), np.zeros(3), up=np.array([0.0, 1.0, 0.0]))
    grid = np.stack(np.meshgrid(np.arange(-2, 2, 0.05) + 0.025, np.arange(-2, 2, 0.05) + 0.025), axis=-1).reshape(-1, 2)
    zbuffer = splat_depth_image(intrinsics, T_world_camera, np.column_stack([grid, np.zeros(len(grid))]), 0.05)
    assert np.all(np.isfinite(zbuffer)) and np.allclose(zbuffer, 3.0)  # a floor 3 m below, no holes


def test_an_image_without_masks_votes_background_and_bad_masks_are_refused():
    from drystone.perception.segment2d import Segmentation

    rng = np.random.default_rng(5)
    mesh, owner, _ = _scene()
    frame = _frame(mesh, owner, np.array([3.0, -1.0, 2.0]), np.array([3.0, -0.2, 2.8]), np.array([0.0, 0.4, 0.3]), rng)
    instance_map = InstanceMap()
    empty = Segmentation(masks=np.zeros((0, 120, 160), dtype=bool), scores=np.zeros(0))
    report = instance_map.update(frame, empty)
    assert report.segments == 0 and instance_map.instances() == []
    assert instance_map.voxel_map.votes[:, 0].sum() > 0 and set(np.unique(instance_map.voxel_labels)) <= {-1, 0}
    with pytest.raises(InputError, match=r"masks must be \(K, 120, 160\)"):
        instance_map.update(frame, Segmentation(masks=np.zeros((1, 60, 80), dtype=bool), scores=np.ones(1)))
    with pytest.raises(InputError, match="project must be"):
        InstanceMapConfig(project="all")


def test_returns_that_arrive_after_the_image_that_shows_their_stone_are_labelled_by_it():
    from drystone.sim.site_views import SiteFrame

    rng = np.random.default_rng(4)
    mesh, owner, _ = _scene()
    camera, lidar = np.array([3.0, -1.0, 2.0]), np.array([3.0, -0.2, 2.8])
    stones = _frame(mesh, owner, camera, lidar, np.array([0.0, 0.4, 0.3]), rng)
    elsewhere = _frame(mesh, owner, camera, lidar, np.array([3.0, -4.0, 0.0]), rng)  # bare ground, no stone in view
    assert not np.any(elsewhere.image.instance >= 0) and not np.any(elsewhere.sweeps[0].truth_instance >= 0)
    # The image showing the stones comes first, with a sweep of bare ground; their returns come with the next
    # image, which looks away from them.
    frames = [SiteFrame(image=stones.image, T_world_camera=stones.T_world_camera, sweeps=elsewhere.sweeps),
              SiteFrame(image=elsewhere.image, T_world_camera=elsewhere.T_world_camera, sweeps=stones.sweeps)]
    assert perceive(frames, None, config=InstanceMapConfig(reproject_frames=0)).instances() == []
    instance_map = perceive(frames, None)
    instances = instance_map.instances()
    assert len(instances) == 2
    points = np.vstack([transform_points(s.T_world_sensor, s.points_sensor) for f in frames for s in f.sweeps])
    truth = np.concatenate([s.truth_instance for f in frames for s in f.sweeps])
    voxel_truth = truth_voxel_labels(instance_map.voxel_map, points, truth)
    owners = set()
    for instance in instances:
        assert [o.frame_index for o in instance.observations] == [0]
        stone_truth = voxel_truth[instance_map.voxel_labels == instance.id]
        stone = int(np.bincount(stone_truth[stone_truth >= 0]).argmax())
        assert np.mean(stone_truth == stone) > 0.8
        owners.add(stone)
    assert owners == {0, 1}


def test_adding_label_columns_keeps_the_votes_and_does_not_reallocate_within_capacity():
    voxel_map = VoxelMap(MappingConfig(voxel_size_m=0.1))
    voxel_map.add_points(np.array([[0.05, 0.05, 0.05], [1.05, 0.05, 0.05]]), np.zeros(3))
    voxel_map.ensure_labels(3)
    voxel_map.votes[:, 2] = [1.0, 2.0]
    width = voxel_map._votes.shape[1]
    for count in range(4, width + 1):
        voxel_map.ensure_labels(count)
    assert voxel_map.label_count == width and voxel_map._votes.shape[1] == width
    np.testing.assert_array_equal(voxel_map.votes[:, 2], [1.0, 2.0])
    assert not voxel_map.votes[:, 3:].any()


def _three_near_views():
    """Three nearby poses of the two-stone scene: the later images see almost only voxels the first
    one labelled."""
    rng = np.random.default_rng(5)
    mesh, owner, _ = _scene()
    target = np.array([0.0, 0.4, 0.3])
    eyes = [(np.array([3.0, -1.0, 2.0]), np.array([3.0, -0.2, 2.8])), (np.array([3.2, -0.6, 2.1]), np.array([3.2, 0.2, 2.9])),
            (np.array([2.8, -1.4, 1.9]), np.array([2.8, -0.6, 2.7]))]
    return [_frame(mesh, owner, camera, lidar, target, rng) for camera, lidar in eyes]


def _masks(frame, joined: bool):
    """The truth masks of a frame, or, a segmenter's mistake, both stones in one mask."""
    from drystone.perception.segment2d import Segmentation

    instance = frame.image.instance
    if joined:
        return Segmentation(masks=(instance >= 0)[None], scores=np.ones(1))
    return Segmentation(masks=np.stack([instance == 0, instance == 1]), scores=np.ones(2))


def _stones_found(frames, segmentations, config: InstanceMapConfig) -> set[int]:
    """The stones that some instance covers at voxel IoU > 0.9."""
    points = np.vstack([transform_points(s.T_world_sensor, s.points_sensor) for f in frames for s in f.sweeps])
    truth = np.concatenate([s.truth_instance for f in frames for s in f.sweeps])
    given = iter(segmentations)
    instance_map = perceive(frames, lambda _rgb: next(given), config=config)
    voxel_truth = truth_voxel_labels(instance_map.voxel_map, points, truth)
    found = set()
    for instance in instance_map.instances():
        own = instance_map.voxel_labels == instance.id
        for stone in (0, 1):
            if np.sum(own & (voxel_truth == stone)) / np.sum(own | (voxel_truth == stone)) > 0.9:
                found.add(stone)
    return found


def test_a_mask_joining_two_stones_the_map_tells_apart_does_not_merge_them():
    frames = _three_near_views()
    # The first image parts the stones, the next two join them.
    segmentations = [_masks(frames[0], False), _masks(frames[1], True), _masks(frames[2], True)]
    base = InstanceMapConfig(mapping=MappingConfig(voxel_size_m=0.05))
    assert _stones_found(frames, segmentations, base) == {0, 1}
    # Without the rule (and without splitting, which the first image's parting masks would also
    # allow) the joined masks outvote the first image: one instance takes both stones.
    assert len(_stones_found(frames, segmentations, dataclasses.replace(base, merged_mask_cover=None, split=None))) < 2


def test_an_instance_founded_by_a_mask_joining_two_stones_is_split_when_later_views_part_them():
    frames = _three_near_views()
    # The first image joins the stones and founds one instance; the next two part them.
    segmentations = [_masks(frames[0], True), _masks(frames[1], False), _masks(frames[2], False)]
    base = InstanceMapConfig(mapping=MappingConfig(voxel_size_m=0.05))
    assert _stones_found(frames, segmentations, base) == {0, 1}
    # Without splitting the founding mask's votes keep both stones in one instance.
    assert len(_stones_found(frames, segmentations, dataclasses.replace(base, split=None))) < 2
    # The cut alone is not enough: no image parts them, no split.
    assert len(_stones_found(frames, [_masks(frame, True) for frame in frames], base)) < 2


def _halved(frame):
    """The truth masks of a frame with a segmenter's other mistake: the box (stone 1) cut into its
    left and right halves."""
    from drystone.perception.segment2d import Segmentation

    instance = frame.image.instance
    box = instance == 1
    middle = int(np.median(np.nonzero(box)[1]))
    left = box & (np.arange(box.shape[1])[None, :] < middle)
    return Segmentation(masks=np.stack([instance == 0, left, box & ~left]), scores=np.ones(3))


def test_fragments_of_one_stone_are_merged_when_a_later_view_shows_it_whole():
    frames = _three_near_views()
    # The first image halves the box and founds two instances on it; the next two show it whole.
    segmentations = [_halved(frames[0]), _masks(frames[1], False), _masks(frames[2], False)]
    # The box's halves cut at Ncut 0.085 (two flat faces and their crease at 0.05 m voxels; the
    # fragments of the simulated stones cut dearer, hence the default threshold of 0.1).
    base = InstanceMapConfig(mapping=MappingConfig(voxel_size_m=0.05), merge=MergeConfig(min_normalized_cut=0.05))
    assert _stones_found(frames, segmentations, base) == {0, 1}
    # Without merging the halves stay apart: the whole masks vote for each half in its own voxels.
    assert _stones_found(frames, segmentations, dataclasses.replace(base, merge=None)) == {0}
    # The dear cut alone is not enough: with every image halving the box, no merge.
    assert _stones_found(frames, [_halved(frame) for frame in frames], base) == {0}
