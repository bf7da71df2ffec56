"""Tests of drystone.sim.inhand_scan: the simulated in-hand LiDAR scan of a held stone."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from drystone.sim.inhand_scan import (
    LABEL_DUST,
    MAX_CONTACT_FRACTION,
    LABEL_JAW,
    LABEL_STONE,
    InHandScan,
    InHandScanConfig,
    grasp_pose,
    read_scan_sidecar,
    simulate_inhand_scan,
    write_scan,
)
from drystone.stones.gripper_jaws import GripperJaws

SIGMA_M = InHandScanConfig().range_noise_m
SHORT_JAWS = InHandScanConfig(jaw_height_m=0.4)
"""Jaws shorter than the test stones are long (the packaged ones are 0.8 m): the tests of what the
jaws hide look for the stone's faces beyond the pads."""


def ellipsoid() -> trimesh.Trimesh:
    """A 1.0 x 0.7 x 0.5 m ellipsoid, long axis along input y, shifted off the origin."""
    mesh = trimesh.creation.icosphere(subdivisions=3)
    mesh.apply_scale([0.35, 0.5, 0.25])
    mesh.apply_translation([2.0, -1.0, 0.5])
    return mesh


def box() -> trimesh.Trimesh:
    """A 0.9 x 0.6 x 0.4 m box, long axis along input x."""
    return trimesh.creation.box(extents=[0.9, 0.6, 0.4])


def posed(mesh: trimesh.Trimesh, T_ee_stone: np.ndarray) -> trimesh.Trimesh:
    out = mesh.copy()
    out.apply_transform(T_ee_stone)
    return out


def box_signed_distance(points: np.ndarray, jaws: GripperJaws) -> np.ndarray:
    """(N,) signed distance to the nearer jaw box, negative inside (the slow, obvious oracle)."""
    centres, half = jaws.boxes()
    distances = []
    for centre, h in zip(centres, half):
        q = np.abs(points - centre) - h
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        inside = np.minimum(q.max(axis=1), 0.0)
        distances.append(outside + inside)
    return np.min(distances, axis=0)


@pytest.fixture(scope="module")
def ellipsoid_scan() -> InHandScan:
    mesh = ellipsoid()
    return simulate_inhand_scan(mesh.vertices, mesh.faces, rng=np.random.default_rng(7), config=SHORT_JAWS)


@pytest.fixture(scope="module")
def box_scan_noise_free() -> InHandScan:
    mesh = box()
    config = replace(SHORT_JAWS, range_noise_m=0.0)
    return simulate_inhand_scan(mesh.vertices, mesh.faces, rng=np.random.default_rng(8), config=config)


# --- the grasp ---------------------------------------------------------------------------------


def test_grasp_puts_long_axis_on_z_and_closes_across_intermediate_axis():
    mesh = ellipsoid()
    T_ee_stone, jaws = grasp_pose(mesh.vertices, mesh.faces, rng=np.random.default_rng(0))
    np.testing.assert_allclose(T_ee_stone[:3, :3] @ T_ee_stone[:3, :3].T, np.eye(3), atol=1e-9)
    assert np.linalg.det(T_ee_stone[:3, :3]) == pytest.approx(1.0)
    stone = posed(mesh, T_ee_stone)
    np.testing.assert_allclose(stone.extents, [0.5, 0.7, 1.0], atol=0.02)
    # Held by the jaw tips: the contact spans MAX_CONTACT_FRACTION of the 1 m length along z.
    contact = min(jaws.jaw_height_m, MAX_CONTACT_FRACTION * 1.0)
    np.testing.assert_allclose(stone.center_mass, [0.0, 0.0, -0.5 * (jaws.jaw_height_m - contact)], atol=1e-3)
    assert jaws.opening_m == pytest.approx(0.7, abs=0.02)


def test_grasp_across_smallest_axis():
    mesh = ellipsoid()
    _, jaws = grasp_pose(mesh.vertices, mesh.faces, rng=np.random.default_rng(0), grip_axis="smallest")
    assert jaws.opening_m == pytest.approx(0.5, abs=0.02)


