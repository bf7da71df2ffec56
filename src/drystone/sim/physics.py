"""Rigid-body physics of stones: drop one candidate onto a scene, or settle a whole scene.

The engine is MuJoCo (ARCHITECTURE.md: ``mujoco==4.0.1``), behind an interface small enough for
another engine (the paper's Bullet) to sit behind it: `PhysicsBackend` is three methods, `drop`,
`settle` and `close`; `PhysicsWorld` is the MuJoCo backend and `FakePhysicsWorld` the in-memory
fake for tests of callers. `PhysicsWorld.push` (stability probing: a force ramp on one body of a
settled group) is MuJoCo-only, outside that interface.

Inputs are plain arrays, not planner records (``sim`` must not import ``planning``):

- the ground is a height field (`HeightField`): a grid of heights, or a triangle mesh whose top
  surface is sampled onto a grid (`HeightField.from_mesh`; a mesh that already is a regular grid,
  as `Scene.flat_ground` and `Scene.from_height_map` make, is taken exactly);
- every stone is a `RigidBody`: convex parts (vertex arrays in the body frame, see
  `drystone.sim.convex.convex_parts`), mass, inertia about the body origin (the centroid) and its
  pose ``T_world_body``.

Conventions: world frame z up, gravity -9.81 m/s^2 along z, SI units. A body's pose is that of its
frame (for a `Stone`, the stone frame: origin at the centroid). A drop reports, between release
and the end of the simulation, ``translation_m`` = the distance moved by the body origin (a stone
released 1 cm above the ground reports ~1 cm) and ``rotation_deg`` = the angle of
``R_final @ R_release^T``. ``survived`` = both stayed below the thresholds.

Speed (module `benchmarks/physics.py`): the static part (ground and placed stones) is fixed per
world; one compiled model per candidate shape is cached and reused with ``mj_resetData`` and a new
``qpos``; the simulation is checked every ``check_interval_s`` and stops as soon as the candidate
rests (slow and not speeding up for ``rest_time_s``) or has moved beyond a threshold.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Protocol, runtime_checkable

import numpy as np

from drystone.errors import DrystoneError, InputError
from drystone.geometry.transforms import check_transform, rotation_angle

GRAVITY_M_S2 = 9.81
"""Standard gravity, along -z of the world frame."""

WALL_NOSLIP_ITERATIONS = 10
"""`PhysicsConfig.noslip_iterations` of the simulation a wall is built in (the construction loop's
truth: every settle, and the final rest check). Without it a wall creeps: the freestanding
build's 85-stone wall, settled 12 s with every stone free, had 10 stones move more than 2 cm and
50 more than 5 mm (at most 6 cm); with 10 iterations none moved 2 cm and 3 moved 5 mm (at most
1 cm), in 31 s of wall time instead of 37 s. The planner's drops and releases keep 0: with the
noslip solver there too, the demo wall's late planner iterations had 280-410 survivors of the
physics check instead of 1-42, three quarters of them failing the robustness check, and its
rounds ran out before they found a placement (4 of 12 iterations came back empty, the wall
stuck at 66 % of its top); without it, creep past 2 cm in the drop rejects such marginal poses
first."""

REASONS = ("rested", "moved", "time_limit", "unstable")
"""Why a simulation stopped: the body came to rest; it moved beyond a threshold (stopped early,
not survived); the time limit came first; the solver diverged (not survived)."""


@dataclass(frozen=True, kw_only=True)
class PhysicsConfig:
    """Parameters of the physics check; the paper gives none, values were tuned on tests here."""

    friction_coefficient: float = 0.6
    """Coulomb friction mu of every contact (stone-stone and stone-ground; issue 4's example)."""
    survive_translation_m: float = 0.02
    """A body that moves this far from its release pose has not survived (issue: 2 cm)."""
    survive_rotation_deg: float = 2.0
    """A body that turns this far from its release pose has not survived (issue: 2 degrees)."""
    timestep_s: float = 0.004
    """Integration step; with the implicit-fast integrator and contact time constant 0.02 s
    (MuJoCo's default solref) 4 ms is stable for stones of 0.1-2 m and 2x cheaper than 2 ms."""
    max_time_s: float = 2.0
    """Simulated time limit of one drop or settle."""
    rest_speed_m_s: float = 0.005
    """Below this speed of the body origin (and below rest_angular_speed_rad_s) a body is slow."""
    rest_angular_speed_rad_s: float = 0.02
    """Below this angular speed (and rest_speed_m_s) a body is slow."""
    rest_time_s: float = 0.1
    """A body slow and not speeding up for this long is at rest (so a toppling start is not)."""
    check_interval_s: float = 0.02
    """Simulated time between checks for rest and thresholds (steps in between run in C)."""
    stop_when_moved: bool = True
    """Stop a drop as soon as a threshold is passed (the result is then known: not survived)."""
    solver_iterations: int = 50
    """Newton solver iteration cap (MuJoCo default 100; contacts converge in a handful)."""
    impratio: float = 10.0
    """Frictional to normal impedance ratio with elliptic cones: stiff friction, so a stone on a
    slope below atan(mu) creeps < 1 mm in 2 s instead of ~6 mm with the defaults."""
    noslip_iterations: int = 0
    """Iterations of MuJoCo's noslip solver, a post-processor of each step that removes the slip
    soft contacts allow below the friction limit (it keeps forces within the friction cones: a
    block past atan(mu) still slides). 0 (MuJoCo's default) for the planner's checks; the
    construction loop settles its wall with `WALL_NOSLIP_ITERATIONS`."""
    max_hull_vertices: int | None = None
    """Cap on the vertices of each part's hull in MuJoCo (None: exact hulls). A cap shrinks parts."""
    model_cache_size: int = 64
    """Compiled models kept per world, one per candidate shape (least recently used go first)."""
    height_field_cell_m: float | None = None
    """Grid spacing when a non-grid ground mesh is sampled into a height field (None: the median
    horizontal edge length of the mesh)."""
    height_field_base_m: float = 1.0
    """Thickness of the solid under the height field's lowest point (MuJoCo needs a base)."""

    def __post_init__(self) -> None:
        positive = ("survive_translation_m", "survive_rotation_deg", "timestep_s", "max_time_s", "rest_speed_m_s",
                    "rest_angular_speed_rad_s", "check_interval_s", "impratio", "height_field_base_m")
        for name in positive:
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise InputError(f"{name} must be positive, got {value}")
        if not (np.isfinite(self.friction_coefficient) and self.friction_coefficient >= 0):
            raise InputError(f"friction_coefficient must be >= 0, got {self.friction_coefficient}")
        if not self.rest_time_s >= 0:
            raise InputError(f"rest_time_s must be >= 0, got {self.rest_time_s}")
        if not (isinstance(self.noslip_iterations, int) and self.noslip_iterations >= 0):
            raise InputError(f"noslip_iterations must be an integer >= 0, got {self.noslip_iterations!r}")
        if self.solver_iterations < 1 or self.model_cache_size < 1:
            raise InputError(f"solver_iterations and model_cache_size must be >= 1, got "
                             f"{self.solver_iterations}, {self.model_cache_size}")
        if self.max_hull_vertices is not None and self.max_hull_vertices < 4:
            raise InputError(f"max_hull_vertices must be None or >= 4, got {self.max_hull_vertices}")
        if self.height_field_cell_m is not None and not self.height_field_cell_m > 0:
            raise InputError(f"height_field_cell_m must be None or positive, got {self.height_field_cell_m}")


@dataclass(frozen=True, kw_only=True, eq=False)
class HeightField:
    """The ground as heights on a regular grid: node (i, j) at origin_xy_m + cell_m * (i, j)."""

    heights_m: np.ndarray
    """(nx, ny) float64 >= (2, 2), metres, world z of each node; read-only."""
    origin_xy_m: tuple[float, float]
    """World (x, y) of node (0, 0)."""
    cell_m: float
    """Grid spacing along x and y."""

    def __post_init__(self) -> None:
        heights = np.array(self.heights_m, dtype=np.float64)
        if heights.ndim != 2 or min(heights.shape) < 2 or not np.all(np.isfinite(heights)):
            raise InputError(f"heights_m must be a finite (nx >= 2, ny >= 2) grid, got shape {heights.shape}")
        if not (np.isfinite(self.cell_m) and self.cell_m > 0):
            raise InputError(f"cell_m must be positive, got {self.cell_m}")
        origin = tuple(float(v) for v in np.asarray(self.origin_xy_m, dtype=float).ravel())
        if len(origin) != 2 or not np.all(np.isfinite(origin)):
            raise InputError(f"origin_xy_m must be two finite numbers, got {self.origin_xy_m}")
        heights.flags.writeable = False
        object.__setattr__(self, "heights_m", heights)
        object.__setattr__(self, "origin_xy_m", origin)
        object.__setattr__(self, "cell_m", float(self.cell_m))

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """(N,) bilinear height of the ground at world (x, y) (N, 2), clamped to the grid."""
        heights = self.heights_m
        u = (np.asarray(xy, dtype=float).reshape(-1, 2) - np.asarray(self.origin_xy_m)) / self.cell_m
        nx, ny = heights.shape
        u[:, 0] = np.clip(u[:, 0], 0.0, nx - 1.0)
        u[:, 1] = np.clip(u[:, 1], 0.0, ny - 1.0)
        i = np.minimum(np.floor(u[:, 0]).astype(int), nx - 2)
        j = np.minimum(np.floor(u[:, 1]).astype(int), ny - 2)
        a, b = u[:, 0] - i, u[:, 1] - j
        return ((1 - a) * (1 - b) * heights[i, j] + a * (1 - b) * heights[i + 1, j] + (1 - a) * b * heights[i, j + 1]
                + a * b * heights[i + 1, j + 1])

    @classmethod
    def from_mesh(cls, vertices: np.ndarray, faces: np.ndarray, *, cell_m: float | None = None) -> "HeightField":
        """The top surface of a ground mesh (world frame, z up) as a height field.

        A mesh whose vertices form a regular square grid (each (x, y) once) is taken exactly;
        any other mesh is sampled by vertical rays on a ``cell_m`` grid (default: the median
        horizontal edge length), its highest hit per node, nodes without a hit filled from the
        nearest node with one.
        """
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) < 3 or not np.all(np.isfinite(vertices)):
            raise InputError(f"ground_vertices must be finite (V >= 3, 3), got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) < 1 or faces.min() < 0 or faces.max() >= len(vertices):
            raise InputError(f"ground_faces must be (F >= 1, 3) indices into the ground vertices, got {faces.shape}")
        grid = _as_grid(vertices)
        if grid is not None and (cell_m is None or np.isclose(cell_m, grid.cell_m)):
            return grid
        faces = faces.astype(np.int64)
        if cell_m is None:
            edges = vertices[faces[:, [1, 2, 0]], :2] - vertices[faces, :2]
            lengths = np.linalg.norm(edges.reshape(-1, 2), axis=1)
            cell_m = float(np.median(lengths[lengths > 0])) if np.any(lengths > 0) else 0.0
        if not cell_m > 0:
            raise InputError(f"cell_m must be positive, got {cell_m}")
        return _sample_top_surface(vertices, faces, cell_m)


@dataclass(frozen=True, kw_only=True, eq=False)
class RigidBody:
    """A stone (or any rigid object) for the simulator: convex parts, mass properties and pose."""

    name: str
    """Label for messages and the engine's model (need not be unique)."""
    convex_parts: tuple[np.ndarray, ...]
    """Each (V_i >= 4, 3) float64, metres, body frame: vertices whose hull is one convex part."""
    mass_kg: float
    """Total mass (used when the body is dynamic)."""
    inertia_kg_m2: np.ndarray
    """(3, 3) inertia tensor about the body origin, which is the centre of mass, body axes."""
    T_world_body: np.ndarray
    """(4, 4) pose: body frame to world; for a drop, the release pose."""
    _shape_key: str = field(init=False, repr=False, default="")

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise InputError(f"name must be a non-empty string, got {self.name!r}")
        if isinstance(self.convex_parts, np.ndarray) or len(self.convex_parts) == 0:
            raise InputError(f"convex_parts of {self.name!r} must be a non-empty sequence of (V, 3) arrays")
        parts = []
        digest = hashlib.blake2b(digest_size=16)
        for index, part in enumerate(self.convex_parts):
            array = np.array(part, dtype=np.float64)
            if array.ndim != 2 or array.shape[1] != 3 or len(array) < 4 or not np.all(np.isfinite(array)):
                raise InputError(f"convex_parts[{index}] of {self.name!r} must be finite (V >= 4, 3), got {array.shape}")
            spread = np.linalg.svd(array - array.mean(axis=0), compute_uv=False)
            if not spread[2] > 1e-9 * spread[0]:
                raise InputError(f"convex_parts[{index}] of {self.name!r} is flat or degenerate: it encloses no volume")
            array.flags.writeable = False
            parts.append(array)
            digest.update(np.int64(len(array)).tobytes() + array.tobytes())
        if not (np.isfinite(self.mass_kg) and self.mass_kg > 0):
            raise InputError(f"mass_kg of {self.name!r} must be positive, got {self.mass_kg}")
        inertia = np.array(self.inertia_kg_m2, dtype=np.float64)
        if inertia.shape != (3, 3) or not np.all(np.isfinite(inertia)):
            raise InputError(f"inertia_kg_m2 of {self.name!r} must be a finite (3, 3) matrix, got {inertia.shape}")
        if not np.allclose(inertia, inertia.T, rtol=1e-6, atol=1e-12 * max(1.0, np.abs(inertia).max())):
            raise InputError(f"inertia_kg_m2 of {self.name!r} must be symmetric, got {inertia.tolist()}")
        inertia = 0.5 * (inertia + inertia.T)
        moments = np.linalg.eigvalsh(inertia)
        if not moments[0] > 0 or moments[0] + moments[1] < moments[2] * (1 - 1e-6):
            raise InputError(f"inertia_kg_m2 of {self.name!r} must be positive definite with principal moments "
                             f"obeying A + B >= C, got moments {moments.tolist()}")
        T = check_transform(self.T_world_body, name=f"T_world_body of {self.name!r}").copy()
        for array in (inertia, T):
            array.flags.writeable = False
        digest.update(np.float64(self.mass_kg).tobytes() + inertia.tobytes())
        object.__setattr__(self, "convex_parts", tuple(parts))
        object.__setattr__(self, "mass_kg", float(self.mass_kg))
        object.__setattr__(self, "inertia_kg_m2", inertia)
        object.__setattr__(self, "T_world_body", T)
        object.__setattr__(self, "_shape_key", digest.hexdigest())

    @classmethod
    def from_stone(cls, stone, T_world_stone: np.ndarray, *, convex_parts: Sequence[np.ndarray]) -> "RigidBody":
        """A `drystone.stones.Stone` at a pose; ``convex_parts`` in the stone frame, made once per
        stone (`drystone.sim.convex.convex_parts` of its low-resolution mesh) and cached by id."""
        return cls(name=stone.id, convex_parts=tuple(convex_parts), mass_kg=stone.mass.mass_kg,
                   inertia_kg_m2=stone.mass.inertia_kg_m2, T_world_body=T_world_stone)

    @classmethod
    def box(cls, name: str, half_extents_m: Sequence[float], *, mass_kg: float, T_world_body: np.ndarray) -> "RigidBody":
        """A solid box of uniform density centred on its frame, edges along the frame's axes."""
        h = np.asarray(half_extents_m, dtype=np.float64)
        if h.shape != (3,) or not np.all(h > 0):
            raise InputError(f"half_extents_m must be three positive lengths, got {half_extents_m}")
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float) * h
        a, b, c = (2 * h) ** 2
        inertia = mass_kg / 12.0 * np.diag([b + c, a + c, a + b])
        return cls(name=name, convex_parts=(corners,), mass_kg=mass_kg, inertia_kg_m2=inertia, T_world_body=T_world_body)

    def with_pose(self, T_world_body: np.ndarray) -> "RigidBody":
        """The same body at another pose."""
        return replace(self, T_world_body=T_world_body)


