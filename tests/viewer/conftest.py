"""A twin as a short construction run leaves it, written through the twin's own build log
(`Inventory.start_build` / `commit_step`, as `drystone.construction.loop` writes it): box stones
in a course inside a small wall design, their placements and events, one planner iteration with
candidates and a rim.
"""

from __future__ import annotations

import numpy as np
import pytest

from drystone.geometry.transforms import make_transform, rotation_about_axis
from drystone.twin.database import Inventory
from drystone.twin.records import EventRecord, PlacementRecord

WALL_TOML = """
name = "short"
units = "m"
path_xy = [[0.0, 0.0], [3.0, 0.0]]
height = 1.0
mean_thickness = 0.8
rake_deg = [3.0, 3.0]
"""
"""A 3 m long, 1 m high, 0.8 m thick wall along +x."""

STONE_HEIGHT_M = 0.12
COURSE = [  # (stone id, status, position error of the as-built pose in metres)
    ("s0", "refined", 0.01), ("s1", "refined", 0.20), ("s2", "placed", 0.05), ("s3", "removed", 0.30), ("s4", "planned", 0.0),
]
CANDIDATES = ["c0", "c1", "c2", "c3", "c4", "c5"]
GROUND_VERTICES = np.array([[-1.0, -2.0, 0.0], [4.0, -2.0, 0.0], [4.0, 2.0, 0.0], [-1.0, 2.0, 0.0]])
GROUND_FACES = np.array([[0, 1, 2], [0, 2, 3]])


def course_pose(k: int) -> np.ndarray:
    """Planned pose of the k-th stone of the first course: on the ground, along the wall's centre."""
    return make_transform(t=np.array([0.35 + 0.55 * k, 0.0, STONE_HEIGHT_M / 2]))


def iteration_arrays() -> dict[str, np.ndarray]:
    """The arrays of one planner iteration, as the loop stores them (`Inventory.iterations`)."""
    rim_x = np.linspace(0.0, 3.0, 13)
    poses = np.stack([make_transform(rotation_about_axis(np.array([0, 0, 1.0]), 0.3 * k), np.array([0.5 + 0.45 * k, 0.0, 0.2]))
                      for k in range(len(CANDIDATES))])
    return {
        "candidate_stone_id": np.array(CANDIDATES),
        "candidate_T_world_stone": poses,
        "candidate_rejection": np.array(["chosen", "chosen", "conflict", "physics", "classifier", "not in top n_top"]),
        "candidate_fitness": np.array([0.9, 0.8, 0.85, 0.5, 0.4, 0.1]),
        "candidate_probability": np.array([0.95, 0.9, 0.9, 0.6, 0.2, 1.0]),
        "candidate_n_place": np.array([[0, 0, 1.0]] * 2 + [[np.nan] * 3] * 4),
        "rim_points": np.stack([rim_x, np.zeros_like(rim_x), np.full_like(rim_x, STONE_HEIGHT_M)], axis=1),
        "rim_seed": rim_x < 1.6,
        "rim_key": np.isin(np.arange(13), [0, 6]),
    }


def short_run(inventory: Inventory) -> int:
    """Write what a short run writes: a build, one iteration, five placements, a fall. Returns the build id."""
    build_id = inventory.start_build(name="short", wall_design_toml=WALL_TOML, config={"seed": 0},
                                     ground_vertices=GROUND_VERTICES, ground_faces=GROUND_FACES)
    inventory.commit_step(build_id, events=[EventRecord(step=0, kind="iteration")],
                          iteration={"iteration": 0, "step": 0, "timings_s": {"seeding": 0.1, "subset": 0.02},
                                     "counts": {"seeds": 6, "chosen": 2}, "arrays": iteration_arrays()})
    for step, (stone_id, status, error) in enumerate(COURSE):
        T_planned = course_pose(step)
        T_built = T_planned.copy()
        T_built[:3, 3] += [error, 0.0, 0.0]
        poses = {}
        if status != "planned":
            poses = {"T_executed": T_built, "T_settled": T_built}
        if status in ("refined", "removed"):
            poses["T_refined"] = T_built
        record = PlacementRecord(step=step, iteration=0, stone_id=stone_id, status=status, T_planned=T_planned,
                                 fitness=1.0 - 0.1 * step, n_place=np.array([0.0, 0.0, 1.0]), **poses)
        statuses = [] if status == "planned" else [(stone_id, "placed", "")]
        inventory.commit_step(build_id, placements=[record], statuses=statuses,
                              events=[EventRecord(step=step, kind="placement", stone_id=stone_id)])
    inventory.commit_step(build_id, events=[EventRecord(step=4, kind="fell", stone_id="s3", detail={"displacement_m": 0.3})],
                          statuses=[("s3", "removed", "fell")])
    return build_id


@pytest.fixture
def twin_path(tmp_path, make_stone):
    """The SQLite file of a twin after a short run: 5 course stones and 6 candidate stones
    (0.4 x 0.3 x 0.12 m boxes)."""
    path = tmp_path / "twin.db"
    with Inventory(path) as inventory:
        inventory.add_many([make_stone(stone_id) for stone_id, _, _ in COURSE] + [make_stone(c) for c in CANDIDATES])
        short_run(inventory)
    return path


@pytest.fixture
def writer(twin_path):
    """The loop's own connection to the twin, to write while a viewer reads."""
    with Inventory(twin_path) as inventory:
        yield inventory