@pytest.mark.parametrize("seed", range(4))
def test_jaws_touch_the_stone_without_penetrating(seed):
    for mesh in (ellipsoid(), box()):
        T_ee_stone, jaws = grasp_pose(mesh.vertices, mesh.faces, rng=np.random.default_rng(seed))
        samples, _ = trimesh.sample.sample_surface(posed(mesh, T_ee_stone), 20_000, seed=seed)
        assert not np.any(jaws.contains(samples, margin_m=-1e-9))
        # The surface reaches both inner jaw faces over the jaw footprint.
        _, half = jaws.boxes()
        footprint = np.all(np.abs(samples[:, [0, 2]]) <= half[0, [0, 2]], axis=1)
        y = samples[footprint, 1]
        assert y.max() == pytest.approx(0.5 * jaws.opening_m, abs=0.01)
        assert y.min() == pytest.approx(-0.5 * jaws.opening_m, abs=0.01)


# --- the cloud ---------------------------------------------------------------------------------


def test_scan_record_shapes_and_labels(ellipsoid_scan):
    scan = ellipsoid_scan
    assert scan.points_ee.dtype == np.float64 and scan.points_ee.shape[1] == 3
    assert scan.labels.dtype == np.int8 and scan.labels.shape == (len(scan.points_ee),)
    assert set(np.unique(scan.labels)) == {LABEL_STONE, LABEL_JAW, LABEL_DUST}
    assert len(scan.points_ee) == scan.config.max_points
    assert scan.raw_point_count > 10 * len(scan.points_ee)
    assert not scan.points_ee.flags.writeable


def test_points_are_in_the_end_effector_frame(ellipsoid_scan):
    # The input mesh sits 2.3 m from its origin; the cloud is around the end-effector origin.
    scan = ellipsoid_scan
    radius = np.linalg.norm(posed(ellipsoid(), scan.T_ee_stone).vertices, axis=1).max()
    stone = scan.points_ee[scan.labels == LABEL_STONE]
    assert np.linalg.norm(stone, axis=1).max() < radius + 5 * SIGMA_M
    np.testing.assert_allclose(stone.mean(axis=0), 0.0, atol=0.05)


def test_stone_points_lie_on_the_posed_surface(ellipsoid_scan):
    scan = ellipsoid_scan
    stone = scan.points_ee[scan.labels == LABEL_STONE][:3000]
    _, distance, _ = trimesh.proximity.closest_point(posed(ellipsoid(), scan.T_ee_stone), stone)
    # Off-surface distance is at most the along-ray noise; |N(0, s)| > 4 s has probability 6e-5.
    assert np.mean(distance <= 4 * SIGMA_M) > 0.999
    assert distance.max() <= 5 * SIGMA_M
    assert np.std(distance) > 0.2 * SIGMA_M  # the noise is there


def test_jaw_points_lie_on_the_jaw_boxes(ellipsoid_scan):
    scan = ellipsoid_scan
    jaw = scan.points_ee[scan.labels == LABEL_JAW]
    assert len(jaw) > 100
    assert np.all(np.abs(box_signed_distance(jaw, scan.jaws)) <= 5 * SIGMA_M)
    assert np.all(scan.jaws.contains(jaw, margin_m=5 * SIGMA_M))


def test_noise_free_returns_lie_exactly_on_stone_and_jaws(box_scan_noise_free):
    scan = box_scan_noise_free
    stone = scan.points_ee[scan.labels == LABEL_STONE][:2000]
    _, distance, _ = trimesh.proximity.closest_point(posed(box(), scan.T_ee_stone), stone)
    assert distance.max() < 1e-4
    jaw = scan.points_ee[scan.labels == LABEL_JAW]
    assert np.abs(box_signed_distance(jaw, scan.jaws)).max() < 1e-4


def test_dust_fraction_is_the_configured_one(ellipsoid_scan):
    scan = ellipsoid_scan
    assert np.mean(scan.labels == LABEL_DUST) == pytest.approx(scan.config.dust_fraction, abs=0.003)
    mesh = ellipsoid()
    clean = simulate_inhand_scan(
        mesh.vertices, mesh.faces, rng=np.random.default_rng(1), config=InHandScanConfig(dust_fraction=0.0)
    )
    assert not np.any(clean.labels == LABEL_DUST)
    dusty = simulate_inhand_scan(
        mesh.vertices, mesh.faces, rng=np.random.default_rng(1), config=InHandScanConfig(dust_fraction=0.1)
    )
    assert np.mean(dusty.labels == LABEL_DUST) == pytest.approx(0.1, abs=0.003)


def test_dust_is_in_front_of_the_surfaces_not_inside_them(ellipsoid_scan):
    scan = ellipsoid_scan
    dust = scan.points_ee[scan.labels == LABEL_DUST]
    assert not np.any(posed(ellipsoid(), scan.T_ee_stone).contains(dust))
    assert not np.any(scan.jaws.contains(dust, margin_m=-1e-9))
    near = scan.config.sensor_distance_m - np.linalg.norm(dust, axis=1).max()
    assert near > 0  # between the sensor and the scene, never behind the sensor


