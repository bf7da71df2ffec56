"""Compatible subset selection (Eq. 10-11): conflicts, fitness, exact and heuristic selection."""

import itertools

import numpy as np
import pytest
import trimesh

from drystone.errors import InputError
from drystone.geometry.transforms import make_transform, rotation_about_axis
from drystone.planning.executor import LocalExecutor
from drystone.planning.subset import (
    ConflictGraph,
    SubsetConfig,
    candidate_conflicts,
    candidate_fitness,
    select_subset,
)
from drystone.stones.digitize import stone_from_mesh


@pytest.fixture(scope="module")
def boxes():
    mesh = trimesh.creation.box(extents=[0.6, 0.5, 0.3])
    a = stone_from_mesh(mesh.vertices, mesh.faces, stone_id="a").stone
    b = stone_from_mesh(mesh.vertices, mesh.faces, stone_id="b").stone
    bar = trimesh.creation.box(extents=[1.0, 0.2, 0.2])
    c = stone_from_mesh(bar.vertices, bar.faces, stone_id="c").stone
    d = stone_from_mesh(bar.vertices, bar.faces, stone_id="d").stone
    return [a, b, c, d]


def _pose(x, y=0.0, z=0.15, yaw_deg=0.0):
    return make_transform(rotation_about_axis([0.0, 0.0, 1.0], np.radians(yaw_deg)), [x, y, z])


def _is_independent(chosen, conflicts):
    chosen = set(chosen.tolist())
    return not any(i in chosen and j in chosen for i, j in conflicts.tolist())


def _brute_force(fitness, conflicts):
    n = len(fitness)
    best = 0.0
    for mask in range(1 << n):
        members = [i for i in range(n) if mask >> i & 1]
        if any((mask >> i & 1) and (mask >> j & 1) for i, j in conflicts):
            continue
        best = max(best, float(np.sum(np.maximum(fitness[members], 0.0))) if members else 0.0)
    return best


def _random_graph(rng, n, density):
    pairs = np.array(list(itertools.combinations(range(n), 2)), dtype=np.int64)
    return pairs[rng.random(len(pairs)) < density]


# --- conflicts -----------------------------------------------------------------------------------


def test_same_stone_conflicts_wherever_the_poses_are(boxes):
    poses = np.array([_pose(0.0), _pose(5.0), _pose(10.0)])
    conflicts = candidate_conflicts(boxes, np.array([0, 0, 1]), poses)
    assert conflicts.tolist() == [[0, 1]]
    result = select_subset(np.array([0.9, 0.8, 0.5]), conflicts)
    assert result.chosen.tolist() == [0, 2]


def test_overlapping_boxes_conflict_and_separated_or_touching_ones_do_not(boxes):
    poses = np.array([
        _pose(0.0), _pose(0.4),              # 20 cm overlap along x
        _pose(3.0), _pose(3.0, 0.505),       # side by side, 5 mm apart
        _pose(6.0), _pose(6.0, z=0.45),      # stacked, touching
        _pose(9.0), _pose(9.35, yaw_deg=45.0),  # rotated corner pushed into the other's face
    ])
    conflicts = candidate_conflicts(boxes, np.array([0, 1, 0, 1, 0, 1, 0, 1]), poses)
    # Same stone pairs come back too; keep the geometric ones (different stones) only.
    geometric = [p for p in conflicts.tolist() if p[0] % 2 != p[1] % 2]
    assert geometric == [[0, 1], [6, 7]]


def test_crossing_bars_conflict_although_no_vertex_is_inside(boxes):
    # A plus sign: neither bar has a corner inside the other; the surface probes catch it.
    poses = np.array([_pose(0.0, z=0.1), _pose(0.0, z=0.1, yaw_deg=90.0)])
    assert candidate_conflicts(boxes, np.array([2, 3]), poses).tolist() == [[0, 1]]


def test_overlapping_meshes_are_never_both_chosen_separated_ones_are(boxes):
    poses = np.array([_pose(0.0), _pose(0.4), _pose(3.0), _pose(4.1)])  # bars 1 m long, 10 cm apart
    index = np.array([0, 1, 2, 3])
    conflicts = candidate_conflicts(boxes, index, poses)
    assert conflicts.tolist() == [[0, 1]]
    result = select_subset(np.array([0.6, 0.7, 0.5, 0.5]), conflicts)
    assert result.chosen.tolist() == [1, 2, 3]
    assert result.method == "milp" and result.gap == 0.0 and result.optimal


