"""Truths of stability probing: a block slides only past mu m g, a slender block rocks at its
tipping force before it slides, a block braced on one side holds in that direction only.

Bodies are boxes (their hull is exact) resting on a fixed slab: stone on stone, as in a wall.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from drystone.construction.probing import (
    ProbeConfig,
    probe_bodies,
    probe_directions,
    probe_scene,
)
from drystone.geometry.transforms import make_transform
from drystone.planning.scene import Scene
from drystone.sim.physics import (
    GRAVITY_M_S2,
    HeightField,
    PhysicsConfig,
    PhysicsWorld,
    RigidBody,
)
from drystone.stones.record import (
    Edges,
    FormDescriptors,
    MassProperties,
    MetaFaces,
    Stone,
)

MU = PhysicsConfig().friction_coefficient  # 0.6
SLAB_TOP = 0.2
SLAB = RigidBody.box("slab", [1.5, 1.5, 0.1], mass_kg=2000.0, T_world_body=make_transform(t=[0.0, 0.0, 0.1]))
FAST = {"directions": 4}


def ground() -> HeightField:
    return HeightField(heights_m=np.zeros((9, 9)), origin_xy_m=(-2.0, -2.0), cell_m=0.5)


def block(half, *, x: float = 0.0, name: str = "block", density: float = 2400.0) -> RigidBody:
    half = np.asarray(half, dtype=float)
    return RigidBody.box(name, half, mass_kg=density * float(np.prod(2 * half)),
                         T_world_body=make_transform(t=[x, 0.0, SLAB_TOP + half[2]]))


def test_directions_are_unit_and_evenly_spread_in_azimuth():
    flat = probe_directions(8)
    assert np.allclose(np.linalg.norm(flat, axis=1), 1.0) and np.allclose(flat[:, 2], 0.0)
    assert np.allclose(flat.sum(axis=0), 0.0, atol=1e-12) and np.allclose(flat[2], [0.0, 1.0, 0.0])
    down = probe_directions(4, inclination_deg=30.0)
    assert np.allclose(down[:, 2], -0.5) and np.allclose(np.linalg.norm(down, axis=1), 1.0)


@pytest.mark.parametrize(("fraction", "slides"), [(0.5, False), (0.8, True)])
def test_block_slides_only_when_the_threshold_exceeds_mu_m_g(fraction, slides):
    body = block([0.2, 0.15, 0.1])  # squat: tips only at 2 m g along x, 1.5 m g along y
    report = probe_bodies(ground(), [body], static_bodies=[SLAB],
                          config=ProbeConfig(threshold_weight_fraction=fraction, **FAST))
    (result,) = report.results
    assert report.settled and result.threshold_N == pytest.approx(fraction * body.mass_kg * GRAVITY_M_S2)
    assert result.moved is slides
    if slides:
        assert result.kind == "slip"
        assert all(p.kind == "slip" for p in result.pushes)  # every direction: friction is isotropic
        assert result.force_N == pytest.approx(MU * result.weight_N, rel=0.06)
        assert np.linalg.norm(result.direction) == pytest.approx(1.0)
        assert report.moved == (result,)
        detail = json.loads(json.dumps(result.detail()))  # JSON-ready, for the twin's "probe" events
        assert detail["kind"] == "slip" and detail["force_over_weight"] == pytest.approx(result.force_N / result.weight_N)
    else:
        assert result.kind == "stable" and np.isnan(result.force_N) and np.all(np.isnan(result.direction))
        assert all(p.slip_m < 1e-3 and p.rotation_deg < 0.2 for p in result.pushes)
        assert report.moved == ()


def test_a_push_inclined_downward_needs_more_force_to_slide():
    # F cos(a) = mu (m g + F sin(a))  =>  F = mu m g / (cos(a) - mu sin(a)): 0.816 m g at 20 deg
    body = block([0.2, 0.15, 0.1])
    config = ProbeConfig(threshold_weight_fraction=1.0, inclination_deg=20.0, directions=2)
    (result,) = probe_bodies(ground(), [body], static_bodies=[SLAB], config=config).results
    a = np.radians(20.0)
    assert result.kind == "slip" and result.direction[2] == pytest.approx(-np.sin(a))
    assert result.force_N == pytest.approx(MU / (np.cos(a) - MU * np.sin(a)) * result.weight_N, rel=0.06)


def test_tall_slender_block_rocks_at_its_tipping_force_before_it_slides():
    half = [0.1, 0.1, 0.4]  # tips at (a / c) m g = 0.25 m g, slides at 0.6 m g
    report = probe_bodies(ground(), [block(half)], static_bodies=[SLAB],
                          config=ProbeConfig(threshold_weight_fraction=0.5, **FAST))
    (result,) = report.results
    assert result.kind == "rock"
    assert result.force_N == pytest.approx(0.25 * result.weight_N, rel=0.08)
    assert all(p.kind == "rock" and p.slip_m < 0.005 for p in result.pushes)
    # below its tipping force it holds
    held = probe_bodies(ground(), [block(half)], static_bodies=[SLAB],
                        config=ProbeConfig(threshold_weight_fraction=0.2, **FAST)).results[0]
    assert held.kind == "stable"


def test_block_braced_against_a_fixed_one_holds_in_that_direction_only():
    body = block([0.2, 0.15, 0.1])
    brace = RigidBody.box("brace", [0.1, 0.5, 0.15], mass_kg=500.0,
                          T_world_body=make_transform(t=[0.2 + 0.1 + 0.001, 0.0, SLAB_TOP + 0.15]))
    report = probe_bodies(ground(), [body], static_bodies=[SLAB, brace],
                          config=ProbeConfig(threshold_weight_fraction=0.8, **FAST))
    (result,) = report.results
    plus_x, others = result.pushes[0], result.pushes[1:]  # directions +x, +y, -x, -y
    assert np.allclose(result.directions[0], [1.0, 0.0, 0.0])
    assert plus_x.kind == "stable" and all(p.kind == "slip" for p in others)
    assert result.kind == "slip" and result.direction[0] < 0.5


def test_pushes_start_from_the_same_state_and_other_stones_are_kept():
    lower = block([0.3, 0.3, 0.1], name="lower")
    upper = RigidBody.box("upper", [0.1, 0.1, 0.4], mass_kg=2400.0 * 0.2 * 0.2 * 0.8,
                          T_world_body=make_transform(t=[0.0, 0.0, SLAB_TOP + 0.2 + 0.4]))
    config = ProbeConfig(threshold_weight_fraction=0.4, directions=2)
    report = probe_bodies(ground(), [lower, upper], [1, 1], static_bodies=[SLAB], config=config)
    first, second = report.results
    assert first.kind == "rock" and [r.index for r in report.results] == [1, 1]
    assert first.force_N == second.force_N  # restored state, deterministic engine
    assert len(report.T_world_stone_settled) == 2 and report.settle_translations_m.shape == (2,)
    # the upper stone rocks on the lower one at its own tipping force (0.25 m g), the lower holds
    assert first.force_N == pytest.approx(0.25 * first.weight_N, rel=0.08)
    lower_result = probe_bodies(ground(), [lower, upper], [0], static_bodies=[SLAB], config=config).results[0]
    assert lower_result.kind == "stable"


def test_neighbourhood_fixes_far_stones_without_changing_a_near_verdict():
    near = block([0.2, 0.15, 0.1])
    far = block([0.2, 0.15, 0.1], x=1.2, name="far")
    exact = ProbeConfig(threshold_weight_fraction=0.8, directions=2, neighbourhood_m=None)
    local = ProbeConfig(threshold_weight_fraction=0.8, directions=2, neighbourhood_m=0.3)
    a = probe_bodies(ground(), [near, far], [0], static_bodies=[SLAB], config=exact).results[0]
    b = probe_bodies(ground(), [near, far], [0], static_bodies=[SLAB], config=local).results[0]
    assert a.kind == b.kind == "slip"
    assert b.force_N == pytest.approx(a.force_N, rel=0.02)


def box_stone(stone_id: str, extents) -> Stone:
    """A minimal Stone record of a box (only meshes and mass properties are real)."""
    mesh = trimesh.creation.box(extents=extents)
    a, b, c = extents
    mass = 2400.0 * a * b * c
    return Stone(
        id=stone_id, vertices=mesh.vertices, faces=mesh.faces, low_vertices=mesh.vertices, low_faces=mesh.faces,
        mass=MassProperties(volume_m3=a * b * c, density_kg_m3=2400.0, mass_kg=mass, centroid=np.zeros(3),
                            inertia_kg_m2=np.diag([b * b + c * c, a * a + c * c, a * a + b * b]) * mass / 12,
                            surface_area_m2=2 * (a * b + b * c + c * a)),
        meta_faces=MetaFaces(face_labels=np.zeros(len(mesh.faces), dtype=np.int64), normals=np.array([[0.0, 0.0, 1.0]]),
                             areas_m2=np.ones(1), centroids=np.zeros((1, 3)), errors=np.zeros(1),
                             adjacency=np.zeros((1, 1), dtype=bool)),
        edges=Edges(region_pairs=np.zeros((0, 2), dtype=np.int64), midpoints=np.zeros((0, 3)), directions=np.zeros((0, 3)),
                    lengths_m=np.zeros(0), T_stone_edge=np.zeros((0, 2, 4, 4)), fpfh=np.zeros((0, 33))),
        form=FormDescriptors(dimensions_m=np.array(sorted(extents, reverse=True)), zingg_class="rod", sphericity=0.7,
                             flatness=1.0, elongation=0.5, rectangularity=1.0, convexity=1.0, stackability=1.0),
        distance_field=None, T_source_stone=np.eye(4))


def test_probe_scene_probes_placed_stones_with_their_hulls():
    scene = Scene.flat_ground((-2.0, -2.0), (2.0, 2.0))
    base = box_stone("base", (0.6, 0.6, 0.2))
    post = box_stone("post", (0.8, 0.2, 0.2))  # long axis x: stood up on its end below
    stand = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    scene = scene.with_stone(base, make_transform(t=[0.0, 0.0, 0.1]))
    scene = scene.with_stone(post, make_transform(stand, [0.0, 0.0, 0.2 + 0.4]))
    hull = lambda stone: (np.asarray(stone.low_vertices),)
    report = probe_scene(scene, hull, [1], config=ProbeConfig(threshold_weight_fraction=0.4, **FAST))
    (result,) = report.results
    assert result.stone_id == "post" and result.index == 1 and result.kind == "rock"
    assert result.force_N == pytest.approx(0.25 * result.weight_N, rel=0.1)


def test_push_reports_slip_rock_and_refuses_bad_input():
    body = block([0.2, 0.15, 0.1])
    with PhysicsWorld.from_height_field(ground(), [SLAB]) as world:
        weight = body.mass_kg * GRAVITY_M_S2
        pushed = world.push([body], 0, [0.8 * weight, 0.0, 0.0])
        assert pushed.moved and pushed.kind == "slip" and pushed.slip_m >= 0.005
        assert pushed.force_N <= pushed.detected_force_N <= pushed.max_force_N <= 0.8 * weight + 1e-9
        with pytest.raises(ValueError, match=r"index must be an int in \[0, 1\), got 3"):
            world.push([body], 3, [1.0, 0.0, 0.0])
        with pytest.raises(ValueError, match="force_world_N must be three finite numbers"):
            world.push([body], 0, [1.0, 0.0])
    with pytest.raises(ValueError, match="threshold_weight_fraction must be positive, got 0"):
        ProbeConfig(threshold_weight_fraction=0.0)
    with pytest.raises(ValueError, match=r"indices must lie in \[0, 1\), got \[2\]"):
        probe_bodies(ground(), [body], [2])
    with pytest.raises(ValueError, match=r"inclination_deg must lie in \[0, 90\)"):
        ProbeConfig(inclination_deg=95.0)
