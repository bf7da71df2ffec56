"""The construction loop: it builds, and a run killed mid-iteration resumes with nothing lost or duplicated."""

import dataclasses
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from drystone.construction.loop import BuildConfig, resume_build
from drystone.twin.database import Inventory

TINY = dict(site_stones=10, inventory_min=5, inventory_max=6, stone_size_range_m=(0.3, 0.5), planner_seeds=400,
            planner_top=80, planner_passes=1, simulated_scan=False, grasp_planning=False, max_iterations=2)

CHILD = textwrap.dedent("""
    import sys
    from drystone.construction.loop import BuildConfig, build_wall
    from drystone.planning.physics_check import ConvexPartsCache
    from drystone.planning.wall import example_design
    from drystone.twin.database import Inventory
    config = BuildConfig(**{config!r})
    with Inventory(sys.argv[1]) as database:
        build_wall(example_design("demo"), database=database, config=config, parts=ConvexPartsCache(sys.argv[2]), workers=1)
""")


def _check_consistent(database: Inventory, build_id: int) -> None:
    records = database.placements(build_id)
    assert [r.step for r in records] == list(range(len(records)))
    in_wall = [r.stone_id for r in records if r.status in ("placed", "refined")]
    assert len(in_wall) == len(set(in_wall)), "a stone is in the wall twice"
    statuses = {row["id"]: row["status"] for row in database.list()}
    build_stones = sorted(s for s in statuses if s.startswith(f"b{build_id}-"))
    events = database.events(build_id)
    not_picked = [f"b{build_id}-{e.detail['site_index']:03d}" for e in events if e.kind == "not picked"]
    assert sorted(build_stones + not_picked) == [f"b{build_id}-{i:03d}" for i in range(len(build_stones) + len(not_picked))], \
        "site stones skipped or repeated"
    for stone_id in build_stones:
        assert (statuses[stone_id] == "placed") == (stone_id in in_wall), stone_id
    placed_steps = [e.step for e in events if e.kind == "placement"]
    assert len(placed_steps) == len(set(placed_steps)), "a placement was executed twice"
    assert set(placed_steps) == {r.step for r in records if r.T_executed is not None}
    stored = [e.stone_id for e in events if e.kind == "inventory"]
    assert sorted(stored) == build_stones, "a stone was stored twice or without its record"
    for record in records:
        if record.status in ("placed", "refined"):
            assert record.T_settled is not None and record.T_executed is not None