def test_conflicts_match_a_pairwise_loop_on_random_poses(boxes):
    rng = np.random.default_rng(4)
    n = 40
    index = rng.integers(0, 4, n)
    poses = np.array([_pose(*rng.uniform(0.0, 3.0, 2), z=0.15, yaw_deg=rng.uniform(0, 360)) for _ in range(n)])
    fast = candidate_conflicts(boxes, index, poses)
    slow = []
    for i, j in itertools.combinations(range(n), 2):
        if index[i] == index[j] or len(candidate_conflicts(boxes, index[[i, j]], poses[[i, j]])):
            slow.append([i, j])
    assert fast.tolist() == slow
    assert fast.dtype == np.int64 and np.all(fast[:, 0] < fast[:, 1])


def test_conflicts_by_probe_clusters_are_those_of_every_probe(boxes, monkeypatch):
    """The cluster certificate (a cluster's centre far enough outside b's field) skips lookups,
    never a hit: on crowded random poses, turned about every axis, and on pairs set face to face
    with overlaps around the tolerance, the conflicts are those of probing every point."""
    from drystone.planning import subset

    rng = np.random.default_rng(6)
    n = 50
    index = rng.integers(0, 4, n)
    poses = [make_transform(rotation_about_axis(rng.normal(size=3), rng.uniform(0, np.pi)), rng.uniform(0.0, 1.6, 3))
             for _ in range(n)]
    tolerance = SubsetConfig().intersection_tolerance_m
    for k in range(20):  # box a beside box b along x, overlapping by -2 to 2 tolerances
        overlap = rng.uniform(-2.0, 2.0) * tolerance
        poses += [_pose(5.0, 2.0 * k), _pose(5.6 - overlap, 2.0 * k)]
        index = np.r_[index, 0, 1]
    poses = np.array(poses)
    probes = {s: subset._probe_points(boxes[s], SubsetConfig()) for s in range(4)}
    assert min(len(p) for p in probes.values()) >= subset._CLUSTERED_PROBES  # the clusters are used
    clustered = candidate_conflicts(boxes, index, poses)
    monkeypatch.setattr(subset, "_CLUSTERED_PROBES", 10**9)
    every = candidate_conflicts(boxes, index, poses)
    assert len(every) > 100 and np.array_equal(clustered, every)
    face_to_face = {(n + 2 * k, n + 2 * k + 1) for k in range(20)}
    assert 0 < len(face_to_face & set(map(tuple, every.tolist()))) < 20


def test_compiled_field_lookup_is_the_distance_fields_own(boxes):
    """The intersection kernel looks stone fields up itself: inside the grid, outside it (the
    border value plus the distance to the grid box) and on its last nodes, the values are those
    of DistanceField.sample (to rounding)."""
    from drystone.planning import subset

    stones = [boxes[0], boxes[2]]
    probes = {s: subset._probe_points(stone, SubsetConfig()) for s, stone in enumerate(stones)}
    bounds = {s: np.array([p.min(axis=0), p.max(axis=0)]) for s, p in probes.items()}
    tables = subset._ProbeTables.of(stones, probes, bounds, 0.01)
    rng = np.random.default_rng(3)
    for s, stone in enumerate(stones):
        field_ = stone.distance_field
        points = np.concatenate([rng.uniform(field_.origin - 0.5, field_.upper + 0.5, (500, 3)), field_.box_corners])
        expected = field_.sample(points)[0]
        got = [subset._field_value(*p, s, tables.values, tables.value_start, tables.shape, tables.origin, tables.upper,
                                   tables.spacing) for p in points]
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)  # rounding only
        assert np.any(expected < 0) and np.any(expected > 0.3)


def test_conflicts_split_over_workers_are_the_same(boxes, monkeypatch):
    from drystone.planning import subset

    rng = np.random.default_rng(5)
    n = 60
    index = rng.integers(0, 4, n)
    poses = np.array([_pose(*rng.uniform(0.0, 2.0, 2), z=0.15, yaw_deg=rng.uniform(0, 360)) for _ in range(n)])
    alone = candidate_conflicts(boxes, index, poses)
    monkeypatch.setattr(subset, "_PARALLEL_PAIRS", 1)
    split = candidate_conflicts(boxes, index, poses, executor=LocalExecutor(2))
    assert len(alone) > 100 and np.array_equal(alone, split)


def test_conflict_input_is_checked(boxes):
    with pytest.raises(InputError, match="T_world_stone must be"):
        candidate_conflicts(boxes, np.array([0, 1]), np.eye(4)[None])
    with pytest.raises(InputError, match=r"stone_index must lie in \[0, 4\)"):
        candidate_conflicts(boxes, np.array([0, 7]), np.array([_pose(0.0), _pose(1.0)]))
    skewed = _pose(0.0)
    skewed[0, 0] = 2.0
    with pytest.raises(InputError, match="orthonormal"):
        candidate_conflicts(boxes, np.array([0, 1]), np.array([_pose(1.0), skewed]))


# --- fitness -------------------------------------------------------------------------------------


