"""Truths of the physics wrapper: boxes rest, slide past atan(mu), topple off ledges, stack.

Geometry here is boxes (their hull is exact, so no coacd is needed) on height-field grounds; the
convex decomposition is checked on an L-shaped prism against point-sampled volumes.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import trimesh
from scipy.spatial import ConvexHull

from drystone.geometry.transforms import make_transform, rotation_about_axis
from drystone.sim.convex import convex_parts
from drystone.sim.physics import (
    WALL_NOSLIP_ITERATIONS,
    DropResult,
    FakePhysicsWorld,
    HeightField,
    PhysicsBackend,
    PhysicsConfig,
    PhysicsWorld,
    RigidBody,
    simulate_drop,
)

HALF = np.array([0.2, 0.15, 0.1])  # the test box: 0.4 x 0.3 x 0.2 m
MASS_KG = 2400.0 * np.prod(2 * HALF)  # concrete density


def grid_ground(heights: np.ndarray, cell_m: float = 0.5) -> HeightField:
    """A square height field centred on the origin."""
    n = heights.shape[0]
    return HeightField(heights_m=heights, origin_xy_m=(-0.5 * cell_m * (n - 1),) * 2, cell_m=cell_m)


def flat_ground() -> HeightField:
    return grid_ground(np.zeros((9, 9)))


def box(z: float = HALF[2], *, x: float = 0.0, R: np.ndarray | None = None, name: str = "box") -> RigidBody:
    return RigidBody.box(name, HALF, mass_kg=MASS_KG, T_world_body=make_transform(R, [x, 0.0, z]))


def ground_mesh(heights: np.ndarray, cell_m: float, origin_xy: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """The triangulated grid Scene.from_height_map makes: node (i, j) at origin + cell * (i, j)."""
    nx, ny = heights.shape
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    vertices = np.column_stack([origin_xy[0] + cell_m * i.ravel(), origin_xy[1] + cell_m * j.ravel(), heights.ravel()])
    index = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = index[:-1, :-1].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel(), index[:-1, 1:].ravel()
    return vertices, np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])


@pytest.fixture(scope="module")
def flat_world():
    with PhysicsWorld.from_height_field(flat_ground()) as world:
        yield world


# --- drops on flat ground -------------------------------------------------------------------------
def test_box_released_resting_survives_without_motion(flat_world):
    result = flat_world.drop(box())
    assert isinstance(result, DropResult)
    assert result.survived and result.reason == "rested"
    assert result.translation_m < 1e-3 and result.rotation_deg < 0.05
    assert result.simulated_s < 0.5  # early exit at rest, far before the 2 s limit


def test_box_dropped_one_centimetre_falls_straight_down_and_rests_flat(flat_world):
    result = flat_world.drop(box(HALF[2] + 0.01))
    assert result.survived and result.reason == "rested"
    assert result.translation_m == pytest.approx(0.01, abs=1e-3)
    moved = result.T_world_body_final[:3, 3] - np.array([0.0, 0.0, HALF[2] + 0.01])
    assert abs(moved[2] + 0.01) < 1e-3 and np.linalg.norm(moved[:2]) < 1e-4  # vertical only
    assert result.rotation_deg < 0.05  # flat


def test_box_dropped_from_high_above_does_not_survive_and_stops_early(flat_world):
    result = flat_world.drop(box(0.5))
    assert not result.survived and result.reason == "moved"
    assert result.translation_m >= flat_world.config.survive_translation_m
    assert result.simulated_s < 0.2  # stopped as soon as 2 cm were passed


# --- friction: slopes either side of atan(mu) ------------------------------------------------------
@pytest.mark.parametrize("noslip_iterations", [0, WALL_NOSLIP_ITERATIONS])
@pytest.mark.parametrize(("slope_deg", "survives"), [(25.0, True), (36.0, False)])
def test_box_on_a_slope_slides_only_beyond_atan_mu(slope_deg, survives, noslip_iterations):
    assert np.degrees(np.arctan(PhysicsConfig().friction_coefficient)) == pytest.approx(30.96, abs=0.01)
    x = 0.5 * (np.arange(9) - 4)
    ground = grid_ground(np.tan(np.radians(slope_deg)) * x[:, None] + np.zeros((1, 9)))  # rises along +x
    R = rotation_about_axis([0.0, 1.0, 0.0], -np.radians(slope_deg))  # bottom face on the slope
    body = RigidBody.box("box", HALF, mass_kg=MASS_KG, T_world_body=make_transform(R, R @ [0.0, 0.0, HALF[2]]))
    with PhysicsWorld.from_height_field(ground, config=PhysicsConfig(noslip_iterations=noslip_iterations)) as world:
        result = world.drop(body)
    assert result.survived is survives
    if not survives:  # it slid down the slope (towards -x), not sideways
        moved = result.T_world_body_final[:3, 3] - body.T_world_body[:3, 3]
        assert moved[0] < 0 and moved[2] < 0 and abs(moved[1]) < 0.5 * abs(moved[0])


@pytest.mark.parametrize(("noslip_iterations", "creeps"), [(WALL_NOSLIP_ITERATIONS, False), (0, True)])
def test_a_stack_on_a_gentle_slope_stays_put_for_ten_seconds(noslip_iterations, creeps):
    """Static friction holds a stack of three boxes on a 15 degree slope (atan 0.6 = 31 degrees,
    and the stack's 0.6 m stands on 0.4 m: it does not tip). With the noslip solver (as a wall is
    settled, WALL_NOSLIP_ITERATIONS) no box moves 2 mm in 10 s beyond its drop onto the one below;
    without it the soft contacts let the stack creep down the slope, as a wall did in the
    freestanding build."""
    slope_deg = 15.0
    x = 0.5 * (np.arange(9) - 4)
    ground = grid_ground(np.tan(np.radians(slope_deg)) * x[:, None] + np.zeros((1, 9)))
    R = rotation_about_axis([0.0, 1.0, 0.0], -np.radians(slope_deg))
    gap = 0.001
    bodies = [RigidBody.box(f"box{k}", HALF, mass_kg=MASS_KG,
                            T_world_body=make_transform(R, R @ [0.0, 0.0, HALF[2] * (2 * k + 1) + gap * (k + 1)]))
              for k in range(3)]
    config = PhysicsConfig(max_time_s=10.0, noslip_iterations=noslip_iterations, rest_time_s=20.0)  # all 10 s
    with PhysicsWorld.from_height_field(ground, config=config) as world:
        result = world.settle(bodies)
    assert result.simulated_s == pytest.approx(10.0, abs=0.05)
    crept = result.translations_m - gap * np.arange(1, 4)  # less each box's drop onto the one below
    assert bool(crept.max() > 0.005) is creeps, crept
    if not creeps:
        assert crept.max() < 0.002


# --- toppling off a ledge ---------------------------------------------------------------------------
@pytest.mark.parametrize(("overhang", "survives"), [(0.3, True), (0.45, True), (0.6, False), (0.75, False)])
def test_box_overhanging_a_ledge_topples_beyond_half_its_length(overhang, survives):
    ledge = RigidBody.box("ledge", [0.5, 0.5, 0.1], mass_kg=500.0, T_world_body=make_transform(t=[-0.5, 0.0, 0.1]))
    x = -HALF[0] + overhang * 2 * HALF[0]  # the ledge ends at x = 0; this share of the box is beyond
    with PhysicsWorld.from_height_field(flat_ground(), [ledge]) as world:
        result = world.drop(box(0.2 + HALF[2], x=x))
    assert result.survived is survives
    if not survives:
        assert result.rotation_deg >= 2.0 and result.reason == "moved"


# --- determinism, settle, grounds given as meshes --------------------------------------------------
def test_drops_are_bit_identical_across_worlds_repeats_and_pickling():
    body = box(HALF[2] + 0.015, R=rotation_about_axis([1.0, 1.0, 0.0], np.radians(3.0)))
    config = PhysicsConfig(stop_when_moved=False)
    with PhysicsWorld.from_height_field(flat_ground(), config=config) as first:
        a, b = first.drop(body), first.drop(body)
    with PhysicsWorld.from_height_field(flat_ground(), config=config) as second:
        c = second.drop(body)
        d = pickle.loads(pickle.dumps(second)).drop(body)  # as sent to an executor's worker
    assert np.array_equal(a.T_world_body_final, b.T_world_body_final)
    assert np.array_equal(a.T_world_body_final, c.T_world_body_final)
    assert np.array_equal(a.T_world_body_final, d.T_world_body_final)
    assert a.simulated_s == c.simulated_s and a.reason == c.reason


def test_prepared_models_compile_once_and_drop_as_the_lazily_compiled_ones():
    """`prepare` compiles each new shape once (a second call compiles nothing, a moved body is the
    same shape) and the drops equal those of a world that compiles on first use."""
    tilted = box(HALF[2] + 0.015, R=rotation_about_axis([1.0, 1.0, 0.0], np.radians(3.0)))
    other = RigidBody.box("other", HALF * [1.5, 1.0, 1.0], mass_kg=1.5 * MASS_KG, T_world_body=make_transform(None, [0.0, 0.0, 0.2]))
    config = PhysicsConfig(stop_when_moved=False)
    with PhysicsWorld.from_height_field(flat_ground(), config=config) as prepared, \
            PhysicsWorld.from_height_field(flat_ground(), config=config) as lazy:
        assert prepared.prepare([tilted, other]) == 2
        assert prepared.prepare([other, tilted.with_pose(make_transform(None, [0.5, 0.0, 0.3]))]) == 0
        for body in (tilted, other):
            assert np.array_equal(prepared.drop(body).T_world_body_final, lazy.drop(body).T_world_body_final)


def test_settle_keeps_a_stack_of_two_boxes_stacked(flat_world):
    lower = RigidBody.box("lower", [0.3, 0.2, 0.1], mass_kg=2 * MASS_KG, T_world_body=make_transform(t=[0, 0, 0.105]))
    upper = box(0.2 + HALF[2] + 0.01, x=0.05, name="upper")
    result = flat_world.settle([lower, upper])
    assert result.rested and result.reason == "rested"
    lower_final, upper_final = result.T_world_body_final
    assert lower_final[2, 3] == pytest.approx(0.1, abs=2e-3)
    assert upper_final[2, 3] == pytest.approx(0.2 + HALF[2], abs=3e-3)
    assert np.allclose(upper_final[:2, 3], [0.05, 0.0], atol=2e-3)
    assert np.all(result.rotations_deg < 0.5)


def test_settle_lets_an_unsupported_box_fall_to_the_ground(flat_world):
    result = flat_world.settle([box(0.6)])
    assert result.rested
    assert result.T_world_body_final[0][2, 3] == pytest.approx(HALF[2], abs=2e-3)
    assert result.translations_m[0] == pytest.approx(0.5, abs=2e-3)


def test_ground_mesh_grid_is_taken_exactly_and_a_step_holds_a_box():
    heights = np.zeros((9, 9))
    heights[5:, :] = 0.3  # a 0.3 m step from x = 0.5 m on (a ramp from x = 0)
    vertices, faces = ground_mesh(heights, 0.5, (-2.0, -2.0))
    ground = HeightField.from_mesh(vertices, faces)
    assert ground.cell_m == 0.5 and ground.origin_xy_m == (-2.0, -2.0)
    assert np.array_equal(ground.heights_m, heights)
    result = simulate_drop(vertices, faces, [], box(0.3 + HALF[2] + 0.005, x=1.0))
    assert result.survived
    assert result.T_world_body_final[2, 3] == pytest.approx(0.3 + HALF[2], abs=1e-3)


def test_irregular_ground_mesh_is_sampled_at_its_top_surface():
    rng = np.random.default_rng(7)
    from scipy.spatial import Delaunay

    xy = np.vstack([rng.uniform(0, 4, (150, 2)), [[0, 0], [4, 0], [4, 4], [0, 4]]])
    faces = Delaunay(xy).simplices
    vertices = np.column_stack([xy, 0.1 * xy[:, 0]])  # a plane rising 10 % along x
    ground = HeightField.from_mesh(vertices, faces, cell_m=0.25)
    x = ground.origin_xy_m[0] + ground.cell_m * np.arange(ground.heights_m.shape[0])
    inner = x <= 4.0
    assert np.allclose(ground.heights_m[inner], 0.1 * x[inner, None], atol=1e-6)


# --- the fake and the interface -------------------------------------------------------------------
def test_world_and_fake_share_the_backend_interface(flat_world):
    fake = FakePhysicsWorld(verdict=lambda body: body.T_world_body[2, 3] < 1.0)
    assert isinstance(flat_world, PhysicsBackend) and isinstance(fake, PhysicsBackend)
    assert fake.drop(box()).survived and not fake.drop(box(2.0)).survived
    assert len(fake.dropped) == 2
    assert np.array_equal(fake.settle([box()]).T_world_body_final[0], box().T_world_body)


def test_closed_world_refuses_work():
    world = PhysicsWorld.from_height_field(flat_ground())
    world.close()
    with pytest.raises(Exception, match="closed"):
        world.drop(box())


# --- bad input ------------------------------------------------------------------------------------
def test_bad_input_raises_value_error():
    T = np.eye(4)
    with pytest.raises(ValueError, match=r"convex_parts\[0\].*\(V >= 4, 3\)"):
        RigidBody(name="b", convex_parts=(np.zeros((3, 3)),), mass_kg=1.0, inertia_kg_m2=np.eye(3), T_world_body=T)
    with pytest.raises(ValueError, match="flat or degenerate"):
        RigidBody(name="b", convex_parts=(np.c_[np.random.default_rng(0).random((8, 2)), np.zeros(8)],),
                  mass_kg=1.0, inertia_kg_m2=np.eye(3), T_world_body=T)
    with pytest.raises(ValueError, match="mass_kg .* must be positive"):
        RigidBody.box("b", HALF, mass_kg=0.0, T_world_body=T)
    with pytest.raises(ValueError, match="A \\+ B >= C"):
        RigidBody(name="b", convex_parts=box().convex_parts, mass_kg=1.0, inertia_kg_m2=np.diag([1.0, 1.0, 3.0]),
                  T_world_body=T)
    with pytest.raises(ValueError, match="T_world_body .* must be \\(4, 4\\)"):
        box().with_pose(np.eye(3))
    with pytest.raises(ValueError, match="friction_coefficient must be >= 0"):
        PhysicsConfig(friction_coefficient=-0.1)
    with pytest.raises(ValueError, match="heights_m must be a finite"):
        HeightField(heights_m=np.zeros(5), origin_xy_m=(0, 0), cell_m=0.5)
    with pytest.raises(ValueError, match="ground_faces must be"):
        PhysicsWorld(np.zeros((4, 3)), np.array([[0, 1, 7]]))
    with pytest.raises(ValueError, match="static_bodies\\[0\\] must be a RigidBody"):
        PhysicsWorld.from_height_field(flat_ground(), ["stone"])
    with pytest.raises(ValueError, match="vertices must be \\(V >= 4, 3\\)"):
        convex_parts(np.zeros((3, 3)), np.array([[0, 1, 2]]))


# --- convex decomposition -------------------------------------------------------------------------
def l_prism(arm_m: float = 0.4, thickness_m: float = 0.2, depth_m: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """A closed L-shaped prism: the L lies in the xz plane, extruded along y."""
    outline = np.array([[0, 0], [arm_m, 0], [arm_m, thickness_m], [thickness_m, thickness_m],
                        [thickness_m, arm_m], [0, arm_m]], dtype=float)
    n = len(outline)
    vertices = np.vstack([np.column_stack([outline[:, 0], np.full(n, y), outline[:, 1]]) for y in (0.0, depth_m)])
    faces = []
    for a, b, c in [(3, 4, 5), (3, 5, 0), (3, 0, 1), (3, 1, 2)]:  # caps fanned from the inner corner
        faces += [(a, b, c), (a + n, c + n, b + n)]
    for i in range(n):
        j = (i + 1) % n
        faces += [(i, j + n, j), (i, i + n, j + n)]
    faces = np.array(faces)
    if trimesh.Trimesh(vertices, faces, process=False).volume < 0:
        faces = faces[:, ::-1]
    return vertices, faces


def test_convex_input_returns_its_hull_without_coacd():
    corners = box().convex_parts[0]
    mesh = trimesh.Trimesh(corners).convex_hull
    parts = convex_parts(mesh.vertices, mesh.faces)
    assert len(parts) == 1 and ConvexHull(parts[0]).volume == pytest.approx(np.prod(2 * HALF))


def test_l_shape_decomposes_into_parts_covering_its_volume():
    pytest.importorskip("coacd", reason="coacd is not installed: non-convex decomposition unavailable")
    vertices, faces = l_prism()
    parts = convex_parts(vertices, faces, seed=0)
    assert len(parts) >= 2
    assert all(np.array_equal(p, q) for p, q in zip(parts, convex_parts(vertices, faces, seed=0)))  # deterministic
    axes = [np.linspace(lo, hi, 31) + 1e-4 for lo, hi in zip(vertices.min(axis=0), vertices.max(axis=0))]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    in_mesh = trimesh.Trimesh(vertices, faces, process=False).contains(points)
    in_union = np.zeros(len(points), dtype=bool)
    for part in parts:
        equations = ConvexHull(part).equations
        in_union |= np.all(points @ equations[:, :3].T + equations[:, 3] <= 1e-9, axis=1)
    assert (in_mesh & in_union).sum() >= 0.97 * in_mesh.sum()  # covered: no gaps to sink into
    assert in_union.sum() <= 1.05 * in_mesh.sum()  # and not bulging into the L's notch
    body = RigidBody(name="L", convex_parts=parts, mass_kg=10.0, inertia_kg_m2=0.1 * np.eye(3),
                     T_world_body=make_transform(t=[0.0, 0.0, 0.5]))
    assert len(body.convex_parts) == len(parts)


def _aborting_child(mesh_path, out_path, settings):
    """The child's code, made to abort as coacd's C++ assertions do."""
    return "import os; os.abort()"


def _aborting_unless_preprocessed(mesh_path, out_path, settings):
    from drystone.sim import convex

    if settings.get("preprocess_mode") != "on":
        return _aborting_child(mesh_path, out_path, settings)
    settings = {k: v for k, v in settings.items() if k != "preprocess_mode"}  # the second try, without its cost
    return convex.__dict__["_child_code_unpatched"](mesh_path, out_path, settings)


def test_a_decomposition_that_aborts_its_process_is_retried_then_falls_back_to_the_hull(monkeypatch):
    """coacd's C++ asserts abort the process they run in (a stone of the freestanding benchmark
    killed the build): it runs in a child process; when that dies it is tried again with coacd's
    preprocessing on, and when that dies too the stone gets its convex hull, with a warning."""
    pytest.importorskip("coacd", reason="coacd is not installed: non-convex decomposition unavailable")
    from drystone.sim import convex

    vertices, faces = l_prism()
    monkeypatch.setattr(convex, "_child_code_unpatched", convex._child_code, raising=False)
    monkeypatch.setattr(convex, "_child_code", _aborting_unless_preprocessed)
    assert len(convex_parts(vertices, faces, seed=0)) >= 2  # decomposed on the second try

    monkeypatch.setattr(convex, "_child_code", _aborting_child)
    with pytest.warns(RuntimeWarning, match="coacd aborted"):
        parts = convex_parts(vertices, faces, seed=0)
    assert len(parts) == 1 and ConvexHull(parts[0]).volume == pytest.approx(ConvexHull(vertices).volume)
