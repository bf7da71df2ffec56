"""The stone gripper and arm of the walking excavator (HEAP) as a collision and reach model.

Paper, "Grasp planning": "a convex polyhedral gripper collision model" of the two-jaw gripper,
aligned with a grasp frame and "moved along the normal direction with several opening angles".
Paper, "Pick and place": reorientation "exploits the particular range of motion of the excavator
arm", revolving the stone "about the wrist's infinite yaw axis".

End-effector (EE) frame, the same as `drystone.stones.gripper_jaws.GripperJaws`: origin midway
between the inner jaw faces at the jaws' mid-height, y along the closing direction, z up the wrist
axis (the infinite yaw axis; the gripper approaches along -z), x = y cross z. The collision model
is three boxes: two parallel jaws (pads facing each other across y) and the palm above them. The
real jaws rotate about pivots; parallel jaws at the same opening are the conservative convex hull
of that motion near the pads.

The arm is a reach and joint-limit model, not full kinematics: the wrist point (on the EE z axis,
``wrist_offset_m`` above the EE origin) must lie in an annulus around the cabin's slew axis within
a height band, and the EE z axis may tilt from vertical within the pitch range in the arm's
vertical plane (boom, dipper and wrist pitch together) and the roll range out of it. Yaw is
unlimited. Figures in `heap.toml` are approximate public figures of a 12 t walking excavator (a
Menzi Muck M545 class machine): configure them for another machine.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from importlib import resources
from typing import Any

import numpy as np

from drystone.config import config_from_dict, read_toml
from drystone.errors import InputError
from drystone.geometry.transforms import check_transform
from drystone.stones.gripper_jaws import GripperJaws

_JAWS = GripperJaws(opening_m=1.0)

PART_NAMES = ("palm", "jaw_minus", "jaw_plus")
"""Order of the boxes returned by `gripper_boxes`: palm, jaw at -y, jaw at +y."""


def _check_positive(obj: Any, names: tuple[str, ...]) -> None:
    for name in names:
        value = getattr(obj, name)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise InputError(f"{name} must be a positive number, got {value!r}")


@dataclass(frozen=True, kw_only=True)
class GripperConfig:
    """The two-jaw stone gripper: box sizes (metres), opening range and closing force."""

    jaw_width_m: float = _JAWS.jaw_width_m
    """Extent of a jaw pad along EE x (the in-hand scan's jaws, `GripperJaws`)."""
    jaw_height_m: float = _JAWS.jaw_height_m
    """Extent of a jaw along EE z: how deep the jaws reach below the palm (0.8 m: a boulder 0.6-1 m
    high is held from above below its widest section; heap.toml)."""
    jaw_thickness_m: float = _JAWS.jaw_thickness_m
    """Extent of a jaw along EE y."""
    palm_width_m: float = 0.40
    """Extent of the palm along EE x."""
    palm_height_m: float = 0.30
    """Extent of the palm along EE z (it sits on top of the jaws)."""
    min_opening_m: float = 0.15
    """Smallest distance between the inner jaw faces: narrower objects cannot be held."""
    max_opening_m: float = 1.30
    """Widest opening of the jaws (the stones of the paper reach I = 1.8 m only seldom)."""
    opening_steps: int = 4
    """Opening widths tried per grasp frame, spread from min to max ("several opening angles")."""
    closing_force_n: float = 60_000.0
    """Squeeze of each jaw at full hydraulic pressure (assumed; holds 3 t at mu 0.6 with margin)."""
    friction_coefficient: float = 0.6
    """Coulomb mu of jaw on stone, used for the friction cones of force closure and in simulation."""

    def __post_init__(self) -> None:
        _check_positive(self, ("jaw_width_m", "jaw_height_m", "jaw_thickness_m", "palm_width_m", "palm_height_m",
                               "min_opening_m", "max_opening_m", "closing_force_n", "friction_coefficient"))
        if self.min_opening_m >= self.max_opening_m:
            raise InputError(f"min_opening_m must be below max_opening_m, got {self.min_opening_m} >= {self.max_opening_m}")
        if not (isinstance(self.opening_steps, int) and self.opening_steps >= 1):
            raise InputError(f"opening_steps must be a positive integer, got {self.opening_steps!r}")

    def openings_m(self) -> np.ndarray:
        """(opening_steps,) opening widths tried per grasp frame, widest last."""
        if self.opening_steps == 1:
            return np.array([self.max_opening_m])
        return np.linspace(self.min_opening_m, self.max_opening_m, self.opening_steps + 1)[1:]

    def jaws(self, opening_m: float) -> GripperJaws:
        """The jaws as the in-hand scan sees them, at ``opening_m``."""
        return GripperJaws(opening_m=opening_m, jaw_width_m=self.jaw_width_m, jaw_height_m=self.jaw_height_m,
                           jaw_thickness_m=self.jaw_thickness_m)


@dataclass(frozen=True, kw_only=True)
class ArmConfig:
    """Reach and joint limits of the excavator arm, relative to the cabin's slew axis (base frame:
    origin on the slew axis at track level, z up)."""

    min_reach_m: float = 2.0
    """Smallest horizontal distance from the slew axis to the wrist (the arm folds over the cabin)."""
    max_reach_m: float = 8.0
    """Largest horizontal distance from the slew axis to the wrist (boom, dipper and telescope out)."""
    min_wrist_height_m: float = -2.0
    """Lowest wrist point below track level (digging depth with the gripper)."""
    max_wrist_height_m: float = 7.0
    """Highest wrist point above track level."""
    wrist_offset_m: float = 0.6
    """Distance from the EE origin up the EE z axis to the wrist pitch joint."""
    pitch_range_deg: tuple[float, float] = (-110.0, 110.0)
    """Tilt of the EE z axis from vertical in the arm's vertical plane (positive: the wrist leans
    away from the cabin); boom, dipper and wrist pitch together reach past horizontal."""
    roll_range_deg: tuple[float, float] = (-45.0, 45.0)
    """Tilt of the EE z axis out of the arm's vertical plane (the rotator's roll joint)."""

    def __post_init__(self) -> None:
        _check_positive(self, ("max_reach_m", "wrist_offset_m"))
        if not (0 <= self.min_reach_m < self.max_reach_m):
            raise InputError(f"need 0 <= min_reach_m < max_reach_m, got {self.min_reach_m}, {self.max_reach_m}")
        if not self.min_wrist_height_m < self.max_wrist_height_m:
            raise InputError(f"min_wrist_height_m must be below max_wrist_height_m, got "
                             f"{self.min_wrist_height_m}, {self.max_wrist_height_m}")
        for name in ("pitch_range_deg", "roll_range_deg"):
            low, high = (float(v) for v in getattr(self, name))
            if not (-180 <= low < high <= 180):
                raise InputError(f"{name} must be (low, high) within [-180, 180], got {getattr(self, name)}")
            object.__setattr__(self, name, (low, high))


@dataclass(frozen=True, kw_only=True)
class HeapConfig:
    """The machine: its gripper and its arm (loaded from `heap.toml` by `load_heap_config`)."""

    gripper: GripperConfig = field(default_factory=GripperConfig)
    """The two-jaw stone gripper."""
    arm: ArmConfig = field(default_factory=ArmConfig)
    """Reach and joint limits."""


def load_heap_config(path: str | os.PathLike | None = None) -> HeapConfig:
    """The machine model of a TOML file with ``[gripper]`` and ``[arm]`` tables (default: the
    packaged ``heap.toml``)."""
    if path is None:
        with resources.as_file(resources.files("drystone.grasping") / "heap.toml") as packaged:
            data = read_toml(packaged, what="machine file")
    else:
        data = read_toml(path, what="machine file")
    data.pop("name", None)
    return config_from_dict(HeapConfig, data)


def gripper_boxes(gripper: GripperConfig, opening_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Centres (3, 3) and half extents (3, 3) of the palm and the two jaws, EE frame, metres.

    Rows in `PART_NAMES` order. The palm spans the jaws' outer faces along y and sits directly on
    top of them (its bottom face at z = jaw_height_m / 2).
    """
    if not (np.isfinite(opening_m) and opening_m > 0):
        raise InputError(f"opening_m must be positive, got {opening_m}")
    g = gripper
    jaw_offset = 0.5 * (opening_m + g.jaw_thickness_m)
    centres = np.array([[0.0, 0.0, 0.5 * (g.jaw_height_m + g.palm_height_m)],
                        [0.0, -jaw_offset, 0.0],
                        [0.0, jaw_offset, 0.0]])
    jaw_half = 0.5 * np.array([g.jaw_width_m, g.jaw_thickness_m, g.jaw_height_m])
    palm_half = 0.5 * np.array([g.palm_width_m, opening_m + 2 * g.jaw_thickness_m, g.palm_height_m])
    return centres, np.stack([palm_half, jaw_half, jaw_half])


def points_in_gripper(points_ee: np.ndarray, gripper: GripperConfig, opening_m: float, *,
                      margin_m: float = 0.0) -> np.ndarray:
    """(N,) bool: points (N, 3, EE frame) within ``margin_m`` of the palm or a jaw box."""
    points_ee = np.asarray(points_ee, dtype=float)
    if points_ee.ndim != 2 or points_ee.shape[1] != 3:
        raise InputError(f"points_ee must be (N, 3), got {points_ee.shape}")
    centres, half = gripper_boxes(gripper, opening_m)
    inside = np.zeros(len(points_ee), dtype=bool)
    for centre, h in zip(centres, half):
        inside |= np.all(np.abs(points_ee - centre) <= h + margin_m, axis=1)
    return inside


def gripper_clearance(points_ee: np.ndarray, gripper: GripperConfig, opening_m: float) -> float:
    """Smallest distance (metres) from the points (N, 3, EE frame) to the gripper boxes; 0 when a
    point is inside one, inf when there are no points."""
    points_ee = np.asarray(points_ee, dtype=float).reshape(-1, 3)
    if len(points_ee) == 0:
        return math.inf
    centres, half = gripper_boxes(gripper, opening_m)
    distances = [np.linalg.norm(np.maximum(np.abs(points_ee - c) - h, 0.0), axis=1) for c, h in zip(centres, half)]
    return float(np.min(np.minimum.reduce(distances)))


@dataclass(frozen=True, kw_only=True)
class Reach:
    """Whether the arm reaches an EE pose, and the wrist figures that decided it."""

    ok: bool
    """Within every limit."""
    reason: str
    """"" when ok, else which limit failed."""
    pitch_deg: float
    """Tilt of EE z from vertical in the arm's vertical plane (positive: leaning away from the cabin)."""
    roll_deg: float
    """Tilt of EE z out of the arm's vertical plane."""
    radius_m: float
    """Horizontal distance of the wrist point from the slew axis (nan without a base pose)."""
    height_m: float
    """Height of the wrist point above the base (nan without a base pose)."""


def reach(T_world_ee: np.ndarray, arm: ArmConfig, T_world_base: np.ndarray | None = None) -> Reach:
    """The arm's verdict on an EE pose (4, 4). Without ``T_world_base`` only the tilt of EE z from
    vertical is checked against the pitch range (the cabin can slew so that the tilt lies in the
    arm's vertical plane, roll 0); with it, reach, wrist height, pitch and roll all are."""
    T = check_transform(T_world_ee, name="T_world_ee")
    z_axis = T[:3, 2]
    wrist = T[:3, 3] + arm.wrist_offset_m * z_axis
    if T_world_base is None:
        horizontal = math.hypot(z_axis[0], z_axis[1])
        pitch = math.degrees(math.atan2(horizontal, z_axis[2]))
        low, high = arm.pitch_range_deg
        # the cabin slews so that the tilt lies in the arm's plane, leaning whichever way fits
        if not (low <= pitch <= high or low <= -pitch <= high):
            return Reach(ok=False, reason=f"wrist pitch {pitch:.0f} deg outside {arm.pitch_range_deg}", pitch_deg=pitch,
                         roll_deg=0.0, radius_m=math.nan, height_m=math.nan)
        return Reach(ok=True, reason="", pitch_deg=pitch, roll_deg=0.0, radius_m=math.nan, height_m=math.nan)
    base = check_transform(T_world_base, name="T_world_base")
    wrist_base = base[:3, :3].T @ (wrist - base[:3, 3])
    z_base = base[:3, :3].T @ z_axis
    radius = math.hypot(wrist_base[0], wrist_base[1])
    radial = np.array([wrist_base[0], wrist_base[1], 0.0]) / max(radius, 1e-9)
    lateral = np.cross([0.0, 0.0, 1.0], radial)
    roll = math.degrees(math.asin(float(np.clip(z_base @ lateral, -1.0, 1.0))))
    pitch = math.degrees(math.atan2(float(z_base @ radial), float(z_base[2])))
    height = float(wrist_base[2])
    result = {"pitch_deg": pitch, "roll_deg": roll, "radius_m": radius, "height_m": height}
    if not arm.min_reach_m <= radius <= arm.max_reach_m:
        return Reach(ok=False, reason=f"wrist {radius:.2f} m from the slew axis, outside "
                     f"[{arm.min_reach_m}, {arm.max_reach_m}] m", **result)
    if not arm.min_wrist_height_m <= height <= arm.max_wrist_height_m:
        return Reach(ok=False, reason=f"wrist {height:.2f} m above the base, outside "
                     f"[{arm.min_wrist_height_m}, {arm.max_wrist_height_m}] m", **result)
    if not arm.pitch_range_deg[0] <= pitch <= arm.pitch_range_deg[1]:
        return Reach(ok=False, reason=f"wrist pitch {pitch:.0f} deg outside {arm.pitch_range_deg}", **result)
    if not arm.roll_range_deg[0] <= roll <= arm.roll_range_deg[1]:
        return Reach(ok=False, reason=f"wrist roll {roll:.0f} deg outside {arm.roll_range_deg}", **result)
    return Reach(ok=True, reason="", **result)


__all__ = [
    "PART_NAMES",
    "ArmConfig",
    "GripperConfig",
    "HeapConfig",
    "Reach",
    "gripper_boxes",
    "gripper_clearance",
    "load_heap_config",
    "points_in_gripper",
    "reach",
]
