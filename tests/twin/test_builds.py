"""Builds in the twin: each step is all or nothing, and what is written reads back the same."""

import numpy as np
import pytest

from drystone.errors import InputError, StorageError
from drystone.planning.wall import example_design, parse_wall_design, wall_design_toml
from drystone.twin.database import Inventory
from drystone.twin.records import EventRecord, PlacementRecord


def _build(inventory):
    return inventory.start_build(name="demo", wall_design_toml=wall_design_toml(example_design("demo")), config={"seed": 1},
                                 ground_vertices=np.zeros((3, 3)), ground_faces=[[0, 1, 2]])


def test_a_step_round_trips_poses_nan_and_events(make_stone):
    with Inventory("sqlite://") as inventory:
        inventory.add(make_stone("a"))
        build = _build(inventory)
        T = np.eye(4)
        T[:3, 3] = [1.0, 2.0, 0.5]
        record = PlacementRecord(step=0, iteration=0, stone_id="a", status="refined", T_planned=T, T_executed=T,
                                 T_settled=T, T_refined=T, fitness=float("nan"))
        inventory.commit_step(build, placements=[record], statuses=[("a", "placed", "step 0")],
                              events=[EventRecord(step=0, kind="placement", stone_id="a", detail={"rmse_m": float("nan")})],
                              state={"iteration": 1},
                              iteration={"iteration": 0, "step": 0, "timings_s": {"seeding": 1.0}, "counts": {"seeds": 3},
                                         "arrays": {"candidate_stone_id": np.array(["a"]), "candidate_T_world_stone": T[None],
                                                    "candidate_rejection": np.array(["chosen"]),
                                                    "candidate_fitness": np.ones(1), "candidate_probability": np.ones(1),
                                                    "candidate_n_place": np.zeros((1, 3))}})
        (back,) = inventory.placements(build)
        np.testing.assert_array_equal(back.T_refined, T)
        assert np.isnan(back.fitness) and np.isnan(back.n_place).all()
        assert inventory.events(build)[0].detail == {"rmse_m": None}
        assert inventory.status("a") == "placed" and inventory.build(build)["state"] == {"iteration": 1}
        (iteration,) = inventory.iterations(build)
        assert list(iteration["candidates"]["rejection"]) == ["chosen"] and iteration["rim"] is None


def test_a_failing_step_writes_nothing(make_stone):
    with Inventory("sqlite://") as inventory:
        inventory.add(make_stone("a"), status="scanned")
        build = _build(inventory)
        record = PlacementRecord(step=0, iteration=0, stone_id="a", status="placed", T_planned=np.eye(4))
        with pytest.raises((InputError, StorageError)):
            inventory.commit_step(build, placements=[record], events=[EventRecord(step=0, kind="placement", stone_id="a")],
                                  statuses=[("a", "placed", "scanned stones cannot be placed")])
        assert inventory.placements(build) == [] and inventory.events(build) == []
        with pytest.raises(InputError, match="event kind"):
            inventory.commit_step(build, events=[EventRecord(step=0, kind="exploded")])


def test_a_wall_design_survives_its_toml_text():
    for name in ("demo", "freestanding", "retaining_curved"):
        design = example_design(name)
        assert parse_wall_design(wall_design_toml(design)) == design