def test_fitness_prefers_fit_probability_contacts_and_low_places():
    base = {"rmse_m": [0.02, 0.02], "probability": [0.8, 0.8], "contacts": [10, 10], "height_m": [0.5, 0.5]}
    for name, better, worse in (("rmse_m", 0.01, 0.05), ("probability", 0.9, 0.4), ("contacts", 20, 3),
                                ("height_m", 0.2, 0.8)):
        values = {k: np.array(v, dtype=float) for k, v in base.items()}
        values[name] = np.array([better, worse], dtype=float)
        v = candidate_fitness(**values)
        assert v[0] > v[1], name
    v = candidate_fitness(np.array([0.0, np.inf]), np.ones(2), np.array([1000, 0]), np.array([0.0, 10.0]))
    assert v[0] == pytest.approx(1.0, abs=1e-6) and v[1] == pytest.approx(0.3, abs=1e-3)  # only the probability
    assert np.all((v >= 0) & (v <= 1))


def test_volume_term_scales_by_the_volume_share_and_fills_with_the_large_stone():
    rmse, probability, contacts, height = np.full(3, 0.02), np.full(3, 0.9), np.full(3, 10.0), np.zeros(3)
    quality = candidate_fitness(rmse, probability, contacts, height)
    volumes = np.array([0.4, 0.1, 0.1])  # one large stone, or the two small ones that take its place
    v = candidate_fitness(rmse, probability, contacts, height, volumes, config=SubsetConfig(volume_exponent=1.0))
    np.testing.assert_allclose(v, quality * volumes / 0.4)
    flat = candidate_fitness(rmse, probability, contacts, height, volumes)  # the default: no size term
    np.testing.assert_allclose(flat, quality)
    conflicts = np.array([[0, 1], [0, 2]])  # the large one overlaps both small ones
    assert select_subset(v, conflicts).chosen.tolist() == [0]
    assert select_subset(flat, conflicts).chosen.tolist() == [1, 2]


def test_fitness_input_is_checked():
    ones = np.ones(3)
    with pytest.raises(InputError, match="probability must be"):
        candidate_fitness(ones, np.ones(2), ones, ones)
    with pytest.raises(InputError, match="rmse_m must be"):
        candidate_fitness(np.array([0.1, np.nan, 0.1]), ones, ones, ones)
    with pytest.raises(InputError, match=r"probability must be finite and in \[0, 1\]"):
        candidate_fitness(ones, np.array([0.5, 1.5, 0.5]), ones, ones)
    with pytest.raises(InputError, match="volume_m3 must be finite and > 0"):
        candidate_fitness(ones, ones, ones, ones, np.array([0.1, 0.0, 0.1]))
    with pytest.raises(InputError, match="volume_m3 must be"):
        candidate_fitness(ones, ones, ones, ones, np.ones(2))
    with pytest.raises(InputError, match="must be finite and > 0"):
        SubsetConfig(rmse_scale_m=0.0)
    with pytest.raises(InputError, match="volume_exponent"):
        SubsetConfig(volume_exponent=-1.0)


# --- selection -----------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(30))
def test_exact_answer_equals_brute_force_and_heuristic_is_feasible_and_no_better(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(8, 13))
    conflicts = _random_graph(rng, n, density=rng.uniform(0.15, 0.6))
    fitness = rng.uniform(0.0, 1.0, n)
    optimum = _brute_force(fitness, conflicts)

    exact = select_subset(fitness, conflicts)
    assert exact.method == "milp" and exact.optimal and exact.gap == 0.0
    assert exact.total_fitness == pytest.approx(optimum, rel=1e-6)
    assert _is_independent(exact.chosen, conflicts)
    assert exact.chosen.dtype == np.int64 and np.all(np.diff(exact.chosen) > 0)

    heuristic = select_subset(fitness, conflicts, config=SubsetConfig(max_exact_candidates=0))
    assert heuristic.method == "greedy" and not heuristic.optimal
    assert _is_independent(heuristic.chosen, conflicts)
    assert heuristic.total_fitness <= optimum + 1e-9
    assert heuristic.upper_bound >= optimum - 1e-9  # the LP bound is a bound
    assert heuristic.gap == pytest.approx((heuristic.upper_bound - heuristic.total_fitness) / heuristic.upper_bound)


def test_heuristic_on_a_large_instance_is_feasible_and_close():
    rng = np.random.default_rng(7)
    n = 500
    points = rng.uniform(0.0, 1.0, (n, 2))
    # A geometric graph like the planner's: nearby candidates conflict (about 2000 edges).
    from scipy.spatial import cKDTree

    conflicts = cKDTree(points).query_pairs(0.071, output_type="ndarray")
    fitness = rng.uniform(0.2, 1.0, n)
    exact = select_subset(fitness, conflicts)
    heuristic = select_subset(fitness, conflicts, config=SubsetConfig(max_exact_candidates=0))
    assert 1500 <= len(conflicts) <= 2500
    assert _is_independent(exact.chosen, conflicts) and _is_independent(heuristic.chosen, conflicts)
    assert heuristic.total_fitness <= exact.total_fitness + 1e-9
    assert heuristic.total_fitness >= 0.95 * exact.total_fitness
    assert heuristic.gap >= (exact.total_fitness - heuristic.total_fitness) / heuristic.upper_bound - 1e-9


