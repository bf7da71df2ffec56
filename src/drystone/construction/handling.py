"""Grasping in the construction loop: every pick is planned and executed in MuJoCo, retried on failure.

Paper, "Grasp planning": "In the case of a slipped grasp or dropped stone, the grasp planner
started afresh." Paper, "Pick and place": grasps valid at the target and at the current pose, a
reorientation through an intermediate pose when there are none.

Two picks happen in a build:
- **At the site** (before the in-hand scan): grasps are planned on the stone's segment of the
  LiDAR map (`drystone.grasping.grasp.plan_segment_grasps`: partial view, centroid and mass
  estimated from the cloud) and executed on the true stone lying where it truly is, lifted,
  tilted and spun a whole turn at the scanning speed (the in-hand scan).
- **From the stock area into the wall**: `drystone.grasping.pickplace.plan_pick_and_place` plans
  at the stone's believed (refined) pose and its target; each leg's pick is executed on the
  true stone (the believed pose differs from it by the refinement error), lifted and carried
  (no spin). A reorientation leg is executed first and then the placement grasp at the
  intermediate pose.

A failed execution is counted and planned again from scratch, up to ``attempts`` times; the
counts go into the placement events and from there into the cycle-time model
(`drystone.report.time_model`). What this does not simulate: the arm's motion between pick and
release (the release itself is `drystone.sim.execution`'s error model), and the stone's shift in
the hand changing the release pose.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from drystone.errors import EmptyInputError, InputError
from drystone.geometry.transforms import invert_transform
from drystone.grasping.grasp import plan_segment_grasps
from drystone.grasping.gripper import HeapConfig, load_heap_config
from drystone.grasping.pickplace import PickPlaceConfig, placement_grasps, plan_pick_and_place
from drystone.planning.scene import PlacedStone
from drystone.sim.grasp_sim import GraspSimConfig, SimGripper, simulate_grasp
from drystone.sim.physics import HeightField, RigidBody


@dataclass(frozen=True, kw_only=True)
class HandlingConfig:
    """How the loop grasps."""

    attempts: int = 3
    """Grasp plans tried per pick before the stone is given up on for now (each failed execution
    starts a fresh plan, as on the machine)."""
    simulate: bool = True
    """Execute each planned grasp in MuJoCo; off, a planned grasp is assumed to hold (faster, for
    tests of the loop's bookkeeping)."""
    scan_spin_rad: float = 2 * np.pi
    """Spin of a site pick (the in-hand scan turns the stone a whole revolution)."""
    carry_lift_m: float = 0.3
    """Lift of a placement pick (held and carried, not spun)."""

    def __post_init__(self) -> None:
        if self.attempts < 1:
            raise InputError(f"attempts must be >= 1, got {self.attempts}")
        if not (self.scan_spin_rad >= 0 and self.carry_lift_m >= 0):
            raise InputError("scan_spin_rad and carry_lift_m must be >= 0")


@dataclass(frozen=True, kw_only=True, eq=False)
class HandlingResult:
    """One pick, with its retries."""

    ok: bool
    """A grasp held."""
    reason: str
    """"" when ok, else why the stone was given up on."""
    failed_grasps: int = 0
    """Executions that failed (each followed by a fresh plan)."""
    failures: tuple[str, ...] = ()
    """Their failure classes (`drystone.sim.grasp_sim.FAILURES`)."""
    plans: int = 0
    """Planning calls made."""
    reoriented: bool = False
    """The stone was turned on the ground into an intermediate pose first."""
    planning_time_s: float = 0.0
    """Wall time spent planning."""
    T_world_ee: np.ndarray | None = field(default=None, repr=False)
    """The grasp that held, at the pick (for a reorientation: the placement grasp)."""

    def detail(self) -> dict:
        """For the twin's events (JSON)."""
        return {"ok": self.ok, "reason": self.reason, "failed_grasps": self.failed_grasps,
                "failures": list(self.failures), "plans": self.plans, "reoriented": self.reoriented,
                "planning_time_s": self.planning_time_s}


def _heap(heap: HeapConfig | None) -> HeapConfig:
    return heap if heap is not None else load_heap_config()


def _lift(body: RigidBody, base: float) -> float:
    """Enough lift that a tilted stone clears the ground (the stone's longest extent + 0.2 m)."""
    extent = max(float(np.ptp(np.vstack(body.convex_parts), axis=0).max()), 0.0)
    return max(base, 0.2 + extent)


def pick_from_site(segment_world: np.ndarray, obstacles_world: np.ndarray, body_true: RigidBody,
                   ground: HeightField, *, rng: np.random.Generator,
                   static_bodies: Sequence[RigidBody] = (), config: HandlingConfig = HandlingConfig(),
                   heap: HeapConfig | None = None, simulation: GraspSimConfig = GraspSimConfig()) -> HandlingResult:
    """Pick a stone seen only as a map segment, and spin it for its scan (module docstring)."""
    heap = _heap(heap)
    failures: list[str] = []
    planning = 0.0
    body = body_true
    sim = replace(simulation, spin_angle_rad=config.scan_spin_rad, lift_height_m=_lift(body_true, simulation.lift_height_m))
    for plans in range(1, config.attempts + 1):
        try:
            # the map holds the stone as several sensors saw it: normals point away from its centroid
            grasps = plan_segment_grasps(segment_world, obstacles_world, rng=rng, gripper=heap.gripper, keep=1)
        except EmptyInputError as error:
            return HandlingResult(ok=False, reason=f"no grasp: {error}", failures=tuple(failures), plans=plans,
                                  failed_grasps=len(failures), planning_time_s=planning)
        planning += grasps.planning_time_s
        if not grasps.grasps:
            if plans < config.attempts:
                continue  # planned again: new samples on the same segment
            return HandlingResult(ok=False, reason="no valid grasp on the segment", failures=tuple(failures),
                                  failed_grasps=len(failures), plans=plans, planning_time_s=planning)
        grasp = grasps.grasps[0]
        if not config.simulate:
            return HandlingResult(ok=True, reason="", plans=plans, planning_time_s=planning, T_world_ee=grasp.T_world_ee)
        outcome = simulate_grasp(body, grasp.T_world_ee, grasp.opening_m, ground,
                                 gripper=SimGripper.from_config(heap.gripper), static_bodies=static_bodies, config=sim)
        if outcome.success:
            return HandlingResult(ok=True, reason="", failed_grasps=len(failures), failures=tuple(failures),
                                  plans=plans, planning_time_s=planning, T_world_ee=grasp.T_world_ee)
        failures.append(outcome.failure)
        # the stone lies where the failed grasp left it; the map is taken again around it
        moved = outcome.T_world_stone_final @ invert_transform(body.T_world_body)
        segment_world = segment_world @ moved[:3, :3].T + moved[:3, 3]
        body = body.with_pose(outcome.T_world_stone_final)
    return HandlingResult(ok=False, reason=f"{len(failures)} grasps failed in {config.attempts} plans",
                          failed_grasps=len(failures),
                          failures=tuple(failures), plans=config.attempts, planning_time_s=planning)


def placement_graspable(stone, T_world_target: np.ndarray, n_place: np.ndarray, scene, *, rng: np.random.Generator,
                        T_world_base: np.ndarray | None = None, heap: HeapConfig | None = None,
                        pickplace: PickPlaceConfig = PickPlaceConfig()) -> bool:
    """Whether the gripper can place ``stone`` at ``T_world_target`` arriving along -``n_place``
    in ``scene``: the target end of `pick_for_placement`'s plan, with the same gripper and settings
    (`drystone.grasping.pickplace.placement_grasps`). Grasps are sampled: one drawn again with
    another ``rng`` (the pick's) may still find none where this found some, rarely."""
    return bool(placement_grasps(stone, T_world_target, n_place, scene, rng=rng, heap=_heap(heap), config=pickplace,
                                 T_world_base=T_world_base, first=True))


class GraspAtTarget:
    """The planner's ``graspable`` (`drystone.planning.planner.plan`) for a scene: `placement_graspable`
    with the placements chosen beside the stone already in place, the machine model read once."""

    def __init__(self, scene, *, rng: np.random.Generator, T_world_base: np.ndarray | None = None,
                 heap: HeapConfig | None = None, pickplace: PickPlaceConfig = PickPlaceConfig()) -> None:
        self.scene, self.rng, self.T_world_base = scene, rng, T_world_base
        self.heap, self.pickplace = _heap(heap), pickplace

    def __call__(self, stone, T_world_target: np.ndarray, n_place: np.ndarray, others: Sequence = ()) -> bool:
        scene = self.scene
        if others:
            scene = replace(scene, placed=tuple(scene.placed) + tuple(PlacedStone(stone=s, T_world_stone=T) for s, T in others))
        return placement_graspable(stone, T_world_target, n_place, scene, rng=self.rng, T_world_base=self.T_world_base,
                                   heap=self.heap, pickplace=self.pickplace)


def pick_for_placement(stone, *, T_world_believed: np.ndarray, T_world_true: np.ndarray, T_world_target: np.ndarray,
                       n_place: np.ndarray, scene, ground: HeightField, convex_parts: Callable,
                       rng: np.random.Generator, T_world_base: np.ndarray | None = None,
                       config: HandlingConfig = HandlingConfig(), heap: HeapConfig | None = None,
                       pickplace: PickPlaceConfig = PickPlaceConfig(),
                       simulation: GraspSimConfig = GraspSimConfig()) -> HandlingResult:
    """Plan the pick and place of a stored stone into the wall and execute its picks (module docstring).

    ``scene`` (the twin's: ground and placed stones) and ``convex_parts(stone)`` as for
    `plan_pick_and_place`; ``T_world_believed`` is the refined stored pose the plan uses,
    ``T_world_true`` where the stone truly lies."""
    heap = _heap(heap)
    parts = tuple(convex_parts(stone))
    body_true = RigidBody.from_stone(stone, T_world_true, convex_parts=parts)
    sim = replace(simulation, spin_angle_rad=0.0, tilt_deg=0.0, lift_height_m=config.carry_lift_m)
    failures: list[str] = []
    planning = 0.0
    believed, true = np.asarray(T_world_believed, dtype=float), np.asarray(T_world_true, dtype=float)
    reoriented = False
    for plans in range(1, config.attempts + 1):
        plan = plan_pick_and_place(stone, believed, T_world_target, n_place, scene, rng=rng, heap=heap, config=pickplace,
                                   T_world_base=T_world_base, convex_parts=lambda _stone: parts)
        planning += plan.planning_time_s
        if not plan.ok:
            return HandlingResult(ok=False, reason=f"no pick-and-place plan: {plan.reason}", failed_grasps=len(failures),
                                  failures=tuple(failures), plans=plans, reoriented=reoriented, planning_time_s=planning)
        reoriented = reoriented or plan.needs_reorientation
        if not config.simulate:
            return HandlingResult(ok=True, reason="", plans=plans, reoriented=reoriented, planning_time_s=planning,
                                  T_world_ee=plan.placement.pick.T_world_ee)
        held = True
        for leg in plan.legs:
            # the plan's grasp is at the believed pose (its world pose is executed); the stone is where it truly is
            first = leg is plan.legs[0]
            T_true_pick = true if first else leg.T_world_pick
            T_believed_pick = believed if first else leg.T_world_pick
            outcome = simulate_grasp(body_true.with_pose(T_true_pick), leg.pick.T_world_ee, leg.pick.opening_m, ground,
                                     gripper=SimGripper.from_config(heap.gripper), config=sim)
            if not outcome.success:
                failures.append(outcome.failure)
                true = outcome.T_world_stone_final
                believed = true @ invert_transform(T_true_pick) @ T_believed_pick
                held = False
                break
            if leg is not plan.legs[-1]:
                # the turn put the stone down at its intermediate pose; picked from there next
                believed = true = plan.legs[-1].T_world_pick
        if held:
            return HandlingResult(ok=True, reason="", failed_grasps=len(failures), failures=tuple(failures),
                                  plans=plans, reoriented=reoriented, planning_time_s=planning,
                                  T_world_ee=plan.placement.pick.T_world_ee)
    return HandlingResult(ok=False, reason=f"{len(failures)} grasps failed in {config.attempts} plans",
                          failed_grasps=len(failures),
                          failures=tuple(failures), plans=config.attempts, reoriented=reoriented, planning_time_s=planning)