@pytest.mark.parametrize("make_mesh", [ellipsoid, box], ids=["ellipsoid", "box"])
def test_coverage_is_full_apart_from_the_jaw_contacts(make_mesh):
    mesh = make_mesh()
    scan = simulate_inhand_scan(mesh.vertices, mesh.faces, rng=np.random.default_rng(3))
    samples, _ = trimesh.sample.sample_surface_even(posed(mesh, scan.T_ee_stone), 10_000, seed=3)
    away_from_jaws = samples[~scan.jaws.contains(samples, margin_m=0.05)]
    distance, _ = cKDTree(scan.points_ee[scan.labels == LABEL_STONE]).query(away_from_jaws)
    assert np.mean(distance < 0.03) > 0.99


def test_jaws_occlude_the_stone(box_scan_noise_free):
    scan = box_scan_noise_free
    stone = scan.points_ee[scan.labels == LABEL_STONE]
    assert not np.any(scan.jaws.contains(stone, margin_m=-1e-9))
    # The box's faces under the jaws (contact patches) are never seen.
    _, half = scan.jaws.boxes()
    under_jaw = (
        (np.abs(stone[:, 0]) < half[0, 0] - 0.02)
        & (np.abs(stone[:, 2]) < half[0, 2] - 0.02)
        & (np.abs(stone[:, 1]) > 0.5 * scan.jaws.opening_m - 0.005)
    )
    assert not np.any(under_jaw)
    # ... while the same faces are seen beyond the jaws.
    on_contact_faces = np.abs(stone[:, 1]) > 0.5 * scan.jaws.opening_m - 0.005
    beyond = on_contact_faces & (np.abs(stone[:, 2]) > half[0, 2] + 0.02)
    assert np.sum(beyond) > 100


def test_same_seed_same_scan_other_seed_other_scan():
    mesh = box()
    config = InHandScanConfig(max_points=2000)
    a = simulate_inhand_scan(mesh.vertices, mesh.faces, rng=np.random.default_rng(5), config=config)
    b = simulate_inhand_scan(mesh.vertices, mesh.faces, rng=np.random.default_rng(5), config=config)
    c = simulate_inhand_scan(mesh.vertices, mesh.faces, rng=np.random.default_rng(6), config=config)
    np.testing.assert_array_equal(a.points_ee, b.points_ee)
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_array_equal(a.T_ee_stone, b.T_ee_stone)
    assert a.jaws == b.jaws
    assert not np.array_equal(a.points_ee, c.points_ee)


def test_point_count_is_at_most_max_points():
    mesh = box()
    scan = simulate_inhand_scan(
        mesh.vertices, mesh.faces, rng=np.random.default_rng(0), config=InHandScanConfig(max_points=1000)
    )
    assert len(scan.points_ee) == 1000


def test_small_scans_keep_every_return():
    # A coarse sensor gives fewer returns than max_points: all rays are cast, nothing is dropped.
    mesh = box()
    config = InHandScanConfig(
        horizontal_resolution_deg=2.0, vertical_resolution_deg=2.0, frame_rate_hz=0.5, max_points=1_000_000
    )
    scan = simulate_inhand_scan(mesh.vertices, mesh.faces, rng=np.random.default_rng(0), config=config)
    assert 0 < len(scan.points_ee) < config.max_points
    assert scan.raw_point_count == len(scan.points_ee)
    assert np.mean(scan.labels == LABEL_DUST) == pytest.approx(config.dust_fraction, abs=0.01)


@pytest.mark.parametrize("elevations", [(0.0,), (-40.0, 40.0), (-45.0, 0.0, 45.0)])
def test_duration_is_one_revolution_per_elevation(elevations):
    mesh = box()
    config = InHandScanConfig(view_elevations_deg=elevations, max_points=500)
    scan = simulate_inhand_scan(mesh.vertices, mesh.faces, rng=np.random.default_rng(0), config=config)
    assert scan.duration_s == pytest.approx(len(elevations) * 2 * math.pi / 0.18)


# --- files -------------------------------------------------------------------------------------


def read_binary_ply(path) -> np.ndarray:
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii")
    count = int(header.split("element vertex ")[1].split()[0])
    return np.frombuffer(data[end:], dtype="<f8").reshape(count, 3)


