"""Torque- and intersection-constrained registration (TICR) and plain point-to-plane ICP.

Paper, "Torque and intersection constrained registration", Eq. 8-9. A candidate stone's sample
points p_i are registered onto their foot points q_i on the boundary of the free search space
(inside M_b, outside the rigid objects M_r). Each iteration:

1. the static-equilibrium test of Eq. 7 on the contact subset H (points within d_c of a rigid
   object, or inside one; 0.1 m voxel subsample);
2. one linearised point-to-plane step (Eq. 9: T(p) ~ p + a x (p - c) + t, rotation a about the
   centroid c) solved as a small QP: minimise sum psi_i^2 [(T(p_i) - q_i) . n_q,i]^2 over J
   (compatible normals, within d_i) with psi = 1 on rigid foot points and 0.5 on the others;
   zero penetration into rigid objects; at most d_p = 0.1 m past the wall surface; and, when
   the stone is in contact but not in equilibrium, a rotation only about the contact-induced
   axis omega and by at least phi (phi = 0.1 rad, halved whenever omega reverses);
3. converged when the pose error (Eq. 12-14) between iterations is below (1e-4, 1e-4), or after
   n_iter = 50 iterations.

The step's constraints are linearised and bounded by a trust region, so they can contradict each
other (a stone wedged between two others cannot leave both in one step). The step then gives
up the forced rotation about omega first; if the rows still contradict, they become soft
constraints (DAQP): their least-squares violation is minimised first, with the wall rows
weighted by psi = 0.5 so that non-penetration prevails, and the fit second.

Where the paper leaves a choice or the measured behaviour asked for one (RegistrationConfig
documents each with its figures): the contact distance d_c is 3 mm; a TICR candidate that stops
without converging and out of equilibrium returns its best balanced, penetration-free iterate, and
one whose best balanced iterate stops improving stops (``keep_best_balanced``,
``balanced_patience``); when only the best fraction is wanted, the clearly worse candidates of a
batch stop early (``early_drops``).

ICP is the same code path with neither the equilibrium test nor the constraints (the baseline
the paper compares against), psi = 1 on every matched point and the same trust region.

Performance (ARCHITECTURE.md): distances and normals come from grid distance fields built once
per planning iteration (`SearchSpace`), never from mesh queries; candidates are registered in
batches, every array operation vectorised across the batch; what runs per candidate or per point
is compiled with numba: the two small solves of each iteration (the NNLS of Eq. 7,
`least_squares.nnls_residuals_of_groups`, and the step's QP with its constraint generation,
`least_squares.constrained_steps`), the free space's field lookups (`_free_space_kernel`) and
the reverse rows (`_reverse_rows_kernel`). On 2048 seeds of the planner benchmark (keep 1/4, one
process) that took registration from 23.2 s to 12.0 s of CPU (scipy's ``nnls`` and DAQP had
cost 130 us and 55 us a call, mostly in the Python around them). The vectorised versions stay as
the tests' oracles (`SearchSpace.query_reference`, `_step` with DAQP, which also solves any QP the
compiled solver leaves unsolved). Batches can be spread over processes, which keep the memory
they free (`_retain_freed_memory`: page faults on fresh temporaries took about 5 % of the CPU
time).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numba
import numpy as np

from drystone.errors import InputError
from drystone.geometry.distance_field import DistanceField, sample_together, trilinear
from drystone.geometry.sampling import sample_surface
from drystone.geometry.transforms import transform_points
from drystone.planning.equilibrium import (
    EquilibriumConfig,
    equilibria_of_groups,
    voxel_subsample_groups,
)
from drystone.planning.executor import Executor, LocalExecutor
from drystone.planning.least_squares import constrained_steps
from drystone.planning.scene import Scene
from drystone.planning.wall import WallTarget
from drystone.stones.record import Stone

METHODS = ("ticr", "icp")

STOP_REASONS = ("converged", "iterations", "stalled", "stuck", "lost", "dropped")
"""Why registration of a candidate stopped, by code: the pose error between iterations fell below
the convergence threshold; n_iter was reached; the pose stopped changing without converging
(RegistrationConfig.stall_window); TICR could not reduce a penetration (stuck_iterations); no
sample point had a foot point within d_i; dropped early as outside the best ``keep_fraction``
(:func:`register_batch`)."""


@dataclass(frozen=True, kw_only=True)
class RegistrationConfig:
    """Parameters of TICR and ICP; defaults are the paper's where it gives them."""

    sample_density_per_m2: float = 1000.0
    """D_p: sample points per square metre of the stone's surface (paper)."""
    max_sample_points: int = 600
    """Cap on the sample (coarse registration: a few hundred points settle the pose)."""
    max_iterations: int = 50
    """n_iter (paper)."""
    convergence: tuple[float, float] = (1e-4, 1e-4)
    """Pose error (position m, sin of angle) between iterations below which registration stops (paper)."""
    match_distance_m: float = 0.3
    """d_i: foot points farther than this from their sample point are ignored."""
    contact_distance_m: float = 0.003
    """d_c: sample points this close to a rigid object (or inside it) are contacts. The paper
    gives no value. Physics survival of TICR results (benchmarks/registration.py setting, every
    registered seed dropped, two samples of 600 seeds: the best-matched and seeds 8000-8599):
    d_c = 1 cm 38.7 % and 21.0 %, 5 mm 42.3 % and 21.8 %, 3 mm 47.8 % and 23.3 %, 2 mm 48.8 % and
    24.5 %; earlier, 2 cm 22 % versus 1 cm 26 % of 400 seeds. A stone "resting" on supports a few
    millimetres away still tilts past the physics check's 2 degrees as it settles onto them; 3 mm
    keeps a margin over the trilinear interpolation error of the 5 cm scene grid. Not more fragile
    under execution error: survivors of 3000 seeds (top 600, one pass) released 4 times with 3 cm /
    3 deg error fell (30 cm / 30 deg) in 24.9 % of releases at 3 mm, 25.5 % at 1 cm
    (physics_check.RobustnessConfig)."""
    clearance_m: float = 0.0
    """Gap the zero-penetration rows keep from rigid objects (0: touching allowed, the paper)."""
    penetration_allowance_m: float = 0.1
    """d_p: how far a stone may reach past the designed wall surface (paper)."""
    rigid_weight: float = 1.0
    """psi on foot points on rigid objects (paper)."""
    surface_weight: float = 0.5
    """psi on foot points on the wall surface (paper)."""
    min_rotation_rad: float = 0.1
    """phi: forced rotation about omega while out of equilibrium (paper), halved when omega reverses."""
    max_step_m: float = 0.05
    """Trust region of one linearised step: translation."""
    max_step_rad: float = 0.1
    """Trust region of one linearised step: rotation."""
    max_escape_step_m: float = 0.15
    """TICR: while a candidate penetrates a rigid object by more than max_step_m, its translation
    step may be as long as the penetration, up to this (a seed sunk 20 cm into its neighbours
    gets out in two steps instead of five)."""
    batch_size: int = 256
    """Candidates registered together (memory grows as batch_size x max_sample_points)."""
    early_drops: tuple[tuple[int, float], ...] = ((3, 2.5), (6, 1.6), (12, 1.25))
    """With ``keep_fraction`` < 1 (:func:`register_batch`): at each (iteration, margin) every
    batch stops the candidates outside its best margin x keep_fraction by (penetrating,
    foot-point RMSE), as RegistrationBatch.ranked orders them. The margins leave room for ranks
    that change later. Replayed on the recorded iterations of 2048 seeds registered to the end
    (keep 1/4): a single stage (8, 2.0) ran 58 % of the candidate-iterations, these three stages
    37 %, with more candidates in equilibrium among the kept quarter (419 against 384 of 512).
    Measured on 8000 seeds, top 2000 through physics, two passes: registration 16 % faster than
    with (3, 3.0), (6, 2.0), (12, 1.5), and 665 against 667 survivors after pass 1, 831 against
    819 after pass 2. Against the single stage (8, 2.0) (the default before; benchmarks/registration.py
    on a quiet machine, the other settings as now): pass 1 of the 2x10^4 / 5x10^3 sequence 90 s
    against 176 s. Survivors' falls under release error: 24.2 % against 25.5 % of releases
    (physics_check.RobustnessConfig)."""
    coarse_sample_points: int = 200
    """Coarse to fine: a candidate registers on this many of its sample points until its pose
    settles, then on all of them (0: always all)."""
    stall_window: int = 5
    """A candidate whose pose comes back within ``stall_tolerance`` of its pose 2 to this many
    iterations before has stalled (cycling between constraints with steps above the convergence
    threshold, or creeping): it stops, not converged. Not in the paper, which runs such
    candidates to n_iter."""
    stall_tolerance: tuple[float, float] = (2e-3, 2e-3)
    """(metres, sin of angle): the pose error over ``stall_window`` iterations that counts as stalled."""
    stuck_iterations: int = 5
    """TICR gives up a candidate that still penetrates a rigid object by more than
    ``stuck_penetration_m`` and has not reduced its deepest penetration for this many iterations
    (a wedged stone: the final result reports its penetration, and it ranks last)."""
    stuck_penetration_m: float = 0.02
    """See ``stuck_iterations``."""
    lift_when_stuck: bool = True
    """The first time a candidate is stuck, lift it straight up by its penetration (plus d_c)
    and go on registering, instead of giving up (not in the paper)."""
    keep_best_balanced: bool = True
    """TICR: a candidate that stops without converging (n_iter, stalled) and whose last pose is
    not in equilibrium (Eq. 7) or penetrates a rigid object returns the pose of lowest foot-point
    RMSE among the iterates that were in equilibrium and penetration-free, if it had one. Not in
    the paper, which returns the last iterate. Measured on a sample (benchmarks/registration.py
    setting): of the candidates that ran to n_iter, 2/3 ended out of equilibrium while cycling
    between a fit step that lifts the stone off its supports and the forced rotation about omega
    back onto them; out-of-equilibrium results survive the physics check in about 2 % of cases,
    balanced ones in about 60 %. Alone it left the survival of 600 seeds unchanged (38.7 %); it
    is what lets ``balanced_patience`` stop cycling candidates early (8 % fewer
    candidate-iterations) without leaving them at an unbalanced last iterate.

    On by default with d_c = 3 mm and the staged drops: together they raise benchmarks/registration.py's
    TICR survival from 22.6 % (d_c 1 cm, single drop (8, 2.0), last iterate) to 27.8 % and cut pass 1
    from 176 s to 90 s (quiet machine). They were off for a while: in the closed loop the demo wall
    lost 26 of 41 released stones to falls with them, against 4 of 22 without (one run each). Their
    survivors are not more fragile under the loop's release error (24.7 % of releases fell with
    this alone, 25.5 % without it, 22.1 % with all three: physics_check.RobustnessConfig); the loop
    now plans with the robustness check (PlannerConfig.robustness), which rejects the chosen
    placements that fall under sampled release error."""
    balanced_patience: int = 10
    """TICR: a candidate whose best balanced iterate (``keep_best_balanced``) has not improved its
    foot-point RMSE by ``balanced_progress_m`` for this many iterations has stalled (0: never)."""
    balanced_progress_m: float = 0.002
    """See ``balanced_patience``."""
    unbalanced_patience: int = 20
    """TICR: a candidate that has not been balanced (Eq. 7) and penetration-free in any of this
    many iterations of its stage (coarse or fine) has stalled (0: never). Not in the paper. Of the
    top quarter of 2048 seeds on the planner benchmark's wall, 181 ran to n_iter = 50 and 145 of
    them were never balanced; their results survived physics in 7 % of cases. With 20: the same
    survivors after pass 1 (159 of 512), 10 % fewer candidate-iterations (31,303 to 28,146); on
    3000 other seeds 214 survivors of 750 against 200, 10 % fewer iterations. 12 cut 26 % of the
    iterations but lost 10 survivors of 159."""
    equilibrium: EquilibriumConfig = field(default_factory=EquilibriumConfig)


