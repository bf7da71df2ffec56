"""One planner iteration end to end, on boxes (convex: no coacd) beside an empty low wall."""

import numpy as np
import pytest
import trimesh

from drystone.geometry.transforms import transform_points
from drystone.planning.executor import LocalExecutor
from drystone.planning.planner import REJECTIONS, STAGES, PlannerConfig, plan
from drystone.planning.scene import Scene
from drystone.planning.seeding import SeedingConfig
from drystone.planning.subset import candidate_conflicts
from drystone.planning.wall import WallDesign, wall_from_design
from drystone.stones.digitize import stone_from_mesh


@pytest.fixture(scope="module")
def planned():
    wall = wall_from_design(WallDesign(name="low", path_xy_m=((0.0, 0.0), (4.0, 0.0)), height_m=1.0, mean_thickness_m=1.0,
                                       rake_deg=(0.0, 0.0)))
    scene = Scene.flat_ground((-2.0, -3.0), (6.0, 3.0))
    rng = np.random.default_rng(0)
    stones = []
    for i in range(6):
        mesh = trimesh.creation.box(extents=[rng.uniform(0.5, 0.8), rng.uniform(0.35, 0.5), rng.uniform(0.2, 0.3)])
        stones.append(stone_from_mesh(mesh.vertices, mesh.faces, stone_id=f"b{i}").stone)
    config = PlannerConfig(top=100, seeding=SeedingConfig(max_seeds=300))
    return stones, plan(scene, wall, stones, config=config, executor=LocalExecutor(1))


def test_the_planner_returns_compatible_placements_on_the_ground(planned):
    stones, result = planned
    assert result.ok and len(result.placements) >= 2
    ids = [p.stone_id for p in result.placements]
    assert len(set(ids)) == len(ids)  # a stone is placed once
    by_id = {s.id: s for s in stones}
    chosen = [by_id[i] for i in ids]
    poses = np.array([p.T_world_stone for p in result.placements])
    assert len(candidate_conflicts(chosen, np.arange(len(chosen)), poses)) == 0  # no two intersect
    for stone, T, placement in zip(chosen, poses, result.placements):
        assert transform_points(T, stone.vertices)[:, 2].min() > -0.01  # not in the ground
        assert np.linalg.norm(placement.n_place) == pytest.approx(1.0) and placement.n_place[2] > 0
    fitness = [p.fitness for p in result.placements]
    assert fitness == sorted(fitness, reverse=True)


def test_every_seed_keeps_the_reason_it_was_rejected(planned):
    _, result = planned
    assert len(result.rejection) == result.counts["seeds"] == len(result.seed_poses)
    assert len(result.rejected("chosen")) == len(result.placements) == result.counts["chosen"]
    assert len(result.rejected("not in top n_top")) == result.counts["seeds"] - result.counts["physics-checked"]
    assert len(result.rejected("physics")) + len(result.rejected("penetrating")) == \
        result.counts["physics-checked"] - result.counts["survived"]
    assert set(result.timings_s) == set(STAGES) and result.subset_method in ("milp", "greedy")
    assert set(np.unique(result.rejection)) <= set(range(len(REJECTIONS)))


def test_placements_serialise_with_a_quaternion_of_their_rotation(planned):
    _, result = planned
    record = result.placements[0].to_dict()
    w, x, y, z = record["quaternion_wxyz"]
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    np.testing.assert_allclose(R, np.array(record["T_world_stone"])[:3, :3], atol=1e-9)
    assert record["position_m"] == record["T_world_stone"][0][3:] + record["T_world_stone"][1][3:] + record["T_world_stone"][2][3:]


def test_fragile_chosen_placements_are_rejected_and_the_subset_solved_again(planned, monkeypatch):
    """The robustness check (PlannerConfig.robustness): a placement that fails its releases is
    excluded, the subset is solved again without it, and its seed keeps the reason "fragile"."""
    import drystone.planning.planner as planner

    stones, plain = planned
    wall = wall_from_design(WallDesign(name="low", path_xy_m=((0.0, 0.0), (4.0, 0.0)), height_m=1.0, mean_thickness_m=1.0,
                                       rake_deg=(0.0, 0.0)))
    scene = Scene.flat_ground((-2.0, -3.0), (6.0, 3.0))
    fragile_stone = plain.placements[0].stone_id  # the fittest choice of the unmodified run
    index = [s.id for s in stones].index(fragile_stone)
    checked = []

    def release_check(world, scene, inventory, stone_index, T_world_stone, parts, *, rng, config, executor):
        checked.append(len(stone_index))
        return np.where(np.asarray(stone_index) == index, config.releases, 0)  # every release of that stone falls

    monkeypatch.setattr(planner, "release_check", release_check)
    result = plan(scene, wall, stones, config=PlannerConfig(top=100, seeding=SeedingConfig(max_seeds=300)),
                  executor=LocalExecutor(1))
    assert result.ok and fragile_stone not in [p.stone_id for p in result.placements]
    fragile = result.rejected("fragile")
    assert len(fragile) == result.counts["fragile"] >= 1
    assert np.all(result.seed_stone[fragile] == index)
    assert len(checked) >= 2  # checked, found fragile, solved again, checked the new choice
    assert result.counts["release-checked"] == sum(checked)


