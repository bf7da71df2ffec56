"""One iteration of the geometric planner: from the scene, the wall and the inventory to a set of
compatible placements to build next (paper, "Geometric planning", Fig. 8).

Stages, each timed, each rejected candidate keeping the stage and the reason that rejected it:

1. the rim and seeding (Eq. 1-6): up to n = 2x10^4 seeded poses;
2. TICR registration of every seed, sorted by foot-point RMSE, the top n_top = 5x10^3 (or
   shared over the stones, PlannerConfig.top_per_stone) dropped in the physics engine, the
   sequence run twice (Eq. 7-9, paper S6);
3. classification of the survivors (the placeability classifier, when one is given: a callable
   from candidates to probabilities; without one every survivor has probability 1);
4. the compatible subset of largest total fitness (Eq. 10-11), then the robustness check (not in
   the paper): each chosen placement is released a few times under sampled execution error
   (`drystone.planning.physics_check.release_check`); the fragile ones are excluded and the
   subset solved again (PlannerConfig.robustness; timed with the subset);
5. the approach direction n_place of each chosen placement among the others (paper, "Pick and
   place"); one with none is dropped;
6. when the caller gives ``graspable`` (not in the paper): a grasp at the target along n_place,
   so that every placement returned can be executed. The construction loop checks with its
   gripper (`drystone.construction.handling.GraspAtTarget`); in the freestanding build,
   before this check, 46 of 169 planned placements had no grasp at the target and were skipped
   after planning. One without a grasp is excluded and the subset solved again.

Stages 4-6 run in rounds on the newly chosen placements (`_Rounds`).

Independent work (registration batches, physics drops) runs on an executor
(:mod:`drystone.planning.executor`): local processes by default.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from drystone.errors import InputError
from drystone.planning.approach import ApproachConfig, approach_directions
from drystone.planning.executor import Executor, LocalExecutor
from drystone.planning.physics_check import (
    ConvexPartsCache,
    RobustnessConfig,
    physics_world,
    register_and_check,
    release_check,
    release_world,
)
from drystone.planning.registration import RegistrationConfig, search_space, stone_samples
from drystone.planning.rim import Rim, RimConfig, find_rim
from drystone.planning.scene import Scene
from drystone.planning.seeding import SeedingConfig, seed_candidates
from drystone.planning.subset import ConflictGraph, SubsetConfig, candidate_conflicts, candidate_fitness, select_subset
from drystone.planning.wall import WallTarget
from drystone.sim.physics import PhysicsConfig
from drystone.stones.record import Stone

STAGES = ("seeding", "registration and physics", "classification", "subset", "approach", "grasps")
"""The planner's stages, in order (PlanResult.timings_s keys)."""

REJECTIONS = ("chosen", "not in top n_top", "penetrating", "physics", "classifier", "conflict", "no approach", "fragile",
              "no grasp")
"""Why a seed did not become a placement (PlanResult.rejection, by code): 0 it did; not among
the n_top best registrations by RMSE; still penetrating a rigid object after registration; moved
or turned past the physics thresholds; classified not placeable; incompatible with a fitter
chosen candidate (subset selection); no free approach direction; chosen, but it failed too many
releases under sampled execution error (the robustness check, PlannerConfig.robustness);
chosen, but ``graspable`` found no grasp at its target."""


