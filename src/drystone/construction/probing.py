"""Stability probing: push each placed stone in physics and report those that slip or rock.

Paper, "Stability probing": global failure modes (sliding, overturning) are checked with design
formulas (`drystone.construction.global_checks`), but "such global methods do not allow for the
stability assessment of individual elements"; HEAP therefore pushed placed stones with a
force-torque sensor "to verify that placed stones were load-bearing and locally stable and could
resist sliding under applied target threshold forces. Identified stones that slip or rock at low
threshold forces could be further stabilized with manually placed wedging stones" (section S9;
probing "could be done either at the end of construction or in batches after each solution set
was placed", Fig. 2K). The main text gives no threshold value; the default here is a fraction of
the stone's own weight (`ProbeConfig.threshold_weight_fraction`).

The simulated probe: the wall (every placed stone dynamic, on the ground) is first settled; then,
from that settled state, each probed stone is pushed at its centroid by a force that grows
linearly from zero to the threshold over ``ramp_s`` and is held for ``hold_s``, in ``directions``
horizontal directions (optionally inclined downward, as a machine pushing from above would). The
state is restored before every push. A push stops as soon as the stone slips (its least-moved
hull vertex travels ``slip_m``) or rocks (it turns ``rock_deg`` without slipping); the force at
which it began to move is the applied force at the last check at which it was still slow
(`drystone.sim.physics.PhysicsWorld.push`). The stone's result is its weakest direction.

Cost: one push simulates at most (ramp_s + hold_s) / timestep steps (300 with the defaults) of
the stones that are dynamic; ``neighbourhood_m`` bounds that set (the stones around the probed
one; farther ones are fixed or left out), at one model compile per probed stone, so the cost of a
probe does not grow with the wall.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from drystone.errors import InputError
from drystone.sim.physics import (
    GRAVITY_M_S2,
    WALL_NOSLIP_ITERATIONS,
    HeightField,
    PhysicsConfig,
    PhysicsWorld,
    PushResult,
    RigidBody,
)

if TYPE_CHECKING:
    from drystone.planning.scene import Scene
    from drystone.stones.record import Stone

PROBE_KINDS = ("slip", "rock", "stable", "unstable")
"""A probed stone's verdict: it slid, it rocked (its weakest direction's first motion), it held
the threshold force in every direction, or the solver diverged in a push and no push moved it."""


@dataclass(frozen=True, kw_only=True)
class ProbeConfig:
    """Parameters of the stability probe; the paper gives no values (module docstring)."""

    threshold_weight_fraction: float = 0.3
    """Threshold force as a fraction of the stone's weight m g (issue 6's guidance: 0.3 m g is
    below the friction limit mu m g = 0.6 m g of a stone on a level bed, so a stone that slips at
    it is held by less than half the friction it should have)."""
    threshold_N: float | None = None
    """A fixed threshold force for every stone, newtons; None: threshold_weight_fraction m g."""
    directions: int = 8
    """Number of push directions, evenly spaced in azimuth from +x of the world frame."""
    inclination_deg: float = 0.0
    """Angle of the push below the horizontal (0: horizontal pushes)."""
    ramp_s: float = 1.0
    """Time over which the force grows from zero to the threshold (slow against the stones'
    response: a box's slip onset is found within ~3 % of mu m g)."""
    hold_s: float = 0.2
    """Time the full threshold force is held after the ramp."""
    slip_m: float = 0.005
    """A stone whose least-moved hull vertex travels this far has slipped."""
    rock_deg: float = 1.0
    """A stone that turns this far (without slipping) has rocked; above the elastic tilt of the
    engine's soft contacts (~0.06 deg for a slender block at 95 % of its tipping force)."""
    neighbourhood_m: float | None = 0.5
    """Only stones whose bounding spheres come within this gap of the probed stone's are dynamic
    in its pushes, those that could touch them are fixed, the rest left out: the cost of a probe
    no longer grows with the wall (measured on running-bond walls of 0.5 x 0.8 x 0.25 m boxes:
    0.12-0.14 s of CPU a push, compile included, for 7, 30 and 69 stones). None: every stone
    dynamic in every push (exact; 0.11, 0.30 and 0.94 s a push for 7, 30 and 69 stones)."""
    settle: bool = True
    """Settle the whole wall once before probing (poses from a scan are not a physics rest state)."""
    physics: PhysicsConfig = field(default_factory=lambda: PhysicsConfig(noslip_iterations=WALL_NOSLIP_ITERATIONS))
    """Engine parameters (friction, time step, rest speeds used for the motion onset); the loop's
    own physics (`drystone.sim.physics.WALL_NOSLIP_ITERATIONS`)."""

    def __post_init__(self) -> None:
        for name in ("threshold_weight_fraction", "ramp_s", "slip_m", "rock_deg"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise InputError(f"{name} must be positive, got {value}")
        if self.threshold_N is not None and not (np.isfinite(self.threshold_N) and self.threshold_N > 0):
            raise InputError(f"threshold_N must be None or positive, got {self.threshold_N}")
        if not (isinstance(self.directions, (int, np.integer)) and self.directions >= 1):
            raise InputError(f"directions must be an int >= 1, got {self.directions!r}")
        if not (np.isfinite(self.inclination_deg) and 0.0 <= self.inclination_deg < 90.0):
            raise InputError(f"inclination_deg must lie in [0, 90), got {self.inclination_deg}")
        if not (np.isfinite(self.hold_s) and self.hold_s >= 0):
            raise InputError(f"hold_s must be >= 0, got {self.hold_s}")
        if self.neighbourhood_m is not None and not (np.isfinite(self.neighbourhood_m) and self.neighbourhood_m >= 0):
            raise InputError(f"neighbourhood_m must be None or >= 0, got {self.neighbourhood_m}")
        if not isinstance(self.physics, PhysicsConfig):
            raise InputError(f"physics must be a PhysicsConfig, got {type(self.physics).__name__}")


@dataclass(frozen=True, kw_only=True, eq=False)
class ProbeResult:
    """The probe of one stone: its weakest direction and every push."""

    index: int
    """Index of the stone in the probed bodies (for a scene: in ``scene.placed``)."""
    stone_id: str
    """The stone's id (the body's name)."""
    kind: str
    """One of PROBE_KINDS."""
    force_N: float
    """Smallest force that moved it over all directions (its onset); NaN if none did."""
    direction: np.ndarray
    """(3,) unit vector, world frame: the push that moved it at force_N; NaN if none did."""
    threshold_N: float
    """The force each push ramped up to."""
    weight_N: float
    """The stone's weight m g."""
    directions: np.ndarray
    """(D, 3) unit push directions, world frame, in the order of ``pushes``."""
    pushes: tuple[PushResult, ...]
    """One result per direction."""
    wall_s: float
    """Computer time spent on this stone's pushes (compile included)."""

    @property
    def moved(self) -> bool:
        """It slipped or rocked under a force up to the threshold."""
        return self.kind in ("slip", "rock")

    def detail(self) -> dict:
        """JSON-ready figures, e.g. for a "probe" `drystone.twin.records.EventRecord`."""
        def number(value: float) -> float | None:
            return None if not np.isfinite(value) else float(value)

        return {"index": self.index, "kind": self.kind, "force_N": number(self.force_N),
                "force_over_weight": number(self.force_N / self.weight_N),
                "direction": None if not self.moved else [float(v) for v in self.direction],
                "threshold_N": float(self.threshold_N), "weight_N": float(self.weight_N),
                "pushes": [{"kind": p.kind, "force_N": number(p.force_N)} for p in self.pushes]}


@dataclass(frozen=True, kw_only=True, eq=False)
class ProbeReport:
    """The probe of a wall: the settle that preceded it and one result per probed stone."""

    results: tuple[ProbeResult, ...]
    """In the order the stones were probed."""
    T_world_stone_settled: tuple[np.ndarray, ...]
    """(4, 4) pose of every stone (all of them, probed or not) in the state every push started from."""
    settle_translations_m: np.ndarray
    """(N,) how far each stone moved in the initial settle (zeros when config.settle is False)."""
    settled: bool
    """The initial settle came to rest (True when config.settle is False)."""
    wall_s: float
    """Computer time of the whole probe, settle included."""

    @property
    def moved(self) -> tuple[ProbeResult, ...]:
        """The stones that slipped or rocked, weakest first."""
        return tuple(sorted((r for r in self.results if r.moved), key=lambda r: r.force_N))


def probe_directions(count: int = 8, *, inclination_deg: float = 0.0) -> np.ndarray:
    """(count, 3) unit push directions: azimuths 360 k / count from +x, ``inclination_deg`` below
    the horizontal."""
    ProbeConfig(directions=count, inclination_deg=inclination_deg)  # the same checks
    azimuth = 2.0 * np.pi * np.arange(count) / count
    down = np.radians(inclination_deg)
    return np.column_stack([np.cos(down) * np.cos(azimuth), np.cos(down) * np.sin(azimuth),
                            np.full(count, -np.sin(down))])


def probe_bodies(ground: HeightField, bodies: Sequence[RigidBody], indices: Sequence[int] | None = None, *,
                 static_bodies: Sequence[RigidBody] = (), config: ProbeConfig = ProbeConfig()) -> ProbeReport:
    """Probe ``bodies[i]`` for i in ``indices`` (default: all), the bodies dynamic on ``ground``
    with ``static_bodies`` fixed (module docstring). Returns the report, results in ``indices`` order."""
    start = time.perf_counter()
    if not isinstance(ground, HeightField):
        raise InputError(f"ground must be a HeightField, got {type(ground).__name__}")
    if not isinstance(config, ProbeConfig):
        raise InputError(f"config must be a ProbeConfig, got {type(config).__name__}")
    bodies = tuple(bodies)
    if not bodies:
        raise InputError("bodies must hold at least one RigidBody")
    for k, body in enumerate(bodies):
        if not isinstance(body, RigidBody):
            raise InputError(f"bodies[{k}] must be a RigidBody, got {type(body).__name__}")
    chosen = list(range(len(bodies))) if indices is None else [int(i) for i in indices]
    bad = [i for i in chosen if not 0 <= i < len(bodies)]
    if bad:
        raise InputError(f"indices must lie in [0, {len(bodies)}), got {bad}")
    static = tuple(static_bodies)
    directions = probe_directions(config.directions, inclination_deg=config.inclination_deg)
    world = PhysicsWorld.from_height_field(ground, static, config=config.physics)
    try:
        if config.settle:
            settle = world.settle(bodies)
            bodies = tuple(b.with_pose(T) for b, T in zip(bodies, settle.T_world_body_final))
            settled, moved_m = settle.rested, np.asarray(settle.translations_m, dtype=float)
        else:
            settled, moved_m = True, np.zeros(len(bodies))
        centres = np.array([b.T_world_body[:3, 3] for b in bodies])
        radii = np.array([max(float(np.linalg.norm(p, axis=1).max()) for p in b.convex_parts) for b in bodies])
        results = []
        for i in chosen:
            t0 = time.perf_counter()
            if config.neighbourhood_m is None:
                pushes = _push_all(world, bodies, i, directions, config)
            else:
                gap = np.linalg.norm(centres - centres[i], axis=1) - radii - radii[i]
                near = np.flatnonzero(gap < config.neighbourhood_m)  # includes i (gap < 0)
                # A fixed stone can touch a dynamic stone j only if its gap to i is below
                # gap_ij + 2 r_j: the others cannot take part and are left out.
                reach = config.neighbourhood_m + 2.0 * radii[near].max() + _REACH_SLACK_M
                far = tuple(bodies[k] for k in np.flatnonzero((gap >= config.neighbourhood_m) & (gap < reach)))
                with PhysicsWorld.from_height_field(ground, static + far, config=config.physics) as local:
                    pushes = _push_all(local, [bodies[k] for k in near], int(np.flatnonzero(near == i)[0]), directions, config)
            results.append(_verdict(i, bodies[i], directions, pushes, config, time.perf_counter() - t0))
    finally:
        world.close()
    return ProbeReport(results=tuple(results), T_world_stone_settled=tuple(b.T_world_body.copy() for b in bodies),
                       settle_translations_m=moved_m, settled=bool(settled), wall_s=time.perf_counter() - start)


def probe_scene(scene: Scene, parts: Callable[[Stone], Sequence[np.ndarray]], indices: Sequence[int] | None = None, *, config: ProbeConfig = ProbeConfig()) -> ProbeReport:
    """Probe the placed stones of a `drystone.planning.scene.Scene` (default: all of them; or a
    batch, e.g. the stones placed since the last probe), on its ground.

    parts: ``parts(stone) -> convex parts`` in the stone frame, e.g. a
    `drystone.planning.physics_check.ConvexPartsCache` (coacd once per stone, cached by id).
    """
    if not scene.placed:
        raise InputError("scene has no placed stones to probe")
    ground = HeightField.from_mesh(scene.ground_vertices, scene.ground_faces, cell_m=config.physics.height_field_cell_m)
    bodies = [RigidBody.from_stone(p.stone, p.T_world_stone, convex_parts=parts(p.stone)) for p in scene.placed]
    return probe_bodies(ground, bodies, indices, config=config)


_REACH_SLACK_M = 0.05
"""Margin on the reach of the fixed stones kept around a neighbourhood (a probe stops at a few mm)."""


def _push_all(world: PhysicsWorld, bodies: Sequence[RigidBody], index: int, directions: np.ndarray,
              config: ProbeConfig) -> tuple[PushResult, ...]:
    threshold = _threshold_N(bodies[index], config)
    return tuple(world.push(bodies, index, threshold * d, ramp_s=config.ramp_s, hold_s=config.hold_s,
                            slip_m=config.slip_m, rock_deg=config.rock_deg) for d in directions)


def _threshold_N(body: RigidBody, config: ProbeConfig) -> float:
    if config.threshold_N is not None:
        return float(config.threshold_N)
    return config.threshold_weight_fraction * body.mass_kg * GRAVITY_M_S2


def _verdict(index: int, body: RigidBody, directions: np.ndarray, pushes: tuple[PushResult, ...],
             config: ProbeConfig, wall_s: float) -> ProbeResult:
    moved = [k for k, p in enumerate(pushes) if p.moved]
    if moved:
        weakest = min(moved, key=lambda k: pushes[k].force_N)
        kind, force, direction = pushes[weakest].kind, pushes[weakest].force_N, directions[weakest].copy()
    else:
        kind = "unstable" if any(p.kind == "unstable" for p in pushes) else "stable"
        force, direction = float("nan"), np.full(3, np.nan)
    return ProbeResult(index=index, stone_id=body.name, kind=kind, force_N=float(force), direction=direction,
                       threshold_N=_threshold_N(body, config), weight_N=body.mass_kg * GRAVITY_M_S2,
                       directions=directions.copy(), pushes=pushes, wall_s=wall_s)


__all__ = ["PROBE_KINDS", "ProbeConfig", "ProbeReport", "ProbeResult", "probe_bodies", "probe_directions", "probe_scene"]
