"""The tables of the digital twin's database: stones, their status history, and the schema version.

Every model derives from `Base`, so one ``Base.metadata.create_all`` creates whatever tables a
database lacks. Later tables (builds: their planned, placed and refined poses, events, planner iterations) are new
models on the same `Base` that point at ``stones.id`` by foreign key; they never change the columns
of earlier tables, so an older database gains them without a migration. A change to an existing table bumps
`DATABASE_SCHEMA_VERSION` and adds a migration in ``database.py``.

Only portable column types are used (no SQLite-only SQL), so the same models serve SQLite and
PostgreSQL.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import (
    JSON,
    DateTime,
    Double,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
)
from sqlalchemy.dialects import mysql
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column
from sqlalchemy.types import TypeDecorator

DATABASE_SCHEMA_VERSION = 1
"""Version of the tables below, stored in `MetaRow` under ``"schema_version"``."""

STONE_STATUSES = ("scanned", "in_inventory", "placed", "removed")
"""Where a stone is in its life: digitized, waiting to be placed, in the wall, retired."""

STATUS_TRANSITIONS: dict[str, tuple[str, ...]] = {
    "scanned": ("in_inventory", "removed"),
    "in_inventory": ("placed", "removed"),
    # A placed stone can come off the wall again (it slid on settling, or the wall was rebuilt).
    "placed": ("in_inventory", "removed"),
    # A retired stone can be brought back into the inventory.
    "removed": ("in_inventory",),
}
"""The status changes `Inventory.set_status` accepts: from a status to the statuses allowed next."""

ID_LENGTH = 128
"""Longest stone id (a bounded VARCHAR so that every backend can index it)."""

# Stable constraint names, so a later migration (e.g. Alembic) can address constraints by name.
_NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utc_now() -> dt.datetime:
    """The current time, timezone-aware, in UTC."""
    return dt.datetime.now(dt.UTC)


class UTCDateTime(TypeDecorator[dt.datetime]):
    """A timestamp stored as naive UTC and read back as timezone-aware UTC, on every backend.

    SQLite has no time zones and PostgreSQL's ``timestamp`` drops them; storing UTC and attaching
    the zone on the way out gives the same values everywhere.
    """

    impl = DateTime
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError(f"timestamps must be timezone-aware, got naive {value!r}")
        return value.astimezone(dt.UTC).replace(tzinfo=None)

    def process_result_value(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=dt.UTC)


# MySQL's plain BLOB holds 64 KiB; a stone blob is a few hundred KiB to a few MiB.
_Blob = LargeBinary().with_variant(mysql.LONGBLOB(), "mysql", "mariadb")


class Base(DeclarativeBase):
    """Declarative base of every twin table."""

    metadata = MetaData(naming_convention=_NAMING_CONVENTION)


class MetaRow(Base):
    """Key/value facts about the database itself (``schema_version``, ``created_by``)."""

    __tablename__ = "meta"

    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    """Name of the fact."""
    value: Mapped[str] = mapped_column(Text)
    """Its value, as text."""


class StoneRow(Base):
    """One digitized stone: headline properties as columns, the full record as an ``.npz`` blob.

    The columns repeat `Stone.summary` so that listing and filtering never load the blob.
    """

    __tablename__ = "stones"

    id: Mapped[str] = mapped_column(String(ID_LENGTH), primary_key=True)
    """`Stone.id`."""
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utc_now)
    """When the stone entered the database (UTC)."""
    status: Mapped[str] = mapped_column(String(32), index=True)
    """Current status, one of `STONE_STATUSES`; its changes are in `StoneStatusRow`."""
    source: Mapped[str] = mapped_column(String(1024), default="")
    """Where the stone came from: a scan or mesh file, or ``"generated"``."""
    density_kg_m3: Mapped[float] = mapped_column(Double)
    """Uniform density."""
    mass_kg: Mapped[float] = mapped_column(Double)
    """Mass."""
    volume_m3: Mapped[float] = mapped_column(Double)
    """Enclosed volume."""
    length_m: Mapped[float] = mapped_column(Double)
    """L, the longest principal extent."""
    intermediate_m: Mapped[float] = mapped_column(Double)
    """I, the intermediate principal extent."""
    short_m: Mapped[float] = mapped_column(Double)
    """S, the shortest principal extent."""
    zingg_class: Mapped[str] = mapped_column(String(16))
    """Zingg form class (`drystone.stones.record.ZINGG_CLASSES`)."""
    sphericity: Mapped[float] = mapped_column(Double)
    """Wadell sphericity."""
    stackability: Mapped[float] = mapped_column(Double)
    """Bed-face score, 0 to 1."""
    meta_face_count: Mapped[int] = mapped_column(Integer)
    """Number of meta-faces K."""
    edge_count: Mapped[int] = mapped_column(Integer)
    """Number of edges E."""
    face_count_full: Mapped[int] = mapped_column(Integer)
    """Triangles of the full-resolution mesh."""
    face_count_low: Mapped[int] = mapped_column(Integer)
    """Triangles of the low-resolution mesh."""
    provenance: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    """`Stone.provenance`: scan file, units, parameters, software version, time."""
    schema_version: Mapped[int] = mapped_column(Integer)
    """`drystone.stones.record.STONE_SCHEMA_VERSION` of the blob in ``data``."""
    data: Mapped[bytes] = mapped_column(_Blob, deferred=True)
    """`Stone.to_npz_bytes`; loaded only when asked for."""


class StoneStatusRow(Base):
    """One status change of a stone; a stone's rows in ``id`` order are its history."""

    __tablename__ = "stone_status_history"
    __table_args__ = (Index("ix_stone_status_history_stone_id_id", "stone_id", "id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    """Increasing with time; orders changes made within the same clock tick."""
    stone_id: Mapped[str] = mapped_column(String(ID_LENGTH), ForeignKey("stones.id"))
    """The stone."""
    status: Mapped[str] = mapped_column(String(32))
    """The status it entered."""
    at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utc_now)
    """When (UTC)."""
    note: Mapped[str] = mapped_column(Text, default="")
    """Why, in words (free text)."""


class BuildRow(Base):
    """One construction run (`drystone.construction.loop`): the wall it builds and its settings."""

    __tablename__ = "builds"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    """Increasing with time."""
    name: Mapped[str] = mapped_column(String(256), default="")
    """The wall design's name."""
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utc_now)
    """When the run started (UTC)."""
    status: Mapped[str] = mapped_column(String(32), default="running")
    """"running" (also after a kill: resume it), "finished" or "stopped" (with the reason in ``reason``)."""
    reason: Mapped[str] = mapped_column(Text, default="")
    """Why it finished or stopped, in words."""
    wall_design_toml: Mapped[str] = mapped_column(Text)
    """The wall design, as the TOML text `drystone.planning.wall.parse_wall_design` reads."""
    config: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    """The run's settings (`BuildConfig.to_dict`), so a resumed run continues with the same ones."""
    ground: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    """The ground mesh: ``{"vertices": [[x, y, z], ...], "faces": [[i, j, k], ...]}``."""
    state: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    """The loop's counters (iteration, site stones taken, timings so far)."""


class PlacementRow(Base):
    """One stone put into a build's wall, with every pose it had (`construction.records.PlacementRecord`)."""

    __tablename__ = "placements"
    __table_args__ = (Index("ix_placements_build_id_step", "build_id", "step", unique=True),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    build_id: Mapped[int] = mapped_column(Integer, ForeignKey("builds.id"))
    step: Mapped[int] = mapped_column(Integer)
    """Order of placement in the wall, from 0."""
    iteration: Mapped[int] = mapped_column(Integer)
    """The planner iteration that chose it."""
    stone_id: Mapped[str] = mapped_column(String(ID_LENGTH), ForeignKey("stones.id"))
    status: Mapped[str] = mapped_column(String(32))
    """One of `drystone.twin.records.PLACEMENT_STATUSES`."""
    poses: Mapped[dict[str, Any]] = mapped_column(JSON)
    """``{"planned", "executed", "settled", "refined"}``: each a 4x4 nested list, or null."""
    fitness: Mapped[float | None] = mapped_column(Double, nullable=True)
    """v_i of Eq. 10 (null when unknown)."""
    n_place: Mapped[list[float | None]] = mapped_column(JSON)
    """The approach direction (nulls when none)."""
    note: Mapped[str] = mapped_column(Text, default="")
    updated_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utc_now)


class BuildEventRow(Base):
    """One entry of a build's event log (`construction.records.EventRecord`)."""

    __tablename__ = "build_events"
    __table_args__ = (Index("ix_build_events_build_id_id", "build_id", "id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    build_id: Mapped[int] = mapped_column(Integer, ForeignKey("builds.id"))
    step: Mapped[int] = mapped_column(Integer)
    kind: Mapped[str] = mapped_column(String(32))
    stone_id: Mapped[str] = mapped_column(String(ID_LENGTH), default="")
    detail: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utc_now)


class PlanIterationRow(Base):
    """One planner iteration of a build: its timings, counts, candidates and rim (for the viewer)."""

    __tablename__ = "plan_iterations"
    __table_args__ = (Index("ix_plan_iterations_build_id_iteration", "build_id", "iteration", unique=True),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    build_id: Mapped[int] = mapped_column(Integer, ForeignKey("builds.id"))
    iteration: Mapped[int] = mapped_column(Integer)
    step: Mapped[int] = mapped_column(Integer)
    """Placements made before it."""
    timings_s: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    counts: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    reason: Mapped[str] = mapped_column(Text, default="")
    """Why it found nothing ("" when it found placements)."""
    data: Mapped[bytes] = mapped_column(_Blob, deferred=True)
    """An ``.npz`` of the physics-checked candidates and the rim (`Inventory.iterations`)."""


__all__ = [
    "DATABASE_SCHEMA_VERSION",
    "ID_LENGTH",
    "STATUS_TRANSITIONS",
    "STONE_STATUSES",
    "Base",
    "BuildEventRow",
    "BuildRow",
    "MetaRow",
    "PlacementRow",
    "PlanIterationRow",
    "StoneRow",
    "StoneStatusRow",
    "UTCDateTime",
    "utc_now",
]