@dataclass(frozen=True, kw_only=True, eq=False)
class DropResult:
    """Outcome of releasing one body at its pose onto the static world."""

    survived: bool
    """The body ended within both thresholds of its release pose without the solver diverging."""
    translation_m: float
    """Distance from the release position to the final position of the body origin."""
    rotation_deg: float
    """Angle of R_final @ R_release^T, in [0, 180]."""
    T_world_body_final: np.ndarray
    """(4, 4) pose at the end (at rest, at the time limit, or when a threshold was passed)."""
    simulated_s: float
    """Simulated time until the stop."""
    reason: str
    """One of REASONS: why the simulation stopped."""


@dataclass(frozen=True, kw_only=True, eq=False)
class SettleResult:
    """Outcome of letting several bodies move together until they rest."""

    T_world_body_final: tuple[np.ndarray, ...]
    """(4, 4) final pose of each body, in input order."""
    translations_m: np.ndarray
    """(B,) distance moved by each body origin."""
    rotations_deg: np.ndarray
    """(B,) rotation of each body, in degrees."""
    rested: bool
    """All bodies came to rest before the time limit (False also when the solver diverged)."""
    simulated_s: float
    """Simulated time until the stop."""
    reason: str
    """One of "rested", "time_limit", "unstable"."""


PUSH_KINDS = ("slip", "rock", "stable", "unstable")
"""How a pushed body answered: it slid (its least-moved point passed the slip threshold), it
rocked (it turned past the rock threshold while no point slid that far), it held the full force,
or the solver diverged."""