@dataclass(frozen=True, kw_only=True)
class PlannerConfig:
    """Every stage's settings; defaults are the paper's where it gives them."""

    rim: RimConfig = field(default_factory=RimConfig)
    seeding: SeedingConfig = field(default_factory=SeedingConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    subset: SubsetConfig = field(default_factory=SubsetConfig)
    approach: ApproachConfig = field(default_factory=ApproachConfig)
    robustness: RobustnessConfig = field(default_factory=RobustnessConfig)
    """The robustness check of the chosen placements (not in the paper; ``releases=0`` turns it off)."""
    top: int = 5_000
    """n_top: registered candidates sent to the physics check (paper)."""
    top_per_stone: bool = False
    """n_top shared fairly over the stones, each stone's best by RMSE (physics_check.stone_shares),
    instead of the paper's one ranking by RMSE. Off by default. In the freestanding build with
    the paper's seeding (35 stones placed, 20 in the inventory) the stones over 850 kg had
    472-2,766 seeds each but about 81 in the top 5,000 and 12 survivors, against about 340 and 98
    for those of 400-850 kg. But their seeds lay at the wall's ends (SeedingConfig.
    frame_correspondences); with the seeds spread over the rim (the construction loop's default)
    the one ranking gave them their part: of one iteration's 20,000 seeds registered to the end,
    2,851 of the top 5,000 were of stones over 850 kg with the one ranking and 3,081 with the
    shares (1,089 against 1,135 in equilibrium). On the planner benchmark the shares raised the
    survivors from 1,924 to 2,384 and the subset stage from 34 s to 59 s (195 s against 167 s in
    all, quiet), with 29 placements against 30."""
    passes: int = 2
    """Registration-plus-physics passes per planner iteration (paper, S6)."""
    min_probability: float = 0.5
    """Survivors the classifier gives a lower placeability probability are rejected."""
    max_penetration_m: float = 0.01
    """A registered candidate still deeper than this in a rigid object ranks after every other
    (RegistrationBatch.ranked) and, if it fails physics, is rejected as "penetrating"."""
    seed: int = 0
    """Seed of the randomised steps (seeding's surface samples)."""

    def __post_init__(self) -> None:
        if self.top < 1 or self.passes not in (1, 2):
            raise InputError(f"top must be >= 1 and passes 1 or 2, got {self.top} and {self.passes}")
        if not 0.0 <= self.min_probability <= 1.0:
            raise InputError(f"min_probability must lie in [0, 1], got {self.min_probability}")


@dataclass(frozen=True, kw_only=True)
class Placement:
    """One chosen placement, what a robot controller needs to execute it."""

    stone_id: str
    T_world_stone: np.ndarray
    """(4, 4) the pose to place the stone at: stone frame to world."""
    fitness: float
    """v_i of Eq. 10."""
    n_place: np.ndarray
    """(3,) unit, world frame: the stone arrives along -n_place over the last metre."""
    rmse_m: float
    probability: float
    """Classifier placeability probability (1 without a classifier)."""

    def to_dict(self) -> dict:
        """JSON-ready: the pose as a 4x4 matrix and as position + quaternion (w, x, y, z)."""
        return {"stone_id": self.stone_id, "T_world_stone": self.T_world_stone.tolist(),
                "position_m": self.T_world_stone[:3, 3].tolist(), "quaternion_wxyz": _quaternion(self.T_world_stone[:3, :3]),
                "fitness": self.fitness, "approach_direction": self.n_place.tolist(), "rmse_m": self.rmse_m,
                "probability": self.probability}


@dataclass(frozen=True, kw_only=True)
class PlanResult:
    """The outcome of one planner iteration."""

    placements: tuple[Placement, ...]
    """The compatible subset, fittest first."""
    ok: bool
    """At least one placement was found."""
    reason: str
    """Why not, when not ok ("" when ok)."""
    timings_s: dict[str, float]
    """Wall-clock seconds per stage (STAGES)."""
    counts: dict[str, int]
    """Candidates at each stage: seeds, physics-checked, survived, placeable, release-checked (by the
    robustness check), fragile (rejected by it), no approach, no grasp (rejected by ``graspable``), chosen."""
    stone_ids: tuple[str, ...]
    """The inventory's stone ids, indexed by ``seed_stone``."""
    seed_stone: np.ndarray
    """(N,) int64: the stone of each seed."""
    seed_poses: np.ndarray
    """(N, 4, 4) the seeded poses."""
    rejection: np.ndarray
    """(N,) int8: per seed, an index into REJECTIONS (0: chosen)."""
    subset_method: str
    """"milp" or "greedy" (SubsetResult.method); "" when no subset was solved."""
    subset_gap: float
    """SubsetResult.gap (0: proven optimal)."""
    rim: Rim | None = None
    """The rim this iteration seeded on (None when seeding was not reached)."""
    candidate_seed: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """(K,) the seed of each physics-checked candidate (its registered pose in candidate_poses)."""
    candidate_poses: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    """(K, 4, 4) the registered poses of the physics-checked candidates."""
    candidate_fitness: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """(K,) v_i of Eq. 10 of the placeable candidates; NaN for the others."""
    candidate_probability: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """(K,) classifier probability of the survivors; NaN for the others."""

    def rejected(self, reason: str) -> np.ndarray:
        """Indices of the seeds rejected for ``reason`` (one of REJECTIONS)."""
        return np.flatnonzero(self.rejection == REJECTIONS.index(reason))


def plan(
    scene: Scene,
    wall: WallTarget,
    inventory: Sequence[Stone],
    *,
    config: PlannerConfig = PlannerConfig(),
    classifier: Callable[..., np.ndarray] | None = None,
    parts: ConvexPartsCache | None = None,
    executor: Executor | None = None,
    progress: Callable[[str, int, int], None] | None = None,
    graspable: Callable[[Stone, np.ndarray, np.ndarray, list[tuple[Stone, np.ndarray]]], bool] | None = None,
) -> PlanResult:
    """One planner iteration (module docstring).

    Args:
        scene: the ground and the stones placed so far.
        wall: the designed wall.
        inventory: the stones available.
        classifier: ``classifier(stones, stone_index, T_world_stone, space) -> (K,) probabilities``;
            None: no classification (every survivor has probability 1).
        parts: convex decompositions (pass a `ConvexPartsCache` with a directory to keep them).
        executor: where registration and physics run (default: local processes, all cores).
        progress: called with (stage, done, total).
        graspable: ``graspable(stone, T_world_stone (4, 4), n_place (3,), others) -> bool``: whether
            the robot can place ``stone`` at that pose arriving along -n_place (stage 6) with
            ``others``, [(Stone, (4, 4) pose)] of the placements chosen with it, already in place;
            called in the main process, in a fixed order. None: not checked.
    """
    inventory = list(inventory)
    if not inventory:
        raise InputError("the inventory holds no stones")
    executor = executor if executor is not None else LocalExecutor()
    parts = parts if parts is not None else ConvexPartsCache()
    timings = {stage: 0.0 for stage in STAGES}
    ids = tuple(s.id for s in inventory)

    start = time.perf_counter()
    rim = find_rim(wall, scene, config=config.rim)
    seeds = seed_candidates(wall, rim, inventory, config=config.seeding, seed=config.seed)
    timings["seeding"] = time.perf_counter() - start
    count = len(seeds)
    rejection = np.full(count, REJECTIONS.index("not in top n_top"), dtype=np.int8)
    counts = {"seeds": count, "physics-checked": 0, "survived": 0, "placeable": 0, "release-checked": 0, "fragile": 0,
              "no approach": 0, "no grasp": 0, "chosen": 0}

    candidates: dict[str, np.ndarray] = {}

    def result(placements: tuple[Placement, ...], reason: str, method: str = "", gap: float = 0.0) -> PlanResult:
        return PlanResult(placements=placements, ok=bool(placements), reason="" if placements else reason, timings_s=timings,
                          counts=counts, stone_ids=ids, seed_stone=seeds.stone_index, seed_poses=seeds.T_world_stone,
                          rejection=rejection, subset_method=method, subset_gap=gap, rim=rim, **candidates)

    if not rim.ok:
        return result((), f"no rim: {rim.reason}")
    if count == 0:
        return result((), "no seeds: no stone edge frame matched a seed frame on the rim or in the core")

    start = time.perf_counter()
    space = search_space(wall, scene)
    world = physics_world(scene, parts, config=config.physics)
    samples = [stone_samples(s, config=config.registration) for s in inventory]
    checked = register_and_check(inventory, seeds.stone_index, seeds.T_world_stone, space, world, parts, top=config.top,
                                 per_stone=config.top_per_stone, passes=config.passes, config=config.registration,
                                 samples=samples, executor=executor, progress=progress)
    timings["registration and physics"] = time.perf_counter() - start
    counts["physics-checked"] = len(checked)
    rejection[checked.seed_index] = np.where(checked.penetration_m > config.max_penetration_m, REJECTIONS.index("penetrating"),
                                             REJECTIONS.index("physics"))
    survivors = np.flatnonzero(checked.survived)
    counts["survived"] = len(survivors)
    candidates.update(candidate_seed=checked.seed_index, candidate_poses=checked.T_world_stone,
                      candidate_fitness=np.full(len(checked), np.nan), candidate_probability=np.full(len(checked), np.nan))
    if len(survivors) == 0:
        return result((), "no registered candidate survived the physics check")

    start = time.perf_counter()
    stone_index = checked.stone_index[survivors]
    poses = checked.T_world_stone[survivors]
    if classifier is None:
        probability = np.ones(len(survivors))
    else:
        probability = np.asarray(classifier(inventory, stone_index, poses, space), dtype=float)
        if probability.shape != (len(survivors),):
            raise InputError(f"the classifier must return ({len(survivors)},) probabilities, got {probability.shape}")
    placeable = probability >= config.min_probability
    candidates["candidate_probability"][survivors] = probability
    rejection[checked.seed_index[survivors[~placeable]]] = REJECTIONS.index("classifier")
    counts["placeable"] = int(placeable.sum())
    timings["classification"] = time.perf_counter() - start
    if not placeable.any():
        return result((), "the classifier found no survivor placeable")

    start = time.perf_counter()
    keep = survivors[placeable]
    volumes = np.array([stone.mass.volume_m3 for stone in inventory])
    fitness = candidate_fitness(checked.rmse_m[keep], probability[placeable], checked.contacts[keep],
                                checked.T_world_stone[keep, 2, 3], volumes[checked.stone_index[keep]],
                                config=config.subset)
    candidates["candidate_fitness"][keep] = fitness
    conflicts = ConflictGraph.from_conflicts(
        candidate_conflicts(inventory, checked.stone_index[keep], checked.T_world_stone[keep], config=config.subset,
                            executor=executor), len(keep))
    subset = select_subset(fitness, conflicts, config=config.subset)
    rounds = _Rounds(fitness, keep, checked, scene, inventory, parts, executor, config, graspable, timings)
    subset = rounds.run(subset, conflicts)
    rejection[checked.seed_index[keep]] = REJECTIONS.index("conflict")
    failed = rounds.verdict < 0
    rejection[checked.seed_index[keep[failed]]] = -rounds.verdict[failed]
    rejection[checked.seed_index[keep[rounds.no_approach()]]] = REJECTIONS.index("no approach")
    counts["release-checked"] = rounds.release_checked
    counts["fragile"] = int((rounds.verdict == -REJECTIONS.index("fragile")).sum())
    counts["no approach"] = len(rounds.no_approach())
    counts["no grasp"] = int((rounds.verdict == -REJECTIONS.index("no grasp")).sum())
    timings["subset"] = time.perf_counter() - start - timings["approach"] - timings["grasps"]

    placements = []
    for k in subset.chosen[np.argsort(-fitness[subset.chosen], kind="stable")]:
        candidate = keep[k]
        rejection[checked.seed_index[candidate]] = REJECTIONS.index("chosen")
        placements.append(Placement(stone_id=inventory[int(checked.stone_index[candidate])].id,
                                    T_world_stone=checked.T_world_stone[candidate].copy(), fitness=float(fitness[k]),
                                    n_place=rounds.n_place[k].copy(), rmse_m=float(checked.rmse_m[candidate]),
                                    probability=float(probability[placeable][k])))
    counts["chosen"] = len(placements)
    return result(tuple(placements), rounds.reason(), subset.method, subset.gap)


@dataclass(frozen=True)
class _CheckedSubset:
    """The last subset solved in the rounds, only its placements that passed every check."""

    chosen: np.ndarray
    method: str
    gap: float


_GRASP_NEIGHBOURHOOD_M = 1.5
"""A chosen placement passed by ``graspable`` is asked again when a placement chosen with it in a
later round lies within this gap of it (between their bounding spheres): the open gripper and
the last metre of the approach reach about this far beyond the stone."""


class _Rounds:
    """The checks of the chosen placements, in rounds (stages 4-6 of the module docstring).

    Each round: the robustness check of the newly chosen placements (PlannerConfig.robustness, in
    one batch on the executor; after a round with a fragile choice, the best unchecked survivors
    with them, RobustnessConfig.pool); then the approach directions of all the robust chosen
    placements together (each among the others, in whatever order they are built); then, when the
    planner was given ``graspable``, a grasp at the target of each new one, with the others chosen
    with it as obstacles (asked again when its approach changed or a new neighbour came within
    _GRASP_NEIGHBOURHOOD_M). Placements that fail the robustness check or the grasp check are
    excluded (fitness 0: never chosen again) and the subset is solved again, up to
    ``robustness.rounds`` solves; those that fail in the last round are dropped without another
    solve. One with no approach direction among the others chosen is ``blocked``: not excluded
    (alone, or beside other placements, it may have one), dropped if it still is at the end, as the
    planner did before these rounds. ``verdict`` per kept candidate: 0 unchecked (or only
    release-checked), 1 passed, minus the index into REJECTIONS of the check it failed."""

    def __init__(self, fitness, keep, checked, scene, inventory, parts, executor, config: PlannerConfig,
                 graspable, timings: dict[str, float]) -> None:
        self.keep, self.checked, self.scene, self.inventory = keep, checked, scene, inventory
        self.parts, self.executor, self.config, self.graspable, self.timings = parts, executor, config, graspable, timings
        self.weights = fitness.copy()
        self.verdict = np.zeros(len(keep), dtype=np.int8)
        self.robust = np.zeros(len(keep), dtype=bool) if config.robustness.releases else np.ones(len(keep), dtype=bool)
        self.n_place = np.full((len(keep), 3), np.nan)
        self.blocked = np.zeros(len(keep), dtype=bool)
        self.final = np.zeros(0, dtype=np.int64)  # the last subset solved
        self.grasped_with: dict[int, frozenset[int]] = {}  # passed by graspable, with these chosen beside it
        self.release_checked = 0
        index = checked.stone_index[keep]
        self.stones = [inventory[int(i)] for i in index]
        self.radius = np.array([float(np.linalg.norm(s.low_vertices, axis=1).max()) for s in inventory])[index]
        self.centre = checked.T_world_stone[keep, :3, 3]

    def run(self, subset, conflicts: ConflictGraph) -> _CheckedSubset:
        robust = self.config.robustness
        world = release_world(self.scene, self.parts, physics=self.config.physics, config=robust) if robust.releases else None
        rng = np.random.default_rng([self.config.seed, 5])
        subset_config = self.config.subset
        pool = False
        try:
            for round_ in range(robust.rounds):
                if world is not None:
                    self.release(subset, world, rng, pool=pool)
                self.execute(subset.chosen[self.robust[subset.chosen] & (self.verdict[subset.chosen] >= 0)])
                if not (self.verdict[subset.chosen] < 0).any() or round_ == robust.rounds - 1:
                    break
                pool = bool((self.verdict[subset.chosen] == -REJECTIONS.index("fragile")).any())
                self.weights[self.verdict < 0] = 0.0
                if not subset.optimal:
                    # HiGHS ran out of its budget on this program; the next differs by a few weights and
                    # would too (12 rounds x 5 s on the planner benchmark): the heuristic alone.
                    subset_config = replace(self.config.subset, max_exact_candidates=0)
                subset = select_subset(self.weights, conflicts, config=subset_config)
        finally:
            if world is not None:
                world.close()
        self.final = subset.chosen
        passed = (self.verdict[subset.chosen] == 1) & ~self.blocked[subset.chosen]
        return _CheckedSubset(chosen=subset.chosen[passed], method=subset.method, gap=subset.gap)

    def release(self, subset, world, rng: np.random.Generator, *, pool: bool) -> None:
        """The robustness check of the newly chosen placements and, with ``pool`` (the last round
        chose a fragile one), of the best unchecked survivors with them (RobustnessConfig.pool)."""
        robust = self.config.robustness
        new = subset.chosen[~self.robust[subset.chosen] & (self.verdict[subset.chosen] == 0)]
        size = len(self.weights) if robust.pool is None else robust.pool
        if pool and len(new) < size:
            unchecked = np.flatnonzero(~self.robust & (self.verdict == 0) & (self.weights > 0))
            unchecked = unchecked[~np.isin(unchecked, new)]
            best = unchecked[np.argsort(-self.weights[unchecked], kind="stable")][:size - len(new)]
            new = np.concatenate([new, best])
        if not len(new):
            return
        candidates = self.keep[new]
        failures = release_check(world, self.scene, self.inventory, self.checked.stone_index[candidates],
                                 self.checked.T_world_stone[candidates], self.parts, rng=rng, config=robust,
                                 executor=self.executor)
        fragile = failures > robust.max_failures
        self.verdict[new[fragile]] = -REJECTIONS.index("fragile")
        self.robust[new[~fragile]] = True
        self.release_checked += len(new)

    def execute(self, chosen: np.ndarray) -> None:
        """The approach directions of the ``chosen`` (robust) placements together and, with
        ``graspable``, a grasp at the target of each that needs one asked (class docstring)."""
        if not len(chosen):
            return
        poses = self.checked.T_world_stone[self.keep[chosen]]
        start = time.perf_counter()
        approaches = approach_directions(self.scene, [self.stones[k] for k in chosen], poses, config=self.config.approach)
        self.timings["approach"] += time.perf_counter() - start
        for k, T, approach in zip(chosen, poses, approaches):
            self.blocked[k] = not approach.ok
            if not approach.ok:
                continue
            turned = not np.array_equal(self.n_place[k], approach.n_place)
            self.n_place[k] = approach.n_place
            if self.graspable is None:
                self.verdict[k] = 1
                continue
            beside = frozenset(int(j) for j in chosen if j != k)
            gap = np.linalg.norm(self.centre[list(beside)] - self.centre[k], axis=1) - self.radius[list(beside)] - self.radius[k]
            near = {j for j, g in zip(beside, gap) if g < _GRASP_NEIGHBOURHOOD_M}
            if self.verdict[k] == 1 and not turned and near <= self.grasped_with[k]:
                continue
            others = [(self.stones[j], self.checked.T_world_stone[self.keep[j]].copy()) for j in sorted(beside)]
            start = time.perf_counter()
            found = bool(self.graspable(self.stones[k], T.copy(), approach.n_place.copy(), others))
            self.timings["grasps"] += time.perf_counter() - start
            self.verdict[k] = 1 if found else -REJECTIONS.index("no grasp")
            if found:
                self.grasped_with[k] = beside

    def no_approach(self) -> np.ndarray:
        """The kept candidates of the last subset dropped for want of an approach direction."""
        return self.final[self.blocked[self.final] & (self.verdict[self.final] >= 0)]

    def reason(self) -> str:
        """Why no placement came through the checks (when none did)."""
        failed = [name for name in ("fragile", "no grasp") if (self.verdict == -REJECTIONS.index(name)).any()]
        failed += ["no approach"] if len(self.no_approach()) else []
        if not failed:
            return "the compatible subset was empty"
        explained = {"fragile": "failed the robustness check", "no approach": "had no free approach direction",
                     "no grasp": "had no grasp at the target"}
        return "every chosen placement " + " or ".join(explained[name] for name in failed)


def _quaternion(R: np.ndarray) -> list[float]:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method)."""
    trace = float(np.trace(R))
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = [0.0] * 4
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q = np.asarray(q, dtype=float)
    q /= np.linalg.norm(q)
    return (q if q[0] >= 0 else -q).tolist()
