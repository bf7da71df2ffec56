"""The physics check of registered candidates (paper: "the top candidates (n_top ~ 5x10^3) were
run through a rigid-body physics engine"; "this entire sequence of registration and simulation
was iterated twice per execution of the geometric planner").

Adapts the planner's records to the physics backend: the scene's ground and placed stones become
a static world once per planning iteration; each candidate is dropped at its registered pose.
Convex parts are made once per stone (coacd, about 1 s a stone) and cached by stone id.

The sequence (:func:`register_and_check`): register every seed by TICR, sort by foot-point RMSE,
drop the top n_top (or shared fairly over the stones, :func:`stone_shares`, so that no stone's
candidates are crowded out of the physics budget by another's: PlannerConfig.top_per_stone);
then, for the second pass, register again the dropped candidates that moved, starting from
where the physics left them (the stone's own way toward rest), and drop those
again. A candidate survives if either pass's drop survived.

The robustness check (:func:`release_check`, not in the paper): a placement the physics check
passes was dropped exactly at its registered pose, but a machine releases it a few centimetres
and degrees off (`drystone.sim.execution`). Each placement is released a few times under sampled
execution error, backed off vertically until clear (as the machine lowering it stops at first
contact), and the releases after which it moved or turned past a threshold are counted; those
that pass near a spot where a placement fell before are released a few more times to confirm it;
the planner rejects the placements that fail too many (PlannerConfig.robustness).
"""

from __future__ import annotations

import hashlib
import io
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from drystone.errors import InputError
from drystone.geometry.io import atomic_write_bytes
from drystone.planning.executor import Executor, LocalExecutor
from drystone.planning.registration import RegistrationConfig, SearchSpace, register_batch
from drystone.planning.scene import Scene
from drystone.sim.convex import convex_parts
from drystone.sim.execution import ExecutionErrorConfig, back_off, perturbed_pose
from drystone.sim.physics import DropResult, HeightField, PhysicsConfig, PhysicsWorld, RigidBody
from drystone.stones.record import Stone


class ConvexPartsCache:
    """Convex decompositions of stones' low-resolution meshes, made once per stone.

    In memory by default; with ``directory`` also on disk, one ``<stone id>-<mesh hash>.npz`` per
    stone, so later planning runs (and other processes) reuse them: a changed mesh has another
    hash and is decomposed again. Files are written atomically.
    """

    def __init__(self, directory: str | os.PathLike | None = None) -> None:
        self._parts: dict[str, tuple[np.ndarray, ...]] = {}
        self.directory = None if directory is None else Path(directory)

    def __call__(self, stone: Stone) -> tuple[np.ndarray, ...]:
        key = f"{stone.id}-{_mesh_hash(stone)}"
        if key in self._parts:
            return self._parts[key]
        path = None if self.directory is None else self.directory / f"{key}.npz"
        if path is not None and path.exists():
            with np.load(path) as archive:
                parts = tuple(archive[f"part_{i}"] for i in range(len(archive.files)))
        else:
            parts = convex_parts(stone.low_vertices, stone.low_faces)
            self._store(key, parts)
        self._parts[key] = parts
        return parts

    def _store(self, key: str, parts: tuple[np.ndarray, ...]) -> None:
        if self.directory is not None:
            buffer = io.BytesIO()
            np.savez(buffer, **{f"part_{i}": part for i, part in enumerate(parts)})
            atomic_write_bytes(self.directory / f"{key}.npz", buffer.getvalue())

    def ensure(self, stones: Sequence[Stone], executor: Executor | None = None) -> None:
        """Decompose the stones not yet cached, spread over ``executor``'s workers (each
        decomposition runs coacd in a child process of its own): the same parts as calling the
        cache stone by stone."""
        missing: dict[str, Stone] = {}
        for stone in stones:
            key = f"{stone.id}-{_mesh_hash(stone)}"
            path = None if self.directory is None else self.directory / f"{key}.npz"
            if key not in self._parts and key not in missing and (path is None or not path.exists()):
                missing[key] = stone
        if len(missing) < 2 or executor is None or getattr(executor, "workers", 1) < 2:
            return  # decomposed one by one when first asked for
        jobs = [(s.low_vertices, s.low_faces) for s in missing.values()]
        for key, parts in zip(missing, executor.map_shared(_convex_parts_job, jobs, {})):
            self._store(key, parts)
            self._parts[key] = parts


