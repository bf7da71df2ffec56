import numpy as np
import pytest
import trimesh

from drystone.geometry.transforms import make_transform, rotation_about_axis, transform_points
from drystone.planning.registration import STOP_REASONS, RegistrationConfig, register, register_batch, search_space, stone_samples
from drystone.planning.scene import Scene
from drystone.planning.wall import WallDesign, wall_from_design
from drystone.stones.digitize import stone_from_mesh


@pytest.fixture(scope="module")
def space():
    wall = wall_from_design(WallDesign(name="box", path_xy_m=((0.0, 0.0), (4.0, 0.0)), height_m=2.0, mean_thickness_m=1.5,
                                       rake_deg=(0.0, 0.0)))
    return search_space(wall, Scene.flat_ground((-2.0, -3.0), (6.0, 3.0)))


@pytest.fixture(scope="module")
def box():
    mesh = trimesh.creation.box(extents=[0.6, 0.5, 0.3])
    return stone_from_mesh(mesh.vertices, mesh.faces, stone_id="box").stone


def _resting(stone, T):
    """Lowest point of the stone (m) and the tilt of its short axis from vertical (degrees)."""
    low = transform_points(T, stone.vertices)[:, 2].min()
    short_axis = T[:3, :3] @ np.eye(3)[np.argmin(np.ptp(stone.vertices, axis=0))]
    return low, np.degrees(np.arccos(min(abs(short_axis[2]), 1.0)))


def test_search_space_signs(space):
    distance, normals, on_rigid = space.query(np.array([[2.0, 0.0, 0.5], [2.0, 0.0, -0.2], [2.0, 0.7, 1.0]]))
    assert distance[0] < 0 and distance[1] == pytest.approx(0.2, abs=0.02) and on_rigid[1]
    np.testing.assert_allclose(normals[1], [0.0, 0.0, -1.0], atol=0.05)  # outward of free space: into the ground
    assert distance[2] == pytest.approx(-0.05, abs=0.01) and not on_rigid[2]
    np.testing.assert_allclose(normals[2], [0.0, 1.0, 0.0], atol=0.05)


def test_the_compiled_query_gives_the_vectorised_one(space):
    rng = np.random.default_rng(5)
    lower, upper = space.wall.origin, space.wall.upper
    points = rng.uniform(lower - 0.3, upper + 0.3, size=(5000, 3))  # inside the grid and beyond it
    for got, want in zip(space.query(points), space.query_reference(points)):
        np.testing.assert_allclose(got, want, atol=1e-12)


def test_the_rigid_field_is_the_ground_or_the_nearest_placed_stone_at_every_node(box):
    # Each placed stone's field is sampled only on the grid block its box covers: the same field
    # as sampling it at every node of the grid.
    wall = wall_from_design(WallDesign(name="box", path_xy_m=((0.0, 0.0), (4.0, 0.0)), height_m=2.0, mean_thickness_m=1.5,
                                       rake_deg=(0.0, 0.0)))
    scene = Scene.flat_ground((-2.0, -3.0), (6.0, 3.0))
    poses = [make_transform(rotation_about_axis(np.array([0.0, 0.0, 1.0]), 0.7), [1.0, 0.2, 0.15]),
             make_transform(rotation_about_axis(np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0), 0.5), [3.2, -0.4, 0.4])]
    for T in poses:
        scene = scene.with_stone(box, T)
    rigid = search_space(wall, scene, spacing_m=0.1).rigid
    nodes = np.stack(np.meshgrid(*[rigid.origin[i] + 0.1 * np.arange(rigid.shape[i]) for i in range(3)], indexing="ij"),
                     axis=-1).reshape(-1, 3)
    expected = nodes[:, 2] - 0.0  # the flat ground at z = 0: above is outside
    for T in poses:
        local = transform_points(np.linalg.inv(T), nodes)
        near = np.all((local >= box.distance_field.origin - 0.5) & (local <= box.distance_field.upper + 0.5), axis=1)
        expected[near] = np.minimum(expected[near], box.distance_field.sample(local[near])[0])
    np.testing.assert_allclose(rigid.values.reshape(-1), expected, atol=1e-5)
    assert (rigid.values < 0).sum() > (nodes[:, 2] < 0).sum()  # the stones are in it


