"""The physics check of registered candidates and the registration-plus-simulation sequence."""

import numpy as np
import pytest
import trimesh

from drystone.geometry.transforms import make_transform, rotation_about_axis
from drystone.planning.physics_check import (
    ConvexPartsCache,
    check_candidates,
    physics_world,
    register_and_check,
    stone_shares,
    top_per_stone,
)
from drystone.planning.registration import search_space
from drystone.planning.scene import Scene
from drystone.planning.wall import WallDesign, wall_from_design
from drystone.stones.digitize import stone_from_mesh


@pytest.fixture(scope="module")
def setting():
    wall = wall_from_design(WallDesign(name="box", path_xy_m=((0.0, 0.0), (4.0, 0.0)), height_m=2.0, mean_thickness_m=1.5,
                                       rake_deg=(0.0, 0.0)))
    scene = Scene.flat_ground((-2.0, -3.0), (6.0, 3.0))
    mesh = trimesh.creation.box(extents=[0.6, 0.5, 0.3])
    box = stone_from_mesh(mesh.vertices, mesh.faces, stone_id="box").stone
    parts = ConvexPartsCache()
    return dict(space=search_space(wall, scene), world=physics_world(scene, parts), parts=parts, stones=[box])


def _poses():
    return np.array([
        make_transform(np.eye(3), [2.0, 0.0, 0.15]),  # resting on the ground
        make_transform(np.eye(3), [2.0, 0.0, 0.45]),  # 30 cm up: falls
        make_transform(rotation_about_axis([1.0, 0.0, 0.0], np.radians(20.0)), [1.0, 0.0, 0.30]),  # tilted, hovering
    ])


def test_stone_shares_are_max_min_fair_and_fill_the_budget():
    """Water filling: the budget is used up to what the stones offer, no stone gets more than it
    offers, and a stone held below what it offers has at least any other's share less one."""
    rng = np.random.default_rng(0)
    assert list(stone_shares(np.array([10, 2, 50, 0, 7]), 20)) == [6, 2, 6, 0, 6]
    for _ in range(500):
        counts = rng.integers(0, 40, rng.integers(1, 9))
        top = int(rng.integers(1, 150))
        share = stone_shares(counts, top)
        assert share.sum() == min(top, counts.sum()) and np.all((share >= 0) & (share <= counts))
        held = share < counts
        if held.any():
            assert share[held].min() >= share.max() - 1


def test_the_top_per_stone_takes_each_stones_best_where_one_ranking_would_take_one_stone():
    """Stone 0's 10 candidates all rank before stone 1's 10: the global top 10 would be stone 0's
    alone; shared, each stone gets 5, its own best 5, in the ranking's order."""
    ranked = np.arange(20)[::-1]  # candidate 19 best
    stone_of = np.where(ranked >= 10, 0, 1)
    chosen = top_per_stone(ranked, stone_of, 10, 2)
    assert list(chosen) == [19, 18, 17, 16, 15, 9, 8, 7, 6, 5]
    assert list(top_per_stone(ranked, stone_of, 30, 2)) == list(ranked)


def test_a_resting_box_survives_and_a_hovering_one_does_not(setting):
    drops = check_candidates(setting["world"], setting["stones"], np.zeros(3, dtype=np.int64), _poses(), setting["parts"])
    assert [d.survived for d in drops] == [True, False, False]
    assert drops[1].translation_m >= 0.02


def test_drops_in_worker_processes_match_one_process(setting):
    poses = _poses()
    one = check_candidates(setting["world"], setting["stones"], np.zeros(3, dtype=np.int64), poses, setting["parts"])
    two = check_candidates(setting["world"], setting["stones"], np.zeros(3, dtype=np.int64), poses, setting["parts"], workers=2)
    assert [d.survived for d in one] == [d.survived for d in two]
    np.testing.assert_allclose([d.translation_m for d in one], [d.translation_m for d in two], atol=1e-9)


def test_ticr_then_physics_lands_hovering_boxes_that_then_survive(setting):
    """The sequence registers the hovering boxes down onto the ground (TICR), ranks by RMSE and
    drops the top ones: each now survives, whichever pass got it there."""
    seen = []
    checked = register_and_check(setting["stones"], np.zeros(3, dtype=np.int64), _poses(), setting["space"],
                                 setting["world"], setting["parts"], top=2, progress=lambda *a: seen.append(a[0]))
    assert len(checked) == 2 and len(set(checked.seed_index.tolist())) == 2
    assert checked.survived.all()
    assert "registration 1" in seen and "physics 1" in seen


def test_bad_sequence_options_are_refused(setting):
    with pytest.raises(ValueError, match="passes"):
        register_and_check(setting["stones"], np.zeros(1, dtype=np.int64), _poses()[:1], setting["space"],
                           setting["world"], setting["parts"], passes=3)


def test_convex_parts_made_on_workers_are_those_made_one_by_one(tmp_path):
    """`ConvexPartsCache.ensure` decomposes the missing stones on the executor's workers: the same
    parts as the cache made stone by stone, kept on disk, each stone once."""
    from drystone.planning.executor import LocalExecutor

    def l_shape(name, long):  # an L-shaped prism, 0.3 m thick: not convex
        outline = np.array([[0, 0], [long, 0], [long, 0.3], [0.3, 0.3], [0.3, 0.7], [0, 0.7]])  # counter-clockwise
        vertices = np.vstack([np.column_stack([outline, np.zeros(6)]), np.column_stack([outline, np.full(6, 0.3)])])
        cap = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 5], [3, 4, 5]])
        sides = [[i, (i + 1) % 6, 6 + (i + 1) % 6] for i in range(6)] + [[i, 6 + (i + 1) % 6, 6 + i] for i in range(6)]
        faces = np.vstack([cap[:, ::-1], cap + 6, sides])
        return stone_from_mesh(vertices, faces, stone_id=name).stone

    stones = [l_shape("l1", 0.9), l_shape("l2", 1.2), l_shape("l1", 0.9)]
    one_by_one = [ConvexPartsCache()(s) for s in stones[:2]]
    assert all(len(p) > 1 for p in one_by_one)  # not convex: coacd ran
    cache = ConvexPartsCache(tmp_path)
    cache.ensure(stones, LocalExecutor(2))
    assert len(list(tmp_path.glob("l*.npz"))) == 2
    for stone, expected in zip(stones[:2], one_by_one):
        got = ConvexPartsCache(tmp_path)(stone)  # read back from disk
        assert len(got) == len(expected) and all(np.array_equal(a, b) for a, b in zip(got, expected))
        assert cache(stone) is cache(stone)


def test_convex_parts_are_kept_on_disk_per_stone_and_mesh(setting, tmp_path):
    box = setting["stones"][0]
    first = ConvexPartsCache(tmp_path)(box)
    files = list(tmp_path.glob("box-*.npz"))
    assert len(files) == 1
    again = ConvexPartsCache(tmp_path)(box)  # a new process: read back, not recomputed
    assert len(again) == len(first) and all(np.array_equal(a, b) for a, b in zip(first, again))
    mesh = trimesh.creation.box(extents=[0.8, 0.5, 0.3])
    other = stone_from_mesh(mesh.vertices, mesh.faces, stone_id="box").stone  # same id, other mesh
    ConvexPartsCache(tmp_path)(other)
    assert len(list(tmp_path.glob("box-*.npz"))) == 2
