"""The stone inventory of the digital twin: a database of digitized stones and their status history.

`Inventory` is a resource (``close()``, or use it as a context manager) over any SQLAlchemy URL:
a SQLite file by default, PostgreSQL when a site runs a server. Every write is one transaction;
when any part of it fails the database is left exactly as it was and `StorageError` says why::

    with Inventory("site.db") as inventory:
        inventory.add(stone, source="scans/stone_017.ply")
        inventory.set_status(stone.id, "placed", note="course 3")
        waiting = inventory.list(status="in_inventory")   # summaries, no blobs loaded
        stone = inventory.get(waiting[0]["id"])
"""

from __future__ import annotations

import builtins
import contextlib
import datetime as dt
import os
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

from sqlalchemy import Connection, create_engine, event, func, inspect, select
from sqlalchemy.engine import URL, make_url
from sqlalchemy.exc import (
    ArgumentError,
    IntegrityError,
    NoSuchModuleError,
    SQLAlchemyError,
)
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.pool import StaticPool

from drystone.errors import InputError, StorageError
from drystone.stones.record import STONE_SCHEMA_VERSION, Stone
from drystone.twin.builds import BuildLog
from drystone.twin.schema import (
    DATABASE_SCHEMA_VERSION,
    ID_LENGTH,
    STATUS_TRANSITIONS,
    STONE_STATUSES,
    Base,
    MetaRow,
    StoneRow,
    StoneStatusRow,
    utc_now,
)

DEFAULT_DATABASE_URL = "sqlite:///drystone.db"
"""A SQLite file ``drystone.db`` in the working directory."""

DATABASE_ENV_VAR = "DRYSTONE_DB"
"""Environment variable holding a path or URL that replaces `DEFAULT_DATABASE_URL`."""

SOURCE_LENGTH = 1024
"""Longest ``source`` string (matches the ``stones.source`` column)."""

_MIGRATIONS: dict[int, Callable[[Connection], None]] = {}
"""Schema upgrades: ``_MIGRATIONS[v]`` takes a database from version v to v + 1, in place."""


def default_database_url() -> str:
    """The URL used when none is given: ``$DRYSTONE_DB`` (a path or a URL) or `DEFAULT_DATABASE_URL`."""
    value = os.environ.get(DATABASE_ENV_VAR, "").strip()
    return database_url(value) if value else DEFAULT_DATABASE_URL


def database_url(path_or_url: str | os.PathLike[str] | None) -> str:
    """A SQLAlchemy URL from a file path, a URL, or ``None`` (the default, `default_database_url`).

    A plain path becomes ``sqlite:///<absolute path>``; anything containing ``://`` is taken as a
    URL and passes through unchanged once it parses.
    """
    if path_or_url is None:
        return default_database_url()
    if isinstance(path_or_url, os.PathLike):
        text = os.fsdecode(os.fspath(path_or_url))
        is_url = False
    elif isinstance(path_or_url, str):
        text = path_or_url.strip()
        is_url = "://" in text
    else:
        raise InputError(f"path_or_url must be a path, a URL string or None, got {type(path_or_url).__name__}")
    if not text:
        raise InputError("path_or_url must not be empty")
    if is_url:
        try:
            make_url(text)
        except ArgumentError as exc:
            raise InputError(f"path_or_url is not a valid database URL: {text!r} ({exc})") from exc
        return text
    return "sqlite:///" + Path(text).expanduser().resolve().as_posix()


def _check_status(status: object, *, name: str = "status") -> str:
    if status not in STONE_STATUSES:
        raise InputError(f"{name} must be one of {STONE_STATUSES}, got {status!r}")
    return str(status)


def _reason(exc: BaseException) -> str:
    """The driver's own message when there is one (short, and free of SQL and parameters)."""
    return str(getattr(exc, "orig", None) or exc)