@dataclass(frozen=True, kw_only=True, eq=False)
class PushResult:
    """Outcome of pushing one body of a group with a force ramp (`PhysicsWorld.push`)."""

    kind: str
    """One of PUSH_KINDS."""
    force_N: float
    """Applied force when the motion began (its speed, which grows as the square of the time since
    then under the ramp, extrapolated back to zero; at most the force of the last check at which
    it was slow by the config's rest speeds); NaN unless it slipped or rocked. Within ~3 % of the
    closed-form slide and tipping forces of a block on a block with the default ramp."""
    detected_force_N: float
    """Applied force when a threshold was passed (an upper bound on the force that moved it); NaN
    unless it slipped or rocked."""
    max_force_N: float
    """Largest force applied before the simulation stopped."""
    slip_m: float
    """At the stop, the displacement of the body's least-moved hull vertex (zero for a pure
    rotation about a resting vertex or edge, the sliding distance for a slide)."""
    rotation_deg: float
    """At the stop, the angle of R_final @ R_start^T."""
    simulated_s: float
    """Simulated time until the stop."""

    @property
    def moved(self) -> bool:
        """It slipped or rocked under a force up to the requested one."""
        return self.kind in ("slip", "rock")


@runtime_checkable
class PhysicsBackend(Protocol):
    """What the planner and the construction loop need from a physics engine."""

    def drop(self, body: RigidBody) -> DropResult:
        """Release ``body`` (dynamic) at its pose onto the static world; simulate; report."""

    def settle(self, bodies: Sequence[RigidBody]) -> SettleResult:
        """Let ``bodies`` (all dynamic, with the static world) move together until they rest."""

    def close(self) -> None:
        """Free the engine's resources; the world cannot be used afterwards."""