@pytest.mark.parametrize("suffix", [".ply", ".npy"])
def test_write_and_read_sidecar_round_trip(ellipsoid_scan, tmp_path, suffix):
    scan = ellipsoid_scan
    path = write_scan(scan, tmp_path / "scans" / f"stone_0{suffix}")
    assert path == tmp_path / "scans" / f"stone_0{suffix}"
    points = read_binary_ply(path) if suffix == ".ply" else np.load(path)
    np.testing.assert_array_equal(points, scan.points_ee)
    if suffix == ".ply":
        np.testing.assert_array_equal(trimesh.load(path).vertices, scan.points_ee)
    sidecar = read_scan_sidecar(path)
    assert sidecar == json.loads(path.with_suffix(".json").read_text())
    assert sidecar["units"] == "m" and sidecar["frame"] == "end_effector"
    assert sidecar["point_count"] == len(scan.points_ee)
    assert GripperJaws.from_dict(sidecar["jaws"]) == scan.jaws
    np.testing.assert_array_equal(np.array(sidecar["T_ee_stone"]), scan.T_ee_stone)
    assert sidecar["duration_s"] == scan.duration_s
    assert InHandScanConfig.from_dict(sidecar["config"]) == scan.config
    written = sorted(p.name for p in path.parent.iterdir())
    assert written == sorted([path.name, path.with_suffix(".json").name])  # no temporary files left


def test_sidecar_is_none_when_absent(tmp_path):
    assert read_scan_sidecar(tmp_path / "nothing.ply") is None


def test_write_scan_rejects_other_suffixes(ellipsoid_scan, tmp_path):
    with pytest.raises(ValueError, match=r"\.ply or \.npy"):
        write_scan(ellipsoid_scan, tmp_path / "scan.xyz")


# --- bad input ---------------------------------------------------------------------------------


def test_open_mesh_is_rejected():
    mesh = box()
    with pytest.raises(ValueError, match="watertight"):
        simulate_inhand_scan(mesh.vertices, mesh.faces[:-1], rng=np.random.default_rng(0))


def test_degenerate_stone_is_rejected():
    flat = trimesh.creation.icosphere(subdivisions=2)
    flat.apply_scale([0.5, 0.5, 1e-5])
    with pytest.raises(ValueError, match="degenerate stone"):
        grasp_pose(flat.vertices, flat.faces, rng=np.random.default_rng(0))


def test_malformed_arrays_are_rejected():
    mesh = box()
    with pytest.raises(ValueError, match=r"vertices must be \(V, 3\)"):
        grasp_pose(mesh.vertices[:, :2], mesh.faces, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="faces index vertices"):
        grasp_pose(mesh.vertices, mesh.faces + 100, rng=np.random.default_rng(0))


def test_sensor_inside_the_scene_is_rejected():
    mesh = box()
    mesh.apply_scale(10.0)  # a box in decimetres read as metres
    with pytest.raises(ValueError, match="sensor_distance_m must exceed"):
        simulate_inhand_scan(mesh.vertices, mesh.faces, rng=np.random.default_rng(0))


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("angular_velocity_rad_s", 0.0),
        ("frame_rate_hz", -1.0),
        ("sensor_distance_m", float("nan")),
        ("horizontal_resolution_deg", 0.0),
        ("vertical_resolution_deg", 45.0),
        ("view_elevations_deg", ()),
        ("view_elevations_deg", (90.0,)),
        ("range_noise_m", -0.01),
        ("dust_fraction", 1.0),
        ("max_points", 0),
        ("max_points", 2.5),
        ("grip_axis", "longest"),
        ("jaw_height_m", 0.0),
    ],
)
def test_bad_config_values_are_rejected(field, value):
    with pytest.raises(ValueError, match=field):
        InHandScanConfig(**{field: value})


def test_config_round_trips_and_rejects_unknown_keys():
    config = InHandScanConfig(view_elevations_deg=(-30.0, 0.0, 30.0), max_points=123)
    assert InHandScanConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    with pytest.raises(ValueError, match="unknown in-hand scan config fields"):
        InHandScanConfig.from_dict({"laser_power_w": 1.0})


def test_scan_record_validates_labels(ellipsoid_scan):
    with pytest.raises(ValueError, match="labels must be 0, 1 or 2"):
        InHandScan(
            points_ee=np.zeros((2, 3)),
            labels=np.array([0, 3]),
            T_ee_stone=np.eye(4),
            jaws=ellipsoid_scan.jaws,
            duration_s=1.0,
            config=ellipsoid_scan.config,
        )