class Inventory(BuildLog):
    """The stones of a site in a database, with the history of each one's status.

    url: a SQLAlchemy URL or a path of a SQLite file (see `database_url`); ``None`` is the default.
    create: make the file and the tables when they are missing; with ``False`` a missing or
    foreign database raises `StorageError` and nothing is written.

    Stones are rows of ``stones`` (headline columns plus the whole record as a blob); each status
    change is a row of ``stone_status_history``. Stones are never deleted: `remove` retires one.
    The construction runs built from them live in the same database (`drystone.twin.builds.BuildLog`).
    """

    def __init__(self, url: str | os.PathLike[str] | None = None, *, create: bool = True) -> None:
        text = database_url(url)
        try:
            parsed = make_url(text)
        except ArgumentError as exc:
            raise InputError(f"url is not a valid database URL: {text!r} ({exc})") from exc
        self._url = parsed.render_as_string(hide_password=True)
        self._closed = True
        engine_options: dict[str, Any] = {"hide_parameters": True}  # never put stone blobs in messages
        is_sqlite = parsed.get_backend_name() == "sqlite"
        in_memory = is_sqlite and parsed.database in (None, "", ":memory:")
        if in_memory:
            # One shared connection, or every connection would see its own empty database.
            engine_options.update(poolclass=StaticPool, connect_args={"check_same_thread": False})
        elif is_sqlite and not parsed.query.get("uri"):
            self._prepare_sqlite_file(parsed, create=create)
        try:
            engine = create_engine(parsed, **engine_options)
        except NoSuchModuleError as exc:
            raise InputError(f"url names an unknown database backend: {self._url!r} ({exc})") from exc
        except ImportError as exc:
            raise ImportError(
                f"the database {self._url!r} needs a driver that is not installed ({exc}); "
                "for PostgreSQL: pip install 'drystone[postgres]'"
            ) from exc
        if is_sqlite and engine.dialect.driver == "pysqlite":
            _configure_sqlite(engine, wal=not in_memory)
        self._engine = engine
        self._read_sessions = sessionmaker(bind=engine, expire_on_commit=False)
        # Writers ask SQLite for the write lock up front (BEGIN IMMEDIATE): a read that later
        # upgrades to a write fails at once when another process wrote in between.
        self._write_sessions = sessionmaker(bind=engine.execution_options(drystone_write=True), expire_on_commit=False)
        try:
            self._prepare_schema(create=create)
        except BaseException:
            engine.dispose()
            raise
        self._closed = False

    # --- opening ---------------------------------------------------------------------------
    def _prepare_sqlite_file(self, parsed: URL, *, create: bool) -> None:
        path = Path(str(parsed.database)).expanduser()
        if path.exists():
            return
        if not create:
            raise StorageError(f"no inventory at {self._url!r}: the file {str(path)!r} does not exist")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StorageError(f"could not create the folder of the inventory {self._url!r}: {exc}") from exc

    def _prepare_schema(self, *, create: bool) -> None:
        try:
            with self._engine.execution_options(drystone_write=True).begin() as connection:
                has_meta = inspect(connection).has_table(MetaRow.__tablename__)
                if not has_meta and not create:
                    raise StorageError(
                        f"{self._url!r} holds no drystone inventory (no {MetaRow.__tablename__!r} table); "
                        "open it with create=True to make one"
                    )
                stored = None
                if has_meta:
                    stored = connection.execute(
                        select(MetaRow.value).where(MetaRow.key == "schema_version")
                    ).scalar_one_or_none()
                if stored is not None:
                    self._upgrade(connection, int(stored), create=create)
                if create:
                    Base.metadata.create_all(connection)
                if stored is None:
                    from drystone import __version__

                    connection.execute(
                        MetaRow.__table__.insert(),
                        [
                            {"key": "schema_version", "value": str(DATABASE_SCHEMA_VERSION)},
                            {"key": "created_by", "value": f"drystone {__version__}"},
                        ],
                    )
        except SQLAlchemyError as exc:
            raise StorageError(f"could not open the inventory at {self._url!r}: {_reason(exc)}") from exc

    def _upgrade(self, connection: Connection, version: int, *, create: bool) -> None:
        if version > DATABASE_SCHEMA_VERSION:
            raise StorageError(
                f"the inventory at {self._url!r} has schema version {version}; this drystone reads "
                f"up to {DATABASE_SCHEMA_VERSION}: upgrade drystone"
            )
        if version == DATABASE_SCHEMA_VERSION:
            return
        if not create:
            raise StorageError(
                f"the inventory at {self._url!r} has schema version {version} and needs an upgrade to "
                f"{DATABASE_SCHEMA_VERSION}; open it with create=True to upgrade it"
            )
        for step in range(version, DATABASE_SCHEMA_VERSION):
            if step not in _MIGRATIONS:
                raise StorageError(f"no migration of the inventory schema from version {step} to {step + 1}")
            _MIGRATIONS[step](connection)
        connection.execute(
            MetaRow.__table__.update().where(MetaRow.key == "schema_version"),
            {"value": str(DATABASE_SCHEMA_VERSION)},
        )

    # --- resource --------------------------------------------------------------------------
    @property
    def url(self) -> str:
        """The database URL, password hidden."""
        return self._url

    @property
    def closed(self) -> bool:
        """Whether `close` was called."""
        return self._closed

    def close(self) -> None:
        """Release the connections. Safe to call twice."""
        if not self._closed:
            self._closed = True
            self._engine.dispose()

    def __enter__(self) -> Inventory:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Inventory({self._url!r}{', closed' if self._closed else ''})"

    @contextlib.contextmanager
    def _session(self, action: str, *, write: bool) -> Iterator[Session]:
        """A session in one transaction: committed on success, rolled back on any exception."""
        if self._closed:
            raise StorageError(f"cannot {action}: the inventory at {self._url!r} is closed")
        sessions = self._write_sessions if write else self._read_sessions
        try:
            with sessions() as session, session.begin():
                yield session
        except SQLAlchemyError as exc:
            raise StorageError(
                f"could not {action} in the inventory at {self._url!r}: {_reason(exc)}"
                + ("; nothing was written" if write else "")
            ) from exc

    # --- writing ---------------------------------------------------------------------------
    def add(self, stone: Stone, *, status: str = "in_inventory", source: str = "", note: str = "") -> None:
        """Store a new stone with status history ``"scanned"`` then ``status``, in one transaction.

        source: the scan or mesh file, or ``"generated"``; empty takes ``stone.provenance["source"]``
        when there is one. note: kept with the last history row. A stone whose id is already
        stored raises `StorageError` and nothing is written.
        """
        self.add_many([(stone, source)], status=status, note=note)

    def add_many(
        self,
        stones: Iterable[Stone | tuple[Stone, str]],
        *,
        status: str = "in_inventory",
        source: str = "",
        note: str = "",
    ) -> None:
        """Store several new stones, all or none, in one transaction.

        stones: `Stone` records, or ``(stone, source)`` pairs giving each its own source;
        ``source`` applies to bare stones. If any stone fails (its id already stored, twice in
        ``stones``, or the database refuses it) `StorageError` is raised and nothing is written.
        """
        _check_status(status)
        items = builtins.list(stones)
        seen: set[str] = set()
        prepared: builtins.list[tuple[StoneRow, builtins.list[StoneStatusRow]]] = []
        now = utc_now()
        for index, item in enumerate(items):
            stone, stone_source = item if isinstance(item, tuple) else (item, source)
            if not isinstance(stone, Stone):
                raise InputError(f"stones[{index}] must be a Stone or a (Stone, source) pair, got {type(stone).__name__}")
            if stone.id in seen:
                raise StorageError(f"stone id {stone.id!r} appears twice in the stones to add; nothing was written")
            seen.add(stone.id)
            prepared.append(self._rows(stone, status=status, source=stone_source, note=note, now=now))
        if not prepared:
            return
        adding: str | None = None
        try:
            with self._session(f"add {len(prepared)} stone(s)", write=True) as session:
                for row, history in prepared:
                    adding = row.id
                    session.add(row)
                    session.add_all(history)
                    session.flush()  # one stone at a time, so a refusal names its stone
                adding = None
        except StorageError as exc:
            if adding is not None and isinstance(exc.__cause__, IntegrityError) and adding in self:
                raise StorageError(
                    f"stone {adding!r} is already in the inventory at {self._url!r}; nothing was written"
                ) from exc.__cause__
            raise

    def _rows(
        self, stone: Stone, *, status: str, source: str, note: str, now: dt.datetime
    ) -> tuple[StoneRow, builtins.list[StoneStatusRow]]:
        if len(stone.id) > ID_LENGTH:
            raise InputError(f"stone id must have at most {ID_LENGTH} characters, got {len(stone.id)}: {stone.id[:40]!r}...")
        if not isinstance(source, str):
            raise InputError(f"source must be a string, got {type(source).__name__}")
        if not source:
            source = str(stone.provenance.get("source", ""))
        if len(source) > SOURCE_LENGTH:
            raise InputError(f"source must have at most {SOURCE_LENGTH} characters, got {len(source)}")
        if not isinstance(note, str):
            raise InputError(f"note must be a string, got {type(note).__name__}")
        summary = stone.summary()
        length_m, intermediate_m, short_m = (float(x) for x in summary["dimensions_m"])
        row = StoneRow(
            id=stone.id,
            created_at=now,
            status=status,
            source=source,
            density_kg_m3=float(summary["density_kg_m3"]),
            mass_kg=float(summary["mass_kg"]),
            volume_m3=float(summary["volume_m3"]),
            length_m=length_m,
            intermediate_m=intermediate_m,
            short_m=short_m,
            zingg_class=summary["zingg_class"],
            sphericity=float(summary["sphericity"]),
            stackability=float(summary["stackability"]),
            meta_face_count=int(summary["meta_faces"]),
            edge_count=int(summary["edges"]),
            face_count_full=int(summary["faces_full"]),
            face_count_low=int(summary["faces_low"]),
            provenance=dict(stone.provenance),
            schema_version=STONE_SCHEMA_VERSION,
            data=stone.to_npz_bytes(),
        )
        statuses = ["scanned"] if status == "scanned" else ["scanned", status]
        history = [
            StoneStatusRow(stone_id=stone.id, status=s, at=now, note=note if i == len(statuses) - 1 else "")
            for i, s in enumerate(statuses)
        ]
        return row, history

    def set_status(self, stone_id: str, status: str, *, note: str = "") -> None:
        """Move a stone to ``status`` and append the change to its history, in one transaction.

        Only the changes in `drystone.twin.schema.STATUS_TRANSITIONS` are accepted; any other
        (including to the status it already has) raises `InputError` and nothing is written.
        """
        _check_status(status)
        if not isinstance(note, str):
            raise InputError(f"note must be a string, got {type(note).__name__}")
        with self._session(f"set the status of stone {stone_id!r}", write=True) as session:
            row = session.get(StoneRow, stone_id, with_for_update=True)
            if row is None:
                raise self._unknown(stone_id)
            allowed = STATUS_TRANSITIONS[row.status]
            if status not in allowed:
                raise InputError(
                    f"stone {stone_id!r} cannot go from {row.status!r} to {status!r}; from {row.status!r} "
                    f"it can go to {allowed}"
                )
            row.status = status
            session.add(StoneStatusRow(stone_id=stone_id, status=status, at=utc_now(), note=note))

    def remove(self, stone_id: str, *, note: str = "") -> None:
        """Retire a stone (status ``"removed"``); its record and history stay in the database."""
        self.set_status(stone_id, "removed", note=note)

    # --- reading ---------------------------------------------------------------------------
    def _unknown(self, stone_id: object) -> InputError:
        return InputError(f"no stone with id {stone_id!r} in the inventory at {self._url!r}")

    def get(self, stone_id: str) -> Stone:
        """The stone ``stone_id``; an unknown id raises `InputError` naming it."""
        with self._session(f"read stone {stone_id!r}", write=False) as session:
            blob = session.execute(select(StoneRow.data).where(StoneRow.id == stone_id)).scalar_one_or_none()
        if blob is None:
            raise self._unknown(stone_id)
        return self._decode(stone_id, blob)

    def get_all(self, *, status: str | None = None) -> builtins.list[Stone]:
        """Every stone (with ``status``, when given), by time added, then id."""
        query = select(StoneRow.id, StoneRow.data).order_by(StoneRow.created_at, StoneRow.id)
        if status is not None:
            query = query.where(StoneRow.status == _check_status(status))
        with self._session("read stones", write=False) as session:
            rows = session.execute(query).all()
        return [self._decode(row.id, row.data) for row in rows]

    def _decode(self, stone_id: str, blob: bytes) -> Stone:
        try:
            return Stone.from_npz_bytes(bytes(blob))
        except Exception as exc:  # any failure to decode means a damaged or foreign blob
            raise StorageError(f"the record of stone {stone_id!r} in {self._url!r} cannot be read: {exc}") from exc

    def list(self, *, status: str | None = None) -> builtins.list[dict[str, Any]]:
        """One summary per stone (the keys of `Stone.summary` plus status, source, created_at),
        by time added, then id, without loading the records."""
        query = select(StoneRow).order_by(StoneRow.created_at, StoneRow.id)
        if status is not None:
            query = query.where(StoneRow.status == _check_status(status))
        with self._session("list stones", write=False) as session:
            rows = session.scalars(query).all()
            return [_summary(row) for row in rows]

    def status(self, stone_id: str) -> str:
        """The current status of a stone."""
        with self._session(f"read stone {stone_id!r}", write=False) as session:
            status = session.execute(select(StoneRow.status).where(StoneRow.id == stone_id)).scalar_one_or_none()
        if status is None:
            raise self._unknown(stone_id)
        return str(status)

    def history(self, stone_id: str) -> builtins.list[dict[str, Any]]:
        """The status changes of a stone, oldest first: ``{"status", "at" (UTC datetime), "note"}``."""
        with self._session(f"read the history of stone {stone_id!r}", write=False) as session:
            if session.execute(select(StoneRow.id).where(StoneRow.id == stone_id)).first() is None:
                raise self._unknown(stone_id)
            rows = session.scalars(
                select(StoneStatusRow).where(StoneStatusRow.stone_id == stone_id).order_by(StoneStatusRow.id)
            ).all()
            return [{"status": row.status, "at": row.at, "note": row.note} for row in rows]

    def count(self, *, status: str | None = None) -> int:
        """Number of stones (with ``status``, when given); removed stones count too."""
        query = select(func.count()).select_from(StoneRow)
        if status is not None:
            query = query.where(StoneRow.status == _check_status(status))
        with self._session("count stones", write=False) as session:
            return int(session.execute(query).scalar_one())

    def __len__(self) -> int:
        return self.count()

    def __contains__(self, stone_id: object) -> bool:
        if isinstance(stone_id, Stone):
            stone_id = stone_id.id
        if not isinstance(stone_id, str):
            return False
        with self._session(f"look up stone {stone_id!r}", write=False) as session:
            return session.execute(select(StoneRow.id).where(StoneRow.id == stone_id)).first() is not None