class PhysicsWorld:
    """The MuJoCo backend: a ground and static bodies, reused for many drops. Not thread-safe:
    one world per thread or process (a world pickles as its inputs, so it can be sent to workers).

    Usage::

        with PhysicsWorld(ground_vertices, ground_faces, placed_bodies) as world:
            results = [world.drop(candidate) for candidate in candidates]
    """

    def __init__(self, ground_vertices: np.ndarray, ground_faces: np.ndarray, static_bodies: Sequence[RigidBody] = (),
                 *, config: PhysicsConfig = PhysicsConfig()) -> None:
        """ground_vertices (Vg, 3) and ground_faces (Fg, 3): the ground mesh, world frame, z up
        (see `HeightField.from_mesh`); static_bodies: bodies that never move (placed stones)."""
        if not isinstance(config, PhysicsConfig):
            raise InputError(f"config must be a PhysicsConfig, got {type(config).__name__}")
        ground = HeightField.from_mesh(ground_vertices, ground_faces, cell_m=config.height_field_cell_m)
        self._setup(ground, static_bodies, config)

    @classmethod
    def from_height_field(cls, ground: HeightField, static_bodies: Sequence[RigidBody] = (), *,
                          config: PhysicsConfig = PhysicsConfig()) -> "PhysicsWorld":
        """A world whose ground is given directly as a height field."""
        if not isinstance(ground, HeightField):
            raise InputError(f"ground must be a HeightField, got {type(ground).__name__}")
        if not isinstance(config, PhysicsConfig):
            raise InputError(f"config must be a PhysicsConfig, got {type(config).__name__}")
        world = cls.__new__(cls)
        world._setup(ground, static_bodies, config)
        return world

    def _setup(self, ground: HeightField, static_bodies: Sequence[RigidBody], config: PhysicsConfig) -> None:
        import mujoco  # heavy: imported when a world is made

        bodies = tuple(static_bodies)
        for index, body in enumerate(bodies):
            if not isinstance(body, RigidBody):
                raise InputError(f"static_bodies[{index}] must be a RigidBody, got {type(body).__name__}")
        self._mujoco = mujoco
        self._ground = ground
        self._static = bodies
        self.config = config
        self._models: OrderedDict[str, tuple] = OrderedDict()
        self._closed = False

    # --- the backend interface ---------------------------------------------------------------
    def drop(self, body: RigidBody) -> DropResult:
        """Release ``body`` at ``body.T_world_body`` with zero velocity and simulate until it rests,
        passes a threshold (when config.stop_when_moved), or reaches config.max_time_s."""
        self._check_open()
        if not isinstance(body, RigidBody):
            raise InputError(f"body must be a RigidBody, got {type(body).__name__}")
        mujoco = self._mujoco
        model, data = self._model_for(body)
        mujoco.mj_resetData(model, data)
        data.qpos[:] = _pose_to_qpos(mujoco, [body.T_world_body])
        translation, rotation, steps, reason = self._run(model, data, [body.T_world_body], drop=True)
        cfg = self.config
        moved = translation[0] >= cfg.survive_translation_m or rotation[0] >= cfg.survive_rotation_deg
        survived = reason != "unstable" and not moved
        return DropResult(survived=bool(survived), translation_m=float(translation[0]), rotation_deg=float(rotation[0]),
                          T_world_body_final=_qpos_to_poses(mujoco, data.qpos)[0], simulated_s=steps * model.opt.timestep,
                          reason=reason)

    def settle(self, bodies: Sequence[RigidBody]) -> SettleResult:
        """Let ``bodies`` fall and push on each other (with the ground and static bodies) until all
        rest or config.max_time_s; never stops on a threshold."""
        self._check_open()
        bodies = tuple(bodies)
        if not bodies:
            raise InputError("bodies must hold at least one RigidBody")
        for index, body in enumerate(bodies):
            if not isinstance(body, RigidBody):
                raise InputError(f"bodies[{index}] must be a RigidBody, got {type(body).__name__}")
        mujoco = self._mujoco
        model = self._compile(bodies)
        data = mujoco.MjData(model)
        releases = [body.T_world_body for body in bodies]
        data.qpos[:] = _pose_to_qpos(mujoco, releases)
        translation, rotation, steps, reason = self._run(model, data, releases, drop=False)
        return SettleResult(T_world_body_final=tuple(_qpos_to_poses(mujoco, data.qpos)), translations_m=translation,
                            rotations_deg=rotation, rested=reason == "rested", simulated_s=steps * model.opt.timestep,
                            reason=reason)

    def push(self, bodies: Sequence[RigidBody], index: int, force_world_N: Sequence[float], *,
             point_body_m: Sequence[float] | None = None, ramp_s: float = 1.0, hold_s: float = 0.2,
             slip_m: float = 0.005, rock_deg: float = 1.0) -> PushResult:
        """Push ``bodies[index]`` with a force ramp while ``bodies`` (all dynamic, released at their
        poses with zero velocity: a settled state) and the static world respond.

        force_world_N: (3,) the full force, newtons, world frame; it grows linearly from zero over
        ``ramp_s`` and is then held for ``hold_s``. point_body_m: (3,) where it acts, body frame
        (default: the origin, the centre of mass). The run stops as soon as the body slips by
        ``slip_m`` (the displacement of its least-moved hull vertex, so rocking about a resting
        edge is not slip) or turns by ``rock_deg``. Bodies are compiled once per group of shapes
        and reused, so pushing the same group in several directions costs one compile.
        """
        self._check_open()
        bodies = tuple(bodies)
        if not bodies:
            raise InputError("bodies must hold at least one RigidBody")
        for k, body in enumerate(bodies):
            if not isinstance(body, RigidBody):
                raise InputError(f"bodies[{k}] must be a RigidBody, got {type(body).__name__}")
        if not (isinstance(index, (int, np.integer)) and 0 <= index < len(bodies)):
            raise InputError(f"index must be an int in [0, {len(bodies)}), got {index!r}")
        force = np.asarray(force_world_N, dtype=np.float64)
        if force.shape != (3,) or not np.all(np.isfinite(force)):
            raise InputError(f"force_world_N must be three finite numbers, got {force_world_N!r}")
        point = np.zeros(3) if point_body_m is None else np.asarray(point_body_m, dtype=np.float64)
        if point.shape != (3,) or not np.all(np.isfinite(point)):
            raise InputError(f"point_body_m must be three finite numbers, got {point_body_m!r}")
        for name, value in (("ramp_s", ramp_s), ("slip_m", slip_m), ("rock_deg", rock_deg)):
            if not (np.isfinite(value) and value > 0):
                raise InputError(f"{name} must be positive, got {value}")
        if not (np.isfinite(hold_s) and hold_s >= 0):
            raise InputError(f"hold_s must be >= 0, got {hold_s}")
        mujoco = self._mujoco
        cfg = self.config
        model, data = self._group_model_for(bodies)
        mujoco.mj_resetData(model, data)
        starts = [body.T_world_body for body in bodies]
        data.qpos[:] = _pose_to_qpos(mujoco, starts)
        body_id = model.body(f"d{index}").id
        vertices = np.vstack(bodies[index].convex_parts)  # body frame
        T_start = bodies[index].T_world_body
        start_vertices = vertices @ T_start[:3, :3].T + T_start[:3, 3]
        magnitude = float(np.linalg.norm(force))
        dt = model.opt.timestep
        total = int(np.ceil((ramp_s + hold_s) / dt - 1e-9))
        chunk = max(1, round(cfg.check_interval_s / dt))
        bad_qacc = int(mujoco.mjtWarning.mjWARN_BADQACC)
        qvel = data.qvel.reshape(len(bodies), 6)
        kind, detected, applied = "stable", float("nan"), 0.0
        slip, rotation, steps = 0.0, 0.0, 0
        R = T_start[:3, :3]
        history = []  # (time_s, linear speed, angular speed) of the pushed body at each check
        last_slow = 0  # index into history + 1 of the last check at which it was slow
        while steps < total:
            for _ in range(min(chunk, total - steps)):
                scale = min(1.0, (steps + 1) * dt / ramp_s)
                applied = scale * magnitude
                data.xfrc_applied[body_id, :3] = scale * force
                data.xfrc_applied[body_id, 3:] = np.cross(R @ point, scale * force)  # about the centre of mass
                mujoco.mj_step(model, data)
                steps += 1
            if data.warning[bad_qacc].number > 0 or not np.all(np.isfinite(data.qpos)):
                kind = "unstable"
                break
            T = _qpos_to_poses(mujoco, data.qpos[7 * index:7 * index + 7])[0]
            R = T[:3, :3]
            slip = float(np.min(np.linalg.norm(vertices @ R.T + T[:3, 3] - start_vertices, axis=1)))
            rotation = float(np.degrees(rotation_angle(R @ T_start[:3, :3].T)))
            speeds = (float(np.linalg.norm(qvel[index, :3])), float(np.linalg.norm(qvel[index, 3:])))
            history.append((steps * dt, *speeds))
            if slip >= slip_m or rotation >= rock_deg:
                kind, detected = ("slip" if slip >= slip_m else "rock"), applied
                break
            if speeds[0] < cfg.rest_speed_m_s and speeds[1] < cfg.rest_angular_speed_rad_s:
                last_slow = len(history)
        onset = float("nan")
        if kind in ("slip", "rock"):
            onset_s = _motion_onset_s(np.array(history), last_slow, 1 if kind == "slip" else 2)
            onset = magnitude * min(1.0, onset_s / ramp_s)
        return PushResult(kind=kind, force_N=onset, detected_force_N=detected,
                          max_force_N=applied, slip_m=slip, rotation_deg=rotation, simulated_s=steps * dt)

    def prepare(self, bodies: Sequence[RigidBody]) -> int:
        """Compile now the single-body models that `drop` would compile for ``bodies``' shapes
        (those not cached yet). Worker processes forked afterwards inherit them (with a spawned
        worker, which receives the world pickled, they are compiled again there). Returns how
        many were compiled."""
        self._check_open()
        compiled = 0
        for body in bodies:
            if not isinstance(body, RigidBody):
                raise InputError(f"bodies must be RigidBody, got {type(body).__name__}")
            compiled += body._shape_key not in self._models
            self._model_for(body)
        return compiled

    def close(self) -> None:
        """Drop every compiled model; further calls raise DrystoneError."""
        self._models.clear()
        self._closed = True

    def __reduce__(self):
        """Pickle the inputs only, so a world can be sent to executor workers; each worker
        compiles its own models on first use."""
        return (_rebuild_world, (self._ground, self._static, self.config))

    def __enter__(self) -> "PhysicsWorld":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # --- internals ---------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise DrystoneError("this PhysicsWorld is closed")

    def _model_for(self, body: RigidBody):
        """The cached (model, data) with ``body``'s shape as the one dynamic body."""
        entry = self._models.get(body._shape_key)
        if entry is not None:
            self._models.move_to_end(body._shape_key)
            return entry
        model = self._compile((body,))
        entry = (model, self._mujoco.MjData(model))
        self._models[body._shape_key] = entry
        while len(self._models) > self.config.model_cache_size:
            self._models.popitem(last=False)
        return entry

    def _group_model_for(self, bodies: Sequence[RigidBody]):
        """The cached (model, data) with ``bodies``' shapes as the dynamic bodies, in order."""
        digest = hashlib.blake2b(digest_size=16)
        for body in bodies:
            digest.update(body._shape_key.encode())
        key = "group-" + digest.hexdigest()
        entry = self._models.get(key)
        if entry is not None:
            self._models.move_to_end(key)
            return entry
        model = self._compile(bodies)
        entry = (model, self._mujoco.MjData(model))
        self._models[key] = entry
        while len(self._models) > self.config.model_cache_size:
            self._models.popitem(last=False)
        return entry

    def _compile(self, dynamic: Sequence[RigidBody]):
        """A model of the ground, the static bodies (welded to the world) and ``dynamic`` bodies
        (one free joint each, qpos in input order)."""
        mujoco = self._mujoco
        cfg = self.config
        spec = mujoco.MjSpec()
        spec.modelname = "drystone"
        spec.option.timestep = cfg.timestep_s
        spec.option.gravity = [0.0, 0.0, -GRAVITY_M_S2]
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        spec.option.impratio = cfg.impratio
        spec.option.iterations = cfg.solver_iterations
        spec.option.noslip_iterations = cfg.noslip_iterations
        # A diverged solve must stay visible (warning counter), not silently reset to qpos0.
        spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
        spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
        friction = [cfg.friction_coefficient, 0.0, 0.0]

        ground = self._ground
        nx, ny = ground.heights_m.shape
        z_low = float(ground.heights_m.min())
        relief = float(ground.heights_m.max()) - z_low
        elevation = max(relief, 1e-6)
        radius_x, radius_y = 0.5 * (nx - 1) * ground.cell_m, 0.5 * (ny - 1) * ground.cell_m
        # MuJoCo's elevation data are rows along y, columns along x, scaled into [0, 1].
        normalised = (ground.heights_m.T - z_low) / elevation
        spec.add_hfield(name="ground", nrow=ny, ncol=nx, size=[radius_x, radius_y, elevation, cfg.height_field_base_m],
                        userdata=normalised.ravel().tolist())
        spec.worldbody.add_geom(name="ground", type=mujoco.mjtGeom.mjGEOM_HFIELD, hfieldname="ground",
                                pos=[ground.origin_xy_m[0] + radius_x, ground.origin_xy_m[1] + radius_y, z_low],
                                friction=friction)

        def add(body: RigidBody, index: int, dynamic_body: bool) -> None:
            pos, quat = _pose_to_pos_quat(mujoco, body.T_world_body)
            tag = f"{'d' if dynamic_body else 's'}{index}"
            frame = spec.worldbody.add_body(name=tag, pos=pos, quat=quat)
            if dynamic_body:
                frame.add_freejoint()
                frame.explicitinertial = True
                frame.mass = body.mass_kg
                I = body.inertia_kg_m2
                frame.fullinertia = [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]
                frame.ipos = [0.0, 0.0, 0.0]
            for p, vertices in enumerate(body.convex_parts):
                mesh = spec.add_mesh(name=f"{tag}_{p}", uservert=vertices.ravel().tolist())
                if cfg.max_hull_vertices is not None:
                    mesh.maxhullvert = cfg.max_hull_vertices
                frame.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"{tag}_{p}", friction=friction)

        for index, body in enumerate(self._static):
            add(body, index, False)
        for index, body in enumerate(dynamic):
            add(body, index, True)
        try:
            return spec.compile()
        except ValueError as error:
            raise InputError(f"MuJoCo rejected the bodies: {error}") from None

    def _run(self, model, data, releases: Sequence[np.ndarray], *, drop: bool):
        """Step ``data`` from its qpos until rest, a threshold (drops), divergence or the limit.

        Returns (translations_m (B,), rotations_deg (B,), steps, reason)."""
        mujoco = self._mujoco
        cfg = self.config
        dt = model.opt.timestep
        chunk = max(1, int(round(cfg.check_interval_s / dt)))
        max_steps = int(np.ceil(cfg.max_time_s / dt - 1e-9))
        rest_checks = max(1, int(np.ceil(cfg.rest_time_s / (chunk * dt) - 1e-9)))
        count = len(releases)
        start_positions = np.array([T[:3, 3] for T in releases])
        start_rotations = np.array([T[:3, :3] for T in releases])
        slow_since: list[np.ndarray] = []  # speeds at the first check of the current slow run
        bad_qacc = int(mujoco.mjtWarning.mjWARN_BADQACC)
        steps, reason = 0, "time_limit"
        while steps < max_steps:
            n = min(chunk, max_steps - steps)
            mujoco.mj_step(model, data, nstep=n)
            steps += n
            qvel = data.qvel.reshape(count, 6)
            if data.warning[bad_qacc].number > 0 or not np.all(np.isfinite(qvel)):
                reason = "unstable"
                break
            if drop:
                translation, rotation = _displacements(mujoco, data.qpos, start_positions, start_rotations)
                if cfg.stop_when_moved and (translation[0] >= cfg.survive_translation_m
                                            or rotation[0] >= cfg.survive_rotation_deg):
                    reason = "moved"
                    break
            speeds = np.column_stack([np.linalg.norm(qvel[:, :3], axis=1), np.linalg.norm(qvel[:, 3:], axis=1)])
            slow = np.all(speeds[:, 0] < cfg.rest_speed_m_s) and np.all(speeds[:, 1] < cfg.rest_angular_speed_rad_s)
            if not slow:
                slow_since.clear()
                continue
            slow_since.append(speeds)
            if len(slow_since) > rest_checks:
                first = slow_since.pop(0)
                # Slow but speeding up (a topple or slide starting from rest) is not rest;
                # below a tenth of the thresholds it is contact jitter, rest whatever its trend.
                floor = 0.1 * np.array([cfg.rest_speed_m_s, cfg.rest_angular_speed_rad_s])
                if np.all((speeds <= first) | (speeds < floor)):
                    reason = "rested"
                    break
        translation, rotation = _displacements(mujoco, data.qpos, start_positions, start_rotations)
        return translation, rotation, steps, reason


