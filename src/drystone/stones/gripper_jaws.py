"""The two jaws of the stone gripper as seen by the in-hand scanner, in the end-effector frame.

Digitization needs the jaw geometry to remove the points that the LiDAR saw on the gripper
(paper, "Scanning"); the simulated scanner needs it to put those points there. The full grasping
model (palm, wrist, arm) belongs to ``drystone.grasping``; this is only what scanning sees.

End-effector frame: origin midway between the inner jaw faces at the jaws' mid-height, y along
the closing direction, z up the wrist axis (the gripper's infinite-yaw axis), x = y x z.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True, kw_only=True)
class GripperJaws:
    """Two box-shaped jaws facing each other across the y axis of the end-effector frame."""

    opening_m: float
    """Distance between the inner faces of the two jaws (the stone's width where it is held)."""
    jaw_width_m: float = 0.30
    """Extent of a jaw along x."""
    jaw_height_m: float = 0.80
    """Extent of a jaw along z (how far the jaws reach below the palm; `drystone.grasping.gripper`)."""
    jaw_thickness_m: float = 0.08
    """Extent of a jaw along y."""

    def __post_init__(self) -> None:
        for name in ("opening_m", "jaw_width_m", "jaw_height_m", "jaw_thickness_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive, got {value}")

    def boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """Centres (2, 3) and half extents (2, 3) of the two axis-aligned jaw boxes, metres."""
        offset = 0.5 * (self.opening_m + self.jaw_thickness_m)
        centres = np.array([[0.0, -offset, 0.0], [0.0, offset, 0.0]])
        half = 0.5 * np.array([self.jaw_width_m, self.jaw_thickness_m, self.jaw_height_m])
        return centres, np.stack([half, half])

    def contains(self, points_ee: np.ndarray, *, margin_m: float = 0.0) -> np.ndarray:
        """(N,) bool: points (N, 3, end-effector frame) within ``margin_m`` of either jaw box."""
        points_ee = np.asarray(points_ee, dtype=float)
        if points_ee.ndim != 2 or points_ee.shape[1] != 3:
            raise ValueError(f"points_ee must be (N, 3), got {points_ee.shape}")
        centres, half = self.boxes()
        inside = np.zeros(len(points_ee), dtype=bool)
        for centre, h in zip(centres, half):
            inside |= np.all(np.abs(points_ee - centre) <= h + margin_m, axis=1)
        return inside

    def clamp_between(self, points_ee: np.ndarray) -> np.ndarray:
        """Points moved back to the inner jaw faces where they lie past them, over the jaw pads.

        A held stone cannot reach through a jaw: where a reconstructed surface bulges past an
        inner face (Poisson extrapolating over the unseen contact patch), it is flattened onto
        that face, which is where the stone touches the jaw. points_ee: (N, 3) end-effector frame.
        """
        points = np.array(points_ee, dtype=float)
        half = 0.5 * self.opening_m
        over_pad = (np.abs(points[:, 0]) <= 0.5 * self.jaw_width_m) & (np.abs(points[:, 2]) <= 0.5 * self.jaw_height_m)
        points[:, 1] = np.where(over_pad, np.clip(points[:, 1], -half, half), points[:, 1])
        return points

    def to_dict(self) -> dict[str, float]:
        """Plain dictionary for JSON sidecars."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, float]) -> "GripperJaws":
        """Inverse of `to_dict`; unknown keys are an error."""
        known = set(cls.__dataclass_fields__)
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown gripper jaw fields {sorted(unknown)}; expected {sorted(known)}")
        return cls(**{k: float(v) for k, v in data.items()})