def _summary(row: StoneRow) -> dict[str, Any]:
    return {
        "id": row.id,
        "status": row.status,
        "source": row.source,
        "created_at": row.created_at,
        "mass_kg": row.mass_kg,
        "volume_m3": row.volume_m3,
        "density_kg_m3": row.density_kg_m3,
        "dimensions_m": [row.length_m, row.intermediate_m, row.short_m],
        "zingg_class": row.zingg_class,
        "sphericity": row.sphericity,
        "stackability": row.stackability,
        "meta_faces": row.meta_face_count,
        "edges": row.edge_count,
        "faces_full": row.face_count_full,
        "faces_low": row.face_count_low,
    }


def _configure_sqlite(engine: Any, *, wal: bool) -> None:
    """Foreign keys on, write-ahead log for files, and real transactions from the sqlite3 driver.

    The driver's legacy mode issues no BEGIN before SELECT or DDL, so reads are not repeatable and
    DDL commits on its own; SQLAlchemy's documented recipe hands BEGIN to us instead.
    """

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection: Any, connection_record: Any) -> None:
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        try:
            cursor.execute("PRAGMA foreign_keys=ON")
            if wal:
                # Readers no longer block the writer: the viewer can read while the loop writes.
                cursor.execute("PRAGMA journal_mode=WAL")
        finally:
            cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(connection: Any) -> None:
        write = connection.get_execution_options().get("drystone_write", False)
        connection.exec_driver_sql("BEGIN IMMEDIATE" if write else "BEGIN")


__all__ = ["DATABASE_ENV_VAR", "DEFAULT_DATABASE_URL", "Inventory", "database_url", "default_database_url"]