class FakePhysicsWorld:
    """In-memory fake of `PhysicsBackend` for tests of callers: nothing moves unless told.

    ``verdict(body) -> bool`` decides survival of a drop (default: every body survives); a drop
    that does not survive reports a fall of one survive threshold straight down. Every dropped
    body is recorded in ``dropped``, every settle in ``settled``.
    """

    def __init__(self, verdict: Callable[[RigidBody], bool] | None = None, *, config: PhysicsConfig = PhysicsConfig()) -> None:
        self._verdict = verdict
        self.config = config
        self.dropped: list[RigidBody] = []
        self.settled: list[tuple[RigidBody, ...]] = []
        self._closed = False

    def drop(self, body: RigidBody) -> DropResult:
        if self._closed:
            raise DrystoneError("this FakePhysicsWorld is closed")
        self.dropped.append(body)
        survived = True if self._verdict is None else bool(self._verdict(body))
        final = body.T_world_body.copy()
        if not survived:
            final[2, 3] -= self.config.survive_translation_m
        return DropResult(survived=survived, translation_m=0.0 if survived else self.config.survive_translation_m,
                          rotation_deg=0.0, T_world_body_final=final, simulated_s=0.0,
                          reason="rested" if survived else "moved")

    def settle(self, bodies: Sequence[RigidBody]) -> SettleResult:
        if self._closed:
            raise DrystoneError("this FakePhysicsWorld is closed")
        bodies = tuple(bodies)
        self.settled.append(bodies)
        return SettleResult(T_world_body_final=tuple(b.T_world_body.copy() for b in bodies),
                            translations_m=np.zeros(len(bodies)), rotations_deg=np.zeros(len(bodies)),
                            rested=True, simulated_s=0.0, reason="rested")

    def close(self) -> None:
        self._closed = True

    def __enter__(self) -> "FakePhysicsWorld":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