@dataclass(frozen=True, kw_only=True)
class SearchSpace:
    """Distance fields of the free search space: inside M_b, outside the rigid objects."""

    wall: DistanceField
    """Signed distance to M_b (negative inside)."""
    rigid: DistanceField
    """Signed distance to M_r (negative inside the ground or a placed stone)."""
    rigid_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """(M, 3) world frame: the placed stones' low-resolution mesh vertices. The sample points of a
    candidate miss a neighbour's corner that pokes into the candidate between them; these points
    are tested against the candidate's own distance field (non-penetration in both directions)."""

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For (N, 3) points: signed distance to the free space's boundary (positive outside it),
        its outward unit normal n_q, and whether the nearest boundary is a rigid object."""
        if self.wall.shape != self.rigid.shape or self.wall.spacing_m != self.rigid.spacing_m or not np.array_equal(
                self.wall.origin, self.rigid.origin):
            return self.query_reference(points)
        return _free_space_kernel(self.wall.values.reshape(-1), self.rigid.values.reshape(-1), self.wall.origin,
                                  self.wall.upper, float(self.wall.spacing_m), np.array(self.wall.shape, dtype=np.int64),
                                  np.ascontiguousarray(points, dtype=float))

    def query_reference(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`query` by vectorised numpy (the test oracle of the compiled one)."""
        (d_wall, g_wall), (d_rigid, g_rigid) = sample_together((self.wall, self.rigid), points)
        # Free space = M_b minus M_r: d = max(d_wall, -d_rigid). Where M_b's bottom lies on the
        # ground the two tie; the ground wins (zero penetration, not the wall's allowance d_p).
        on_rigid = -d_rigid >= d_wall - self.wall.spacing_m
        distance = np.where(on_rigid, -d_rigid, d_wall)
        gradient = np.where(on_rigid[:, None], -g_rigid, g_wall)
        norm = np.sqrt(np.einsum("ij,ij->i", gradient, gradient))[:, None]
        return distance, gradient / np.maximum(norm, 1e-12), on_rigid


