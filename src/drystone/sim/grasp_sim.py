"""Grasp execution in MuJoCo: approach, close the jaws, lift, tilt and spin at the scanning speed.

Paper, "Grasp planning": failures "most commonly occurred because of stone movement during grasp
closure, either from imprecise grasp pose execution, slight grasp asymmetries that caused the
stone to shift before both sides of the gripper made contact, or wedge-shaped stones that were
pushed away by the gripper's closing force"; physical success 82.2 %. Paper, "Scanning": the
held stone spins at 0.18 rad/s in front of the cabin LiDAR, tilted so that it is seen from above
and from below.

The model: the ground as a height field, static bodies welded to the world, the stone as a free
body of convex parts, and the gripper as a hand (the palm) softly welded to the commanded pose of
the arm (a kinematic mocap target), with two
jaws on slide joints along EE y, coupled so that they close symmetrically (one hydraulic
cylinder), each driven by a position servo whose force saturates at the closing force. Frames and
box sizes are those of `drystone.grasping.gripper` (EE frame: y closing, z up the wrist axis; the
palm on top of the jaws). ``sim`` does not import ``grasping``: the gripper comes as a
`SimGripper` of plain numbers (`drystone.grasping.gripper.GripperConfig` has the same fields).

Phases and the failure each can end in (`FAILURES`):

1. settle: the stone rests on the ground for ``settle_time_s`` and then until it is still
   (``rest_speed_m_s``, ``rest_angular_speed_rad_s``; at most ``settle_max_time_s``), the open
   hand held back by ``approach_distance_m`` along EE z. A stone settled by another engine may
   still rock here (different contact model): `settle_stone` gives the pose at which this
   model holds it still, the pose to plan on;
2. approach along -EE z to the grasp pose: ``collision`` when the palm or a jaw presses on the
   ground, a static body or the stone, or the stone is pushed by more than ``collision_shift_m``
   while the hand touches it;
3. close at ``closing_speed_m_s`` per jaw, then hold ``hold_time_s``: when both jaws do not
   touch the stone at the end, ``wedge_pushed_out`` if the stone moved out of the jaws' mouth
   (along -EE z) by more than ``wedge_out_m``, else ``slip_on_closure``;
4. lift by ``lift_height_m``, tilt the EE z axis to ``tilt_deg`` from vertical, and spin about
   it at ``angular_velocity_rad_s`` through ``spin_angle_rad``: ``dropped`` when the stone is no
   longer between the jaws, ``slip_in_hold`` when it is but moved in the hand by more than
   ``slip_translation_m`` or ``slip_rotation_deg`` since the end of closing.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from drystone.errors import InputError
from drystone.geometry.transforms import (
    check_transform,
    invert_transform,
    rotation_angle,
)
from drystone.sim.physics import GRAVITY_M_S2, HeightField, RigidBody
from drystone.stones.gripper_jaws import GripperJaws

FAILURES = ("collision", "slip_on_closure", "wedge_pushed_out", "dropped", "slip_in_hold")
"""Ways a simulated grasp fails (module docstring)."""


_JAWS = GripperJaws(opening_m=1.0)  # the jaw sizes, as the grasp model and the in-hand scan have them


@dataclass(frozen=True, kw_only=True)
class SimGripper:
    """The gripper's boxes (metres), closing force and friction, as `GripperConfig` gives them."""

    jaw_width_m: float = _JAWS.jaw_width_m
    """Jaw pad extent along EE x."""
    jaw_height_m: float = _JAWS.jaw_height_m
    """Jaw extent along EE z."""
    jaw_thickness_m: float = _JAWS.jaw_thickness_m
    """Jaw extent along EE y."""
    palm_width_m: float = 0.40
    """Palm extent along EE x."""
    palm_height_m: float = 0.30
    """Palm extent along EE z."""
    closing_force_n: float = 60_000.0
    """Largest squeeze of each jaw."""
    friction_coefficient: float = 0.6
    """Coulomb mu of every contact with the gripper."""
    jaw_mass_kg: float = 150.0
    """Mass of each jaw (steel plate and linkage)."""
    torsional_friction_m: float = 0.02
    """MuJoCo's torsional friction of a jaw contact: the largest twist about the contact normal is
    this times the normal force (about 2/3 mu r for a contact patch of radius r = 5 cm)."""

    def __post_init__(self) -> None:
        for name in ("jaw_width_m", "jaw_height_m", "jaw_thickness_m", "palm_width_m", "palm_height_m",
                     "closing_force_n", "friction_coefficient", "jaw_mass_kg", "torsional_friction_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise InputError(f"{name} must be positive, got {value!r}")

    @classmethod
    def from_config(cls, gripper) -> SimGripper:
        """From any object with the fields of `drystone.grasping.gripper.GripperConfig`."""
        return cls(**{name: getattr(gripper, name) for name in
                      ("jaw_width_m", "jaw_height_m", "jaw_thickness_m", "palm_width_m", "palm_height_m",
                       "closing_force_n", "friction_coefficient")})


@dataclass(frozen=True, kw_only=True)
class GraspSimConfig:
    """Motion and failure thresholds of a simulated grasp (chosen here; the paper gives the spin)."""

    timestep_s: float = 0.002
    """Integration step (stiffer than the settling checks' 4 ms: jaws squeeze at tens of kN)."""
    settle_time_s: float = 0.5
    """The stone rests at least this long before the approach."""
    settle_max_time_s: float = 5.0
    """... and then until it is still, for at most this long in all."""
    rest_speed_m_s: float = 0.005
    """Still: the stone's centroid slower than this (as `drystone.sim.physics.PhysicsConfig`)..."""
    rest_angular_speed_rad_s: float = 0.02
    """... and it turns slower than this..."""
    rest_time_s: float = 0.2
    """... for this long without a break (a rocking stone is slow only at its turning points)."""
    approach_distance_m: float = 0.3
    """The hand starts this far back along EE z from the grasp pose."""
    approach_speed_m_s: float = 0.3
    """Speed of the approach and of the lift."""
    closing_speed_m_s: float = 0.25
    """Closing speed of each jaw until it is blocked."""
    hold_time_s: float = 0.5
    """Time at full squeeze before the lift."""
    lift_height_m: float = 0.5
    """Vertical lift after closing."""
    tilt_deg: float = 40.0
    """Tilt of EE z from vertical while spinning (the in-hand scan's view elevation)."""
    tilt_time_s: float = 2.0
    """Time to turn the hand into the tilted pose."""
    angular_velocity_rad_s: float = 0.18
    """Spin about EE z (paper: the scanning speed)."""
    spin_angle_rad: float = 2 * math.pi
    """How far the stone spins (a whole revolution by default)."""
    collision_force_n: float = 2_000.0
    """The palm or a jaw pressing on the ground, a static body or the stone harder than this
    during the approach collides."""
    collision_shift_m: float = 0.02
    """The stone pushed this far during the approach means the gripper hit it."""
    wedge_out_m: float = 0.05
    """Movement out of the jaws' mouth (along -EE z) during closing that marks a wedge pushed out."""
    slip_translation_m: float = 0.05
    """Largest movement of the stone in the hand between closing and the end."""
    slip_rotation_deg: float = 10.0
    """Largest turn of the stone in the hand between closing and the end."""
    hand_mass_kg: float = 800.0
    """Mass of the palm and wrist, welded to the arm's commanded pose."""
    weld_time_constant_s: float = 0.01
    """Time constant of the soft weld that makes the hand follow the commanded pose."""
    noslip_iterations: int = 5
    """MuJoCo's no-slip solver iterations (0: off; 5 stops the creep, at about 1.5x the cost)."""
    impratio: float = 100.0
    """MuJoCo's ratio of frictional to normal constraint impedance (elliptic cones). At 10 a
    squeezed stone turned in the jaws at about 1 deg/s under a quarter of the torsional friction
    limit (soft-constraint creep the no-slip pass does not remove: 25 deg over a scan); at 100
    it sticks (3.6 deg on the same grasp), and a twist past the limit still slips."""
    control_interval_s: float = 0.01
    """The hand's pose and the jaw targets are updated this often (steps in between run in C)."""

    def __post_init__(self) -> None:
        for name in ("timestep_s", "approach_speed_m_s", "closing_speed_m_s", "tilt_time_s", "angular_velocity_rad_s",
                     "collision_force_n", "collision_shift_m", "wedge_out_m", "rest_speed_m_s",
                     "rest_angular_speed_rad_s", "slip_translation_m",
                     "slip_rotation_deg", "control_interval_s", "hand_mass_kg", "weld_time_constant_s", "impratio"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise InputError(f"{name} must be positive, got {value!r}")
        for name in ("settle_time_s", "settle_max_time_s", "rest_time_s", "approach_distance_m", "hold_time_s", "lift_height_m", "spin_angle_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise InputError(f"{name} must be >= 0, got {value!r}")
        if not 0 <= self.tilt_deg < 90:
            raise InputError(f"tilt_deg must be in [0, 90), got {self.tilt_deg}")


@dataclass(frozen=True, kw_only=True, eq=False)
class GraspOutcome:
    """The result of one simulated grasp."""

    success: bool
    """The stone was closed on, lifted, tilted and spun without leaving the hand."""
    failure: str
    """"" on success, else one of FAILURES."""
    phase: str
    """The phase that ended the run: "approach", "closing", "hold" or "done"."""
    closed_width_m: float
    """Distance between the jaws' inner faces at the end of closing."""
    shift_on_closure_m: float
    """How far the stone moved in the world while the jaws closed (asymmetric first contact)."""
    slip_m: float
    """Movement of the stone in the hand from the end of closing to the end of the run."""
    slip_deg: float
    """Turn of the stone in the hand from the end of closing to the end of the run."""
    simulated_s: float
    """Simulated time of the run."""
    T_world_stone_final: np.ndarray = field(repr=False)
    """(4, 4) the stone's pose at the end."""


def simulate_grasp(body: RigidBody, T_world_ee: np.ndarray, opening_m: float, ground: HeightField, *,
                   gripper: SimGripper = SimGripper(), static_bodies: Sequence[RigidBody] = (),
                   config: GraspSimConfig = GraspSimConfig()) -> GraspOutcome:
    """Execute the grasp ``T_world_ee`` (4, 4), jaws open to ``opening_m``, on ``body`` (released at
    its pose, then settled) lying on ``ground`` among ``static_bodies`` (module docstring)."""
    import mujoco

    T_ee = check_transform(T_world_ee, name="T_world_ee").copy()
    if not isinstance(body, RigidBody):
        raise InputError(f"body must be a RigidBody, got {type(body).__name__}")
    if not (math.isfinite(opening_m) and opening_m > 0):
        raise InputError(f"opening_m must be positive, got {opening_m}")
    model = _build_model(mujoco, body, opening_m, ground, tuple(static_bodies), gripper, config)
    data = mujoco.MjData(model)
    run = _Run(mujoco, model, data, config, opening_m)
    z_axis = T_ee[:3, 2]

    # 1. settle, the hand held back
    start = T_ee.copy()
    start[:3, 3] += config.approach_distance_m * z_axis
    run.set_hand(start, teleport=True)
    run.settle(start)
    T_settled = run.stone_pose()

    # 2. approach
    jaw_ground, touched = run.approach(start, T_ee, config.approach_distance_m / config.approach_speed_m_s)
    shift = float(np.linalg.norm(run.stone_pose()[:3, 3] - T_settled[:3, 3])) if touched else 0.0
    if jaw_ground > config.collision_force_n or shift > config.collision_shift_m:
        return run.outcome(False, "collision", "approach", T_settled)

    # 3. close, then squeeze
    T_before = run.stone_pose()
    run.close(T_ee, opening_m / 2 / config.closing_speed_m_s)
    run.hold(config.hold_time_s, T_ee)
    T_closed = run.stone_pose()
    run.shift_on_closure = float(np.linalg.norm(T_closed[:3, 3] - T_before[:3, 3]))
    run.closed_width = opening_m - 2 * float(data.qpos[run.jaw_qpos].mean())
    if not run.both_jaws_touch():
        out_of_mouth = float(-(T_closed[:3, 3] - T_before[:3, 3]) @ z_axis)
        failure = "wedge_pushed_out" if out_of_mouth > config.wedge_out_m else "slip_on_closure"
        return run.outcome(False, failure, "closing", T_before)
    T_ee_stone = invert_transform(run.hand_pose()) @ T_closed

    # 4. lift, tilt, spin
    lifted = T_ee.copy()
    lifted[2, 3] += config.lift_height_m
    run.move(T_ee, lifted, config.lift_height_m / config.approach_speed_m_s)
    tilted = _tilted(lifted, math.radians(config.tilt_deg))
    run.move(lifted, tilted, config.tilt_time_s)
    spin_time = config.spin_angle_rad / config.angular_velocity_rad_s
    run.spin(tilted, config.spin_angle_rad, spin_time)
    # in the frame of the hand as it is (the weld to the commanded pose gives a little under load)
    T_hand_stone = invert_transform(run.hand_pose()) @ run.stone_pose()
    slip_m = float(np.linalg.norm(T_hand_stone[:3, 3] - T_ee_stone[:3, 3]))
    slip_deg = math.degrees(rotation_angle(T_hand_stone[:3, :3] @ T_ee_stone[:3, :3].T))
    run.slip = (slip_m, slip_deg)
    if not run.both_jaws_touch():
        return run.outcome(False, "dropped", "hold", T_before)
    if slip_m > config.slip_translation_m or slip_deg > config.slip_rotation_deg:
        return run.outcome(False, "slip_in_hold", "hold", T_before)
    return run.outcome(True, "", "done", T_before)


class _Run:
    """One simulated grasp: the model, its data and the bookkeeping of the phases."""

    def __init__(self, mujoco, model, data, config: GraspSimConfig, opening_m: float) -> None:
        self.mujoco, self.model, self.data, self.config = mujoco, model, data, config
        self.opening = opening_m
        self.chunk = max(1, round(config.control_interval_s / model.opt.timestep))
        self.stone_qpos = model.jnt_qposadr[model.joint("stone").id]
        self.stone_dof = model.jnt_dofadr[model.joint("stone").id]
        self.hand_qpos = model.jnt_qposadr[model.joint("hand").id]
        self.jaw_qpos = np.array([model.jnt_qposadr[model.joint(n).id] for n in ("jaw_minus", "jaw_plus")])
        self.jaw_geoms = {model.geom("jaw_minus").id, model.geom("jaw_plus").id}
        self.jaw_minus, self.jaw_plus = model.geom("jaw_minus").id, model.geom("jaw_plus").id
        self.stone_body = model.body("stone").id
        self.world_geoms = {g for g in range(model.ngeom) if model.geom_bodyid[g] == 0
                            or model.body(int(model.geom_bodyid[g])).name.startswith("static")}
        self.hand_geoms = self.jaw_geoms | {model.geom("palm").id}
        self.closed_width = opening_m
        self.shift_on_closure = 0.0
        self.slip = (0.0, 0.0)
        self.steps = 0

    def set_hand(self, T: np.ndarray, *, teleport: bool = False) -> None:
        """Command the hand's pose; ``teleport`` also puts the hand there (at the start)."""
        quat = np.zeros(4)
        self.mujoco.mju_mat2Quat(quat, np.ascontiguousarray(T[:3, :3]).ravel())
        self.data.mocap_pos[0] = T[:3, 3]
        self.data.mocap_quat[0] = quat
        if teleport:
            self.data.qpos[self.hand_qpos:self.hand_qpos + 3] = T[:3, 3]
            self.data.qpos[self.hand_qpos + 3:self.hand_qpos + 7] = quat
            self.mujoco.mj_forward(self.model, self.data)

    def step(self) -> None:
        self.mujoco.mj_step(self.model, self.data, nstep=self.chunk)
        self.steps += self.chunk

    def _count(self, seconds: float) -> int:
        return max(1, math.ceil(seconds / (self.chunk * self.model.opt.timestep) - 1e-9))

    def hold(self, seconds: float, T: np.ndarray) -> None:
        self.set_hand(T)
        for _ in range(self._count(seconds) if seconds > 0 else 0):
            self.step()

    def settle(self, T: np.ndarray) -> None:
        """Hold the hand at ``T`` for the settle time, then until the stone is still (at most the
        settle limit)."""
        config = self.config
        self.hold(config.settle_time_s, T)
        dt = self.chunk * self.model.opt.timestep
        elapsed = self._count(config.settle_time_s) * dt if config.settle_time_s > 0 else 0.0
        still = 0.0
        while elapsed < config.settle_max_time_s and still < config.rest_time_s:
            self.step()
            elapsed += dt
            still = still + dt if self.stone_still() else 0.0

    def stone_still(self) -> bool:
        velocity = self.data.qvel[self.stone_dof:self.stone_dof + 6]
        return bool(np.linalg.norm(velocity[:3]) < self.config.rest_speed_m_s
                    and np.linalg.norm(velocity[3:]) < self.config.rest_angular_speed_rad_s)

    def move(self, T_from: np.ndarray, T_to: np.ndarray, seconds: float) -> None:
        n = self._count(seconds)
        for i in range(1, n + 1):
            self.set_hand(_interpolate(T_from, T_to, i / n))
            self.step()

    def approach(self, T_from: np.ndarray, T_to: np.ndarray, seconds: float) -> tuple[float, bool]:
        """Move; return the largest normal force of the hand on anything (`hand_force`) and
        whether the hand touched the stone on the way."""
        n = self._count(seconds)
        worst, touched = 0.0, False
        for i in range(1, n + 1):
            self.set_hand(_interpolate(T_from, T_to, i / n))
            self.step()
            worst = max(worst, self.hand_force())
            touched = touched or self.hand_touches_stone()
        return worst, touched

    def hand_touches_stone(self) -> bool:
        return any((g1 in self.hand_geoms and self.model.geom_bodyid[g2] == self.stone_body)
                   or (g2 in self.hand_geoms and self.model.geom_bodyid[g1] == self.stone_body)
                   for g1, g2, _ in self._contacts())

    def close(self, T: np.ndarray, seconds: float) -> None:
        self.set_hand(T)
        n = self._count(seconds)
        travel = 0.5 * self.opening
        for i in range(1, n + 1):
            self.data.ctrl[:] = travel * i / n
            self.step()

    def spin(self, T_from: np.ndarray, angle: float, seconds: float) -> np.ndarray:
        n = self._count(seconds)
        T = T_from
        for i in range(1, n + 1):
            T = T_from.copy()
            c, s = math.cos(angle * i / n), math.sin(angle * i / n)
            T[:3, :3] = T_from[:3, :3] @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            self.set_hand(T)
            self.step()
        return T

    def stone_pose(self) -> np.ndarray:
        return self._pose(self.stone_qpos)

    def hand_pose(self) -> np.ndarray:
        return self._pose(self.hand_qpos)

    def _pose(self, address: int) -> np.ndarray:
        qpos = self.data.qpos[address:address + 7]
        R = np.zeros(9)
        self.mujoco.mju_quat2Mat(R, qpos[3:] / np.linalg.norm(qpos[3:]))
        T = np.eye(4)
        T[:3, :3] = R.reshape(3, 3)
        T[:3, 3] = qpos[:3]
        return T

    def _contacts(self):
        data = self.data
        for i in range(data.ncon):
            contact = data.contact[i]
            yield contact.geom1, contact.geom2, i

    def hand_force(self) -> float:
        """Largest normal force of the palm or a jaw on the ground, a static body or the stone."""
        force = np.zeros(6)
        worst = 0.0
        for g1, g2, i in self._contacts():
            pair = {g1, g2}
            others = {g for g in pair if g not in self.hand_geoms}
            touched = any(g in self.world_geoms or self.model.geom_bodyid[g] == self.stone_body for g in others)
            if pair & self.hand_geoms and touched:
                self.mujoco.mj_contactForce(self.model, self.data, i, force)
                worst = max(worst, abs(force[0]))
        return worst

    def both_jaws_touch(self) -> bool:
        touched = set()
        for g1, g2, _ in self._contacts():
            for jaw, other in ((g1, g2), (g2, g1)):
                if jaw in self.jaw_geoms and self.model.geom_bodyid[other] == self.stone_body:
                    touched.add(jaw)
        return touched == self.jaw_geoms

    def outcome(self, success: bool, failure: str, phase: str, T_reference: np.ndarray) -> GraspOutcome:
        return GraspOutcome(success=success, failure=failure, phase=phase, closed_width_m=self.closed_width,
                            shift_on_closure_m=self.shift_on_closure, slip_m=self.slip[0], slip_deg=self.slip[1],
                            simulated_s=self.steps * self.model.opt.timestep, T_world_stone_final=self.stone_pose())


def settle_stone(body: RigidBody, ground: HeightField, *, gripper: SimGripper = SimGripper(),
                 static_bodies: Sequence[RigidBody] = (), config: GraspSimConfig = GraspSimConfig()) -> np.ndarray:
    """(4, 4) the pose at which ``body``, released at its pose on ``ground`` among
    ``static_bodies``, is still in this grasp model (the open hand far above it): the pose a map
    of the resting stone shows and grasps are planned on (module docstring, phase 1)."""
    import mujoco

    if not isinstance(body, RigidBody):
        raise InputError(f"body must be a RigidBody, got {type(body).__name__}")
    opening = 1.0
    model = _build_model(mujoco, body, opening, ground, tuple(static_bodies), gripper, config)
    data = mujoco.MjData(model)
    run = _Run(mujoco, model, data, replace(config, settle_time_s=max(config.settle_time_s, config.control_interval_s)),
               opening)
    far = np.eye(4)
    far[:3, 3] = body.T_world_body[:3, 3] + [0.0, 0.0, 50.0]
    run.set_hand(far, teleport=True)
    run.settle(far)
    return run.stone_pose()


def _interpolate(T_a: np.ndarray, T_b: np.ndarray, s: float) -> np.ndarray:
    """Pose a fraction ``s`` of the way from T_a to T_b (straight line, rotation about one axis)."""
    R_rel = T_a[:3, :3].T @ T_b[:3, :3]
    angle = rotation_angle(R_rel)
    T = np.eye(4)
    T[:3, 3] = (1 - s) * T_a[:3, 3] + s * T_b[:3, 3]
    if angle < 1e-9:
        T[:3, :3] = T_a[:3, :3]
        return T
    axis = np.array([R_rel[2, 1] - R_rel[1, 2], R_rel[0, 2] - R_rel[2, 0], R_rel[1, 0] - R_rel[0, 1]])
    if np.linalg.norm(axis) < 1e-9:  # a half turn: the axis from the symmetric part
        w, v = np.linalg.eigh(R_rel)
        axis = v[:, np.argmax(w)]
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    a = angle * s
    T[:3, :3] = T_a[:3, :3] @ (np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K)
    return T


def _tilted(T: np.ndarray, tilt_rad: float) -> np.ndarray:
    """``T`` turned about its origin so that its z axis is ``tilt_rad`` from vertical, leaning the
    way it leans now (x kept as close as possible)."""
    z = T[:3, 2]
    horizontal = np.array([z[0], z[1], 0.0])
    lean = horizontal / np.linalg.norm(horizontal) if np.linalg.norm(horizontal) > 1e-6 else T[:3, 0] * [1, 1, 0]
    if np.linalg.norm(lean) < 1e-9:
        lean = np.array([1.0, 0.0, 0.0])
    lean = lean / np.linalg.norm(lean)
    z_new = math.cos(tilt_rad) * np.array([0.0, 0.0, 1.0]) + math.sin(tilt_rad) * lean
    x = T[:3, 0] - (T[:3, 0] @ z_new) * z_new
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(T[:3, 1], z_new)
    x /= np.linalg.norm(x)
    out = T.copy()
    out[:3, :3] = np.column_stack([x, np.cross(z_new, x), z_new])
    return out


def _build_model(mujoco, body: RigidBody, opening_m: float, ground: HeightField, static: tuple[RigidBody, ...],
                 gripper: SimGripper, config: GraspSimConfig):
    spec = mujoco.MjSpec()
    spec.modelname = "grasp"
    spec.option.timestep = config.timestep_s
    spec.option.gravity = [0.0, 0.0, -GRAVITY_M_S2]
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = config.impratio
    # Soft contacts let a squeezed stone creep under a steady load (mm/s: centimetres over a
    # revolution); the no-slip post-pass removes that creep from the frictional forces.
    spec.option.noslip_iterations = config.noslip_iterations
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    friction = [gripper.friction_coefficient, 0.005, 0.0001]
    # Jaw pads (steel teeth on rock) touch over a patch, not a point: torsional friction (condim 4)
    # about the contact normal with a patch length scale, or a pinched stone would pivot freely.
    jaw_friction = [gripper.friction_coefficient, gripper.torsional_friction_m, 0.0001]
    # With MuJoCo's default contact time constant (20 ms) tens of kN would sink a jaw ~15 cm into
    # the stone; the gripper's contacts (priority 1: their parameters win) get the stiffest stable one.
    stiff = [2 * config.timestep_s, 1.0]

    nx, ny = ground.heights_m.shape
    z_low = float(ground.heights_m.min())
    elevation = max(float(ground.heights_m.max()) - z_low, 1e-6)
    rx, ry = 0.5 * (nx - 1) * ground.cell_m, 0.5 * (ny - 1) * ground.cell_m
    spec.add_hfield(name="ground", nrow=ny, ncol=nx, size=[rx, ry, elevation, 1.0],
                    userdata=((ground.heights_m.T - z_low) / elevation).ravel().tolist())
    spec.worldbody.add_geom(name="ground", type=mujoco.mjtGeom.mjGEOM_HFIELD, hfieldname="ground",
                            pos=[ground.origin_xy_m[0] + rx, ground.origin_xy_m[1] + ry, z_low], friction=friction)

    def pos_quat(T):
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(T[:3, :3]).ravel())
        return T[:3, 3].tolist(), quat.tolist()

    for index, other in enumerate(static):
        pos, quat = pos_quat(other.T_world_body)
        frame = spec.worldbody.add_body(name=f"static{index}", pos=pos, quat=quat)
        for p, vertices in enumerate(other.convex_parts):
            spec.add_mesh(name=f"static{index}_{p}", uservert=vertices.ravel().tolist())
            frame.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"static{index}_{p}", friction=friction)

    pos, quat = pos_quat(body.T_world_body)
    stone = spec.worldbody.add_body(name="stone", pos=pos, quat=quat)
    stone.add_freejoint(name="stone")
    stone.explicitinertial = True
    stone.mass = body.mass_kg
    I = body.inertia_kg_m2
    stone.fullinertia = [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]
    stone.ipos = [0.0, 0.0, 0.0]
    for p, vertices in enumerate(body.convex_parts):
        spec.add_mesh(name=f"stone_{p}", uservert=vertices.ravel().tolist())
        stone.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"stone_{p}", friction=friction)

    g = gripper
    # The hand is a dynamic body welded to a kinematic (mocap) target: moved directly, a mocap body
    # has no velocity for the contact solver, and friction would not carry the stone along.
    spec.worldbody.add_body(name="target", mocap=True)
    hand = spec.worldbody.add_body(name="hand")
    hand.add_freejoint(name="hand")
    hand.explicitinertial = True
    hand.mass = config.hand_mass_kg
    hand.fullinertia = [config.hand_mass_kg * 0.1] * 3 + [0.0, 0.0, 0.0]
    hand.add_geom(name="palm", type=mujoco.mjtGeom.mjGEOM_BOX, pos=[0.0, 0.0, 0.5 * (g.jaw_height_m + g.palm_height_m)],
                  size=[0.5 * g.palm_width_m, 0.5 * opening_m + g.jaw_thickness_m, 0.5 * g.palm_height_m],
                  friction=friction, priority=1, solref=stiff)
    travel = 0.5 * opening_m
    # Position servo stiff enough to reach the squeeze within 2 cm of blocked travel, near critical damping.
    kp = g.closing_force_n / 0.02
    for name, sign in (("jaw_minus", -1.0), ("jaw_plus", 1.0)):
        jaw = hand.add_body(name=name, pos=[0.0, sign * 0.5 * (opening_m + g.jaw_thickness_m), 0.0])
        jaw.explicitinertial = True
        jaw.mass = g.jaw_mass_kg
        jaw.fullinertia = [1.0, 1.0, 1.0, 0.0, 0.0, 0.0]
        jaw.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0.0, -sign, 0.0], range=[0.0, travel],
                      damping=2.0 * math.sqrt(kp * g.jaw_mass_kg))
        jaw.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX,
                     size=[0.5 * g.jaw_width_m, 0.5 * g.jaw_thickness_m, 0.5 * g.jaw_height_m], friction=jaw_friction,
                     condim=4, priority=1, solref=stiff)
        actuator = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        actuator.set_to_position(kp=kp)
        actuator.forcelimited = True
        actuator.forcerange = [-g.closing_force_n, g.closing_force_n]
        actuator.ctrlrange = [0.0, travel]
    weld = spec.add_equality(type=mujoco.mjtEq.mjEQ_WELD, name1="target", name2="hand",
                             objtype=mujoco.mjtObj.mjOBJ_BODY)
    weld.solref = [max(config.weld_time_constant_s, 2 * config.timestep_s), 1.0]
    spec.add_equality(type=mujoco.mjtEq.mjEQ_JOINT, name1="jaw_minus", name2="jaw_plus", data=[0.0, 1.0, 0, 0, 0] + [0.0] * 7)
    try:
        return spec.compile()
    except ValueError as error:
        raise InputError(f"MuJoCo rejected the grasp model: {error}") from None


__all__ = ["FAILURES", "GraspOutcome", "GraspSimConfig", "SimGripper", "settle_stone", "simulate_grasp"]