def simulate_drop(ground_vertices: np.ndarray, ground_faces: np.ndarray, static_bodies: Sequence[RigidBody],
                  body: RigidBody, *, config: PhysicsConfig = PhysicsConfig()) -> DropResult:
    """One-shot `PhysicsWorld.drop`; for many candidates on one scene keep a `PhysicsWorld`."""
    with PhysicsWorld(ground_vertices, ground_faces, static_bodies, config=config) as world:
        return world.drop(body)


# --- helpers ---------------------------------------------------------------------------------
def _rebuild_world(ground: HeightField, static_bodies: tuple[RigidBody, ...], config: PhysicsConfig) -> PhysicsWorld:
    return PhysicsWorld.from_height_field(ground, static_bodies, config=config)


def _as_grid(vertices: np.ndarray) -> HeightField | None:
    """The height field whose nodes are exactly ``vertices``, if they form a regular square grid."""
    xs, ix = np.unique(np.round(vertices[:, 0], 9), return_inverse=True)
    ys, iy = np.unique(np.round(vertices[:, 1], 9), return_inverse=True)
    if len(xs) < 2 or len(ys) < 2 or len(xs) * len(ys) != len(vertices):
        return None
    steps = np.concatenate([np.diff(xs), np.diff(ys)])
    cell = float(steps.mean())
    if not np.allclose(steps, cell, rtol=1e-6, atol=1e-9):
        return None
    heights = np.full((len(xs), len(ys)), np.nan)
    heights[ix.ravel(), iy.ravel()] = vertices[:, 2]
    if np.isnan(heights).any():  # some (x, y) twice, another missing: not a height field
        return None
    return HeightField(heights_m=heights, origin_xy_m=(xs[0], ys[0]), cell_m=cell)