@pytest.mark.parametrize("seed", range(6))
def test_clique_cover_covers_every_conflict_with_true_cliques_either_way(seed):
    # The planner's graphs: every pair of one stone's candidates, plus overlaps of nearby ones.
    from scipy.spatial import cKDTree

    from drystone.planning.subset import _check_conflicts, _clique_cover, _clique_cover_sets

    rng = np.random.default_rng(seed)
    stones = rng.integers(0, 6, 150)
    same = np.argwhere(np.triu(stones[:, None] == stones[None, :], k=1))
    overlaps = cKDTree(rng.uniform(0.0, 1.0, (150, 2))).query_pairs(rng.uniform(0.05, 0.3), output_type="ndarray")
    edges = _check_conflicts(np.concatenate([same, overlaps]), 150)
    cliques = _clique_cover(edges, 150)
    adjacent = np.zeros((150, 150), dtype=bool)
    adjacent[edges[:, 0], edges[:, 1]] = adjacent[edges[:, 1], edges[:, 0]] = True
    covered = np.zeros_like(adjacent)
    for clique in cliques:
        block = adjacent[np.ix_(clique, clique)]
        assert block.sum() == len(clique) * (len(clique) - 1)  # every pair of a clique conflicts
        covered[np.ix_(clique, clique)] = True
    assert np.all(covered[adjacent])
    slow = _clique_cover_sets(edges, 150)  # the path for graphs too large for dense rows
    assert len(slow) == len(cliques) and all(np.array_equal(a, b) for a, b in zip(slow, cliques))


def test_a_conflict_graph_solved_again_with_other_fitness_gives_the_arrays_answer():
    rng = np.random.default_rng(12)
    # The exact program on a graph it solves at once (a time-limited solve could stop at another
    # incumbent on a loaded machine), the heuristic on a larger one.
    for n, config in ((60, SubsetConfig()), (200, SubsetConfig(max_exact_candidates=0))):
        conflicts = _random_graph(rng, n, density=0.06 if n == 60 else 0.03)
        graph = ConflictGraph.from_conflicts(np.concatenate([conflicts, conflicts[:, ::-1]]), n)  # duplicates, either order
        assert np.array_equal(graph.edges, conflicts)
        for _ in range(3):
            fitness = rng.uniform(0.0, 1.0, n)
            again, fresh = select_subset(fitness, graph, config=config), select_subset(fitness, conflicts, config=config)
            assert np.array_equal(again.chosen, fresh.chosen) and again.method == fresh.method
            assert again.optimal == fresh.optimal == (n == 60)
    with pytest.raises(InputError, match="conflict graph has 200 candidates, the fitness 3"):
        select_subset(np.ones(3), graph)


def test_time_limited_milp_falls_back_and_stays_feasible():
    rng = np.random.default_rng(11)
    n = 300
    conflicts = _random_graph(rng, n, density=0.05)
    fitness = rng.uniform(0.0, 1.0, n)
    result = select_subset(fitness, conflicts, config=SubsetConfig(time_limit_s=0.001))
    assert _is_independent(result.chosen, conflicts)
    if not result.optimal:
        assert result.gap > 0.0 and result.upper_bound >= result.total_fitness


def test_no_conflicts_take_every_positive_candidate():
    result = select_subset(np.array([0.5, 0.0, -1.0, 0.2]), np.zeros((0, 2), dtype=np.int64))
    assert result.chosen.tolist() == [0, 3] and result.total_fitness == pytest.approx(0.7)
    empty = select_subset(np.zeros(0), np.zeros((0, 2)))
    assert empty.chosen.tolist() == [] and empty.total_fitness == 0.0


def test_selection_input_is_checked():
    with pytest.raises(InputError, match=r"fitness must be \(N,\)"):
        select_subset(np.ones((3, 2)), np.zeros((0, 2)))
    with pytest.raises(InputError, match="fitness must be finite, got nan at index 1"):
        select_subset(np.array([0.5, np.nan]), np.zeros((0, 2)))
    with pytest.raises(InputError, match=r"conflicts must be \(E, 2\)"):
        select_subset(np.ones(3), np.array([[0, 1, 2]]))
    with pytest.raises(InputError, match=r"conflicts must index candidates in \[0, 3\), got \[0, 5\]"):
        select_subset(np.ones(3), np.array([[0, 5]]))
    with pytest.raises(InputError, match="integer candidate indices"):
        select_subset(np.ones(3), np.array([[0.5, 1.0]]))