def test_a_killed_build_resumes_from_its_last_step(tmp_path):
    db, parts = tmp_path / "twin.db", tmp_path / "parts"
    child = subprocess.Popen([sys.executable, "-c", CHILD.format(config=TINY), str(db), str(parts)],
                             env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.monotonic() + 400
    killed_at = None
    try:
        while time.monotonic() < deadline and child.poll() is None:
            time.sleep(0.2)
            if not db.exists():
                continue
            try:
                with Inventory(db, create=False) as database:
                    done = [r for r in database.placements(1) if r.status != "planned"]
            except Exception:
                continue
            if len(done) >= 2:
                child.send_signal(signal.SIGKILL)
                killed_at = len(done)
                break
    finally:
        if child.poll() is None:
            child.kill()
        child.wait()
    assert killed_at is not None, "the build placed fewer than 2 stones before the deadline"

    with Inventory(db) as database:
        assert database.build(1)["status"] == "running"
        _check_consistent(database, 1)
        before = database.placements(1)
        from drystone.planning.physics_check import ConvexPartsCache

        outcome = resume_build(database, parts=ConvexPartsCache(parts), workers=1)
        _check_consistent(database, 1)
        after = database.placements(1)
        assert any(e.kind == "resume" for e in database.events(1))
        # after the resumed run's placements the whole wall settled (`_Loop.settle_wall`)
        assert any(e.kind == "wall settled" for e in database.events(1))
        # Nothing committed before the kill changed, except what later settling legitimately moved.
        for old, new in zip(before, after):
            assert (old.stone_id, old.iteration) == (new.stone_id, new.iteration)
            np.testing.assert_array_equal(old.T_planned, new.T_planned)
        assert len(after) > len(before) or outcome.status != "running"
        assert outcome.placed >= 1


def test_build_config_round_trips_and_refuses_unknown_settings():
    config = BuildConfig(**TINY)
    assert BuildConfig.from_dict(config.to_dict()) == config
    with pytest.raises(Exception, match="unknown build settings"):
        BuildConfig.from_dict({**config.to_dict(), "colour": "red"})
    with pytest.raises(Exception, match="whole_wall_settle_time_s"):
        BuildConfig(**TINY, whole_wall_settle_time_s=0.0)


def test_core_seeding_reaches_the_planner_and_builds_stored_before_it_resume_without_it():
    assert BuildConfig(core_seeds=True).planner().rim.core_frames
    assert not BuildConfig().planner().rim.core_frames
    stored_before = {k: v for k, v in BuildConfig(core_seeds=True).to_dict().items() if k != "core_seeds"}
    assert BuildConfig.from_dict(stored_before).core_seeds is False  # it resumes as it began


def _wall_of(database: Inventory, placed: list, config: BuildConfig) -> int:
    """A demo build whose wall holds ``placed`` = [(stone, T_world_stone)], at rest as given."""
    from drystone.planning.scene import Scene
    from drystone.planning.wall import example_design, wall_design_toml
    from drystone.twin.records import PlacementRecord

    ground = Scene.flat_ground((-1.0, -1.5), (3.0, 1.5))
    build_id = database.start_build(name="demo", wall_design_toml=wall_design_toml(example_design("demo")),
                                    config=config.to_dict(), ground_vertices=ground.ground_vertices,
                                    ground_faces=ground.ground_faces)
    records = [PlacementRecord(step=k, iteration=0, stone_id=stone.id, status="refined", T_planned=T, T_executed=T,
                               T_settled=T, T_refined=T) for k, (stone, T) in enumerate(placed)]
    database.commit_step(build_id, new_stones=[(stone, "test") for stone, _ in placed], placements=records,
                         statuses=[(stone.id, "placed", "test") for stone, _ in placed], state={})
    return build_id


def _at(x: float, z: float) -> np.ndarray:
    """A pose translated to (x, 0, z)."""
    T = np.eye(4)
    T[:3, 3] = (x, 0.0, z)
    return T


def test_take_out_sets_aside_a_stone_nothing_rests_on(tmp_path, make_stone):
    """Stuck with the top short of the design, the supervisor takes out the small stone lying on
    the big one, never the big one it rests on (without it the small one falls 20 cm)."""
    from drystone.construction.loop import _Loop
    from drystone.planning.physics_check import ConvexPartsCache

    big = make_stone("b1-000", extents_m=(1.2, 0.6, 0.2))
    small = make_stone("b1-001", extents_m=(0.3, 0.25, 0.2))
    config = BuildConfig(**{**TINY, "simulated_scan": False})
    with Inventory(f"sqlite:///{tmp_path / 'd.db'}") as database:
        build_id = _wall_of(database, [(big, _at(1.0, 0.1)), (small, _at(1.0, 0.3))], config)
        loop = _Loop(database, build_id, parts=ConvexPartsCache(tmp_path / "convex"), workers=1, progress=None)
        assert loop.take_out_beside_unreached_top()
        statuses = {row["id"]: row["status"] for row in database.list()}
        assert statuses == {"b1-000": "placed", "b1-001": "removed"}
        assert [r.stone_id for r in loop.in_wall()] == ["b1-000"]
        removed = [e for e in database.events(build_id) if e.kind == "removed"]
        assert [e.stone_id for e in removed] == ["b1-001"] and removed[0].detail["retired"]
        # the big stone bears nothing now: it may go too, but no more than max_take_outs in all
        loop.config = dataclasses.replace(loop.config, max_take_outs=1)
        assert not loop.take_out_beside_unreached_top()
        assert [r.status for r in database.placements(build_id)] == ["refined", "removed"]


def test_where_a_released_stone_fell_the_planner_confirms_its_next_placements(tmp_path, make_stone, monkeypatch):
    """A stone released 1.5 m above the ground falls; the supervisor takes it out, and the next
    planner call asks the robustness check to confirm placements near where it was planned
    (RobustnessConfig.confirm_at: that centroid), not elsewhere."""
    import drystone.construction.loop as loop_module
    from drystone.construction.loop import _Loop
    from drystone.planning.physics_check import ConvexPartsCache
    from drystone.twin.records import PlacementRecord

    big = make_stone("b1-000", extents_m=(1.2, 0.6, 0.2))
    small = make_stone("b1-001", extents_m=(0.3, 0.25, 0.2))
    on_ground = np.eye(4)
    on_ground[:3, 3] = (1.0, 0.0, 0.1)
    config = BuildConfig(**{**TINY, "simulated_scan": False})
    with Inventory(f"sqlite:///{tmp_path / 'd.db'}") as database:
        build_id = _wall_of(database, [(big, on_ground)], config)
        database.commit_step(build_id, new_stones=[(small, "test")], placements=[], statuses=[], state={})
        loop = _Loop(database, build_id, parts=ConvexPartsCache(tmp_path / "convex"), workers=1, progress=None)
        assert loop.fall_spots() == ()
        high = np.eye(4)
        high[:3, 3] = (2.2, 0.0, 1.5)
        record = PlacementRecord(step=1, iteration=0, stone_id=small.id, status="planned", T_planned=high,
                                 n_place=np.array([0.0, 0.0, 1.0]))
        loop.records[1] = record
        loop.execute(record)
        assert "fell" in [e.kind for e in database.events(build_id) if e.stone_id == small.id]
        assert loop.fall_spots() == ((2.2, 0.0, 1.5),)
        seen = []
        monkeypatch.setattr(loop_module, "plan", lambda scene, wall, inventory, *, config, **_: seen.append(config) or
                            (_ for _ in ()).throw(RuntimeError("planned")))
        with pytest.raises(RuntimeError, match="planned"):
            loop.plan(loop.inventory())
        assert seen[0].robustness.confirm_at == ((2.2, 0.0, 1.5),)


def test_the_whole_wall_settles_after_an_iteration_under_the_supervisor(tmp_path, make_stone):
    """After an iteration's placements every wall stone is free: a block left 0.5 m in the air (what
    held it up was taken out) falls 0.5 m and is taken out; one 8 cm above the big block drops onto
    it and is mapped and refined again; the big block on the ground stays where it is. Run once per
    step: a second call does nothing."""
    from drystone.construction.loop import _Loop
    from drystone.planning.physics_check import ConvexPartsCache

    big = make_stone("b1-000", extents_m=(1.2, 0.6, 0.2))
    dropping = make_stone("b1-001", extents_m=(0.3, 0.25, 0.2))
    hovering = make_stone("b1-002", extents_m=(0.3, 0.25, 0.2))
    config = BuildConfig(**TINY)
    with Inventory(f"sqlite:///{tmp_path / 'd.db'}") as database:
        build_id = _wall_of(database, [(big, _at(1.0, 0.1)), (dropping, _at(0.8, 0.38)), (hovering, _at(2.4, 0.6))], config)
        loop = _Loop(database, build_id, parts=ConvexPartsCache(tmp_path / "convex"), workers=1, progress=None)
        assert loop.settle_wall()
        records = {r.stone_id: r for r in database.placements(build_id)}
        assert records["b1-002"].status == "removed"
        assert records["b1-002"].T_settled[2, 3] < 0.15  # it lies on the ground now
        assert {row["id"]: row["status"] for row in database.list()}["b1-002"] == "in_inventory"
        np.testing.assert_allclose(records["b1-000"].T_settled[:3, 3], (1.0, 0.0, 0.1), atol=0.01)
        assert records["b1-001"].status == "refined"
        assert records["b1-001"].T_settled[2, 3] == pytest.approx(0.3, abs=0.01)  # on the big block's top
        assert abs(records["b1-001"].T_refined[2, 3] - records["b1-001"].T_settled[2, 3]) < 0.03
        settled = [e for e in database.events(build_id) if e.kind == "wall settled"]
        assert len(settled) == 1 and settled[0].detail["fell"] == ["b1-002"] and settled[0].detail["disturbed"] == ["b1-001"]
        assert settled[0].step == 2  # the iteration's last step, not the next placement's
        assert settled[0].detail["rested"] and settled[0].detail["simulated_s"] <= config.whole_wall_settle_time_s
        assert [e.stone_id for e in database.events(build_id) if e.kind == "fell"] == ["b1-002"]
        assert not loop.settle_wall()
        # a new loop (a resumed run) knows it ran after the last placement
        assert not _Loop(database, build_id, parts=ConvexPartsCache(tmp_path / "convex"), workers=1, progress=None).settle_wall()


def test_the_whole_wall_is_not_settled_when_that_is_turned_off(tmp_path, make_stone):
    from drystone.construction.loop import _Loop
    from drystone.planning.physics_check import ConvexPartsCache

    T = np.eye(4)
    T[:3, 3] = (1.0, 0.0, 0.6)  # in the air: it would fall
    config = BuildConfig(**{**TINY, "settle_whole_wall": False})
    with Inventory(f"sqlite:///{tmp_path / 'd.db'}") as database:
        build_id = _wall_of(database, [(make_stone("b1-000", extents_m=(0.3, 0.25, 0.2)), T)], config)
        loop = _Loop(database, build_id, parts=ConvexPartsCache(tmp_path / "convex"), workers=1, progress=None)
        assert not loop.settle_wall()
        assert [r.status for r in database.placements(build_id)] == ["refined"]


@pytest.mark.parametrize("grasp_planning, graspable_plans", [(True, True), (True, False), (False, True)])
def test_the_planner_asks_the_loops_gripper_for_a_grasp_at_each_target(tmp_path, make_stone, monkeypatch,
                                                                       grasp_planning, graspable_plans):
    """With grasp planning (and BuildConfig.graspable_plans) the planner is given the loop's own
    grasp check on the twin's wall: a stone beside the big block can be lowered in from above,
    not pushed in sideways through the block. Without either, it is given none."""
    import drystone.construction.loop as loop_module
    from drystone.construction.loop import _Loop
    from drystone.planning.physics_check import ConvexPartsCache

    big = make_stone("b1-000", extents_m=(1.2, 0.6, 0.2))
    small = make_stone("b1-001", extents_m=(0.3, 0.25, 0.2))
    config = BuildConfig(**{**TINY, "grasp_planning": grasp_planning, "graspable_plans": graspable_plans})
    with Inventory(f"sqlite:///{tmp_path / 'd.db'}") as database:
        build_id = _wall_of(database, [(big, _at(1.0, 0.1))], config)
        database.commit_step(build_id, new_stones=[(small, "test")], placements=[], statuses=[], state={})
        loop = _Loop(database, build_id, parts=ConvexPartsCache(tmp_path / "convex"), workers=1, progress=None)
        given = []
        monkeypatch.setattr(loop_module, "plan", lambda scene, wall, inventory, *, graspable, **_: given.append(graspable) or
                            (_ for _ in ()).throw(RuntimeError("planned")))
        with pytest.raises(RuntimeError, match="planned"):
            loop.plan(loop.inventory())
    if not (grasp_planning and graspable_plans):
        assert given == [None]
        return
    beside = _at(0.0, 0.1)  # 0.25 m from the big block, on the ground as it is
    assert given[0](small, beside, np.array([0.0, 0.0, 1.0]))
    assert not given[0](small, beside, np.array([1.0, 0.0, 0.0]))  # it would come in through the block


@pytest.mark.parametrize("pick_batch, inventory_max, batches", [
    (2, 6, [[0, 1], [2, 3], [4, 5], [6, 7], [8, 9]]),  # short by one after each failed pick: two at once
    (1, 6, [[i] for i in range(10)]),
    (2, 1, [[i] for i in range(10)]),  # no room for a second stone
])
def test_a_top_up_picks_at_least_a_batch_where_the_inventory_has_room(tmp_path, monkeypatch, pick_batch, inventory_max,
                                                                     batches):
    """BuildConfig.pick_batch: a top-up one stone short still picks two at once (both workers
    busy), within inventory_max; every pick here fails, so it goes on until the site is empty."""
    import drystone.construction.loop as loop_module
    from drystone.construction.loop import _Loop
    from drystone.planning.physics_check import ConvexPartsCache

    config = BuildConfig(**{**TINY, "inventory_min": 1, "inventory_max": inventory_max, "pick_batch": pick_batch})
    asked = []

    def store_stones(jobs, *, on_not_picked, **_):
        asked.append([index for index, _, _ in jobs])
        for index, _, _ in jobs:
            on_not_picked(index, {"reason": "no valid grasp on the segment"})

    monkeypatch.setattr(loop_module, "store_stones", store_stones)
    with Inventory(f"sqlite:///{tmp_path / 'd.db'}") as database:
        build_id = _wall_of(database, [], config)
        loop = _Loop(database, build_id, parts=ConvexPartsCache(tmp_path / "convex"), workers=1, progress=None)
        loop.site_stones = lambda first, last: [(index, None) for index in range(first, last)]  # not generated: not picked
        loop.top_up(1)
        assert asked == batches and loop.site_left() == 0
        assert sorted(e.detail["site_index"] for e in database.events(build_id) if e.kind == "not picked") == list(range(10))