def _sample_top_surface(vertices: np.ndarray, faces: np.ndarray, cell_m: float) -> HeightField:
    """Highest hit of vertical rays on a ``cell_m`` grid over the mesh's footprint."""
    import trimesh
    from scipy import ndimage

    lower, upper = vertices[:, :2].min(axis=0), vertices[:, :2].max(axis=0)
    counts = np.maximum(np.ceil((upper - lower) / cell_m - 1e-9).astype(int) + 1, 2)
    if counts.prod() > 4_000_000:
        raise InputError(f"a {cell_m} m height field over {upper - lower} m needs {counts.prod()} nodes; "
                         "pass a larger height_field_cell_m")
    i, j = np.meshgrid(np.arange(counts[0]), np.arange(counts[1]), indexing="ij")
    xy = lower + cell_m * np.column_stack([i.ravel(), j.ravel()])
    top = vertices[:, 2].max() + 1.0
    inset = 1e-6 * cell_m  # rays exactly on the outline's edges miss; nudge them just inside
    origins = np.column_stack([np.clip(xy, lower + inset, upper - inset), np.full(len(xy), top)])
    directions = np.tile([0.0, 0.0, -1.0], (len(xy), 1))
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    locations, rays, _ = mesh.ray.intersects_location(origins, directions, multiple_hits=False)
    heights = np.full(len(xy), np.nan)
    np.fmax.at(heights, rays, locations[:, 2])
    heights = heights.reshape(counts)
    missing = np.isnan(heights)
    if missing.all():
        raise InputError("the ground mesh has no upward-facing surface under any grid node")
    if missing.any():
        _, (ii, jj) = ndimage.distance_transform_edt(missing, return_indices=True)
        heights = heights[ii, jj]
    return HeightField(heights_m=heights, origin_xy_m=tuple(lower), cell_m=cell_m)