def test_ticr_lands_a_hovering_box_on_the_plane(space, box):
    T0 = make_transform(np.eye(3), [2.0, 0.0, 0.25])  # 10 cm above the ground
    result = register(box, T0, space, method="ticr")
    low, tilt = _resting(box, result.T_world_stone)
    assert result.converged and result.in_equilibrium
    assert low == pytest.approx(0.0, abs=0.01) and result.penetration_m < 0.005
    assert tilt < 1.0


def test_ticr_rotates_a_tilted_box_down_flat(space, box):
    T0 = make_transform(rotation_about_axis([1.0, 0.0, 0.0], np.radians(15.0)), [2.0, 0.0, 0.23])
    result = register(box, T0, space, method="ticr")
    low, tilt = _resting(box, result.T_world_stone)
    assert result.in_equilibrium and tilt < 2.0
    assert low == pytest.approx(0.0, abs=0.01) and result.penetration_m < 0.005


def test_icp_penetrates_or_stays_tilted_where_ticr_does_not(space, box):
    for T0 in (make_transform(np.eye(3), [2.0, 0.0, 0.25]),
               make_transform(rotation_about_axis([1.0, 0.0, 0.0], np.radians(15.0)), [2.0, 0.0, 0.23])):
        icp = register(box, T0, space, method="icp")
        _, tilt = _resting(box, icp.T_world_stone)
        assert icp.penetration_m > 0.02 or tilt > 2.0


def test_unknown_method_is_refused(space, box):
    with pytest.raises(ValueError, match="method"):
        register(box, np.eye(4), space, method="magic")


def test_a_batch_registers_each_candidate_as_it_would_alone(space, box):
    poses = np.array([make_transform(np.eye(3), [2.0, 0.0, 0.25]),
                      make_transform(rotation_about_axis([1.0, 0.0, 0.0], np.radians(15.0)), [2.5, 0.1, 0.23]),
                      make_transform(rotation_about_axis([0.0, 1.0, 0.0], np.radians(-10.0)), [1.5, -0.2, 0.3])])
    batch = register_batch([box], np.zeros(3, dtype=np.int64), poses, space)
    for i, T0 in enumerate(poses):
        alone = register(box, T0, space)
        np.testing.assert_allclose(batch.T_world_stone[i], alone.T_world_stone, atol=1e-9)
        assert batch[i].iterations == alone.iterations and batch[i].stop_reason == alone.stop_reason
    clear = batch.penetration_m <= 0.01
    assert list(batch.ranked()) == list(np.flatnonzero(clear)[np.argsort(batch.rmse_m[clear], kind="stable")]) + \
        list(np.flatnonzero(~clear)[np.argsort(batch.rmse_m[~clear], kind="stable")])