def test_the_robust_placements_of_boxes_on_the_ground_all_pass_the_check(planned):
    _, result = planned
    assert result.counts["fragile"] == 0 and result.counts["release-checked"] >= result.counts["chosen"]


def test_after_a_fragile_round_the_best_unchecked_survivors_are_checked_in_one_batch(planned, monkeypatch):
    """RobustnessConfig.pool: the second round checks, with the new choice, the best unchecked
    survivors up to the pool size, or all of them with None (the default); with pool 0 only the
    chosen placements are ever checked."""
    import drystone.planning.planner as planner
    from drystone.planning.physics_check import RobustnessConfig

    stones, plain = planned
    wall = wall_from_design(WallDesign(name="low", path_xy_m=((0.0, 0.0), (4.0, 0.0)), height_m=1.0, mean_thickness_m=1.0,
                                       rake_deg=(0.0, 0.0)))
    scene = Scene.flat_ground((-2.0, -3.0), (6.0, 3.0))
    index = [s.id for s in stones].index(plain.placements[0].stone_id)

    def run(pool):
        checked = []

        def release_check(world, scene, inventory, stone_index, T_world_stone, parts, *, rng, config, executor):
            checked.append(len(stone_index))
            return np.where(np.asarray(stone_index) == index, config.releases, 0)

        monkeypatch.setattr(planner, "release_check", release_check)
        config = PlannerConfig(top=100, seeding=SeedingConfig(max_seeds=300), robustness=RobustnessConfig(pool=pool))
        return plan(scene, wall, stones, config=config, executor=LocalExecutor(1)), checked

    pooled, checked = run(5)
    assert pooled.ok and len(checked) >= 2 and checked[0] == len(plain.placements)
    assert checked[1] == min(5, pooled.counts["placeable"] - checked[0]) > 1  # more than the one new choice
    every, checked_every = run(None)
    assert every.ok and checked_every[0] == checked[0]
    assert checked_every[1] == every.counts["placeable"] - checked_every[0] > checked[1]  # every unchecked survivor
    alone, checked_alone = run(0)
    assert sum(checked_alone) == alone.counts["release-checked"] < pooled.counts["release-checked"]


def test_placements_without_a_grasp_at_the_target_are_rejected_and_the_subset_solved_again(planned):
    """``graspable`` (stage 6): a chosen placement it turns down is excluded, the subset is solved
    again without it, its seed keeps the reason "no grasp", and every placement returned was
    accepted with the approach direction it is returned with."""
    stones, plain = planned
    wall = wall_from_design(WallDesign(name="low", path_xy_m=((0.0, 0.0), (4.0, 0.0)), height_m=1.0, mean_thickness_m=1.0,
                                       rake_deg=(0.0, 0.0)))
    scene = Scene.flat_ground((-2.0, -3.0), (6.0, 3.0))
    ungraspable = plain.placements[0].stone_id
    asked = []

    def graspable(stone, T_world_stone, n_place, others):
        asked.append((stone.id, T_world_stone, n_place, [other.id for other, _ in others]))
        return stone.id != ungraspable

    result = plan(scene, wall, stones, config=PlannerConfig(top=100, seeding=SeedingConfig(max_seeds=300)),
                  executor=LocalExecutor(1), graspable=graspable)
    assert result.ok and ungraspable not in [p.stone_id for p in result.placements]
    turned_down = result.rejected("no grasp")
    assert len(turned_down) == result.counts["no grasp"] == sum(stone_id == ungraspable for stone_id, *_ in asked) >= 1
    assert np.all(result.seed_stone[turned_down] == [s.id for s in stones].index(ungraspable))
    returned = {p.stone_id for p in result.placements}
    for placement in result.placements:
        # asked with the approach it comes back with, the others returned with it already in place
        assert any(stone_id == placement.stone_id and np.array_equal(T, placement.T_world_stone)
                   and np.array_equal(n, placement.n_place) and returned - {stone_id} <= set(others)
                   for stone_id, T, n, others in asked)
    assert result.timings_s["grasps"] > 0


def test_a_planner_whose_every_choice_has_no_grasp_says_so(planned):
    stones, _ = planned
    wall = wall_from_design(WallDesign(name="low", path_xy_m=((0.0, 0.0), (4.0, 0.0)), height_m=1.0, mean_thickness_m=1.0,
                                       rake_deg=(0.0, 0.0)))
    scene = Scene.flat_ground((-2.0, -3.0), (6.0, 3.0))
    config = PlannerConfig(top=100, seeding=SeedingConfig(max_seeds=300))
    result = plan(scene, wall, stones, config=config, executor=LocalExecutor(1), graspable=lambda *_: False)
    assert not result.ok and result.placements == () and "no grasp at the target" in result.reason
    assert result.counts["no grasp"] >= 1 and len(result.rejected("chosen")) == 0
