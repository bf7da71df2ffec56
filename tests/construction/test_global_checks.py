"""Truths of the global wall checks: textbook gravity walls of blocks, Coulomb against Rankine and
against a numerical trial wedge, mass points against a solid's volume and centroid."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from drystone.construction.global_checks import (
    GRAVITY_M_S2,
    GlobalCheckConfig,
    SoilConfig,
    check_design,
    check_sections,
    check_wall,
    coulomb_ka,
    stone_mass_points,
    wall_mass_points,
)
from drystone.geometry.transforms import make_transform
from drystone.planning.scene import Scene
from drystone.planning.wall import WallDesign, wall_from_design
from drystone.stones.record import (
    Edges,
    FormDescriptors,
    MassProperties,
    MetaFaces,
    Stone,
)

RHO = 2500.0
BLOCK = (0.5, 1.0, 0.5)  # x along the wall, y across it (B = 1 m), z up
NO_LOAD = {"wind_pressure_Pa": 0.0, "seismic_coefficient": 0.0}


def block_points(extents=BLOCK, *, cell_m: float = 0.05):
    mesh = trimesh.creation.box(extents=extents)
    return stone_mass_points(mesh.vertices, mesh.faces, mass_kg=RHO * float(np.prod(extents)), centroid=np.zeros(3),
                             cell_m=cell_m)


def block_wall(length_m: float = 2.0, height_m: float = 2.0, *, shift_y: float = 0.0):
    """Mass points of a rectangular wall of 0.5 x 1 x 0.5 m blocks along +x from the origin,
    centred on y = shift_y, from z = 0 to height_m."""
    p0, m0 = block_points()
    pts, ms = [], []
    for ix in range(round(length_m / 0.5)):
        for iz in range(round(height_m / 0.5)):
            pts.append(p0 + [0.25 + 0.5 * ix, shift_y, 0.25 + 0.5 * iz])
            ms.append(m0)
    return np.vstack(pts), np.concatenate(ms)


PATH = np.array([[0.0, 0.0], [2.0, 0.0]])


def trial_wedge_ka(phi_deg, delta_deg, theta_deg, beta_deg):
    """K_a as the largest thrust over planar failure wedges behind a wall of height 1 (gamma 1):
    the wedge's weight held by the reaction on the failure plane (at phi to its normal) and the
    wall's push (at delta to the back face's normal); theta > 0 leans the back face over the fill."""
    phi, delta, theta, beta = np.radians([phi_deg, delta_deg, theta_deg, beta_deg])
    rho = np.radians(np.linspace(beta_deg + 0.01, 89.9, 40001))
    top = np.array([-np.tan(theta), 1.0])
    x_c = (1 + np.tan(theta) * np.tan(beta)) / (np.tan(rho) - np.tan(beta))
    area = 0.5 * np.abs(top[0] * x_c * np.tan(rho) - top[1] * x_c)
    r = np.stack([-np.sin(rho) + np.tan(phi) * np.cos(rho), np.cos(rho) + np.tan(phi) * np.sin(rho)], axis=1)
    p = np.array([np.cos(theta) - np.tan(delta) * np.sin(theta), np.sin(theta) + np.tan(delta) * np.cos(theta)])
    # N r + P_n p = (0, area): Cramer's rule
    det = r[:, 0] * p[1] - r[:, 1] * p[0]
    P_n = r[:, 0] * area / det
    wedge = x_c > top[0]  # the failure plane meets the fill beyond the top of the back face
    return float(np.max(P_n[wedge] / np.cos(delta)) / 0.5)


# --- Coulomb ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("phi", [20.0, 30.0, 40.0])
def test_coulomb_reduces_to_rankine_for_a_vertical_smooth_wall_and_level_fill(phi):
    assert coulomb_ka(phi) == pytest.approx(math.tan(math.radians(45.0 - phi / 2)) ** 2, rel=1e-12)


@pytest.mark.parametrize(("phi", "delta", "theta", "beta"),
                         [(30, 20, 0, 0), (30, 20, 11.3, 0), (30, 20, -10, 0), (35, 15, 5, 10), (38, 25, 3, 20)])
def test_coulomb_equals_the_largest_trial_wedge_thrust(phi, delta, theta, beta):
    ka = coulomb_ka(phi, wall_friction_deg=delta, back_batter_deg=theta, backfill_slope_deg=beta)
    assert ka == pytest.approx(trial_wedge_ka(phi, delta, theta, beta), rel=1e-5)


def test_back_face_leaning_over_the_fill_raises_the_thrust():
    assert coulomb_ka(30, back_batter_deg=10) > coulomb_ka(30) > coulomb_ka(30, back_batter_deg=-10)


# --- mass points -----------------------------------------------------------------------------------
def test_mass_points_keep_a_solids_mass_and_centroid_and_split_its_volume():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
    centroid = np.asarray(sphere.center_mass)
    points, masses = stone_mass_points(sphere.vertices, sphere.faces, mass_kg=500.0, centroid=centroid, cell_m=0.04)
    assert masses.sum() == pytest.approx(500.0, rel=1e-12)
    assert np.allclose(points.mean(axis=0), centroid, atol=1e-12)
    assert np.all(np.linalg.norm(points, axis=1) < 0.4 + 0.02)
    # the cap above z = 0.2 holds (5/32) of a ball's volume: pi h^2 (3 r - h) / 3 with h = r / 2
    cap = masses[points[:, 2] >= 0.2].sum() / 500.0
    assert cap == pytest.approx(5 / 32, abs=0.02)


def test_a_block_of_whole_cells_is_tiled_exactly():
    points, masses = block_points(cell_m=0.05)
    assert len(points) == 10 * 20 * 10 and np.allclose(masses, RHO * 0.25 / 2000)
    assert np.allclose(points.min(axis=0), [-0.225, -0.475, -0.225]) and np.allclose(points.max(axis=0), [0.225, 0.475, 0.225])


@pytest.mark.parametrize("name", ["stone_000", "stone_007", "stone_042"])
def test_mass_points_of_real_stones_split_their_volume_like_an_exact_plane_cut(shared_data, name):
    import manifold3d

    from drystone.geometry.io import read_mesh

    vertices, faces, _ = read_mesh(shared_data / "stones-stonepacking3d" / f"{name}.obj", units="cm")
    mesh = trimesh.Trimesh(5.0 * vertices, faces, process=True)  # lab stones scaled x5 to boulders
    assert mesh.is_watertight
    centroid = np.asarray(mesh.center_mass)
    points, masses = stone_mass_points(mesh.vertices, mesh.faces, mass_kg=1000.0, centroid=centroid, cell_m=0.02)
    assert masses.sum() == pytest.approx(1000.0) and np.allclose(points.mean(axis=0), centroid, atol=1e-12)
    solid = manifold3d.Manifold(manifold3d.Mesh(vert_properties=np.asarray(mesh.vertices, dtype=np.float32),
                                                tri_verts=np.asarray(mesh.faces, dtype=np.uint32)))
    low, high = mesh.bounds[:, 2]
    for z in np.linspace(low, high, 7)[1:-1]:
        exact = solid.trim_by_plane((0.0, 0.0, 1.0), float(z)).volume() / solid.volume()
        assert masses[points[:, 2] >= z].sum() / 1000.0 == pytest.approx(exact, abs=0.03)


# --- freestanding walls ----------------------------------------------------------------------------
def test_block_wall_under_wind_has_the_textbook_safety_factors_at_every_course():
    points, masses = block_wall()
    q, mu = 1_000.0, 0.6
    checks = check_sections(points, masses, PATH, config=GlobalCheckConfig(wind_pressure_Pa=q, friction_coefficient=mu))
    assert checks.kind == "freestanding" and math.isnan(checks.ka)
    assert len(checks.sections) == 2 * 8  # two 1 m segments, courses every 0.25 m up to 2 m
    for section in checks.sections:
        H = 2.0 - section.z_m
        W = RHO * GRAVITY_M_S2 * 1.0 * H * 1.0  # B = 1 m, 1 m of wall
        F = q * H * 1.0
        assert section.width_m == pytest.approx(1.0) and section.weight_N == pytest.approx(W, rel=1e-9)
        assert section.fs_sliding == pytest.approx(mu * W / F, rel=1e-9)
        assert section.fs_overturning == pytest.approx((W * 0.5) / (F * H / 2), rel=1e-9)
        assert section.eccentricity_m == pytest.approx(F * H / 2 / W, rel=1e-9)
    base = checks.sections[checks.governing_overturning]
    W, F = RHO * GRAVITY_M_S2 * 2.0, q * 2.0  # at the base
    assert base.z_m == pytest.approx(0.0, abs=1e-9)
    assert checks.min_fs_overturning == pytest.approx(W * 0.5 / (F * 1.0), rel=1e-9)  # 12.26
    assert checks.ok


def test_middle_third_rule_fails_once_the_overturning_moment_passes_w_b_over_6():
    points, masses = block_wall()
    W = RHO * GRAVITY_M_S2 * 2.0  # per metre at the base
    q_limit = W * (1.0 / 6.0) / 2.0  # q H^2 / 2 = W B / 6 with H = 2, B = 1
    below = check_sections(points, masses, PATH, config=GlobalCheckConfig(wind_pressure_Pa=0.9 * q_limit))
    above = check_sections(points, masses, PATH, config=GlobalCheckConfig(wind_pressure_Pa=1.1 * q_limit))
    assert below.middle_third and not above.middle_third
    assert not above.ok and above.min_fs_overturning == pytest.approx(3.0 / 1.1, rel=1e-9)  # FS = B/2 / e


def test_seismic_sliding_factor_is_mu_over_kh_whatever_the_geometry():
    points, masses = block_wall(shift_y=0.3)
    checks = check_sections(points, masses, PATH, config=GlobalCheckConfig(wind_pressure_Pa=0.0, seismic_coefficient=0.2))
    assert all(s.fs_sliding == pytest.approx(0.6 / 0.2, rel=1e-9) for s in checks.sections)
    # overturning about the toe: (W B/2) / (kh W H/2) = 0.5 / (0.2 x 1.0) at the base; e = kh H/2 = 0.2 > B/6
    assert checks.min_fs_overturning == pytest.approx(2.5, rel=1e-9)
    assert not checks.middle_third and not checks.ok


def test_per_metre_and_whole_wall_sections_agree_on_a_uniform_wall():
    points, masses = block_wall(length_m=3.0)
    path = np.array([[0.0, 0.0], [3.0, 0.0]])
    per_metre = check_sections(points, masses, path, config=GlobalCheckConfig())
    whole = check_sections(points, masses, path, config=GlobalCheckConfig(segment_length_m=None))
    assert {s.segment for s in per_metre.sections} == {0, 1, 2} and {s.segment for s in whole.sections} == {0}
    assert whole.sections[0].s_end_m == pytest.approx(3.0)
    assert whole.min_fs_overturning == pytest.approx(per_metre.min_fs_overturning, rel=1e-9)
    assert whole.min_fs_sliding == pytest.approx(per_metre.min_fs_sliding, rel=1e-9)


def test_a_wall_leaning_off_its_base_leaves_the_middle_third_without_any_load():
    p0, m0 = block_points()
    pts = [p0 + [0.25 + 0.5 * ix, 0.0, 0.25] for ix in range(4)]
    pts += [p0 + [0.25 + 0.5 * ix, 0.45, 0.75] for ix in range(4)]  # upper course overhangs 0.45 m to +y
    points, masses = np.vstack(pts), np.concatenate([m0] * 8)
    checks = check_sections(points, masses, PATH, config=GlobalCheckConfig(**NO_LOAD))
    upper_cut = [s for s in checks.sections if s.z_m == pytest.approx(0.5)]
    base = [s for s in checks.sections if s.z_m == pytest.approx(0.0, abs=1e-9)]
    assert all(s.middle_third for s in upper_cut)  # centred on its own base
    # at the base: W at y = 0.225 on a base spanning [-0.5, 0.5]: e = 0.225 > 1/6
    assert all(s.eccentricity_m == pytest.approx(0.225, rel=1e-9) and not s.middle_third for s in base)
    assert math.isinf(checks.min_fs_overturning) and not checks.ok


# --- retaining walls -------------------------------------------------------------------------------
@pytest.mark.parametrize("delta", [0.0, 20.0])
def test_block_retaining_wall_has_the_textbook_coulomb_safety_factors(delta):
    points, masses = block_wall()
    soil = SoilConfig(unit_weight_N_m3=18_000.0, friction_angle_deg=30.0, wall_friction_deg=delta)
    config = GlobalCheckConfig(soil=soil, **NO_LOAD)
    checks = check_sections(points, masses, PATH, earth_side=1, config=config)  # earth on +y
    ka = coulomb_ka(30.0, wall_friction_deg=delta)
    assert checks.kind == "retaining" and checks.ka == pytest.approx(ka)
    base = [s for s in checks.sections if s.z_m == pytest.approx(0.0, abs=1e-9)]
    assert len(base) == 2
    H, B, W = 2.0, 1.0, RHO * GRAVITY_M_S2 * 2.0
    P = 0.5 * ka * 18_000.0 * H ** 2
    P_h, P_v = P * math.cos(math.radians(delta)), P * math.sin(math.radians(delta))
    for s in base:
        assert s.direction == -1 and s.retained_height_m == pytest.approx(H)
        assert s.vertical_thrust_N == pytest.approx(P_v, rel=1e-9)
        assert s.fs_sliding == pytest.approx(0.6 * (W + P_v) / P_h, rel=1e-9)
        assert s.fs_overturning == pytest.approx((W * B / 2 + P_v * B) / (P_h * H / 3), rel=1e-9)
        x = (W * B / 2 + P_v * B - P_h * H / 3) / (W + P_v)
        assert s.eccentricity_m == pytest.approx(B / 2 - x, rel=1e-9)
    assert checks.ok == (checks.min_fs_sliding >= 1.5 and checks.min_fs_overturning >= 1.5 and checks.middle_third)


def test_parapet_above_the_earth_carries_no_earth_pressure():
    points, masses = block_wall()
    config = GlobalCheckConfig(parapet_height_m=0.5, **NO_LOAD)
    checks = check_sections(points, masses, PATH, earth_side=-1, config=config)
    for s in checks.sections:
        assert s.retained_height_m == pytest.approx(max(0.0, 1.5 - s.z_m))
        if s.z_m >= 1.5 - 1e-9:
            assert s.horizontal_load_N == 0.0 and math.isinf(s.fs_sliding)
        else:
            assert s.direction == 1  # earth on -y pushes toward +y


# --- from a scene and a designed wall ------------------------------------------------------------
def box_stone(stone_id: str, extents) -> Stone:
    """A minimal Stone record of a box (only meshes and mass properties are real)."""
    mesh = trimesh.creation.box(extents=extents)
    a, b, c = extents
    mass = RHO * a * b * c
    labels = np.zeros(len(mesh.faces), dtype=np.int64)
    return Stone(
        id=stone_id, vertices=mesh.vertices, faces=mesh.faces, low_vertices=mesh.vertices, low_faces=mesh.faces,
        mass=MassProperties(volume_m3=a * b * c, density_kg_m3=RHO, mass_kg=mass, centroid=np.zeros(3),
                            inertia_kg_m2=np.diag([b * b + c * c, a * a + c * c, a * a + b * b]) * mass / 12,
                            surface_area_m2=2 * (a * b + b * c + c * a)),
        meta_faces=MetaFaces(face_labels=labels, normals=np.array([[0.0, 0.0, 1.0]]), areas_m2=np.ones(1),
                             centroids=np.zeros((1, 3)), errors=np.zeros(1), adjacency=np.zeros((1, 1), dtype=bool)),
        edges=Edges(region_pairs=np.zeros((0, 2), dtype=np.int64), midpoints=np.zeros((0, 3)), directions=np.zeros((0, 3)),
                    lengths_m=np.zeros(0), T_stone_edge=np.zeros((0, 2, 4, 4)), fpfh=np.zeros((0, 33))),
        form=FormDescriptors(dimensions_m=np.array(sorted(extents, reverse=True)), zingg_class="blade", sphericity=0.8,
                             flatness=0.5, elongation=0.5, rectangularity=1.0, convexity=1.0, stackability=1.0),
        distance_field=None, T_source_stone=np.eye(4))


def block_scene() -> Scene:
    scene = Scene.flat_ground((-1.0, -2.0), (3.0, 2.0))
    stone = box_stone("block", (1.0, 0.5, 0.5))  # long axis first: turned 90 deg about z to lie along +x
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    for ix in range(4):
        for iz in range(4):
            scene = scene.with_stone(stone, make_transform(R, [0.25 + 0.5 * ix, 0.0, 0.25 + 0.5 * iz]))
    return scene


@pytest.mark.parametrize("free_faces", [(True, True), (True, False), (False, True)])
def test_check_wall_reads_the_earth_side_and_path_from_the_design(free_faces):
    design = WallDesign(name="blocks", path_xy_m=((0.0, 0.0), (2.0, 0.0)), height_m=2.0, mean_thickness_m=1.0,
                        rake_deg=(0.0, 0.0), free_faces=free_faces)
    wall = wall_from_design(design)
    config = GlobalCheckConfig(soil=SoilConfig(wall_friction_deg=0.0))
    checks = check_wall(block_scene(), wall, config=config)
    points, masses = block_wall()
    earth = 0 if all(free_faces) else (-1 if not free_faces[0] else 1)
    expected = check_sections(points, masses, PATH, earth_side=earth, config=config)
    assert checks.kind == ("freestanding" if earth == 0 else "retaining")
    assert checks.min_fs_sliding == pytest.approx(expected.min_fs_sliding, rel=1e-9)
    assert checks.min_fs_overturning == pytest.approx(expected.min_fs_overturning, rel=1e-9)
    if earth:
        assert {s.direction for s in checks.sections if s.retained_height_m > 0} == {-earth}


def test_a_stone_sunk_into_the_ground_does_not_cut_a_section_below_the_foundation():
    """A small stone at one face sunk 10 cm into the ground: cut below the ground, its buried part
    alone would be the base under the whole wall (a negative overturning factor); the ground
    carries it, so the lowest section lies at the foundation and the wall's factors stay those of
    the blocks (the small stone adds little)."""
    design = WallDesign(name="blocks", path_xy_m=((0.0, 0.0), (2.0, 0.0)), height_m=2.0, mean_thickness_m=1.0,
                        rake_deg=(0.0, 0.0))
    wall = wall_from_design(design)
    sunk = block_scene().with_stone(box_stone("pebble", (0.2, 0.2, 0.2)), make_transform(np.eye(3), [1.0, 0.4, 0.0]))
    checks = check_wall(sunk, wall)
    assert min(c.z_m for c in checks.sections) == pytest.approx(wall.foundation_z_m)
    assert checks.min_fs_overturning > 1.5
    points, masses, _ = wall_mass_points(sunk)
    below = check_sections(points, masses, PATH)  # cut from the pebble's bottom, as before
    assert below.min_fs_overturning < 0


def test_design_check_of_a_rectangular_wall_is_the_textbook_one_and_batter_helps():
    rect = WallDesign(name="rect", path_xy_m=((0.0, 0.0), (2.0, 0.0)), height_m=2.0, mean_thickness_m=1.0,
                      rake_deg=(0.0, 0.0))
    q = 1_000.0
    config = GlobalCheckConfig(wind_pressure_Pa=q)
    checks = check_design(wall_from_design(rect), density_kg_m3=RHO, void_ratio=0.2, config=config)
    W = 0.8 * RHO * GRAVITY_M_S2 * 2.0  # per metre
    assert checks.min_fs_overturning == pytest.approx(W * 0.5 / (q * 2.0 * 1.0), rel=1e-6)
    assert checks.min_fs_sliding == pytest.approx(0.6 * W / (q * 2.0), rel=1e-6)
    battered = WallDesign(name="battered", path_xy_m=((0.0, 0.0), (2.0, 0.0)), height_m=2.0, mean_thickness_m=1.0,
                          rake_deg=(5.7, 5.7))  # same volume, wider base
    assert check_design(wall_from_design(battered), density_kg_m3=RHO, void_ratio=0.2,
                        config=config).min_fs_overturning > 1.1 * checks.min_fs_overturning


# --- bad input -------------------------------------------------------------------------------------
def test_bad_input_raises_with_the_value():
    points, masses = block_wall()
    with pytest.raises(ValueError, match="earth_side must be -1, \\+1"):
        check_sections(points, masses, PATH, earth_side=2)
    with pytest.raises(ValueError, match="masses_kg must be"):
        check_sections(points, masses[:-1], PATH)
    with pytest.raises(ValueError, match="wall_friction_deg must lie in \\[0, friction_angle_deg = 30.0\\], got 35"):
        SoilConfig(wall_friction_deg=35.0)
    with pytest.raises(ValueError, match="segment_length_m must be None or positive, got 0"):
        GlobalCheckConfig(segment_length_m=0.0)
    design = WallDesign(name="x", path_xy_m=((0.0, 0.0), (2.0, 0.0)), height_m=2.0, mean_thickness_m=1.0,
                        rake_deg=(0.0, 0.0), free_faces=(False, False))
    with pytest.raises(ValueError, match="no free face"):
        check_wall(block_scene(), wall_from_design(design))
