"""The construction runs in the digital twin: builds, their placements, events and planner iterations.

`BuildLog` is mixed into `drystone.twin.database.Inventory`, so one database holds the stones and
every wall built from them. Each method is one transaction: a placement step (the new poses of
every stone in the wall, the events, the stones' status changes and the loop's counters) is
committed all together or not at all, which is what lets a killed run resume from its last step.
"""

from __future__ import annotations

import builtins
import io
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from drystone.errors import InputError
from drystone.twin.records import (
    EVENT_KINDS,
    PLACEMENT_STATUSES,
    EventRecord,
    PlacementRecord,
)
from drystone.twin.schema import (
    STATUS_TRANSITIONS,
    BuildEventRow,
    BuildRow,
    PlacementRow,
    PlanIterationRow,
    StoneRow,
    StoneStatusRow,
    utc_now,
)

BUILD_STATUSES = ("running", "finished", "stopped")
"""A build is running (or was killed while running: resume it), finished (the wall is complete) or
stopped (no more placements could be found, or the site ran out of stones)."""

_POSE_KEYS = ("planned", "executed", "settled", "refined")


def json_ready(value: Any) -> Any:
    """``value`` with numpy scalars and arrays made plain and every non-finite float made None
    (JSON has no NaN; PostgreSQL refuses it)."""
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_ready(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        return float(value) if np.isfinite(value) else None
    return value


def _pose_json(T: np.ndarray | None) -> list | None:
    return None if T is None else np.asarray(T, dtype=float).tolist()


def _pose_array(value: list | None) -> np.ndarray | None:
    return None if value is None else np.asarray(value, dtype=float).reshape(4, 4)


def _placement_row(build_id: int, record: PlacementRecord) -> dict[str, Any]:
    if record.status not in PLACEMENT_STATUSES:
        raise InputError(f"placement status must be one of {PLACEMENT_STATUSES}, got {record.status!r}")
    poses = (record.T_planned, record.T_executed, record.T_settled, record.T_refined)
    return {"build_id": build_id, "step": int(record.step), "iteration": int(record.iteration), "stone_id": record.stone_id,
            "status": record.status, "poses": {k: _pose_json(T) for k, T in zip(_POSE_KEYS, poses)},
            "fitness": json_ready(float(record.fitness)), "n_place": json_ready(np.asarray(record.n_place, dtype=float)),
            "note": record.note, "updated_at": utc_now()}


def _record(row: PlacementRow) -> PlacementRecord:
    poses = {k: _pose_array(row.poses.get(k)) for k in _POSE_KEYS}
    return PlacementRecord(step=row.step, iteration=row.iteration, stone_id=row.stone_id, status=row.status,
                           T_planned=poses["planned"], T_executed=poses["executed"], T_settled=poses["settled"],
                           T_refined=poses["refined"], fitness=float("nan") if row.fitness is None else row.fitness,
                           n_place=np.array([np.nan if v is None else v for v in row.n_place], dtype=float),
                           note=row.note)


def _event_row(build_id: int, event: EventRecord) -> BuildEventRow:
    if event.kind not in EVENT_KINDS:
        raise InputError(f"event kind must be one of {EVENT_KINDS}, got {event.kind!r}")
    return BuildEventRow(build_id=build_id, step=int(event.step), kind=event.kind, stone_id=event.stone_id,
                         detail=json_ready(dict(event.detail)), at=utc_now())


def _set_status(session: Session, stone_id: str, status: str, note: str) -> None:
    row = session.get(StoneRow, stone_id, with_for_update=True)
    if row is None:
        raise InputError(f"no stone with id {stone_id!r} in the inventory")
    if row.status == status:
        return
    if status not in STATUS_TRANSITIONS[row.status]:
        raise InputError(f"stone {stone_id!r} cannot go from {row.status!r} to {status!r}")
    row.status = status
    session.add(StoneStatusRow(stone_id=stone_id, status=status, at=utc_now(), note=note))


def _npz(arrays: dict[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **{k: np.asarray(v) for k, v in arrays.items()})
    return buffer.getvalue()


class BuildLog:
    """Builds in the twin (module docstring). Mixed into `Inventory`; uses its ``_session``."""

    def _session(self, action: str, *, write: bool):  # provided by Inventory
        raise NotImplementedError

    # --- builds ----------------------------------------------------------------------------
    def start_build(self, *, name: str, wall_design_toml: str, config: dict[str, Any], ground_vertices: np.ndarray,
                    ground_faces: np.ndarray) -> int:
        """Record a new build (status "running"); returns its id."""
        ground = {"vertices": np.asarray(ground_vertices, dtype=float).tolist(),
                  "faces": np.asarray(ground_faces, dtype=np.int64).tolist()}
        with self._session("start a build", write=True) as session:
            row = BuildRow(name=name, created_at=utc_now(), status="running", reason="", wall_design_toml=wall_design_toml,
                           config=json_ready(config), ground=ground, state={})
            session.add(row)
            session.flush()
            return int(row.id)

    def builds(self) -> builtins.list[dict[str, Any]]:
        """Every build, oldest first: ``{"id", "name", "created_at", "status", "reason", "wall_design_toml",
        "config", "ground", "state"}``."""
        with self._session("list builds", write=False) as session:
            rows = session.scalars(select(BuildRow).order_by(BuildRow.id)).all()
            return [_build_dict(row) for row in rows]

    def build(self, build_id: int) -> dict[str, Any]:
        """One build (as in `builds`); an unknown id raises InputError."""
        with self._session(f"read build {build_id}", write=False) as session:
            row = session.get(BuildRow, build_id)
            if row is None:
                raise InputError(f"no build with id {build_id} in the database")
            return _build_dict(row)

    def update_build(self, build_id: int, *, status: str | None = None, reason: str | None = None,
                     state: dict[str, Any] | None = None) -> None:
        """Change a build's status, reason or loop counters."""
        if status is not None and status not in BUILD_STATUSES:
            raise InputError(f"build status must be one of {BUILD_STATUSES}, got {status!r}")
        with self._session(f"update build {build_id}", write=True) as session:
            row = session.get(BuildRow, build_id, with_for_update=True)
            if row is None:
                raise InputError(f"no build with id {build_id} in the database")
            if status is not None:
                row.status = status
            if reason is not None:
                row.reason = reason
            if state is not None:
                row.state = json_ready(dict(state))

    # --- one transaction per loop step ------------------------------------------------------
    def commit_step(
        self,
        build_id: int,
        *,
        placements: Sequence[PlacementRecord] = (),
        events: Sequence[EventRecord] = (),
        statuses: Iterable[tuple[str, str, str]] = (),
        state: dict[str, Any] | None = None,
        iteration: dict[str, Any] | None = None,
        new_stones: Sequence[tuple[Any, str]] = (),
    ) -> None:
        """Write one step of the loop, all or nothing.

        new_stones: (Stone, source) pairs to add to the inventory (status "in_inventory") in the same transaction.
        placements: new or changed placement records (matched by step); events: appended;
        statuses: (stone id, new status, note) changes (a stone already in that status is left);
        state: the loop's counters after the step; iteration: a planner iteration to record
        (``{"iteration", "step", "timings_s", "counts", "reason", "arrays"}``, arrays as in `iterations`).
        """
        with self._session(f"commit a step of build {build_id}", write=True) as session:
            build = session.get(BuildRow, build_id, with_for_update=True)
            if build is None:
                raise InputError(f"no build with id {build_id} in the database")
            now = utc_now()
            for stone, source in new_stones:
                row, history = self._rows(stone, status="in_inventory", source=source, note=f"build {build_id}", now=now)
                session.add(row)
                session.add_all(history)
                session.flush()
            existing = {row.step: row for row in session.scalars(
                select(PlacementRow).where(PlacementRow.build_id == build_id,
                                           PlacementRow.step.in_([int(p.step) for p in placements]))).all()}
            for record in placements:
                values = _placement_row(build_id, record)
                row = existing.get(int(record.step))
                if row is None:
                    session.add(PlacementRow(**values))
                else:
                    for key, value in values.items():
                        setattr(row, key, value)
            for event in events:
                session.add(_event_row(build_id, event))
            for stone_id, status, note in statuses:
                _set_status(session, stone_id, status, note)
            if iteration is not None:
                session.add(PlanIterationRow(build_id=build_id, iteration=int(iteration["iteration"]),
                                             step=int(iteration["step"]), timings_s=json_ready(iteration.get("timings_s", {})),
                                             counts=json_ready(iteration.get("counts", {})), reason=str(iteration.get("reason", "")),
                                             data=_npz(iteration.get("arrays", {}))))
            if state is not None:
                build.state = json_ready(dict(state))

    # --- reading ---------------------------------------------------------------------------
    def placements(self, build_id: int) -> builtins.list[PlacementRecord]:
        """A build's placements, by step."""
        with self._session(f"read the placements of build {build_id}", write=False) as session:
            rows = session.scalars(select(PlacementRow).where(PlacementRow.build_id == build_id)
                                   .order_by(PlacementRow.step)).all()
            return [_record(row) for row in rows]

    def events(self, build_id: int) -> builtins.list[EventRecord]:
        """A build's event log, oldest first."""
        with self._session(f"read the events of build {build_id}", write=False) as session:
            rows = session.scalars(select(BuildEventRow).where(BuildEventRow.build_id == build_id)
                                   .order_by(BuildEventRow.id)).all()
            return [EventRecord(step=row.step, kind=row.kind, stone_id=row.stone_id, detail=dict(row.detail)) for row in rows]

    def iterations(self, build_id: int, *, arrays: bool = True) -> builtins.list[dict[str, Any]]:
        """A build's planner iterations, in order: ``{"iteration", "step", "timings_s", "counts", "reason",
        "candidates", "rim"}``. ``candidates``: ``{"stone_id" (K,) str, "T_world_stone" (K, 4, 4), "rejection"
        (K,) str (a name of `drystone.planning.planner.REJECTIONS`), "fitness" (K,), "probability" (K,),
        "n_place" (K, 3)}``; ``rim``: ``{"points" (R, 3), "seed" (R,) bool, "key" (R,) bool}`` or None.
        With ``arrays=False`` both are None (no blobs loaded)."""
        query = select(PlanIterationRow).where(PlanIterationRow.build_id == build_id).order_by(PlanIterationRow.iteration)
        with self._session(f"read the planner iterations of build {build_id}", write=False) as session:
            rows = session.scalars(query).all()
            result = []
            for row in rows:
                item = {"iteration": row.iteration, "step": row.step, "timings_s": dict(row.timings_s),
                        "counts": dict(row.counts), "reason": row.reason, "candidates": None, "rim": None}
                if arrays:
                    item["candidates"], item["rim"] = _iteration_arrays(bytes(row.data))
                result.append(item)
            return result


def _build_dict(row: BuildRow) -> dict[str, Any]:
    return {"id": row.id, "name": row.name, "created_at": row.created_at, "status": row.status, "reason": row.reason,
            "wall_design_toml": row.wall_design_toml, "config": dict(row.config), "ground": dict(row.ground),
            "state": dict(row.state)}


def _iteration_arrays(blob: bytes) -> tuple[dict[str, np.ndarray] | None, dict[str, np.ndarray] | None]:
    with np.load(io.BytesIO(blob), allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    candidates = None
    if "candidate_T_world_stone" in arrays:
        candidates = {key: arrays[f"candidate_{key}"] for key in
                      ("stone_id", "T_world_stone", "rejection", "fitness", "probability", "n_place")}
    rim = None
    if "rim_points" in arrays:
        rim = {"points": arrays["rim_points"], "seed": arrays["rim_seed"], "key": arrays["rim_key"],
               "core": arrays.get("rim_core", np.zeros((0, 3)))}
    return candidates, rim
