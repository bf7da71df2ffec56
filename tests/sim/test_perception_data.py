"""The simulated perception data: piles (sim/piles.py), the camera (sim/camera.py) and site views
(sim/site_views.py) checked against closed-form geometry and the physics they claim."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from drystone.errors import InputError
from drystone.geometry.camera import CameraIntrinsics, project
from drystone.geometry.transforms import make_transform, rotation_angle
from drystone.sim.camera import RenderConfig, render, render_dataset
from drystone.sim.physics import HeightField
from drystone.sim.piles import (
    PileConfig,
    PileStone,
    SimulatedPile,
    TerrainConfig,
    height_field_mesh,
    make_pile,
    terrain_height,
)
from drystone.sim.site_views import (
    SENSORS,
    SiteViewConfig,
    T_base_sensor,
    T_lidar_camera_true,
    box_mesh,
    cast_sweep,
    machine_boxes,
    observe_site,
)

BOX_HALF = np.array([0.5, 0.3, 0.2])  # a 1.0 x 0.6 x 0.4 m block on flat ground at the origin
CAMERA_HEIGHT_M = 5.0
QUIET = RenderConfig(noise_std_range=(0.0, 0.0), exposure_range=(1.0, 1.0), ambient_range=(0.3, 0.3),
                     ground_style="soil", stone_texture_strength=0.0)


def _box_on_flat_ground() -> SimulatedPile:
    ground = HeightField(heights_m=np.zeros((13, 13)), origin_xy_m=(-3.0, -3.0), cell_m=0.5)
    terrain_v, terrain_f = height_field_mesh(ground)
    vertices, faces = box_mesh(make_transform(None, [0.0, 0.0, BOX_HALF[2]]), BOX_HALF)
    return SimulatedPile(terrain_vertices=terrain_v, terrain_faces=terrain_f,
                         stones=[PileStone(index=0, vertices=vertices, faces=faces, source={"source": "test box"})])


def _looking_down(x: float, y: float, height: float) -> np.ndarray:
    # OpenCV frame looking along -z: image x along world x, image y along world -y.
    return make_transform(np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]), [x, y, height])


@pytest.fixture(scope="module")
def small_pile() -> SimulatedPile:
    config = PileConfig(n_stones=8, terrain=TerrainConfig(size_m=14.0, cell_m=0.15))
    return make_pile(seed=4, config=config)


def test_camera_straight_down_sees_the_box_footprint_at_its_depth():
    pile = _box_on_flat_ground()
    K = CameraIntrinsics.from_fov(160, 120, 60.0)
    eye = np.array([0.1, -0.05, CAMERA_HEIGHT_M])
    image = render(pile, _looking_down(*eye), K, rng=np.random.default_rng(0), config=QUIET)
    # Where each pixel-centre ray meets the plane of the box top (closed form for this pose).
    cols, rows = np.meshgrid(np.arange(K.width) + 0.5, np.arange(K.height) + 0.5)
    drop = CAMERA_HEIGHT_M - 2 * BOX_HALF[2]
    x = eye[0] + (cols - K.cx) / K.fx * drop
    y = eye[1] - (rows - K.cy) / K.fy * drop
    pixel_m = drop / K.fx
    inside = (np.abs(x) < BOX_HALF[0] - pixel_m) & (np.abs(y) < BOX_HALF[1] - pixel_m)
    outside = (np.abs(x) > BOX_HALF[0] + pixel_m) | (np.abs(y) > BOX_HALF[1] + pixel_m)
    assert inside.sum() > 300
    assert np.all(image.instance[inside] == 0)
    assert np.all(image.instance[outside] == -1)
    np.testing.assert_allclose(image.depth[inside], drop, atol=1e-4)
    np.testing.assert_allclose(image.depth[outside], CAMERA_HEIGHT_M, atol=1e-4)  # the flat ground
    assert image.rgb.shape == (120, 160, 3) and image.rgb.dtype == np.uint8


def test_the_box_casts_its_shadow_away_from_the_sun():
    pile = _box_on_flat_ground()
    K = CameraIntrinsics.from_fov(200, 160, 70.0)
    T = _looking_down(0.0, 0.0, CAMERA_HEIGHT_M)
    # Sun from +x at 45 degrees: the 0.4 m high box shades the ground 0.4 m beyond its -x face.
    image = render(pile, T, K, rng=np.random.default_rng(1), config=RenderConfig(
        **{**QUIET.__dict__, "sun_direction": (1.0, 0.0, 1.0)}))
    grey = image.rgb.astype(float).mean(axis=2)

    def mean_over(x_range, y_range):
        xs, ys = np.meshgrid(np.linspace(*x_range, 8), np.linspace(*y_range, 8))
        uv, _ = project(K, T, np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)]))
        return grey[np.floor(uv[:, 1]).astype(int), np.floor(uv[:, 0]).astype(int)].mean()

    shaded = mean_over((-0.85, -0.6), (-0.2, 0.2))
    lit = mean_over((0.6, 0.85), (-0.2, 0.2))
    assert shaded < 0.75 * lit


def test_lidar_returns_of_a_known_box_lie_on_its_surface_within_the_noise():
    pile = _box_on_flat_ground()
    meshes = pile.meshes()
    T_world_sensor = make_transform(None, [-3.0, 0.5, 1.5])
    directions = np.array([[np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)]
                           for e in np.radians(np.linspace(-40, 0, 40)) for a in np.radians(np.linspace(-30, 30, 120))])
    points, truth = cast_sweep(meshes, T_world_sensor, directions, rng=np.random.default_rng(2), range_noise_m=0.01,
                               range_m=(0.5, 40.0))
    on_box = points[truth == 0] + T_world_sensor[:3, 3]  # sensor frame = world axes here
    assert len(on_box) > 200
    local = on_box - np.array([0.0, 0.0, BOX_HALF[2]])
    gap = np.abs(local) - BOX_HALF
    outside = np.linalg.norm(np.clip(gap, 0, None), axis=1)
    signed = np.where(outside > 0, outside, gap.max(axis=1))  # signed distance to the box surface
    assert np.abs(signed).max() < 0.05
    assert 0.004 < np.std(signed) < 0.012  # 1 cm range noise, partly along the surface
    ground = points[truth == -1] + T_world_sensor[:3, 3]
    assert len(ground) > 200 and np.abs(ground[:, 2]).max() < 0.05


def test_make_pile_rests_on_the_terrain_and_stones_do_not_interpenetrate(small_pile):
    manifold3d = pytest.importorskip("manifold3d", reason="exact stone-stone intersection volumes need manifold3d")
    stones = small_pile.stones
    assert len(stones) == 8 and [s.index for s in stones] == list(range(8))
    gaps = []
    for stone in stones:
        lowest = stone.vertices[np.argmin(stone.vertices[:, 2])]
        gaps.append(lowest[2] - terrain_height(small_pile, lowest[None, :2])[0])
    gaps = np.array(gaps)
    assert gaps.min() > -0.03  # nothing sinks into the ground
    assert np.sum(np.abs(gaps) < 0.03) >= 3  # the bottom layer lies on it
    assert np.all(gaps < 1.0)  # nothing hovers: the rest lie on stones

    def solid(stone):
        return manifold3d.Manifold(mesh=manifold3d.Mesh(vert_properties=stone.vertices.astype(np.float32),
                                                        tri_verts=stone.faces.astype(np.uint32)))

    solids = [solid(s) for s in stones]
    volumes = [m.volume() for m in solids]
    assert min(volumes) > 0
    for i in range(len(stones)):
        for j in range(i + 1, len(stones)):
            overlap = (solids[i] ^ solids[j]).volume()
            assert overlap < 0.02 * min(volumes[i], volumes[j])
    # A pile: stones heaped within a couple of metres of the centre.
    centres = np.array([s.vertices.mean(axis=0) for s in stones])
    assert np.median(np.linalg.norm(centres[:, :2], axis=1)) < 1.5


def test_make_pile_is_deterministic_and_checks_its_config():
    config = PileConfig(n_stones=2, terrain=TerrainConfig(size_m=6.0, cell_m=0.2))
    a, b = make_pile(seed=9, config=config), make_pile(seed=9, config=config)
    np.testing.assert_array_equal(a.stones[1].vertices, b.stones[1].vertices)
    with pytest.raises(InputError, match="layout must be one of"):
        PileConfig(layout="heap")
    with pytest.raises(InputError, match="n_stones must be a positive integer"):
        PileConfig(n_stones=0)


@pytest.fixture(scope="module")
def site_frames(small_pile):
    config = SiteViewConfig(lidar_beams=32, lidar_azimuth_steps=256, camera=CameraIntrinsics.from_fov(96, 72, 70.0),
                            sweeps_per_view=(3, 3), arm_raised_fraction=1.0)
    return observe_site(small_pile, n_views=2, seed=5, config=config)


def test_self_points_are_labelled_and_lie_inside_the_body_boxes(site_frames):
    n_self = 0
    for frame in site_frames:
        for sweep in frame.sweeps:
            points = sweep.points_world
            inside_grown = np.zeros(len(points), dtype=bool)
            inside_shrunk = np.zeros(len(points), dtype=bool)
            for T_world_box, half in sweep.self_boxes:
                local = (points - T_world_box[:3, 3]) @ T_world_box[:3, :3]
                inside_grown |= np.all(np.abs(local) <= half + 0.04, axis=1)  # 4 range-noise sigmas
                inside_shrunk |= np.all(np.abs(local) <= half - 0.04, axis=1)
            own = sweep.truth_instance == -2
            n_self += own.sum()
            assert np.all(inside_grown[own])  # believed boxes hold every self-point
            assert not np.any(inside_shrunk)  # and nothing is seen deep inside the body
    assert n_self > 100


def test_the_believed_camera_pose_is_off_by_the_calibration_error(small_pile):
    config = SiteViewConfig(lidar_beams=4, lidar_azimuth_steps=16, camera=CameraIntrinsics.from_fov(32, 24, 70.0),
                            calibration_error_m=0.05, calibration_error_deg=1.0, odometry_noise_m=0.0,
                            odometry_noise_deg=0.0, sweeps_per_view=(1, 1))
    frames = observe_site(small_pile, n_views=2, seed=6, config=config)
    for frame in frames:
        error = np.linalg.inv(frame.image.T_world_camera) @ frame.T_world_camera
        assert np.linalg.norm(error[:3, 3]) == pytest.approx(0.05, abs=1e-9)
        assert np.degrees(rotation_angle(error[:3, :3])) == pytest.approx(1.0, abs=1e-6)
        for sweep in frame.sweeps:  # no odometry noise: the LiDAR pose is believed exactly
            np.testing.assert_allclose(sweep.T_world_sensor, sweep.T_world_sensor_true, atol=1e-12)
    # The machine's arm is in the image with its own label.
    assert any((frame.image.instance == -2).any() for frame in frames)


def test_machine_boxes_follow_the_kinematic_state(site_frames):
    state = site_frames[0].state
    boxes = machine_boxes(state)
    boom_T, _ = boxes[11]
    boom_axis = boom_T[:3, 0]
    elevation = np.degrees(np.arcsin(boom_axis @ np.array([0.0, 0.0, 1.0])))
    assert elevation == pytest.approx(state.boom_deg, abs=1e-9)
    # The legs reach the ground under the base.
    wheels_bottom = [T[2, 3] - h[2] for T, h in boxes[4:8]]
    np.testing.assert_allclose(wheels_bottom, state.T_world_base[2, 3], atol=1e-9)
    # Every sensor sits outside the body (a sensor inside a box would see only the box).
    sensors = [state.T_world_base @ T_base_sensor(state, name) for name in SENSORS]
    sensors.append(sensors[0] @ T_lidar_camera_true())
    for T_world_sensor in sensors:
        for T_world_box, half in boxes:
            local = (T_world_sensor[:3, 3] - T_world_box[:3, 3]) @ T_world_box[:3, :3]
            assert not np.all(np.abs(local) < half)


def test_render_dataset_writes_resumable_deterministic_images(tmp_path: Path):
    out = tmp_path / "set"
    kwargs = {"seed": 3, "image_size": (48, 32), "views_per_pile": 2, "n_stones_range": (2, 3), "progress": False}
    render_dataset(out, 2, **kwargs)
    files = sorted(out.glob("image_*.npz"))
    assert [f.name for f in files] == ["image_000000.npz", "image_000001.npz"]
    with np.load(files[1]) as data:
        rgb, instance = data["rgb"], data["instance"]
        n = int(data["n_stones"])
    assert rgb.shape == (32, 48, 3) and rgb.dtype == np.uint8 and instance.shape == (32, 48)
    assert instance.min() >= -1 and instance.max() < n
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["complete"] and meta["seed"] == 3 and meta["count"] == 2
    files[1].unlink()
    render_dataset(out, 2, **kwargs)  # resumes: rebuilds only the missing image, identically
    with np.load(files[1]) as data:
        np.testing.assert_array_equal(data["rgb"], rgb)
        np.testing.assert_array_equal(data["instance"], instance)
    with pytest.raises(InputError, match="other settings"):
        render_dataset(out, 2, **{**kwargs, "seed": 4})


def test_render_dataset_machine_views_show_the_arm_as_machine(tmp_path: Path):
    out = render_dataset(tmp_path / "machine", 1, seed=1, image_size=(64, 48), views_per_pile=1, n_stones_range=(2, 2),
                         machine_fraction=1.0, progress=False)
    with np.load(out / "image_000000.npz") as data:
        assert (data["instance"] == -2).sum() > 20
