"""Simulated machine time of a wall: a cycle-time model with the paper's measured durations.

Paper, Results ("Robotic stone wall assembly", "Construction speed") and Materials and Methods
("Stone digitization"): the freestanding wall was built "at a rate of 17.4 min per stone
placement, with direct placements taking an average of 11.8 min and placements requiring
intermediate reorientations taking 21.8 min each, inclusive of regrasp attempts"; the retaining
wall at 16.25 +- 6.88 min per placement "inclusive of grasping, driving, and refinement"; "the
full scanning sequence took 4.7 min per stone"; together "our process currently requires 21 min
per stone placement".

The simulator does not move a real machine, so its machine time is this model applied to what
the loop did (`CycleCounts`): every placement costs a direct or a reoriented placement (or the
mean placement time when the loop did not record which), every stone brought into the inventory
one scan, and interventions (a stone removed, a failed grasp, a probe) their own durations.
Durations the paper does not give are marked "assumed"; override any of them from TOML with
`drystone.config.load_config(TimeModel, path)`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

from drystone.construction.metrics import iteration_compute_s
from drystone.errors import InputError
from drystone.twin.records import EventRecord, PlacementRecord

MIN = 60.0
"""Seconds per minute."""


@dataclass(frozen=True, kw_only=True)
class TimeModel:
    """Durations of the machine's routines, minutes (the paper's figures where it gives them)."""

    placement_mean_min: float = 17.4
    """Mean placement, when direct and reoriented ones are not told apart (freestanding wall,
    "17.4 min per stone placement", inclusive of regrasp attempts). The retaining wall gave 16.25."""
    placement_direct_min: float = 11.8
    """Placement straight from the inventory pose ("direct placements taking an average of 11.8 min")."""
    placement_reoriented_min: float = 21.8
    """Placement with an intermediate reorientation ("21.8 min each, inclusive of regrasp attempts")."""
    scan_min: float = 4.7
    """Picking a stone from the site, scanning it in hand and setting it down in the inventory
    ("the full scanning sequence took 4.7 min per stone, averaged across 110 field-digitized boulders")."""
    failed_grasp_min: float = 0.0
    """Extra time per failed grasp. 0 by default because the paper's placement times are inclusive
    of regrasp attempts; set it (a few minutes, assumed) if placements are timed without them."""
    removal_min: float = 15.0
    """Removing a stone that fell or settled badly: the supervisor interrupts, the stone is moved
    away and every stone relocalized from the LiDAR map before planning resumes (paper, Discussion);
    assumed, the paper gives no duration."""
    probe_min: float = 3.0
    """One stability probe with the force-torque sensor (section S9); assumed."""
    add_planning_time: bool = False
    """Add the planner's compute time to machine time (the machine waits for the plan). False by
    default: the paper's placement times were measured between placements and so already hold the
    planning (about 4.8 min per solver run) that was not overlapped with other work."""

    def __post_init__(self) -> None:
        for item in fields(self):
            value = getattr(self, item.name)
            if item.name == "add_planning_time":
                if not isinstance(value, bool):
                    raise ValueError(f"add_planning_time must be true or false, got {value!r}")
                continue
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{item.name} must be a non-negative number of minutes, got {value!r}")


@dataclass(frozen=True, kw_only=True)
class CycleCounts:
    """What the loop did, as counts the time model prices."""

    placements: int
    """Stones released into the wall (later removals included: the machine placed them)."""
    reoriented: int | None = None
    """Of those, placements that needed an intermediate reorientation; None when unknown (then
    every placement costs the mean placement time)."""
    scans: int = 0
    """Stones picked and scanned into the inventory."""
    failed_grasps: int = 0
    """Grasp attempts that failed."""
    removals: int = 0
    """Stones taken out of the wall (fell or removed)."""
    probes: int = 0
    """Stability probes made."""
    planning_s: float = 0.0
    """Planner compute time, seconds (priced only with TimeModel.add_planning_time)."""

    def __post_init__(self) -> None:
        for name in ("placements", "scans", "failed_grasps", "removals", "probes"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
        if self.reoriented is not None and not (isinstance(self.reoriented, int) and 0 <= self.reoriented <= self.placements):
            raise ValueError(f"reoriented must be None or an integer in [0, placements={self.placements}], got {self.reoriented!r}")
        if not (math.isfinite(self.planning_s) and self.planning_s >= 0):
            raise ValueError(f"planning_s must be non-negative seconds, got {self.planning_s!r}")

    @classmethod
    def from_log(cls, records: Sequence[PlacementRecord], events: Sequence[EventRecord] = ()) -> CycleCounts:
        """Counts from the loop's records and event log.

        placements: records that reached the wall (status placed or refined, or removed after the
            machine released them: a "placement" event or T_executed; skipped ones never left the
            inventory).
        reoriented: "placement" events with ``detail["reoriented"]`` (True/False); None unless
            every placement event carries the key.
        scans: one per "inventory" event that names a stone (the loop logs each stone it scans
            and stores), or ``detail["scanned"]`` where an event gives a count; without inventory
            events, the distinct stones placed (each was scanned once).
        failed_grasps: the sum of ``detail["failed_grasps"]`` over the events of picks ("inventory",
            "not picked", "placement", "skipped").
        removals: distinct (stone, step) among "fell" and "removed" events.
        probes: "probe" events. planning_s: `iteration_compute_s` of "iteration" events.
        """
        placement_events = [e for e in events if e.kind == "placement"]
        released = {e.step for e in placement_events}
        placed = [r for r in records if r.status in ("placed", "refined")
                  or (r.status == "removed" and (r.T_executed is not None or r.step in released))]
        flags = [e.detail.get("reoriented") for e in placement_events]
        reoriented = sum(bool(f) for f in flags) if placement_events and all(f is not None for f in flags) else None
        if reoriented is not None:
            reoriented = min(reoriented, len(placed))
        inventory = [e for e in events if e.kind == "inventory"]
        if any("scanned" in e.detail or e.stone_id for e in inventory):
            scans = sum(int(e.detail["scanned"]) if "scanned" in e.detail else int(bool(e.stone_id)) for e in inventory)
        else:
            scans = len({r.stone_id for r in placed})
        return cls(
            placements=len(placed),
            reoriented=reoriented,
            scans=scans,
            failed_grasps=sum(int(e.detail.get("failed_grasps", 0)) for e in events
                              if e.kind in ("inventory", "not picked", "placement", "skipped")),
            removals=len({(e.stone_id, e.step) for e in events if e.kind in ("fell", "removed")}),
            probes=sum(e.kind == "probe" for e in events),
            planning_s=float(sum(iteration_compute_s(e) or 0.0 for e in events if e.kind == "iteration")),
        )


@dataclass(frozen=True, kw_only=True)
class MachineTime:
    """Simulated machine time of a run, seconds, with its parts."""

    total_s: float
    """Sum of the parts."""
    parts_s: dict[str, float]
    """Time per routine: placements, scans, failed_grasps, removals, probes, planning."""
    placements: int
    """Placements priced."""
    per_placement_s: float
    """Placement routines only, per placement (the paper's 17.4 min)."""
    per_scan_s: float
    """Scanning per scanned stone (the paper's 4.7 min); NaN without scans."""
    per_placed_stone_s: float
    """Everything divided by the placements (the paper's "21 min per stone placement"); NaN for none."""
    machine_hours: float
    """total_s in hours (what fuel use is priced by)."""

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in data.items()}


