"""Static equilibrium (Eq. 7): boxes on planes, slopes, ledges and between walls.

Input errors are drystone InputError, a ValueError.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from drystone.planning.equilibrium import EquilibriumConfig, static_equilibrium, voxel_subsample

MU = 0.6
MASS_KG = 500.0
G = 9.81
BOX_M = (1.0, 0.6, 0.4)  # length (x), width (y), height (z)


def bottom_grid(x_range, y_range, step_m=0.1):
    """(H, 3) grid points on z = 0, both ends included."""
    xs = np.arange(x_range[0], x_range[1] + 1e-9, step_m)
    ys = np.arange(y_range[0], y_range[1] + 1e-9, step_m)
    x, y = np.meshgrid(xs, ys, indexing="ij")
    return np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])


def box_on_plane():
    """Contacts at the bottom face of BOX_M (0.1 m grid), upward normals, and the centroid."""
    lx, ly, lz = BOX_M
    points = bottom_grid((-lx / 2, lx / 2), (-ly / 2, ly / 2))
    return points, np.tile([0.0, 0.0, 1.0], (len(points), 1)), np.array([0.0, 0.0, lz / 2])


def rotation_y(angle_rad):
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rotation_z(angle_rad):
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def tilted_box(slope_rad, yaw_rad=0.0):
    """The box on a plane tilted by slope_rad, falling toward +x before yaw; and the downhill unit vector."""
    points, normals, centroid = box_on_plane()
    R = rotation_z(yaw_rad) @ rotation_y(slope_rad)  # local z -> plane normal (sin, 0, cos)
    downhill = R @ np.array([1.0, 0.0, 0.0])  # (cos, 0, -sin) before yaw
    return points @ R.T, normals @ R.T, R @ centroid, downhill


def test_box_on_horizontal_plane_is_balanced():
    points, normals, centroid = box_on_plane()
    result = static_equilibrium(points, normals, MASS_KG, centroid)
    assert result.ok and result.reason == "balanced"
    assert result.contact_count == len(points)
    np.testing.assert_allclose(result.residual_force_n, 0.0, atol=1e-6)
    np.testing.assert_allclose(result.residual_torque_nm, 0.0, atol=1e-6)
    np.testing.assert_array_equal(result.rotation_axis, np.zeros(3))
    np.testing.assert_allclose(result.contact_forces_n.sum(axis=0), [0.0, 0.0, MASS_KG * G], atol=1e-6)
    torque = np.cross(points - centroid, result.contact_forces_n).sum(axis=0)
    np.testing.assert_allclose(torque, 0.0, atol=1e-6)
    # Every force lies in its cone.
    normal = result.contact_forces_n @ [0.0, 0.0, 1.0]
    tangential = np.linalg.norm(result.contact_forces_n[:, :2], axis=1)
    assert (normal >= -1e-9).all() and (tangential <= MU * normal + 1e-9).all()


@pytest.mark.parametrize("edges", [4, 8])
@pytest.mark.parametrize("yaw_deg", [0.0, 37.0])
def test_slope_below_friction_angle_is_balanced(edges, yaw_deg):
    slope = math.atan(MU) - math.radians(1.0)
    points, normals, centroid, _ = tilted_box(slope, math.radians(yaw_deg))
    result = static_equilibrium(points, normals, MASS_KG, centroid, config=EquilibriumConfig(cone_edges=edges))
    assert result.ok, (result.force_residual_fraction, result.torque_residual_fraction)
    np.testing.assert_allclose(result.contact_forces_n.sum(axis=0), [0.0, 0.0, MASS_KG * G], atol=1e-6)


@pytest.mark.parametrize("edges", [4, 8])
@pytest.mark.parametrize("yaw_deg", [0.0, 37.0])
def test_slope_beyond_friction_angle_slides_down_the_slope(edges, yaw_deg):
    slope = math.atan(MU) + math.radians(3.0)
    points, normals, centroid, downhill = tilted_box(slope, math.radians(yaw_deg))
    result = static_equilibrium(points, normals, MASS_KG, centroid, config=EquilibriumConfig(cone_edges=edges))
    assert not result.ok and result.reason == "sliding"
    force = result.residual_force_n
    plane_normal = normals[0]
    across = np.cross(plane_normal, downhill)
    # The net force points down the slope; its part in the plane is exactly downhill.
    assert force @ downhill > 0.0
    assert abs(force @ across) < 1e-6 * np.linalg.norm(force)
    # The least-squares residual is the weight's part across the cone's uphill edge: m g sin(slope
    # - atan(mu)), tilted off the plane by atan(mu); along the slope m g (sin - mu cos) / (1 + mu^2).
    np.testing.assert_allclose(np.linalg.norm(force), MASS_KG * G * math.sin(slope - math.atan(MU)), rtol=1e-9)
    along = MASS_KG * G * (math.sin(slope) - MU * math.cos(slope)) / (1.0 + MU**2)
    np.testing.assert_allclose(force @ downhill, along, rtol=1e-9)
    np.testing.assert_allclose(force @ plane_normal, MU * along, rtol=1e-9)
    # omega = up x force: horizontal, across the slope, tipping the stone's top downhill.
    omega = result.rotation_axis
    assert math.isclose(np.linalg.norm(omega), 1.0)
    assert abs(omega[2]) < 1e-9 and abs(omega @ downhill) < 1e-9
    downhill_horizontal = downhill * [1.0, 1.0, 0.0] / np.linalg.norm(downhill[:2])
    np.testing.assert_allclose(np.cross(omega, [0.0, 0.0, 1.0]), downhill_horizontal, atol=1e-9)


def ledge_box(overhang_m):
    """BOX_M on a ledge (top z = 0 for x <= 0, edge along y) reaching overhang_m past the edge."""
    lx, ly, lz = BOX_M
    x0 = overhang_m - lx
    points = bottom_grid((x0, 0.0), (-ly / 2, ly / 2))
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    return points, normals, np.array([x0 + lx / 2, 0.0, lz / 2])


def test_overhang_beyond_half_tips_over_the_edge():
    points, normals, centroid = ledge_box(0.6)
    result = static_equilibrium(points, normals, MASS_KG, centroid)
    assert not result.ok and result.reason == "tipping"
    omega = result.rotation_axis
    np.testing.assert_allclose(omega, [0.0, 1.0, 0.0], atol=1e-6)  # along the ledge edge
    # Right-hand rule: the overhanging end (+x) goes down.
    assert np.cross(omega, [1.0, 0.0, 0.0])[2] < -0.99
    assert np.linalg.norm(result.residual_torque_nm) > 1.0
    # Moving along the residual wrench pushes no contact into the ledge (module docstring).
    spin = result.residual_torque_nm / result.length_scale_m**2
    velocity = result.residual_force_n + np.cross(spin, points - centroid)
    assert (velocity @ [0.0, 0.0, 1.0] >= -1e-9).all()
    assert velocity[points[:, 0] < -0.1, 2].min() > 0.0  # the far end lifts


def test_overhang_under_half_is_balanced():
    points, normals, centroid = ledge_box(0.4)
    assert static_equilibrium(points, normals, MASS_KG, centroid).ok


def walls(incline_rad, mu):
    """A box between two walls leaning in by incline_rad (gap narrowing upward), contacts on both sides.

    Normals point into the gap (toward the box) and down by incline_rad. Statics: each wall can
    lift at most N (mu cos - sin) with unbounded N (rigid wedging), so the box is held iff
    mu > tan(incline); for vertical walls, iff mu > 0.
    """
    lx, ly, lz = BOX_M
    ys = np.arange(-ly / 2, ly / 2 + 1e-9, 0.1)
    zs = np.arange(0.0, lz + 1e-9, 0.1)
    y, z = (a.ravel() for a in np.meshgrid(ys, zs, indexing="ij"))
    s, c = math.sin(incline_rad), math.cos(incline_rad)
    left = np.column_stack([-lx / 2 + s * (z - lz / 2), y, z])
    right = np.column_stack([lx / 2 - s * (z - lz / 2), y, z])
    points = np.vstack([left, right])
    normals = np.vstack([np.tile([c, 0.0, -s], (len(y), 1)), np.tile([-c, 0.0, -s], (len(y), 1))])
    result = static_equilibrium(points, normals, MASS_KG, np.array([0.0, 0.0, lz / 2]),
                                config=EquilibriumConfig(friction_coefficient=mu))
    return result


def test_box_between_vertical_walls_held_by_friction_only():
    assert walls(0.0, 0.3).ok
    smooth = walls(0.0, 0.0)
    assert not smooth.ok and smooth.reason == "sliding"
    np.testing.assert_allclose(smooth.residual_force_n, [0.0, 0.0, -MASS_KG * G], atol=1e-6)
    np.testing.assert_array_equal(smooth.rotation_axis, np.zeros(3))  # falls straight: no axis


def test_wedge_threshold_is_tan_of_incline():
    incline = math.radians(20.0)
    assert walls(incline, math.tan(incline) + 0.02).ok
    assert not walls(incline, math.tan(incline) - 0.02).ok


def test_no_contacts_is_not_balanced():
    result = static_equilibrium(np.zeros((0, 3)), np.zeros((0, 3)), MASS_KG, np.zeros(3))
    assert not result.ok and result.reason == "no contacts" and result.contact_count == 0
    np.testing.assert_allclose(result.residual_force_n, [0.0, 0.0, -MASS_KG * G])
    np.testing.assert_array_equal(result.rotation_axis, np.zeros(3))
    assert result.contact_forces_n.shape == (0, 3)


def test_single_point_under_the_centroid_balances_and_off_it_tips():
    normal = np.array([[0.0, 0.0, 1.0]])
    smooth = EquilibriumConfig(friction_coefficient=0.0)
    assert static_equilibrium(np.array([[0.0, 0.0, -0.2]]), normal, MASS_KG, np.zeros(3), config=smooth).ok
    off = static_equilibrium(np.array([[0.1, 0.0, -0.2]]), normal, MASS_KG, np.zeros(3), config=smooth)
    assert not off.ok and off.reason == "tipping"
    # Supported at +x only, the stone turns its -x side down: omega = -y.
    np.testing.assert_allclose(off.rotation_axis, [0.0, -1.0, 0.0], atol=1e-9)
    assert np.cross(off.rotation_axis, [-1.0, 0.0, 0.0])[2] < -0.99


def test_voxel_subsample_keeps_one_point_per_voxel(rng):
    points = rng.uniform(0.0, 0.5, size=(4000, 3)) * [1.0, 1.0, 0.2]
    normals = np.tile([0.0, 0.0, 2.0], (len(points), 1)) + rng.normal(0.0, 0.05, size=points.shape)
    kept, kept_normals = voxel_subsample(points, normals, 0.1)
    keys = np.floor(kept / 0.1).astype(int)
    assert len(np.unique(keys, axis=0)) == len(kept) == len(np.unique(np.floor(points / 0.1).astype(int), axis=0))
    assert len(kept) == 25  # 5 x 5 voxels, one layer in z
    assert np.isin(kept, points).all()  # actual samples
    np.testing.assert_allclose(np.linalg.norm(kept_normals, axis=1), 1.0)
    assert (kept_normals[:, 2] > 0.99).all()
    # The representative is near its voxel's centre.
    centres = (keys + 0.5) * 0.1
    assert (np.abs(kept - centres)[:, :2] < 0.03).all()


def test_voxel_subsample_of_nothing_is_empty():
    kept, kept_normals = voxel_subsample(np.zeros((0, 3)), np.zeros((0, 3)), 0.1)
    assert kept.shape == (0, 3) and kept_normals.shape == (0, 3)


def test_bad_input_raises():
    points, normals, centroid = box_on_plane()
    with pytest.raises(ValueError, match=r"contact_points must be \(H, 3\)"):
        static_equilibrium(points[:, :2], normals, MASS_KG, centroid)
    with pytest.raises(ValueError, match="contact_normals must have the shape"):
        static_equilibrium(points, normals[:-1], MASS_KG, centroid)
    with pytest.raises(ValueError, match=r"centroid must be \(3,\)"):
        static_equilibrium(points, normals, MASS_KG, centroid[:2])
    with pytest.raises(ValueError, match="mass_kg must be finite and > 0, got -1"):
        static_equilibrium(points, normals, -1.0, centroid)
    bad = points.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="must be finite"):
        static_equilibrium(bad, normals, MASS_KG, centroid)
    zero = normals.copy()
    zero[3] = 0.0
    with pytest.raises(ValueError, match="contact_normals must be non-zero"):
        static_equilibrium(points, zero, MASS_KG, centroid)
    with pytest.raises(ValueError, match="length_scale_m must be finite and > 0, got 0"):
        static_equilibrium(points, normals, MASS_KG, centroid, length_scale_m=0.0)
    with pytest.raises(ValueError, match="friction_coefficient must be finite and >= 0, got -0.1"):
        EquilibriumConfig(friction_coefficient=-0.1)
    with pytest.raises(ValueError, match="cone_edges must be an int >= 3"):
        EquilibriumConfig(cone_edges=2)
    with pytest.raises(ValueError, match="voxel_m must be finite and > 0"):
        voxel_subsample(points, normals, 0.0)
    with pytest.raises(ValueError, match="normals must have the shape of points"):
        voxel_subsample(points, normals[:, :2], 0.1)


def test_groups_give_what_each_stone_gives_alone(rng):
    """The batched form (registration's inner loop) is the one-stone test applied per group."""
    from drystone.planning.equilibrium import equilibria_of_groups

    points, normals, centroid = box_on_plane()
    cases = [(points, normals, centroid),  # flat: balanced
             (points[points[:, 0] < -0.2], normals[points[:, 0] < -0.2], centroid),  # overhanging: tips
             (points @ rotation_y(0.7).T, normals @ rotation_y(0.7).T, rotation_y(0.7) @ centroid)]  # steep: slides
    groups = np.concatenate([np.full(len(p), i) for i, (p, _, _) in enumerate(cases)])
    ok, axes = equilibria_of_groups(np.concatenate([c[0] for c in cases]), np.concatenate([c[1] for c in cases]), groups,
                                    np.array([c[2] for c in cases]), np.full(3, 0.5), EquilibriumConfig())
    for i, (p, n, c) in enumerate(cases):
        alone = static_equilibrium(p, n, MASS_KG, c, length_scale_m=0.5)
        assert ok[i] == alone.ok
        np.testing.assert_allclose(axes[i], alone.rotation_axis, atol=1e-9)
    assert list(ok) == [True, False, False]


def test_voxel_subsample_of_groups_keeps_groups_apart(rng):
    from drystone.planning.equilibrium import voxel_subsample_groups

    points = rng.uniform(0.0, 0.3, size=(200, 3))
    normals = np.tile([0.0, 0.0, 1.0], (200, 1))
    groups = np.repeat([0, 1], 100)
    sub, _, sub_groups = voxel_subsample_groups(points, normals, groups, 0.1)
    for g in (0, 1):
        alone, _ = voxel_subsample(points[groups == g], normals[groups == g], 0.1)
        np.testing.assert_array_equal(sub[sub_groups == g], alone)