def _motion_onset_s(history: np.ndarray, last_slow: int, column: int) -> float:
    """When a motion began, from (time_s, linear speed, angular speed) rows at each check.

    Under a force growing linearly past the one that starts a slide or a topple, the excess force
    grows as (t - t0), so the speed grows as (t - t0)^2: sqrt(speed) is linear in t. The line
    through the checks after the last slow one (``column`` 1: linear speed for a slip, 2: angular
    speed for a rock) meets zero at t0, clamped to [0, time of the last slow check]; with fewer
    than two such checks t0 is the time of the last slow check.
    """
    slow_time = float(history[last_slow - 1, 0]) if last_slow > 0 else 0.0
    moving = history[last_slow:]
    if len(moving) >= 2:
        t, root = moving[:, 0], np.sqrt(moving[:, column])
        slope, intercept = np.polyfit(t, root, 1)
        if slope > 0:
            return float(np.clip(-intercept / slope, 0.0, slow_time))
    return slow_time


def _pose_to_pos_quat(mujoco, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(T[:3, :3]).ravel())
    return T[:3, 3].copy(), quat


def _pose_to_qpos(mujoco, poses: Sequence[np.ndarray]) -> np.ndarray:
    """Free-joint qpos (x, y, z, qw, qx, qy, qz per body) of (4, 4) poses."""
    return np.concatenate([np.concatenate(_pose_to_pos_quat(mujoco, T)) for T in poses])


def _qpos_to_poses(mujoco, qpos: np.ndarray) -> list[np.ndarray]:
    poses = []
    for block in np.asarray(qpos).reshape(-1, 7):
        R = np.zeros(9)
        quat = block[3:] / np.linalg.norm(block[3:])
        mujoco.mju_quat2Mat(R, quat)
        T = np.eye(4)
        T[:3, :3] = R.reshape(3, 3)
        T[:3, 3] = block[:3]
        poses.append(T)
    return poses


def _displacements(mujoco, qpos: np.ndarray, start_positions: np.ndarray, start_rotations: np.ndarray):
    """(translations_m (B,), rotations_deg (B,)) of the free bodies in ``qpos`` from their starts."""
    poses = _qpos_to_poses(mujoco, qpos)
    translation = np.array([np.linalg.norm(T[:3, 3] - p) for T, p in zip(poses, start_positions)])
    rotation = np.degrees([rotation_angle(T[:3, :3] @ R.T) for T, R in zip(poses, start_rotations)])
    return translation, np.asarray(rotation, dtype=float)


__all__ = ["DropResult", "FakePhysicsWorld", "GRAVITY_M_S2", "HeightField", "PUSH_KINDS", "PhysicsBackend", "PhysicsConfig",
           "PhysicsWorld", "PushResult", "REASONS", "RigidBody", "SettleResult", "simulate_drop"]