def machine_time(counts: CycleCounts, model: TimeModel = TimeModel()) -> MachineTime:
    """The simulated machine time of ``counts`` under ``model``."""
    if not isinstance(counts, CycleCounts):
        raise InputError(f"counts must be a CycleCounts, got {type(counts).__name__}")
    if not isinstance(model, TimeModel):
        raise InputError(f"model must be a TimeModel, got {type(model).__name__}")
    if counts.reoriented is None:
        placing_min = counts.placements * model.placement_mean_min
    else:
        placing_min = ((counts.placements - counts.reoriented) * model.placement_direct_min
                       + counts.reoriented * model.placement_reoriented_min)
    parts = {
        "placements": placing_min * MIN,
        "scans": counts.scans * model.scan_min * MIN,
        "failed_grasps": counts.failed_grasps * model.failed_grasp_min * MIN,
        "removals": counts.removals * model.removal_min * MIN,
        "probes": counts.probes * model.probe_min * MIN,
        "planning": counts.planning_s if model.add_planning_time else 0.0,
    }
    total = float(sum(parts.values()))
    nan = float("nan")
    return MachineTime(
        total_s=total,
        parts_s={k: float(v) for k, v in parts.items()},
        placements=counts.placements,
        per_placement_s=parts["placements"] / counts.placements if counts.placements else nan,
        per_scan_s=parts["scans"] / counts.scans if counts.scans else nan,
        per_placed_stone_s=total / counts.placements if counts.placements else nan,
        machine_hours=total / 3600.0,
    )


__all__ = ["CycleCounts", "MachineTime", "TimeModel", "machine_time"]