def search_space(wall: WallTarget, scene: Scene, *, spacing_m: float = 0.05, margin_m: float = 0.5) -> SearchSpace:
    """Build the fields once per planning iteration over M_b's box grown by ``margin_m``.

    M_b's field is exact (libigl, fast winding-number sign); the rigid field is the ground's
    (pseudonormal sign: above is outside) combined by minimum with each placed stone's own field
    from digitization, moved to its pose: no new distance computation for stones.
    """
    import igl

    lower = wall.volume_vertices.min(axis=0) - margin_m
    upper = wall.volume_vertices.max(axis=0) + margin_m
    counts = np.ceil((upper - lower) / spacing_m).astype(int) + 1
    axes = [lower[i] + spacing_m * np.arange(counts[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    d_wall, _, _, _ = igl.signed_distance(grid, np.asarray(wall.volume_vertices), np.asarray(wall.volume_faces),
                                          sign_type=igl.SignedDistanceType.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER)
    d_rigid, _, _, _ = igl.signed_distance(grid, np.asarray(scene.ground_vertices), np.asarray(scene.ground_faces),
                                           sign_type=igl.SignedDistanceType.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
    shape = tuple(counts)
    d_rigid = d_rigid.reshape(shape)
    grid = grid.reshape(*shape, 3)
    for placed in scene.placed:
        field_ = placed.stone.distance_field
        # Only the grid nodes inside the world box of the stone's field box (grown by the margin)
        # can be near it: a block of about the stone's size, not the whole wall's grid.
        local_box = np.array([field_.origin - margin_m, field_.upper + margin_m])
        corners = np.array([[local_box[i, 0], local_box[j, 1], local_box[k, 2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
        world_box = transform_points(placed.T_world_stone, corners)
        first = np.clip(np.floor((world_box.min(axis=0) - lower) / spacing_m).astype(int), 0, counts)
        last = np.clip(np.ceil((world_box.max(axis=0) - lower) / spacing_m).astype(int) + 1, 0, counts)
        if np.any(last <= first):
            continue
        block = tuple(slice(a, b) for a, b in zip(first, last))
        local = transform_points(np.linalg.inv(placed.T_world_stone), grid[block].reshape(-1, 3))
        near = np.all((local >= local_box[0]) & (local <= local_box[1]), axis=1)
        if near.any():
            values, _ = field_.sample(local[near])
            rigid_block = d_rigid[block].reshape(-1)
            rigid_block[near] = np.minimum(rigid_block[near], values)
            d_rigid[block] = rigid_block.reshape(d_rigid[block].shape)
    rigid_points = [transform_points(p.T_world_stone, p.stone.low_vertices) for p in scene.placed]
    return SearchSpace(
        wall=DistanceField(origin=lower, spacing_m=spacing_m, values=d_wall.reshape(shape)),
        rigid=DistanceField(origin=lower, spacing_m=spacing_m, values=d_rigid),
        rigid_points=np.concatenate(rigid_points) if rigid_points else np.zeros((0, 3)),
    )


@dataclass(frozen=True, kw_only=True)
class RegistrationResult:
    """A registered candidate pose and how it got there."""

    T_world_stone: np.ndarray
    """(4, 4) final pose."""
    converged: bool
    """Pose change fell below the convergence threshold before n_iter."""
    iterations: int
    rmse_m: float
    """Foot-point RMSE over the matched points J at the final pose (inf if none matched)."""
    in_equilibrium: bool
    """Eq. 7 at the final pose."""
    penetration_m: float
    """Deepest sample point inside a rigid object at the final pose (0 if none)."""
    contacts: int
    """Contact points (after voxel subsampling) at the final pose."""
    stop_reason: str
    """One of STOP_REASONS."""


@dataclass(frozen=True, kw_only=True)
class RegistrationBatch:
    """Registered candidates, one entry per input pose, in input order (see :meth:`ranked`)."""

    T_world_stone: np.ndarray
    """(N, 4, 4) final poses."""
    converged: np.ndarray
    """(N,) bool: the pose change fell below the convergence threshold before n_iter."""
    iterations: np.ndarray
    """(N,) int64: iterations run."""
    rmse_m: np.ndarray
    """(N,) foot-point RMSE over the matched points J at the final pose (inf if none matched)."""
    in_equilibrium: np.ndarray
    """(N,) bool: Eq. 7 at the final pose."""
    penetration_m: np.ndarray
    """(N,) deepest sample point inside a rigid object at the final pose (0 if none)."""
    contacts: np.ndarray
    """(N,) int64: contact points (after voxel subsampling) at the final pose."""
    stop_reason: np.ndarray
    """(N,) int8: index into STOP_REASONS."""

    def __len__(self) -> int:
        return len(self.rmse_m)

    def __getitem__(self, index: int) -> RegistrationResult:
        return RegistrationResult(
            T_world_stone=self.T_world_stone[index], converged=bool(self.converged[index]),
            iterations=int(self.iterations[index]), rmse_m=float(self.rmse_m[index]),
            in_equilibrium=bool(self.in_equilibrium[index]), penetration_m=float(self.penetration_m[index]),
            contacts=int(self.contacts[index]), stop_reason=STOP_REASONS[int(self.stop_reason[index])],
        )

    def ranked(self, *, max_penetration_m: float = 0.01) -> np.ndarray:
        """(N,) indices by increasing foot-point RMSE (paper: "sorted by the foot-point distance
        RMSE"; the top n_top go to the physics check), the candidates that still penetrate a
        rigid object by more than ``max_penetration_m`` after all of them: the paper's TICR
        never leaves a penetration, so its ranking is among penetration-free poses (a stone sunk
        into its neighbours has many foot points close by and a deceptively small RMSE). Ties
        keep input order."""
        return np.lexsort((self.rmse_m, self.penetration_m > max_penetration_m))


def stone_samples(stone: Stone, *, config: RegistrationConfig = RegistrationConfig(), seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Sample points (P, 3) and outward normals on the stone (stone frame) at D_p, capped."""
    count = int(np.clip(np.ceil(config.sample_density_per_m2 * stone.mass.surface_area_m2), 50, config.max_sample_points))
    points, normals, _ = sample_surface(stone.vertices, stone.faces, count, rng=np.random.default_rng(seed))
    return points, normals


def register(
    stone: Stone,
    T_world_stone: np.ndarray,
    space: SearchSpace,
    *,
    method: str = "ticr",
    config: RegistrationConfig = RegistrationConfig(),
    samples: tuple[np.ndarray, np.ndarray] | None = None,
) -> RegistrationResult:
    """Register one ``stone`` from ``T_world_stone`` into the search space by TICR or plain ICP
    (:func:`register_batch` with one candidate)."""
    batch = register_batch([stone], np.zeros(1, dtype=np.int64), np.asarray(T_world_stone, dtype=float)[None], space,
                           method=method, config=config, samples=None if samples is None else [samples])
    return batch[0]


def register_batch(
    stones: Sequence[Stone],
    stone_index: np.ndarray,
    T_world_stone: np.ndarray,
    space: SearchSpace,
    *,
    method: str = "ticr",
    config: RegistrationConfig = RegistrationConfig(),
    samples: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
    workers: int = 1,
    executor: Executor | None = None,
    keep_fraction: float | np.ndarray = 1.0,
    progress: Callable[[int, int], None] | None = None,
) -> RegistrationBatch:
    """Register many candidates: stone ``stones[stone_index[i]]`` from pose ``T_world_stone[i]``.

    Args:
        stones: the inventory the candidates draw from.
        stone_index: (N,) int, into ``stones``.
        T_world_stone: (N, 4, 4) seed poses (e.g. :class:`~drystone.planning.seeding.Seeds`).
        space: the search space's fields, built once per planning iteration.
        method: "ticr" or "icp" (the baseline).
        samples: per stone of ``stones``, its (P, 3) sample points and normals, stone frame
            (default :func:`stone_samples`).
        workers: local processes to spread the batches over (1: this process; each worker
            receives the search space once), when no ``executor`` is given.
        executor: where the batches run (:mod:`drystone.planning.executor`).
        keep_fraction: in (0, 1]: only this best fraction is wanted (the caller keeps the top
            n_top by RMSE): at ``config.early_drops`` the clearly worse ones stop ("dropped"; the
            paper registers every seed to the end). 1: none is dropped. A (len(stones),) array:
            each stone's own fraction, its candidates ranked among themselves.
        progress: called with (candidates done, total) after each batch.

    Returns:
        The registered candidates in input order.
    """
    if method not in METHODS:
        raise ValueError(f"method must be 'ticr' or 'icp', got {method!r}")
    stone_index = np.asarray(stone_index, dtype=np.int64)
    T_world_stone = np.asarray(T_world_stone, dtype=float)
    if stone_index.ndim != 1 or T_world_stone.shape != (len(stone_index), 4, 4):
        raise InputError(f"stone_index must be (N,) and T_world_stone (N, 4, 4), got {stone_index.shape} and {T_world_stone.shape}")
    if len(stone_index) and (stone_index.min() < 0 or stone_index.max() >= len(stones)):
        raise InputError(f"stone_index must lie in [0, {len(stones)}), got values in [{stone_index.min()}, {stone_index.max()}]")
    if samples is not None and len(samples) != len(stones):
        raise InputError(f"samples must hold one (points, normals) pair per stone ({len(stones)}), got {len(samples)}")
    if workers < 1:
        raise InputError(f"workers must be >= 1, got {workers}")
    keep_fraction = np.broadcast_to(np.asarray(keep_fraction, dtype=float), (len(stones),))
    if np.any(~(keep_fraction > 0.0) | (keep_fraction > 1.0)):
        raise InputError(f"keep_fraction must lie in (0, 1], got values in [{keep_fraction.min()}, {keep_fraction.max()}]")
    count = len(stone_index)
    if samples is None:
        used = set(np.unique(stone_index).tolist())
        samples = [stone_samples(stones[i], config=config) if i in used else (np.zeros((0, 3)), np.zeros((0, 3)))
                   for i in range(len(stones))]
    points, normals, valid = _pad_samples(samples)
    inventory = _Inventory(points=points, normals=normals, valid=valid,
                           length_scale_m=np.array([0.5 * float(s.form.dimensions_m[0]) for s in stones]),
                           fields=_PackedFields.of([s.distance_field for s in stones]),
                           half_extents_m=np.array([np.abs(s.vertices).max(axis=0) for s in stones]))

    out = _empty_batch(count)
    chunks = [np.arange(start, min(start + config.batch_size, count)) for start in range(0, count, config.batch_size)]
    executor = executor if executor is not None else LocalExecutor(workers)
    shared = dict(inventory=inventory, space=space, ticr=method == "ticr", config=config, keep_fraction=keep_fraction)
    if count and getattr(executor, "workers", 1) > 1:
        _ready_kernels(stone_index[:1], T_world_stone[:1], shared)
    done = 0
    for chunk, result in zip(chunks, executor.map_shared(_register_chunk, ((stone_index[c], T_world_stone[c]) for c in chunks),
                                                          shared)):
        for key, value in result.items():
            out[key][chunk] = value
        done += len(chunk)
        if progress is not None:
            progress(done, count)
    return RegistrationBatch(**out)


_kernels_ready = set()


def _ready_kernels(stone_index: np.ndarray, T_world_stone: np.ndarray, shared: dict) -> None:
    """Register one candidate here, once per process and method, before the batches go to worker
    processes: numba then compiles the kernels (about 35 s on 2 cores, the first time on a
    machine) or loads them from its cache (a second) in this process, and forked workers inherit
    them instead of each compiling or loading its own."""
    key = bool(shared["ticr"])
    if key not in _kernels_ready:
        _register_chunk((stone_index, T_world_stone), **shared)
        _kernels_ready.add(key)


@dataclass(frozen=True, kw_only=True)
class _PackedFields:
    """Several distance fields (one per stone, each its own grid) in one flat array, so that
    points of many stones are interpolated in one vectorised pass instead of one call per stone.
    Gives what :meth:`DistanceField.sample` gives, field by field (the test oracle)."""

    values: np.ndarray
    """(sum of node counts,) float32: every field's values, flattened, one after another."""
    offset: np.ndarray
    """(S,) int64: where each field's values start."""
    origin: np.ndarray
    """(S, 3) grid origins."""
    upper: np.ndarray
    """(S, 3) last grid nodes."""
    spacing_m: np.ndarray
    """(S,) grid spacings."""
    shape: np.ndarray
    """(S, 3) int64 node counts."""

    @classmethod
    def of(cls, fields: Sequence[DistanceField]) -> _PackedFields:
        sizes = np.array([f.values.size for f in fields], dtype=np.int64)
        return cls(values=np.concatenate([f.values.reshape(-1) for f in fields]) if len(fields) else np.zeros(0, np.float32),
                   offset=np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64),
                   origin=np.array([f.origin for f in fields]).reshape(-1, 3),
                   upper=np.array([f.upper for f in fields]).reshape(-1, 3),
                   spacing_m=np.array([f.spacing_m for f in fields]),
                   shape=np.array([f.shape for f in fields], dtype=np.int64).reshape(-1, 3))

    def sample(self, field_index: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,) values and (N, 3) gradients of field ``field_index[k]`` at ``points[k]`` (its frame)."""
        origin, upper, shape = (np.take(a, field_index, axis=0) for a in (self.origin, self.upper, self.shape))
        spacing = self.spacing_m[field_index]
        clamped = np.minimum(np.maximum(points, origin), upper)  # np.clip, without its overhead
        outside = points - clamped
        outside_distance = np.sqrt(np.einsum("ij,ij->i", outside, outside))
        far = outside_distance > 0
        u = (clamped - origin) / spacing[:, None]
        i0 = np.minimum(np.floor(u).astype(np.int64), shape - 2)
        t = u - i0
        sy = shape[:, 2]
        sx = shape[:, 1] * sy
        base = self.offset[field_index] + (i0[:, 0] * shape[:, 1] + i0[:, 1]) * sy + i0[:, 2]
        value, gradient = trilinear(self.values, base, sx, sy, t, spacing)
        if far.any():
            value = value + outside_distance
            gradient[far] = outside[far] / outside_distance[far, None]
        return value.astype(float, copy=False), gradient


@dataclass(frozen=True, kw_only=True)
class _Inventory:
    """What registration needs of each stone, stacked: samples padded to one width."""

    points: np.ndarray
    """(S, P, 3) sample points, stone frames."""
    normals: np.ndarray
    """(S, P, 3) their outward normals."""
    valid: np.ndarray
    """(S, P) bool: real samples (the rest is padding)."""
    length_scale_m: np.ndarray
    """(S,) L of Eq. 7's torque weighing: half the stone's longest dimension."""
    fields: _PackedFields
    """The stones' own distance fields (from digitization), stone frames."""
    half_extents_m: np.ndarray
    """(S, 3) half the extent of each stone's axis-aligned box in its frame (about its centroid:
    the largest |coordinate| of its vertices along each axis)."""


def _empty_batch(count: int) -> dict[str, np.ndarray]:
    return dict(T_world_stone=np.zeros((count, 4, 4)), converged=np.zeros(count, bool), iterations=np.zeros(count, np.int64),
                rmse_m=np.zeros(count), in_equilibrium=np.zeros(count, bool), penetration_m=np.zeros(count),
                contacts=np.zeros(count, np.int64), stop_reason=np.zeros(count, np.int8))


def _pad_samples(samples: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stack per-stone samples into (S, P_max, 3) points and normals and a (S, P_max) validity mask."""
    width = max((len(p) for p, _ in samples), default=1)
    points = np.zeros((len(samples), width, 3))
    normals = np.zeros((len(samples), width, 3))
    normals[..., 2] = 1.0  # padding: any unit normal, masked out everywhere
    valid = np.zeros((len(samples), width), dtype=bool)
    for i, (p, n) in enumerate(samples):
        points[i, : len(p)] = p
        normals[i, : len(p)] = n
        valid[i, : len(p)] = True
    return points, normals, valid


@dataclass(frozen=True)
class _Foot:
    """Sample points of a batch at its current poses and their foot points, all (B, P, ...)."""

    p: np.ndarray
    """(B, P, 3) sample points, world frame."""
    d: np.ndarray
    """(B, P) signed distance to the free space's boundary (positive outside it)."""
    n_q: np.ndarray
    """(B, P, 3) outward normal of the free space at the foot point."""
    on_rigid: np.ndarray
    """(B, P) the foot point is on a rigid object."""
    matched: np.ndarray
    """(B, P) in J: compatible normals and within d_i."""
    contact: np.ndarray
    """(B, P) a rigid foot point within d_c (or the point is inside the object)."""


def _foot_points(T: np.ndarray, points: np.ndarray, normals: np.ndarray, valid: np.ndarray, space: SearchSpace,
                 config: RegistrationConfig) -> _Foot:
    R, t = T[:, :3, :3], T[:, :3, 3]
    Rt = R.transpose(0, 2, 1)
    p = np.matmul(points, Rt) + t[:, None, :]
    n_p = np.matmul(normals, Rt)
    d, n_q, on_rigid = space.query(p.reshape(-1, 3))
    d, n_q, on_rigid = d.reshape(valid.shape), n_q.reshape(p.shape), on_rigid.reshape(valid.shape)
    within = valid & (np.abs(d) <= config.match_distance_m)
    matched = within & (np.einsum("bpi,bpi->bp", n_p, n_q) >= 0)
    contact = valid & on_rigid & (d >= -config.contact_distance_m) & (d <= config.match_distance_m)
    return _Foot(p=p, d=d, n_q=n_q, on_rigid=on_rigid, matched=matched, contact=contact)


def _equilibria(foot: _Foot, centroids: np.ndarray, length_scale_m: np.ndarray,
                config: RegistrationConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. 7 for each candidate of a batch: (B,) in equilibrium, (B, 3) omega (zeros when balanced
    or without contact) and (B,) contact count after the voxel subsample."""
    group, point = np.nonzero(foot.contact)
    cp, cn, cg = voxel_subsample_groups(foot.p[group, point], -foot.n_q[group, point], group, config.equilibrium.contact_voxel_m)
    ok, axes = equilibria_of_groups(cp, cn, cg, centroids, length_scale_m, config.equilibrium)
    return ok, axes, np.bincount(cg, minlength=len(centroids))


def _qp(H: np.ndarray, f: np.ndarray, A: np.ndarray, upper_A: np.ndarray, lower: np.ndarray, upper: np.ndarray, *,
        soft: bool) -> tuple[np.ndarray | None, bool]:
    """argmin 1/2 x'Hx + f'x s.t. A x <= upper_A, lower <= x <= upper (daqp).

    Returns (x, every row of A satisfied). With ``soft`` the rows of A may be violated, at a cost
    that dominates the objective (the least-squares violation is found first); the bounds never
    are. Without it, x is None when the rows cannot all hold."""
    import daqp

    n = len(f)
    bu = np.concatenate([upper, upper_A])
    bl = np.concatenate([lower, np.full(len(upper_A), -1e30)])
    sense = np.zeros(n + len(upper_A), dtype=np.int32)
    if soft:
        sense[n:] = 8  # DAQP: soft constraint
    x, _, exitflag, _ = daqp.solve(H, f, np.ascontiguousarray(A), bu, bl, sense)
    if exitflag < 1:
        return None, False
    return np.asarray(x), exitflag == 1


def _step(H: np.ndarray, f: np.ndarray, A: np.ndarray, b: np.ndarray, row_points: np.ndarray, axis: np.ndarray | None,
          phi: float, step_m: float, config: RegistrationConfig) -> np.ndarray:
    """One constrained step x = (a, t) of Eq. 8: A x <= b (soft if they contradict), the trust
    region (``step_m`` of translation, max_step_rad of rotation), and with ``axis`` the rotation
    about omega by at least phi if that keeps A x <= b. ``row_points`` (M, 3) are the points of
    the rows.

    Most rows are far from active; they are added only once a solution violates them
    (constraint generation), starting from the rows with the least slack."""
    upper = np.array([config.max_step_rad] * 3 + [step_m] * 3)
    lower = -upper
    reduce = None
    if axis is not None:
        # Rotation only about omega, by at least phi: x = (s omega, t) with phi <= s. The reduced
        # objective and bounds are the same in every round: made once.
        reduce = np.zeros((6, 4))
        reduce[:3, 0] = axis
        reduce[3:, 1:] = np.eye(3)
        H_reduced, f_reduced = reduce.T @ H @ reduce, reduce.T @ f
        lower_reduced = np.array([min(phi, config.max_step_rad)] + [-step_m] * 3)
        upper_reduced = np.array([config.max_step_rad] + [step_m] * 3)
    taken = b <= _INITIAL_SLACK_M
    rows = np.flatnonzero(taken)
    for _ in range(_CONSTRAINT_ROUNDS):
        if reduce is not None:
            x, feasible = _qp(H_reduced, f_reduced, A[rows] @ reduce, b[rows], lower_reduced, upper_reduced, soft=False)
            if feasible:
                x = reduce @ x
            else:
                reduce = None  # give up the forced rotation, keep the rows found so far
        if reduce is None:
            x, feasible = _qp(H, f, A[rows], b[rows], lower, upper, soft=False)
            if not feasible:
                # The rows contradict: least violation (soft rows), on one row per voxel (the
                # one demanding most), which keeps the soft problem small.
                soft_rows = _one_per_voxel(rows, b, row_points, _SOFT_VOXEL_M)
                x, _ = _qp(H, f, A[soft_rows], b[soft_rows], lower, upper, soft=True)
                return np.zeros(6) if x is None else x
        violated = (A @ x - b > _ROW_TOLERANCE_M) & ~taken
        if not violated.any():
            break
        taken |= violated
        rows = np.flatnonzero(taken)
    return x


def _one_per_voxel(rows: np.ndarray, b: np.ndarray, points: np.ndarray, voxel_m: float) -> np.ndarray:
    """Of ``rows``, the one with the smallest bound b (most demanding) in each voxel of its point,
    in the voxels' (x, y, z) order. The voxel's three indices become one number: sorting on it
    instead of on the three took a fifth less time (the 4204 calls of 512 demo-wall candidates)."""
    if len(rows) == 0:
        return rows
    cells = np.floor(points[rows] / voxel_m).astype(np.int64)
    cells -= cells.min(axis=0)
    span = cells.max(axis=0) + 1
    key = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
    order = np.lexsort((b[rows], key))
    sorted_key = key[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = sorted_key[1:] != sorted_key[:-1]
    return rows[order[first]]


_SOFT_VOXEL_M = 0.2
"""Voxel of the soft rows' subsample. Soft solves were 71 % of DAQP's time (median 86 rows and 70
active-set iterations, about 0.4 ms each, at 0.1 m, the contact voxel of Eq. 7). Measured on 3000
seeds of the planner benchmark's wall (keep 1/4, top 750 dropped in physics): 0.1 m 71.5 s of CPU
and 214 survivors, 0.15 m 67.0 s / 203, 0.2 m 57.7 s / 248, 0.25 m 60.1 s / 224, 0.3 m 61.2 s /
229; on 2048 other seeds 0.2 m 168 survivors of 512 against 159."""
_SOFT_WEIGHT = 1e6
"""Cost of a soft row's squared violation (metres^2) in the step's QP where the rows contradict:
far above the fit's (the squared foot-point distances of a few hundred points), so that the
least violation is found first."""
_INITIAL_SLACK_M = 0.01
"""Rows with at most this slack at the current pose start the constraint generation."""
_ROW_TOLERANCE_M = 1e-4
"""A row violated by more than this is added to the next round."""
_CONSTRAINT_ROUNDS = 4
"""Rounds of constraint generation (the last solution is taken if rows are still violated)."""
_RANK_PENETRATION_M = 0.01
"""Penetration beyond which a candidate ranks after every penetration-free one (ranked's default)."""
_STEP_SETTINGS = dict(soft_weight=_SOFT_WEIGHT, initial_slack_m=_INITIAL_SLACK_M, row_tolerance_m=_ROW_TOLERANCE_M,
                      rounds=_CONSTRAINT_ROUNDS, soft_voxel_m=_SOFT_VOXEL_M)
"""The compiled step's settings (least_squares.constrained_steps), those of :func:`_step`."""
_PENETRATION_PROGRESS_M = 1e-3
"""A reduction of the deepest penetration by less than this is no progress (stuck_iterations)."""


def _sin_angle(R: np.ndarray) -> np.ndarray:
    """(B,) sin of the angle of each (B, 3, 3) rotation (Eq. 14: |w sin(theta)|)."""
    w = 0.5 * np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    return np.sqrt(np.einsum("bi,bi->b", w, w))


def _rotations(a: np.ndarray) -> np.ndarray:
    """(B, 3, 3) rotations by |a_b| about a_b (Rodrigues), identity where a_b = 0."""
    angle = np.sqrt(np.einsum("bi,bi->b", a, a))
    k = a / np.maximum(angle, 1e-300)[:, None]
    K = np.zeros((len(a), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    sin, cos = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + sin * K + (1.0 - cos) * (K @ K)


def _reverse_rows(tree, rigid_points: np.ndarray, fields: _PackedFields, half_extents_m: np.ndarray,
                  stone_index: np.ndarray, T: np.ndarray, radius_m: np.ndarray,
                  reach_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Non-penetration rows for the rigid points near each candidate, against its own field.

    The candidate at pose T has signed distance phi(q) at a rigid point q and outward gradient g
    (world); a step x = (a, t) moves q relative to the stone by -(a x (q - c) + t), so phi' ~
    phi - g . (a x (q - c) + t) >= 0 is the row [(q - c) x g, g] . x <= phi. For each candidate
    (B poses T of stones ``stone_index``) the points within ``reach_m`` of the stone (those a step
    can reach): rows (K, 6), phi (K,), points (K, 3), candidate b's in [bounds[b], bounds[b + 1])
    of the (B + 1,) bounds; every stone's field is interpolated in one pass.

    The tree query is scipy's; the rest is one compiled loop over the found points
    (:func:`_reverse_rows_kernel`), which makes none of the (K, 3) temporaries of the vectorised
    version it replaced (2.4 s against 5.1 s under the profiler on 2048 planner-benchmark seeds,
    most of the old time in gathering rows and rotating them block by block). Caching each
    candidate's neighbours across iterations saved nothing: the tree query is a sixth of this
    function.
    """
    c = T[:, :3, 3]
    R = np.ascontiguousarray(T[:, :3, :3])
    found = tree.query_ball_point(c, radius_m + reach_m, return_sorted=False)
    counts = np.fromiter((len(f) for f in found), dtype=np.int64, count=len(found))
    index = np.fromiter(itertools.chain.from_iterable(found), dtype=np.int64, count=int(counts.sum()))
    # Only points within reach of the stone's box can reach the stone in one step.
    limit = half_extents_m[stone_index] + reach_m[:, None]
    rows, phi, kept, owner_counts = _reverse_rows_kernel(
        index, counts, rigid_points, np.ascontiguousarray(c), R, limit, np.asarray(reach_m, dtype=float), stone_index,
        fields.values, fields.offset, fields.origin, fields.upper, fields.spacing_m, fields.shape)
    bounds = np.concatenate([[0], np.cumsum(owner_counts)])
    return rows, phi, np.take(rigid_points, kept, axis=0), bounds


@numba.njit(cache=True)
def _reverse_rows_kernel(index: np.ndarray, counts: np.ndarray, rigid_points: np.ndarray, c: np.ndarray, R: np.ndarray,
                         limit: np.ndarray, reach_m: np.ndarray, field_of: np.ndarray, values: np.ndarray, offset: np.ndarray,
                         origin: np.ndarray, upper: np.ndarray, spacing: np.ndarray,
                         shape: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover
    """The loop of :func:`_reverse_rows` over candidate b's found points ``index`` (counts[b]
    of them, in order): q - c into the stone's frame, the box test against ``limit``, the
    stone's field (packed, :class:`_PackedFields`) and the reach test, the row. Returns rows
    (K, 6), phi (K,), the kept points' indices (K,) and (B,) counts per candidate."""
    total = len(index)
    rows = np.empty((total, 6))
    phi = np.empty(total)
    kept = np.empty(total, dtype=np.int64)
    owner_counts = np.zeros(len(counts), dtype=np.int64)
    local = np.empty(3)
    gradient = np.empty(3)
    k = 0
    position = 0
    for b in range(len(counts)):
        s = field_of[b]
        for _ in range(counts[b]):
            i = index[position]
            position += 1
            o0, o1, o2 = rigid_points[i, 0] - c[b, 0], rigid_points[i, 1] - c[b, 1], rigid_points[i, 2] - c[b, 2]
            inside = True
            for d in range(3):  # R^T (q - c)
                local[d] = R[b, 0, d] * o0 + R[b, 1, d] * o1 + R[b, 2, d] * o2
                inside = inside and abs(local[d]) <= limit[b, d]
            if not inside:
                continue
            value = _trilinear_at(values, offset[s], origin[s], upper[s], spacing[s], shape[s], local, gradient)
            if value > reach_m[b]:
                continue
            g0 = R[b, 0, 0] * gradient[0] + R[b, 0, 1] * gradient[1] + R[b, 0, 2] * gradient[2]
            g1 = R[b, 1, 0] * gradient[0] + R[b, 1, 1] * gradient[1] + R[b, 1, 2] * gradient[2]
            g2 = R[b, 2, 0] * gradient[0] + R[b, 2, 1] * gradient[1] + R[b, 2, 2] * gradient[2]
            rows[k, 0] = o1 * g2 - o2 * g1  # (q - c) x g, then g
            rows[k, 1] = o2 * g0 - o0 * g2
            rows[k, 2] = o0 * g1 - o1 * g0
            rows[k, 3], rows[k, 4], rows[k, 5] = g0, g1, g2
            phi[k] = value
            kept[k] = i
            owner_counts[b] += 1
            k += 1
    return rows[:k], phi[:k], kept[:k], owner_counts


@numba.njit(cache=True)
def _free_space_kernel(wall: np.ndarray, rigid: np.ndarray, origin: np.ndarray, upper: np.ndarray, spacing: float,
                       shape: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover
    """:meth:`SearchSpace.query` point by point, both fields (flat, one grid) interpolated in
    one compiled loop."""
    count = len(points)
    distance = np.empty(count)
    normal = np.empty((count, 3))
    on_rigid = np.empty(count, dtype=np.bool_)
    g_wall = np.empty(3)
    g_rigid = np.empty(3)
    for i in range(count):
        d_wall = _trilinear_at(wall, 0, origin, upper, spacing, shape, points[i], g_wall)
        d_rigid = _trilinear_at(rigid, 0, origin, upper, spacing, shape, points[i], g_rigid)
        rigid_wins = -d_rigid >= d_wall - spacing  # the ground wins a tie (query_reference)
        on_rigid[i] = rigid_wins
        if rigid_wins:
            distance[i] = -d_rigid
            g0, g1, g2 = -g_rigid[0], -g_rigid[1], -g_rigid[2]
        else:
            distance[i] = d_wall
            g0, g1, g2 = g_wall[0], g_wall[1], g_wall[2]
        norm = max(np.sqrt(g0 * g0 + g1 * g1 + g2 * g2), 1e-12)
        normal[i, 0], normal[i, 1], normal[i, 2] = g0 / norm, g1 / norm, g2 / norm
    return distance, normal, on_rigid


@numba.njit(cache=True)
def _trilinear_at(values: np.ndarray, offset: int, origin: np.ndarray, upper: np.ndarray, spacing: float, shape: np.ndarray,
                  point: np.ndarray, gradient: np.ndarray) -> float:  # pragma: no cover - compiled
    """Value at ``point`` of the distance field stored flat in ``values[offset:]`` (its grid's
    origin, last node, spacing and (3,) node counts), its gradient written into ``gradient``:
    what DistanceField.sample gives one point (trilinear inside the box; outside, the value at
    the nearest box point plus the distance to it, and the direction away from it)."""
    p0, p1, p2 = point[0], point[1], point[2]
    k0, k1, k2 = min(max(p0, origin[0]), upper[0]), min(max(p1, origin[1]), upper[1]), min(max(p2, origin[2]), upper[2])
    u0, u1, u2 = (k0 - origin[0]) / spacing, (k1 - origin[1]) / spacing, (k2 - origin[2]) / spacing
    i0, i1, i2 = min(np.int64(np.floor(u0)), shape[0] - 2), min(np.int64(np.floor(u1)), shape[1] - 2), min(
        np.int64(np.floor(u2)), shape[2] - 2)
    tx, ty, tz = u0 - i0, u1 - i1, u2 - i2
    sy = shape[2]
    sx = shape[1] * sy
    base = offset + (i0 * shape[1] + i1) * sy + i2
    c000, c100, c010, c110 = values[base], values[base + sx], values[base + sy], values[base + sx + sy]
    c001, c101, c011, c111 = values[base + 1], values[base + sx + 1], values[base + sy + 1], values[base + sx + sy + 1]
    x00, x10, x01, x11 = c100 - c000, c110 - c010, c101 - c001, c111 - c011
    c00, c10, c01, c11 = c000 + tx * x00, c010 + tx * x10, c001 + tx * x01, c011 + tx * x11
    c0, c1 = c00 + ty * (c10 - c00), c01 + ty * (c11 - c01)
    value = c0 + tz * (c1 - c0)
    dx0, dx1 = x00 + ty * (x10 - x00), x01 + ty * (x11 - x01)
    dy0, dy1 = c10 - c00, c11 - c01
    gradient[0] = (dx0 + tz * (dx1 - dx0)) / spacing
    gradient[1] = (dy0 + tz * (dy1 - dy0)) / spacing
    gradient[2] = (c1 - c0) / spacing
    o0, o1, o2 = p0 - k0, p1 - k1, p2 - k2
    outside_sq = o0 * o0 + o1 * o1 + o2 * o2
    if outside_sq > 0.0:
        distance = np.sqrt(outside_sq)
        value += distance
        gradient[0], gradient[1], gradient[2] = o0 / distance, o1 / distance, o2 / distance
    return value


def _cross_into(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    """out[..., :3] = a x b for (..., 3) arrays: np.cross's products and differences, in its order
    (the same digits), written in place instead of through its copies and a concatenation."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    np.multiply(a1, b2, out=out[..., 0])
    out[..., 0] -= a2 * b1
    np.multiply(a2, b0, out=out[..., 1])
    out[..., 1] -= a0 * b2
    np.multiply(a0, b1, out=out[..., 2])
    out[..., 2] -= a1 * b0


def _reverse_penetration(phi: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """(B,) deepest penetration max(0, -min phi) of each candidate's rigid points (_reverse_rows)."""
    out = np.zeros(len(bounds) - 1)
    nonempty = np.flatnonzero(np.diff(bounds) > 0)
    if len(nonempty):
        out[nonempty] = np.maximum(0.0, -np.minimum.reduceat(phi, bounds[nonempty]))
    return out


@dataclass
class _ChunkState:
    """Per-candidate state of one batch while it registers (arrays of length B)."""

    T: np.ndarray
    phi: np.ndarray
    previous_axis: np.ndarray
    penetration: np.ndarray
    """Deepest penetration at the last iteration (both directions)."""


def _group_steps(idx: np.ndarray, width: int, state: _ChunkState, *, stone_index: np.ndarray, inventory: _Inventory,
                 space: SearchSpace, tree, radius: np.ndarray, ticr: bool,
                 config: RegistrationConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One iteration's steps (len(idx), 6) for candidates ``idx`` of a batch on their first
    ``width`` sample points; also whether each had no foot point (lost), its penetration, its
    foot-point RMSE and whether it was in equilibrium (TICR; False for ICP), all before the step."""
    stones = stone_index[idx]
    points, normals, valid = (inventory.points[stones, :width], inventory.normals[stones, :width],
                              inventory.valid[stones, :width])
    T = state.T
    step_m = np.full(len(idx), config.max_step_m)
    if ticr:
        step_m = np.clip(state.penetration[idx], config.max_step_m, max(config.max_step_m, config.max_escape_step_m))
    # A point moves at most this far in one step (translation plus rotation about the centroid):
    # only points that close to a boundary can reach it, so only they need a constraint row.
    reach = step_m + config.max_step_rad * radius[idx]
    foot = _foot_points(T[idx], points, normals, valid, space, config)
    c = T[idx, :3, 3]
    rows = np.empty(foot.p.shape[:2] + (6,))  # d(residual)/d(a, t), Eq. 9: [(p - c) x n_q, n_q]
    _cross_into(foot.p - c[:, None, :], foot.n_q, rows)
    rows[..., 3:] = foot.n_q
    if ticr:
        weights = np.where(foot.on_rigid, config.rigid_weight, config.surface_weight) * foot.matched
    else:
        weights = foot.matched.astype(float)
    weighted = rows * weights[..., None]
    H = np.matmul(weighted.transpose(0, 2, 1), weighted) + 1e-9 * np.eye(6)
    f = np.matmul(weighted.transpose(0, 2, 1), (weights * foot.d)[..., None])[..., 0]
    lost = ~foot.matched.any(axis=1)
    rmse = np.sqrt(np.where(foot.matched, foot.d**2, 0.0).sum(axis=1) / np.maximum(foot.matched.sum(axis=1), 1))
    if not ticr:
        steps, _ = constrained_steps(H, f, np.zeros((0, 6)), np.zeros(0), np.zeros((0, 3)),
                                     np.zeros(len(idx) + 1, dtype=np.int64), np.zeros((len(idx), 3)),
                                     np.zeros(len(idx), dtype=bool), np.zeros(len(idx)), step_m, config.max_step_rad,
                                     **_STEP_SETTINGS)
        return steps, lost, np.zeros(len(idx)), rmse, np.zeros(len(idx), dtype=bool)

    balanced, axes, counts = _equilibria(foot, c, inventory.length_scale_m[stones], config)
    has_axis = (counts > 0) & ~balanced & (np.abs(axes).sum(axis=1) > 0)
    reversed_ = has_axis & (np.einsum("bi,bi->b", axes, state.previous_axis[idx]) < 0)
    state.phi[idx[reversed_]] *= 0.5  # omega reversed: halve the forced rotation (paper)
    state.previous_axis[idx[has_axis]] = axes[has_axis]
    near = (foot.d >= -reach[:, None]) & valid & (foot.d <= config.match_distance_m)
    rigid_rows = near & foot.on_rigid  # zero penetration into rigid objects
    wall_rows = near & ~foot.on_rigid & (foot.d >= config.penetration_allowance_m - reach[:, None])  # at most d_p
    reverse_all, phi_all, q_all, reverse_bounds = (
        _reverse_rows(tree, space.rigid_points, inventory.fields, inventory.half_extents_m, stones, T[idx], radius[idx], reach)
        if tree is not None else (np.zeros((0, 6)), np.zeros(0), np.zeros((0, 3)), np.zeros(len(idx) + 1, dtype=np.int64)))
    # Every candidate's constraint rows at once, candidate by candidate (rigid, wall, then the
    # reverse rows, each in point order). Penetrating points must come out (within one step's
    # reach); the wall rows are scaled by psi so that, where the rows contradict, the rigid ones prevail.
    # Flat (candidate, point) indices and np.take: gathering rows this way is three times faster
    # than fancy indexing with numpy 2.4 (the same values).
    width_p = rows.shape[1]
    fr, fw = np.flatnonzero(rigid_rows), np.flatnonzero(wall_rows)
    jr, jw = fr // width_p, fw // width_p
    jv = np.repeat(np.arange(len(idx)), np.diff(reverse_bounds))
    owner = np.concatenate([jr, jw, jv])
    order = np.argsort(owner, kind="stable")  # by candidate; the concatenation's order within one
    rows_flat, d_flat = rows.reshape(-1, 6), foot.d.reshape(-1)
    A_all = np.take(np.concatenate([np.take(rows_flat, fr, axis=0), config.surface_weight * np.take(rows_flat, fw, axis=0),
                                    reverse_all]), order, axis=0)
    b_all = np.concatenate([np.maximum(-d_flat[fr] - config.clearance_m, -step_m[jr]),
                            config.surface_weight * np.maximum(config.penetration_allowance_m - d_flat[fw], -step_m[jw]),
                            np.maximum(phi_all - config.clearance_m, -step_m[jv])])[order]
    p_flat = foot.p.reshape(-1, 3)
    points_all = np.take(np.concatenate([np.take(p_flat, fr, axis=0), np.take(p_flat, fw, axis=0), q_all]), order, axis=0)
    bounds = np.searchsorted(owner[order], np.arange(len(idx) + 1))
    steps, failed = constrained_steps(H, f, A_all, b_all, points_all, bounds, axes, has_axis, state.phi[idx], step_m,
                                      config.max_step_rad, **_STEP_SETTINGS)
    for j in np.flatnonzero(failed):  # a soft QP the compiled solver could not resolve: DAQP
        lo, hi = bounds[j], bounds[j + 1]
        steps[j] = _step(H[j], f[j], A_all[lo:hi], b_all[lo:hi], points_all[lo:hi],
                         axes[j] if has_axis[j] else None, state.phi[idx[j]], step_m[j], config)
    penetration = np.maximum(np.where(valid & foot.on_rigid, foot.d, 0.0).max(axis=1),
                             _reverse_penetration(phi_all, reverse_bounds))
    return steps, lost, penetration, rmse, balanced


def _register_chunk(job: tuple[np.ndarray, np.ndarray], *, inventory: _Inventory, space: SearchSpace, ticr: bool,
                    config: RegistrationConfig, keep_fraction: np.ndarray | float = 1.0) -> dict[str, np.ndarray]:
    """Register one batch of candidates: ``job`` = (B,) stones of ``inventory`` and (B, 4, 4) seed poses.

    Coarse to fine (ARCHITECTURE.md): each candidate iterates on the first
    ``coarse_sample_points`` of its samples (a uniform subsample: they are drawn at random)
    until its pose settles (converges or stalls), then on all of them until it settles again.
    """
    from scipy.spatial import cKDTree

    _retain_freed_memory()
    stone_index, T0 = job
    batch = len(T0)
    width = inventory.points.shape[1]
    coarse_width = min(width, config.coarse_sample_points) if config.coarse_sample_points else width
    state = _ChunkState(T=T0.copy(), phi=np.full(batch, config.min_rotation_rad), previous_axis=np.zeros((batch, 3)),
                        penetration=np.zeros(batch))
    T = state.T
    fine = np.full(batch, coarse_width == width)
    since = np.zeros(batch, dtype=np.int64)  # the iteration the current (coarse or fine) stage started
    active = np.ones(batch, dtype=bool)
    converged = np.zeros(batch, dtype=bool)
    iterations = np.zeros(batch, dtype=np.int64)
    reason = np.full(batch, STOP_REASONS.index("iterations"), dtype=np.int8)
    points, valid = inventory.points[stone_index], inventory.valid[stone_index]
    radius = np.sqrt((np.einsum("bpi,bpi->bp", points, points) * valid).max(axis=1))
    least_penetration = np.full(batch, np.inf)
    least_penetration_iteration = np.zeros(batch, dtype=np.int64)
    tree = cKDTree(space.rigid_points) if ticr and len(space.rigid_points) else None
    history = [(0, T.copy())]  # (iteration, poses after it), recent ones, for the stall test
    last_rmse = np.full(batch, np.inf)
    lifted = np.zeros(batch, dtype=bool)
    best_T = T.copy()
    best_rmse = np.full(batch, np.inf)
    best_iteration = np.zeros(batch, dtype=np.int64)
    last_balanced = np.zeros(batch, dtype=np.int64)
    shared = dict(stone_index=stone_index, inventory=inventory, space=space, tree=tree, radius=radius, ticr=ticr, config=config)
    # The early drops rank the batch as a whole, or each stone's candidates among themselves when
    # the stones have their own fractions (physics_check.stone_shares).
    fraction = np.broadcast_to(np.asarray(keep_fraction, dtype=float), (len(inventory.length_scale_m),))
    if np.all(fraction == fraction[0]):
        drop_groups, drop_fraction = [np.arange(batch)], [float(fraction[0])]
    else:
        drop_groups = [np.flatnonzero(stone_index == s) for s in np.unique(stone_index)]
        drop_fraction = [float(fraction[stone_index[g[0]]]) for g in drop_groups]

    for iteration in range(1, config.max_iterations + 1):
        idx = np.flatnonzero(active)
        if len(idx) == 0:
            break
        iterations[idx] = iteration
        groups = [g for g in (idx[~fine[idx]], idx[fine[idx]]) if len(g)]
        outputs = [_group_steps(g, coarse_width if not fine[g[0]] else width, state, **shared) for g in groups]
        idx = np.concatenate(groups)
        steps, lost, now, rmse_now, balanced_now = (np.concatenate(parts) for parts in zip(*outputs))
        last_rmse[idx] = np.where(lost, np.inf, rmse_now)
        if ticr and config.keep_best_balanced:
            # The best balanced, penetration-free iterate so far (RegistrationConfig.keep_best_balanced).
            good = balanced_now & ~lost & (now <= _RANK_PENETRATION_M) & (rmse_now < best_rmse[idx])
            progress_made = good & (rmse_now < best_rmse[idx] - config.balanced_progress_m)
            best_rmse[idx[good]] = rmse_now[good]
            best_T[idx[good]] = T[idx[good]]
            best_iteration[idx[progress_made]] = iteration
        if ticr:
            last_balanced[idx[balanced_now & ~lost & (now <= _RANK_PENETRATION_M)]] = iteration

        c = T[idx, :3, 3].copy()
        a, t = steps[:, :3], steps[:, 3:]
        T[idx, :3, :3] = _rotations(a) @ T[idx, :3, :3]  # rotate about the centroid, then translate
        T[idx, :3, 3] = c + t
        # Eq. 12-14 between iterations: |t| and sin |a| (the centroid moves by t, turns by |a|).
        angle = np.sqrt(np.einsum("bi,bi->b", a, a))
        settled = (np.sqrt(np.einsum("bi,bi->b", t, t)) < config.convergence[0]) & (
            np.sin(np.minimum(angle, np.pi / 2)) < config.convergence[1])
        active[idx[lost]] = False  # nothing within d_i to register onto: no step was made
        reason[idx[lost]] = STOP_REASONS.index("lost")
        settled &= ~lost
        # Stalled: back (within stall_tolerance) at a pose of 2 to stall_window iterations ago in
        # this stage, i.e. cycling between constraints (a 2-cycle is the common case) or creeping.
        stalled = np.zeros(len(idx), dtype=bool)
        for when, before in history[:-1]:
            moved = np.linalg.norm(T[idx, :3, 3] - before[idx, :3, 3], axis=1)
            turned = _sin_angle(T[idx, :3, :3] @ before[idx, :3, :3].transpose(0, 2, 1))
            stalled |= (moved < config.stall_tolerance[0]) & (turned < config.stall_tolerance[1]) & (when >= since[idx])
        if ticr and config.keep_best_balanced and config.balanced_patience:
            # No better balanced pose for balanced_patience iterations: cycling about a balanced
            # pose that the fit step keeps leaving (RegistrationConfig.balanced_patience).
            stalled |= np.isfinite(best_rmse[idx]) & (iteration - np.maximum(best_iteration[idx], since[idx])
                                                      >= config.balanced_patience)
        if ticr and config.unbalanced_patience:
            stalled |= iteration - np.maximum(last_balanced[idx], since[idx]) >= config.unbalanced_patience
        stalled &= ~settled & ~lost
        refine = (settled | stalled) & ~fine[idx]  # the coarse stage is over: go on with every sample point
        fine[idx[refine]] = True
        since[idx[refine]] = iteration
        finished = ~refine & ~lost
        converged[idx[settled & finished]] = True
        active[idx[(settled | stalled) & finished]] = False
        reason[idx[settled & finished]] = STOP_REASONS.index("converged")
        reason[idx[stalled & finished]] = STOP_REASONS.index("stalled")
        history.append((iteration, T.copy()))
        if len(history) > config.stall_window:
            history.pop(0)
        if ticr:
            state.penetration[idx] = now
            improved = now < least_penetration[idx] - _PENETRATION_PROGRESS_M
            least_penetration[idx[improved]] = now[improved]
            least_penetration_iteration[idx[improved]] = iteration
            stuck = (now > config.stuck_penetration_m) & (
                iteration - least_penetration_iteration[idx] >= config.stuck_iterations) & active[idx]
            if config.lift_when_stuck:
                # A wedged stone's way out is up (its neighbours close in below it): lift it once by
                # its penetration and let registration bring it back down onto them.
                lift = stuck & ~lifted[idx]
                T[idx[lift], 2, 3] += now[lift] + config.contact_distance_m
                lifted[idx[lift]] = True
                least_penetration[idx[lift]] = np.inf
                least_penetration_iteration[idx[lift]] = iteration
                stuck &= ~lift
            active[idx[stuck]] = False
            reason[idx[stuck]] = STOP_REASONS.index("stuck")
        margin = dict(config.early_drops).get(iteration)
        if margin is not None and np.any(fraction * margin < 1.0):
            score = last_rmse + np.where(state.penetration > _RANK_PENETRATION_M, 1e3, 0.0)  # as RegistrationBatch.ranked
            dropped = np.zeros(batch, dtype=bool)
            for group, wanted in zip(drop_groups, drop_fraction):  # each stone's own, or the whole batch
                if wanted * margin >= 1.0:
                    continue
                keep = max(1, int(np.ceil(wanted * margin * len(group))))
                threshold = np.partition(score[group], keep - 1)[keep - 1]
                dropped[group] = score[group] > threshold
            dropped &= active
            active[dropped] = False
            reason[dropped] = STOP_REASONS.index("dropped")

    final = _final_state(T, stone_index, points, valid, radius, inventory, space, tree, config)
    if ticr and config.keep_best_balanced:
        unsettled = (reason == STOP_REASONS.index("iterations")) | (reason == STOP_REASONS.index("stalled"))
        swap = np.flatnonzero(unsettled & np.isfinite(best_rmse)
                              & (~final["in_equilibrium"] | (final["penetration_m"] > _RANK_PENETRATION_M)))
        if len(swap):
            T[swap] = best_T[swap]
            again = _final_state(T[swap], stone_index[swap], points[swap], valid[swap], radius[swap], inventory, space, tree,
                                 config)
            for key, value in again.items():
                final[key][swap] = value
    return dict(T_world_stone=T, converged=converged, iterations=iterations, stop_reason=reason, **final)


_RETAINED_HEAP_BYTES = 256 << 20
"""glibc malloc: freed memory up to this much stays with the process (M_TRIM_THRESHOLD)."""
_HEAP_PAD_BYTES = 64 << 20
"""glibc malloc: the heap grows by at least this much at a time (M_TOP_PAD)."""
_MMAP_THRESHOLD_BYTES = 32 << 20
"""glibc malloc: only allocations above this are their own memory maps (M_MMAP_THRESHOLD)."""
_heap_tuned = False


def _retain_freed_memory() -> None:
    """Keep freed memory in the process instead of returning it to the system (glibc ``mallopt``;
    elsewhere nothing), once per process.

    An iteration of a batch makes hundreds of temporaries of 0.1-10 MB (the batch's sample points:
    distances, gradients, constraint rows). glibc returns a freed block at the top of its heap to
    the system once more than 128 kB (adaptively a few MB) is free there, and serves blocks above
    its map threshold by mmap, so most temporaries come back as fresh pages, each a page fault on
    first touch (about 2 us of CPU here, a virtual machine): 2,000 faults per trilinear
    interpolation of 40,000 points, 3,600 per search-space query. With 256 MB kept, 64 MB heap
    growth and maps only above 32 MB (glibc's largest threshold), registering 512 seeds (keep 1/4)
    makes 24,000 instead of 110,000 faults and spends 0.05 s instead of 0.24 s in the kernel, about
    5 % of its CPU time. Digits are unchanged (allocation only). The memory stays with the process
    (at most the registration's own peak, a few hundred MB), so this is done in the processes that
    register (``_register_chunk``), not at import.
    """
    global _heap_tuned
    if _heap_tuned:
        return
    _heap_tuned = True
    import ctypes

    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError, TypeError):  # not glibc (macOS, Windows): its allocator is left as it is
        return
    M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    mallopt(M_TRIM_THRESHOLD, _RETAINED_HEAP_BYTES)
    mallopt(M_TOP_PAD, _HEAP_PAD_BYTES)
    mallopt(M_MMAP_THRESHOLD, _MMAP_THRESHOLD_BYTES)


def _final_state(T: np.ndarray, stone_index: np.ndarray, points: np.ndarray, valid: np.ndarray, radius: np.ndarray,
                 inventory: _Inventory, space: SearchSpace, tree, config: RegistrationConfig) -> dict[str, np.ndarray]:
    """RMSE over every sample point, equilibrium, contacts and penetration (both directions) at poses T."""
    from scipy.spatial import cKDTree

    normals = inventory.normals[stone_index]
    foot = _foot_points(T, points, normals, valid, space, config)
    in_equilibrium, _, contacts = _equilibria(foot, T[:, :3, 3], inventory.length_scale_m[stone_index], config)
    matched_count = foot.matched.sum(axis=1)
    rmse = np.sqrt(np.where(foot.matched, foot.d**2, 0.0).sum(axis=1) / np.maximum(matched_count, 1))
    rmse[matched_count == 0] = np.inf
    penetration = np.where(valid & foot.on_rigid, foot.d, 0.0).max(axis=1).clip(min=0.0)
    if len(space.rigid_points):
        tree = tree if tree is not None else cKDTree(space.rigid_points)
        _, phi, _, bounds = _reverse_rows(tree, space.rigid_points, inventory.fields, inventory.half_extents_m, stone_index, T,
                                          radius, np.zeros(len(T)))
        penetration = np.maximum(penetration, _reverse_penetration(phi, bounds))
    return dict(rmse_m=rmse, in_equilibrium=in_equilibrium, penetration_m=penetration, contacts=contacts)