def _convex_parts_job(job: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, ...]:
    vertices, faces = job
    return convex_parts(vertices, faces)


def _mesh_hash(stone: Stone) -> str:
    digest = hashlib.blake2b(digest_size=8)
    digest.update(np.ascontiguousarray(stone.low_vertices, dtype=np.float64).tobytes())
    digest.update(np.ascontiguousarray(stone.low_faces, dtype=np.int64).tobytes())
    return digest.hexdigest()


def physics_world(scene: Scene, parts: ConvexPartsCache, *, config: PhysicsConfig = PhysicsConfig()) -> PhysicsWorld:
    """The static world of a scene: its ground and every placed stone fixed at its pose."""
    static = [RigidBody.from_stone(p.stone, p.T_world_stone, convex_parts=parts(p.stone)) for p in scene.placed]
    return PhysicsWorld(scene.ground_vertices, scene.ground_faces, static, config=config)


def check_candidates(
    world: PhysicsWorld,
    stones: Sequence[Stone],
    stone_index: np.ndarray,
    T_world_stone: np.ndarray,
    parts: ConvexPartsCache,
    *,
    workers: int = 1,
    executor: Executor | None = None,
    progress: Callable[[int, int], None] | None = None,
    lift: Lift | None = None,
    prepare: bool = False,
) -> list[DropResult]:
    """Drop each candidate (stone ``stones[stone_index[i]]`` at ``T_world_stone[i]``) in ``world``.

    The drops run on ``executor`` (default: ``workers`` local processes, each rebuilding the world
    from its inputs); the results are the same as in one process, in input order. ``progress``
    gets (done, total). With ``lift``, each pose is first backed off by it, where the drop runs.
    With ``prepare``, the world first compiles in this process the models of the stones it lacks
    (`PhysicsWorld.prepare`): a world used for many small batches (the robustness rounds) then
    compiles each stone once, and forked workers inherit the models instead of compiling them
    again for every batch.
    """
    stone_index = np.asarray(stone_index, dtype=np.int64)
    T_world_stone = np.asarray(T_world_stone, dtype=float)
    if stone_index.ndim != 1 or T_world_stone.shape != (len(stone_index), 4, 4):
        raise InputError(f"stone_index must be (N,) and T_world_stone (N, 4, 4), got {stone_index.shape} and {T_world_stone.shape}")
    if workers < 1:
        raise InputError(f"workers must be >= 1, got {workers}")
    executor = executor if executor is not None else LocalExecutor(workers)
    parts.ensure([stones[int(i)] for i in np.unique(stone_index)], executor)
    bodies = {int(i): RigidBody.from_stone(stones[int(i)], np.eye(4), convex_parts=parts(stones[int(i)]))
              for i in np.unique(stone_index)}
    if prepare:
        world.prepare(list(bodies.values()))
    count = len(stone_index)
    size = max(1, min(_DROP_CHUNK, -(-count // max(1, getattr(executor, "workers", 1)))))
    # Chunks of candidates of few stones: a world compiles one model per stone it drops (about
    # 0.1 s each), so a worker given the drops of a few stones compiles a few models, not all.
    # Each drop starts from a reset state, so the order does not change any result.
    order = np.argsort(stone_index, kind="stable")
    chunks = [order[start:start + size] for start in range(0, count, size)]
    results: list[DropResult | None] = [None] * count
    done = 0
    shared = dict(world=world, bodies=bodies)
    if lift is not None:
        shared.update(lift=lift, lift_points={i: stones[i].low_vertices for i in bodies})
    for chunk, chunk_results in zip(chunks, executor.map_shared(_drop_chunk, ((stone_index[c], T_world_stone[c]) for c in chunks),
                                                                  shared)):
        for k, result in zip(chunk, chunk_results):
            results[k] = result
        done += len(chunk)
        if progress is not None:
            progress(done, count)
    return results  # type: ignore[return-value]


_DROP_CHUNK = 250
"""Drops sent to a worker at a time."""


def _drop_chunk(job: tuple[np.ndarray, np.ndarray], *, world: PhysicsWorld, bodies: dict[int, RigidBody],
                lift: Lift | None = None, lift_points: dict[int, np.ndarray] | None = None) -> list[DropResult]:
    stone_index, T_world_stone = job
    if lift is not None:
        T_world_stone = [lift(lift_points[int(i)], T) for i, T in zip(stone_index, T_world_stone)]
    return [world.drop(bodies[int(i)].with_pose(T)) for i, T in zip(stone_index, T_world_stone)]


@dataclass(frozen=True)
class Lift:
    """`back_off` straight up, clear of a scene's ground and placed stones: what a release does
    before its drop (`release_check`)."""

    obstacles: list
    """(distance field, T_world_obstacle) of each placed stone."""
    ground: HeightField
    config: ExecutionErrorConfig

    def __call__(self, points: np.ndarray, T_world_stone: np.ndarray) -> np.ndarray:
        T, _ = back_off(points, T_world_stone, np.array([0.0, 0.0, 1.0]), self.obstacles, self.ground.height_at,
                        config=self.config)
        return T


@dataclass(frozen=True, kw_only=True)
class CheckedCandidates:
    """The top candidates of a registration-and-simulation sequence, best RMSE first."""

    seed_index: np.ndarray
    """(K,) int64: which input seed each candidate came from."""
    stone_index: np.ndarray
    """(K,) int64: into the stones."""
    T_world_stone: np.ndarray
    """(K, 4, 4) the registered pose that was dropped last (pass 2's if the candidate got there)."""
    rmse_m: np.ndarray
    """(K,) foot-point RMSE of that registration."""
    contacts: np.ndarray
    """(K,) int64: contact points (0.1 m voxels) of that registration."""
    penetration_m: np.ndarray
    """(K,) deepest penetration into a rigid object after that registration."""
    survived: np.ndarray
    """(K,) bool: the drop of that pose survived."""
    passes: np.ndarray
    """(K,) int8: 1 or 2, the pass whose result this is."""
    drops: tuple[DropResult, ...]
    """The physics result of that drop."""

    def __len__(self) -> int:
        return len(self.seed_index)


def register_and_check(
    stones: Sequence[Stone],
    stone_index: np.ndarray,
    T_world_stone: np.ndarray,
    space: SearchSpace,
    world: PhysicsWorld,
    parts: ConvexPartsCache,
    *,
    top: int = 5_000,
    passes: int = 2,
    per_stone: bool = False,
    config: RegistrationConfig = RegistrationConfig(),
    samples: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
    workers: int = 1,
    executor: Executor | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> CheckedCandidates:
    """TICR on every seed, the top ``top`` by RMSE through physics, repeated ``passes`` times
    (module docstring). ``per_stone``: the top ``top`` shared over the stones
    (:func:`stone_shares`), each stone's best by RMSE; False: the paper's one ranking. ``progress``
    gets (stage, done, total)."""
    if passes not in (1, 2):
        raise InputError(f"passes must be 1 or 2, got {passes}")
    if top < 1:
        raise InputError(f"top must be >= 1, got {top}")

    def report(stage: str) -> Callable[[int, int], None] | None:
        return None if progress is None else (lambda done, total: progress(stage, done, total))

    stone_index = np.asarray(stone_index, dtype=np.int64)
    executor = executor if executor is not None else LocalExecutor(workers)
    # Only the top n_top are wanted: the clearly worse stop early (RegistrationConfig.early_drops).
    if per_stone:
        seeds_per_stone = np.bincount(stone_index, minlength=len(stones))
        keep = np.maximum(1, stone_shares(seeds_per_stone, top)) / np.maximum(1, seeds_per_stone)
    else:
        keep = min(1.0, top / max(1, len(stone_index)))
    first = register_batch(stones, stone_index, T_world_stone, space, config=config, samples=samples, executor=executor,
                           keep_fraction=keep, progress=report("registration 1"))
    ranked = first.ranked()
    ranked = ranked[np.isfinite(first.rmse_m[ranked])]
    chosen = top_per_stone(ranked, stone_index[ranked], top, len(stones)) if per_stone else ranked[:top]
    poses = first.T_world_stone[chosen]
    rmse = first.rmse_m[chosen]
    contacts = first.contacts[chosen]
    penetration = first.penetration_m[chosen]
    drops = check_candidates(world, stones, stone_index[chosen], poses, parts, executor=executor, progress=report("physics 1"))
    survived = np.array([d.survived for d in drops], dtype=bool)
    pass_of = np.ones(len(chosen), dtype=np.int8)
    if passes == 2:
        again = np.flatnonzero(~survived & np.array([d.reason != "unstable" for d in drops], dtype=bool))
        if len(again):
            restart = np.array([drops[k].T_world_body_final for k in again])
            second = register_batch(stones, stone_index[chosen[again]], restart, space, config=config, samples=samples,
                                    executor=executor, progress=report("registration 2"))
            redrops = check_candidates(world, stones, stone_index[chosen[again]], second.T_world_stone, parts,
                                       executor=executor, progress=report("physics 2"))
            poses[again] = second.T_world_stone
            rmse[again] = second.rmse_m
            contacts[again] = second.contacts
            penetration[again] = second.penetration_m
            survived[again] = [d.survived for d in redrops]
            pass_of[again] = 2
            drops = list(drops)
            for k, d in zip(again, redrops):
                drops[k] = d
    return CheckedCandidates(seed_index=chosen, stone_index=stone_index[chosen], T_world_stone=poses, rmse_m=rmse,
                             contacts=contacts, penetration_m=penetration, survived=survived, passes=pass_of, drops=tuple(drops))


def stone_shares(counts: np.ndarray, top: int) -> np.ndarray:
    """(S,) int: how many of ``top`` places each stone gets when stone s offers ``counts[s]``
    candidates: the max-min fair share (water filling). Every stone gets min(count, c) for the
    largest c that fits, and the places left over go one each to the first stones that have more
    (a stone with fewer than its share leaves the rest to the others). Sums to min(top, sum)."""
    counts = np.asarray(counts, dtype=np.int64)
    if counts.sum() <= top:
        return counts.copy()
    low, high = 0, int(counts.max())  # the largest level c with sum(min(counts, c)) <= top: bisect
    while high - low > 1:
        mid = (low + high) // 2
        low, high = (mid, high) if np.minimum(counts, mid).sum() <= top else (low, mid)
    share = np.minimum(counts, low)
    extra = np.flatnonzero(counts > low)[: top - int(share.sum())]
    share[extra] += 1
    return share


def top_per_stone(ranked: np.ndarray, stone_of_ranked: np.ndarray, top: int, stones: int) -> np.ndarray:
    """The ``top`` of the ranked candidates (``ranked``, best first, of stones
    ``stone_of_ranked``) with each stone's places given by :func:`stone_shares`: each stone's
    best, in the order of the ranking; ``top`` of them whenever that many are ranked."""
    ranked = np.asarray(ranked, dtype=np.int64)
    stone_of_ranked = np.asarray(stone_of_ranked, dtype=np.int64)
    if len(ranked) <= top:
        return ranked
    # rank of each candidate among its stone's, best 0
    order = np.argsort(stone_of_ranked, kind="stable")
    starts = np.searchsorted(stone_of_ranked[order], stone_of_ranked[order])
    within = np.empty(len(ranked), dtype=np.int64)
    within[order] = np.arange(len(ranked)) - starts
    share = stone_shares(np.bincount(stone_of_ranked, minlength=stones), top)
    return ranked[within < share[stone_of_ranked]]


@dataclass(frozen=True, kw_only=True)
class RobustnessConfig:
    """The robustness check of chosen placements (module docstring; not in the paper).

    Chosen on the registration benchmark's scene (``benchmarks/registration.py --release-seeds 3000``,
    its part 3: the first 3000 seeds, the top 600 through physics, one pass, as ``drystone run``
    plans; every survivor released 4 times with the demo's 3 cm / 3 deg error, vertical back-off,
    3 s simulated; each TICR setting through the same steps). Per
    release, 22-26 % of the survivors moved 30 cm or turned 30 deg (the loop's "fell" / "settled
    badly"), whatever the TICR settings: 25.5 % with d_c 1 cm, single early drop, last iterate
    (231 survivors); 24.9 % with d_c 3 mm alone (231); 24.7 % keep_best_balanced alone (228);
    24.2 % the staged drops alone (220); 22.1 % all three (285). Rejecting the survivors that failed
    (10 cm / 10 deg) any of their first 3 releases rejected 43-54 % of them and left 0.9-4.9 % falls
    in the held-out 4th release (1.9 % old settings, 4.9 % all three); 2 releases left 2.5-7.9 %.
    The 30 cm / 30 deg threshold as the failure test rejected fewer (34-38 %) and left 3.4-5.6 %.

    In the closed loop (``drystone run``, seed 0, stand-in grasp, these RegistrationConfig
    defaults; loaded machine, one worker): with the check 14 stones released, none fell or settled
    badly, 14 in the wall, global checks min FS sliding 1.69 and overturning 6.48, void ratio 0.56;
    the check rejected 32 of 52 checked placements, mostly in the later iterations, and the run
    stopped when every choice was fragile or had no approach. Without it: 18 released, 2 settled
    badly and were taken out, 16 in the wall, FS sliding 0.21 and overturning 0.60 (the wall's top
    unstable), void ratio 0.46. Before both (another code state, old TICR defaults): 4 of 22 taken out.

    Those runs failed a release at 10 cm / 10 deg. Late in a build that rejected almost every
    survivor (`drystone run`, seed 0, loaded, one worker: 17 of 18 checked in one iteration, 7 of
    7 in the last) and the demo stopped short of complete (17 stones, the top over 79 % of the
    design, complete at 80 %; with ``pool`` 24 as well: 14 stones, 49 %; allowing one failed
    release of three: 16 stones, 78 %, 2 taken out, smallest FS sliding 1.43). Failing a release
    where the loop's supervisor would take the stone out (30 cm / 30 deg, the defaults now; the
    loop passes its own thresholds) with ``pool`` 24: the demo wall complete after 4 planner
    iterations, 17 stones, none taken out, every stone at rest at the end, void ratio 0.432,
    smallest safety factors 3.16 sliding and 8.74 overturning, the middle-third rule met (it
    checked 159 placements and rejected 41). But not every time: the loop is chaotic (a
    different choice early on changes the wall; the refinement's open3d threads made runs differ
    in the last digits, now one thread). Of seven runs with these settings (seeds 0 and 1, 36 or
    50 site stones, one or two workers, two with SeedingConfig.spread_over_frames) three completed
    and four stopped with the top over 51-78 % of the design when every remaining choice was
    fragile (the demo as then shipped, 36 site stones, quiet, two workers: 15 stones, 51 %). With
    the loop's take-out and 48 site stones (the demo now) both quiet runs completed (seeds 0 and
    1), but 2 and 8 of their placements that passed this check fell when executed (8: most at one
    spot, where the confirming releases, ``confirm_releases``, now catch them).

    Cost: releases x the checked placements, up to a few hundred drops per planner iteration late
    in a build (0.5-14 s of the subset stage per planner iteration in those runs, loaded). With
    every survivor checked (``pool`` None) and 6 releases: the planner benchmark's subset stage
    61 s of the whole iteration's 118 s (2,155 survivors, each released at least once)."""

    releases: int = 6
    """Releases per checked placement (0: no check). Each release after the first drops only the
    placements none of whose releases has failed yet, so most of the cost is the first. Late in
    the freestanding build, with every survivor checked (``pool``), the placements that passed 3
    releases (and 3 more near a fall spot) fell far more often when executed than those that
    passed 6: continued from the same stalled twin, 8 of 25 planned placements fell in 2.5
    iterations (and knocked 4 others off) against 7 of 41 in 6 iterations with 6 releases
    (knocking 9 off). The chosen placements are the lucky ones of a population that mostly fails
    (85 % of the checked there): 10 releases each of one iteration's 8 chosen placements, on the
    twin it was planned on, failed 0-3 (after the loop's procedure, the neighbours free: 0-7)."""
    confirm_releases: int = 3
    """Further releases of a placement that passed the first ``releases`` and lies within
    ``confirm_within_m`` of a spot in ``confirm_at``; their failures count with the first ones
    against ``max_failures``. Three releases pass a placement that fails one release in three
    30 % of the time, and late in a build the check sees many such placements: in ``drystone run
    --seed 1`` (without this stage) 8 of 26 executed placements fell, 6 of them at one spot at the
    wall's end, and there each of the four fallen placements replayed on the twin failed 4 of 12
    releases (vertical back-off, static wall) or 4-7 of 12 (approach back-off, the neighbours free,
    as the loop executes). Six releases pass such a placement 9 % of the time. Confirming every
    placement (no ``confirm_at`` filter) made seed 1 complete with none fallen (92 %, 6 planner
    iterations, 16 stones, loaded), but seed 0 stalled: from its fifth iteration on most
    iterations found every chosen placement fragile, four take-outs, 56 % after 17 iterations
    (loaded, 35 min). So the loop asks for it only where its placements fell: seed 1 then
    complete after 9 iterations instead of 15, 17 stones, 1 fell (and knocked one off) instead of
    8; seed 0 the same wall to the last digit (its one later fall was elsewhere) (0: never)."""
    confirm_within_m: float = 0.25
    """A placement whose centroid lies this close to a spot in ``confirm_at`` is confirmed."""
    confirm_at: tuple[tuple[float, float, float], ...] = ()
    """World points where confirmation is asked for (the construction loop: the planned centroids
    of the placements that fell or settled badly in this build)."""
    max_failures: int = 0
    """A placement that fails more releases than this is rejected ("fragile")."""
    fail_distance_m: float = 0.3
    """A release after which the stone's centroid moved this far has failed (the construction
    loop passes its supervisor's ``fell_distance_m``: the check rejects what would be taken out)."""
    fail_rotation_deg: float = 30.0
    """A release after which the stone turned this far has failed."""
    time_s: float = 3.0
    """Simulated seconds per release (the construction loop settles for 3 s)."""
    rounds: int = 12
    """Subset solves: after each, the newly chosen placements are checked and the fragile ones
    excluded; the fragile ones of the last round are dropped without another solve. With 4 (and
    10 cm / 10 deg, no pool), late iterations of the demo ran out of rounds at one candidate per
    round (14 stones, the wall's top over 48 % of the design, loaded, one worker); with 12 (quiet,
    2 workers): 15 stones, none fell, its top over 68 % of the design, 6.6 min of compute. The
    planner's other checks of chosen placements (an approach direction, a grasp at the target)
    run in the same rounds and share this bound, with ``releases`` 0 too (`planner._Rounds`)."""
    pool: int | None = None
    """After a round that chose a fragile placement, the next checks, with the newly chosen
    placements, the best unchecked survivors by fitness up to this many in all (in one batch):
    late in a build most survivors are fragile and the rounds would otherwise check one or two a
    round (0: only the chosen ones; None: every unchecked survivor). With 24 the freestanding
    build stalled at 2 m: late in it its planner iterations checked 280 of their 1100-1400
    survivors, 85 % of the checked were fragile, and it found 2-6 placements an iteration. Six
    iterations continued from that stalled twin (57 stones, 1.99 m, 20 iterations) with every
    survivor checked and 6 releases: 700-1100 survivors checked an iteration, 6-8 placements, the
    wall 77 stones, 2.79 m high, 12.2 m^3 of stone in the design; with 24 and 3 releases (the fall
    spots confirmed): 278 checked, 2-6 placements, 67 stones, 2.33 m, 11.5 m^3 (both run side by
    side on 2 cores; 40-65 s more of this stage an iteration)."""
    execution: ExecutionErrorConfig = field(
        default_factory=lambda: ExecutionErrorConfig(position_sigma_m=0.03, rotation_sigma_deg=3.0))
    """The sampled release error: the demo's (`drystone run`: 3 cm, 3 deg). A loop with another
    machine error should pass its own."""

    def __post_init__(self) -> None:
        if (self.releases < 0 or self.confirm_releases < 0 or self.max_failures < 0 or self.rounds < 1
                or (self.pool is not None and self.pool < 0)):
            raise InputError(f"releases, confirm_releases, max_failures and pool (or None) must be >= 0 and rounds >= 1, got "
                             f"{self.releases}, {self.confirm_releases}, {self.max_failures}, {self.pool} and {self.rounds}")
        spots = np.asarray(self.confirm_at, dtype=float)
        if len(self.confirm_at) and (spots.ndim != 2 or spots.shape[1] != 3 or not np.all(np.isfinite(spots))):
            raise InputError(f"confirm_at must be finite (x, y, z) points, got {self.confirm_at!r}")
        for name in ("fail_distance_m", "fail_rotation_deg", "confirm_within_m", "time_s"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise InputError(f"{name} must be positive, got {value}")


def release_world(scene: Scene, parts: ConvexPartsCache, *, physics: PhysicsConfig = PhysicsConfig(),
                  config: RobustnessConfig = RobustnessConfig()) -> PhysicsWorld:
    """The scene's static world with the robustness check's thresholds and time limit."""
    return physics_world(scene, parts, config=replace(physics, survive_translation_m=config.fail_distance_m,
                                                      survive_rotation_deg=config.fail_rotation_deg, max_time_s=config.time_s))


def release_check(
    world: PhysicsWorld,
    scene: Scene,
    stones: Sequence[Stone],
    stone_index: np.ndarray,
    T_world_stone: np.ndarray,
    parts: ConvexPartsCache,
    *,
    rng: np.random.Generator,
    config: RobustnessConfig = RobustnessConfig(),
    executor: Executor | None = None,
) -> np.ndarray:
    """(N,) int64: how many releases of each placement failed: ``config.releases`` of each, then
    ``config.confirm_releases`` more of those that had failed at most ``config.max_failures`` and
    lie within ``config.confirm_within_m`` of a point of ``config.confirm_at``. A placement is
    released no more once it has failed more than ``config.max_failures`` times (its verdict is
    then known), so a count above ``max_failures`` means "rejected", not how many of all its
    releases would have failed.

    Each release: the planned pose ``T_world_stone[i]`` moved by sampled execution error
    (`perturbed_pose`), backed off vertically until it clears the scene's ground and placed stones
    (`back_off`), dropped in ``world`` (:func:`release_world`: its thresholds are the failure
    thresholds); failed = passed a threshold or the solver diverged. Every release's error is
    sampled before any is dropped, in the same order whichever are dropped, so the verdicts do
    not depend on which releases were skipped. The releases run one after another in batches
    (the first release of every placement, then the second of those not yet rejected, ...):
    on the planner benchmark about half of the checked placements fail, most at their first
    release.
    """
    stone_index = np.asarray(stone_index, dtype=np.int64)
    T_world_stone = np.asarray(T_world_stone, dtype=float)
    if stone_index.ndim != 1 or T_world_stone.shape != (len(stone_index), 4, 4):
        raise InputError(f"stone_index must be (N,) and T_world_stone (N, 4, 4), got {stone_index.shape} and {T_world_stone.shape}")
    failures = np.zeros(len(stone_index), dtype=np.int64)
    if len(stone_index) == 0 or config.releases == 0:
        return failures
    lift = Lift(obstacles=[(p.stone.distance_field, p.T_world_stone) for p in scene.placed],
                ground=HeightField.from_mesh(scene.ground_vertices, scene.ground_faces), config=config.execution)

    def release(which: np.ndarray, releases: int) -> None:
        poses = np.empty((len(which), releases, 4, 4))
        for j, i in enumerate(which):
            for k in range(releases):
                poses[j, k] = perturbed_pose(T_world_stone[i], rng=rng, config=config.execution)
        for k in range(releases):
            open_ = np.flatnonzero(failures[which] <= config.max_failures)
            if not len(open_):
                break
            drops = check_candidates(world, stones, stone_index[which[open_]], poses[open_, k], parts, executor=executor,
                                     lift=lift, prepare=True)
            failures[which[open_]] += np.array([not d.survived for d in drops], dtype=np.int64)

    release(np.arange(len(stone_index)), config.releases)
    passed = np.flatnonzero(failures <= config.max_failures)
    if config.confirm_at and len(passed):
        spots = np.asarray(config.confirm_at, dtype=float)
        gaps = np.linalg.norm(T_world_stone[passed, None, :3, 3] - spots[None], axis=2).min(axis=1)
        passed = passed[gaps <= config.confirm_within_m]
    else:
        passed = passed[:0]
    if config.confirm_releases and len(passed):
        release(passed, config.confirm_releases)
    return failures
