"""What the construction loop records about a wall: every placement and every event.

These are the rows of the digital twin (`drystone.twin`), as the loop, the metrics, the report and
the viewer read them. Poses are (4, 4) stone-frame-to-world transforms.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

PLACEMENT_STATUSES = ("planned", "placed", "refined", "removed")
"""A placement's life: chosen by the planner; released by the machine and settled; its pose
refined from the LiDAR scan (what the twin believes from then on); taken out of the wall (fell,
settled badly or failed a probe)."""

EVENT_KINDS = ("inventory", "not picked", "iteration", "placement", "skipped", "fell", "settled badly", "removed", "wall settled",
               "probe", "rest check", "resume", "finished")
"""Kinds of entries in the loop's event log."""


@dataclass(frozen=True, kw_only=True)
class PlacementRecord:
    """One stone put into the wall."""

    step: int
    """Order of placement in the wall, from 0."""
    iteration: int
    """The planner iteration that chose it, from 0."""
    stone_id: str
    status: str
    """One of PLACEMENT_STATUSES."""
    T_planned: np.ndarray
    """The pose the planner chose."""
    T_executed: np.ndarray | None = None
    """Where the machine released it: the planned pose with the execution error."""
    T_settled: np.ndarray | None = None
    """Where it came to rest in physics: the simulation's truth (unknown on a real site)."""
    T_refined: np.ndarray | None = None
    """The as-built pose estimated by ICP against the LiDAR scan: what the twin believes."""
    fitness: float = float("nan")
    n_place: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    """(3,) the approach direction (Placement.n_place)."""
    note: str = ""

    @property
    def T_believed(self) -> np.ndarray:
        """The best pose the twin has: refined, else settled, else executed, else planned."""
        for T in (self.T_refined, self.T_settled, self.T_executed):
            if T is not None:
                return T
        return self.T_planned


@dataclass(frozen=True, kw_only=True)
class EventRecord:
    """One entry of the loop's event log."""

    step: int
    """The placement step it happened at (the number of placements made so far)."""
    kind: str
    """One of EVENT_KINDS."""
    stone_id: str = ""
    detail: dict = field(default_factory=dict)
    """JSON-ready details (displacement, force, timings, ...)."""