def test_a_neighbours_corner_between_sample_points_does_not_pierce_the_stone(box):
    """A pyramid's apex pokes up under the middle of a box whose only sample points are near its
    rim: the box's samples cannot see the apex, the reverse test (the placed stone's vertices
    against the box's own distance field) must stop the box on it."""
    wall = wall_from_design(WallDesign(name="box", path_xy_m=((0.0, 0.0), (4.0, 0.0)), height_m=2.0, mean_thickness_m=1.5,
                                       rake_deg=(0.0, 0.0)))
    apex_m = 0.4
    pyramid_mesh = trimesh.Trimesh(vertices=[[-0.3, -0.3, 0.0], [0.3, -0.3, 0.0], [0.3, 0.3, 0.0], [-0.3, 0.3, 0.0], [0.0, 0.0, apex_m]],
                                   faces=[[0, 2, 1], [0, 3, 2], [0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
    pyramid = stone_from_mesh(pyramid_mesh.vertices, pyramid_mesh.faces, stone_id="pyramid").stone
    T_world_pyramid = make_transform(np.eye(3), [2.0, 0.0, 0.0]) @ pyramid.T_source_stone
    scene = Scene.flat_ground((-2.0, -3.0), (6.0, 3.0)).with_stone(pyramid, T_world_pyramid)
    space = search_space(wall, scene)
    points, normals = stone_samples(box)
    rim = np.linalg.norm(points[:, :2], axis=1) > 0.2  # nothing near the middle of the faces
    T0 = make_transform(np.eye(3), [2.0, 0.0, apex_m + 0.15 + 0.1])  # box (0.3 high) 10 cm above the apex
    result = register(box, T0, space, samples=(points[rim], normals[rim]))
    apex_in_box = transform_points(np.linalg.inv(result.T_world_stone), [[2.0, 0.0, apex_m]])[0]
    depth = np.min(np.array([0.3, 0.25, 0.15]) - np.abs(apex_in_box))  # > 0: the apex is inside the box
    assert depth < 0.01
    assert result.penetration_m < 0.015


def test_a_candidate_with_nothing_in_reach_is_lost(space, box):
    far = make_transform(np.eye(3), [2.0, 0.0, 5.0])  # 3 m above the wall's top: no foot point within d_i
    result = register(box, far, space)
    assert result.stop_reason == "lost" and result.iterations == 1 and not result.converged
    assert set(STOP_REASONS) >= {result.stop_reason}


def test_bad_batches_are_refused(space, box):
    with pytest.raises(ValueError, match="stone_index"):
        register_batch([box], np.array([1]), np.eye(4)[None], space)
    with pytest.raises(ValueError, match="T_world_stone"):
        register_batch([box], np.array([0, 0]), np.eye(4)[None], space)


def test_ranking_puts_penetrating_candidates_last_whatever_their_rmse():
    from drystone.planning.registration import RegistrationBatch

    n = 4
    batch = RegistrationBatch(T_world_stone=np.tile(np.eye(4), (n, 1, 1)), converged=np.ones(n, bool),
                              iterations=np.ones(n, np.int64), rmse_m=np.array([0.05, 0.01, 0.03, np.inf]),
                              in_equilibrium=np.ones(n, bool), penetration_m=np.array([0.0, 0.12, 0.0, 0.0]),
                              contacts=np.ones(n, np.int64), stop_reason=np.zeros(n, np.int8))
    assert list(batch.ranked()) == [2, 0, 3, 1]


def test_early_drop_stops_only_the_worse_candidates_and_leaves_the_others_unchanged(space, box):
    rng = np.random.default_rng(3)
    poses = np.array([make_transform(rotation_about_axis([1.0, 0.0, 0.0], np.radians(rng.uniform(-25, 25))),
                                     [rng.uniform(0.8, 3.2), rng.uniform(-0.3, 0.3), rng.uniform(0.3, 0.9)]) for _ in range(8)])
    full = register_batch([box], np.zeros(8, dtype=np.int64), poses, space)
    some = register_batch([box], np.zeros(8, dtype=np.int64), poses, space, keep_fraction=0.125)
    dropped = some.stop_reason == STOP_REASONS.index("dropped")
    assert not (full.stop_reason == STOP_REASONS.index("dropped")).any()
    drop_iterations = [iteration for iteration, _ in RegistrationConfig().early_drops]
    assert 0 < dropped.sum() <= 7 and np.all(np.isin(some.iterations[dropped], drop_iterations))
    np.testing.assert_allclose(some.T_world_stone[~dropped], full.T_world_stone[~dropped], atol=1e-9)
    with pytest.raises(ValueError, match="keep_fraction"):
        register_batch([box], np.zeros(1, dtype=np.int64), poses[:1], space, keep_fraction=0.0)


def test_early_drops_with_a_fraction_per_stone_rank_each_stone_among_its_own(space, box):
    """Two stones (the same box under two indices), 8 candidates each: the first keeps every
    candidate (fraction 1), the second only its best (1/8), counted among its own 8."""
    rng = np.random.default_rng(3)
    poses = np.array([make_transform(rotation_about_axis([1.0, 0.0, 0.0], np.radians(rng.uniform(-25, 25))),
                                     [rng.uniform(0.8, 3.2), rng.uniform(-0.3, 0.3), rng.uniform(0.3, 0.9)]) for _ in range(8)])
    stone_index = np.repeat([0, 1], 8)
    both = np.concatenate([poses, poses])
    full = register_batch([box, box], stone_index, both, space)
    some = register_batch([box, box], stone_index, both, space, keep_fraction=np.array([1.0, 0.125]))
    dropped = some.stop_reason == STOP_REASONS.index("dropped")
    assert not dropped[:8].any() and 0 < dropped[8:].sum() <= 7
    np.testing.assert_allclose(some.T_world_stone[~dropped], full.T_world_stone[~dropped], atol=1e-9)


def test_a_stone_seeded_deep_between_two_others_is_lifted_out_not_left_stuck(box):
    """Four placed boxes around a 0.24 m x 0.26 m pit; the 0.6 m x 0.5 m box is seeded down into
    it, sunk into all four. No sideways motion or turn gets it out of all of them: it is lifted
    once and registered down again, onto them, without penetration (the paper's TICR stays
    stuck). Out of a 0.4 m x 0.4 m pit the soft steps (0.2 m rows) get it out without the lift."""
    import dataclasses

    wall = wall_from_design(WallDesign(name="box", path_xy_m=((0.0, 0.0), (4.0, 0.0)), height_m=2.0, mean_thickness_m=1.5,
                                       rake_deg=(0.0, 0.0)))
    scene = Scene.flat_ground((-2.0, -3.0), (6.0, 3.0))
    for x, y in ((1.58, 0.0), (2.42, 0.0), (2.0, 0.38), (2.0, -0.38)):
        scene = scene.with_stone(box, make_transform(np.eye(3), [x, y, 0.15]))
    space = search_space(wall, scene)
    T0 = make_transform(np.eye(3), [2.0, 0.0, 0.15])  # level with them, in the middle of the pit
    lifted = register(box, T0, space)
    assert lifted.penetration_m < 0.01 and lifted.stop_reason != "stuck"
    assert transform_points(lifted.T_world_stone, box.vertices)[:, 2].min() > 0.29  # on top of them
    stuck = register(box, T0, space, config=dataclasses.replace(RegistrationConfig(), lift_when_stuck=False))
    assert stuck.penetration_m > 0.02


def test_batches_in_worker_processes_give_what_one_process_gives(space, box):
    import dataclasses

    poses = np.array([make_transform(np.eye(3), [x, 0.0, 0.3]) for x in (1.2, 2.0, 2.8)])
    config = dataclasses.replace(RegistrationConfig(), batch_size=1)
    one = register_batch([box], np.zeros(3, dtype=np.int64), poses, space, config=config)
    two = register_batch([box], np.zeros(3, dtype=np.int64), poses, space, config=config, workers=2)
    np.testing.assert_allclose(one.T_world_stone, two.T_world_stone, atol=1e-12)
    assert list(one.stop_reason) == list(two.stop_reason)


@pytest.fixture(scope="module")
def boxes_on_boxes(box):
    """Three boxes on the ground, each turned about z, and 24 boxes seeded tilted above them."""
    wall = wall_from_design(WallDesign(name="box", path_xy_m=((0.0, 0.0), (4.0, 0.0)), height_m=2.0, mean_thickness_m=1.5,
                                       rake_deg=(0.0, 0.0)))
    scene = Scene.flat_ground((-2.0, -3.0), (6.0, 3.0))
    for x in (1.0, 2.0, 3.0):
        scene = scene.with_stone(box, make_transform(rotation_about_axis([0.0, 0.0, 1.0], 0.3 * x), [x, 0.1 * x - 0.2, 0.15]))
    rng = np.random.default_rng(5)
    poses = np.array([make_transform(rotation_about_axis(rng.normal(size=3), np.radians(rng.uniform(0, 30))),
                                     [rng.uniform(0.8, 3.2), rng.uniform(-0.4, 0.4), rng.uniform(0.35, 0.6)]) for _ in range(24)])
    return search_space(wall, scene), poses


def test_a_candidate_stopped_out_of_equilibrium_returns_its_best_balanced_iterate(box, boxes_on_boxes):
    import dataclasses

    space, poses = boxes_on_boxes
    base = RegistrationConfig(max_iterations=10, balanced_patience=0, keep_best_balanced=True)
    on = register_batch([box], np.zeros(len(poses), dtype=np.int64), poses, space, config=base)
    off = register_batch([box], np.zeros(len(poses), dtype=np.int64), poses, space,
                         config=dataclasses.replace(base, keep_best_balanced=False))
    swapped = np.abs(on.T_world_stone - off.T_world_stone).max(axis=(1, 2)) > 0
    assert swapped.any()
    unsettled = [STOP_REASONS.index("iterations"), STOP_REASONS.index("stalled")]
    assert np.isin(off.stop_reason[swapped], unsettled).all()
    assert (~off.in_equilibrium[swapped] | (off.penetration_m[swapped] > 0.01)).all()  # the last iterate was not good
    assert on.in_equilibrium[swapped].all() and (on.penetration_m[swapped] <= 0.01).all()
    np.testing.assert_array_equal(on.T_world_stone[~swapped], off.T_world_stone[~swapped])


def test_no_balanced_progress_for_the_patience_stops_a_candidate_as_stalled(box, boxes_on_boxes):
    import dataclasses

    space, poses = boxes_on_boxes
    patient = register_batch([box], np.zeros(len(poses), dtype=np.int64), poses, space,
                             config=dataclasses.replace(RegistrationConfig(keep_best_balanced=True), balanced_patience=0))
    impatient = register_batch([box], np.zeros(len(poses), dtype=np.int64), poses, space,
                               config=dataclasses.replace(RegistrationConfig(keep_best_balanced=True), balanced_patience=4))
    assert impatient.iterations.sum() < patient.iterations.sum()
    stopped_earlier = impatient.iterations < patient.iterations
    assert (impatient.stop_reason[stopped_earlier] == STOP_REASONS.index("stalled")).all()
    # Stopping early on a balanced pose loses no equilibrium.
    assert impatient.in_equilibrium.sum() >= patient.in_equilibrium.sum() - 1


def test_a_candidate_never_balanced_for_the_unbalanced_patience_stops_as_stalled(box, boxes_on_boxes):
    import dataclasses

    space, poses = boxes_on_boxes
    base = RegistrationConfig(keep_best_balanced=True, balanced_patience=0)
    patient = register_batch([box], np.zeros(len(poses), dtype=np.int64), poses, space,
                             config=dataclasses.replace(base, unbalanced_patience=0))
    impatient = register_batch([box], np.zeros(len(poses), dtype=np.int64), poses, space,
                               config=dataclasses.replace(base, unbalanced_patience=3))
    stopped_earlier = impatient.iterations < patient.iterations
    assert stopped_earlier.any()
    assert (impatient.stop_reason[stopped_earlier] == STOP_REASONS.index("stalled")).all()
    assert (impatient.iterations[stopped_earlier] >= 3).all()
    # The rule does not depend on keeping the best balanced iterate (which, without
    # balanced_patience, changes only the pose returned, not the iterations).
    plain = register_batch([box], np.zeros(len(poses), dtype=np.int64), poses, space,
                           config=dataclasses.replace(base, unbalanced_patience=3, keep_best_balanced=False))
    np.testing.assert_array_equal(plain.iterations, impatient.iterations)


def test_packed_stone_fields_interpolate_as_each_field_alone(box):
    from drystone.planning.registration import _PackedFields

    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    ball = stone_from_mesh(mesh.vertices, mesh.faces, stone_id="ball").stone
    fields = [box.distance_field, ball.distance_field]
    rng = np.random.default_rng(0)
    which = rng.integers(0, 2, 500)
    points = rng.normal(scale=0.4, size=(500, 3))  # inside, near and beyond both grids
    value, gradient = _PackedFields.of(fields).sample(which, points)
    for k, field_ in enumerate(fields):
        expected_value, expected_gradient = field_.sample(points[which == k])
        np.testing.assert_array_equal(value[which == k], expected_value)
        np.testing.assert_array_equal(gradient[which == k], expected_gradient)


def test_reverse_rows_are_each_candidates_nearby_rigid_points_against_its_own_field(box):
    """_reverse_rows against the obvious construction, candidate by candidate: every rigid point
    within radius + reach of the centroid, within reach of the stone's box and of its surface
    (its own field, DistanceField.sample), gives the row [(q - c) x g, g] with g = R grad phi."""
    from scipy.spatial import cKDTree

    from drystone.planning.registration import _PackedFields, _reverse_rows

    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    ball = stone_from_mesh(mesh.vertices, mesh.faces, stone_id="ball").stone
    stones = [box, ball]
    rng = np.random.default_rng(3)
    rigid_points = rng.uniform([0.0, -0.6, 0.0], [2.0, 0.6, 0.6], size=(3000, 3))
    count = 40
    stone_index = rng.integers(0, 2, count)
    T = np.array([make_transform(rotation_about_axis(rng.normal(size=3), rng.uniform(0, np.pi)),
                                 rng.uniform([0.2, -0.4, 0.1], [1.8, 0.4, 0.5])) for _ in range(count)])
    T[-5:, 2, 3] += 3.0  # far above every rigid point
    radius = np.array([np.linalg.norm(stones[i].vertices, axis=1).max() for i in stone_index]) * rng.uniform(0.7, 1.0, count)
    reach = rng.uniform(0.0, 0.15, count)
    half_extents = np.array([np.abs(s.vertices).max(axis=0) for s in stones])
    fields = _PackedFields.of([s.distance_field for s in stones])
    rows, phi, q, bounds = _reverse_rows(cKDTree(rigid_points), rigid_points, fields, half_extents, stone_index, T, radius, reach)
    assert bounds[0] == 0 and bounds[-1] == len(rows) == len(phi) == len(q) and np.all(np.diff(bounds) >= 0)
    assert np.diff(bounds).min() == 0 < np.diff(bounds).max()  # some candidates have none, others many
    for b in range(count):
        c, R = T[b, :3, 3], T[b, :3, :3]
        local = (rigid_points - c) @ R
        expected_phi, gradient = stones[stone_index[b]].distance_field.sample(local)
        near = ((np.linalg.norm(rigid_points - c, axis=1) <= radius[b] + reach[b])
                & np.all(np.abs(local) <= half_extents[stone_index[b]] + reach[b], axis=1) & (expected_phi <= reach[b]))
        g = gradient[near] @ R.T
        expected_rows = np.concatenate([np.cross(rigid_points[near] - c, g), g], axis=1)
        got, want = slice(bounds[b], bounds[b + 1]), np.lexsort(rigid_points[near].T)
        order = np.lexsort(q[got].T)
        np.testing.assert_array_equal(q[got][order], rigid_points[near][want])
        np.testing.assert_allclose(phi[got][order], expected_phi[near][want], atol=1e-12)
        np.testing.assert_allclose(rows[got][order], expected_rows[want], atol=1e-12)


@pytest.mark.parametrize("compiled", [False, True])
def test_one_row_per_voxel_is_the_most_demanding_row_of_each_voxel(compiled):
    from drystone.planning.least_squares import _one_row_per_voxel
    from drystone.planning.registration import _one_per_voxel

    _one_per_voxel = _one_row_per_voxel if compiled else _one_per_voxel
    rng = np.random.default_rng(4)
    points = rng.uniform(-0.5, 0.5, size=(400, 3))
    b = rng.integers(0, 20, 400) * 0.01  # with ties: the first of them in rows is kept
    rows = rng.choice(400, 300, replace=False)
    chosen = _one_per_voxel(rows, b, points, 0.1)
    best = {}
    for row in rows:
        cell = tuple(np.floor(points[row] / 0.1).astype(int))
        if cell not in best or b[row] < b[best[cell]]:
            best[cell] = row
    np.testing.assert_array_equal(chosen, [best[cell] for cell in sorted(best)])
    assert len(_one_per_voxel(rows[:0], b, points, 0.1)) == 0


def test_cross_into_gives_np_cross_digits():
    from drystone.planning.registration import _cross_into

    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(4, 50, 3)) * 10.0, rng.normal(size=(4, 50, 3))
    out = np.full((4, 50, 6), np.nan)
    _cross_into(a, b, out)
    np.testing.assert_array_equal(out[..., :3], np.cross(a, b))
    assert np.isnan(out[..., 3:]).all()  # the rest untouched
