"""The control plane's SQLite database: each device's current config, model snapshots, the
thresholds suggested by its calibrations and the audit log. One connection guarded by a lock
(callers come from many threads), WAL journal, schema created on first open and migrated by
numbered steps recorded in ``user_version``.

A database that another process holds locked, or that sits on a read-only filesystem, never
hangs or crashes a request: after ``busy_timeout_s`` the operation is refused with a
``DatabaseUnavailableError`` naming the cause (answered 503), nothing is changed, and the
refusals are counted (``failures``, in the log and the answer). A read-only database is still
read; every write tries a writable connection again first. An audit entry of something already
done (an override published, a model deployed) is never refused: it is kept in order and
written with the next write the database takes (``pending_audit``)."""

from __future__ import annotations

import json
import logging
import os
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from orthosis.algorithm.threshold_suggestion import ThresholdSuggestion
from orthosis.errors import InvalidInputError, ModelFormatError
from orthosis.model.model_file import Model, model_from_dict
from orthosis.wire.messages import DeviceConfig, decode, encode
from orthosis_services.control_plane.errors import (
    ControlPlaneError,
    CorruptSnapshotError,
    DatabaseLockedError,
    DatabaseReadOnlyError,
    DatabaseUnavailableError,
    SnapshotNotFoundError,
)

logger = logging.getLogger(__name__)

# How long an operation waits for a database another connection holds before it is refused:
# long enough for any transaction of ours, short enough for a therapist waiting on a page.
BUSY_TIMEOUT_S = 2.0
# An audit entry of what is already done waits this little: the override must not wait.
_AUDIT_PATIENCE_S = 0.05

# The format of a snapshot's stored model data (the model document has its own version too).
SNAPSHOT_FORMAT_VERSION = 1

# Migration n brings the schema from version n-1 to n; never edit a released step, add one.
_MIGRATIONS: tuple[str, ...] = (
    """
    CREATE TABLE device_config (
        device TEXT PRIMARY KEY,
        config_version INTEGER NOT NULL,
        document TEXT NOT NULL
    );
    CREATE TABLE snapshot (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        device TEXT NOT NULL,
        name TEXT NOT NULL,
        note TEXT NOT NULL,
        created_wall_ns INTEGER NOT NULL,
        created_by TEXT NOT NULL,
        automatic INTEGER NOT NULL,
        model_version INTEGER NOT NULL,
        oracle_updates INTEGER NOT NULL,
        format_version INTEGER NOT NULL,
        model TEXT NOT NULL
    );
    CREATE INDEX snapshot_device ON snapshot (device, id);
    CREATE TABLE audit (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        wall_time_ns INTEGER NOT NULL,
        who TEXT NOT NULL,
        role TEXT NOT NULL,
        device TEXT NOT NULL,
        action TEXT NOT NULL,
        before TEXT NOT NULL,
        after TEXT NOT NULL
    );
    """,
    """
    CREATE TABLE threshold_suggestion (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        device TEXT NOT NULL,
        calibration_id TEXT NOT NULL,
        snapshot_id INTEGER NOT NULL,
        created_wall_ns INTEGER NOT NULL,
        document TEXT NOT NULL
    );
    CREATE INDEX threshold_suggestion_device ON threshold_suggestion (device, id);
    """,
)
SCHEMA_VERSION = len(_MIGRATIONS)


class DatabaseVersionError(ControlPlaneError):
    """The database was written by a newer control plane than this one."""


@dataclass(frozen=True)
class SnapshotRow:
    """A snapshot's metadata; its model is loaded (and validated) separately."""

    id: int
    device: str
    name: str
    note: str
    created_wall_ns: int
    created_by: str
    automatic: bool
    model_version: int
    oracle_updates: int


@dataclass(frozen=True)
class StoredSuggestion:
    """The thresholds a calibration suggested, with the calibration and the snapshot of the
    model it trained (the suggestion was cross-validated on the same recording)."""

    id: int
    device: str
    calibration_id: str
    snapshot_id: int
    created_wall_ns: int
    suggestion: ThresholdSuggestion


@dataclass(frozen=True)
class AuditEntry:
    """One change: who (name, role) did what to which device, the state before and after."""

    who: str
    role: str
    device: str
    action: str
    before: Any
    after: Any

    def after_dict(self) -> dict[str, Any]:
        return dict(self.after) if isinstance(self.after, dict) else {"value": self.after}

    def with_after(self, after: Any) -> AuditEntry:
        return AuditEntry(self.who, self.role, self.device, self.action, self.before, after)


@dataclass(frozen=True)
class AuditRow(AuditEntry):
    """An entry as stored: numbered, and stamped with the wall time it was written at."""

    id: int
    wall_time_ns: int


_AUDIT_COLUMNS = "who, role, device, action, before, after, id, wall_time_ns"
_SUGGESTION_COLUMNS = "id, device, calibration_id, snapshot_id, created_wall_ns, document"
_SNAPSHOT_COLUMNS = (
    "id, device, name, note, created_wall_ns, created_by, automatic, model_version, oracle_updates"
)


class Store:
    """The database. Every method is one transaction and safe from any thread."""

    def __init__(self, path: Path, *, busy_timeout_s: float = BUSY_TIMEOUT_S) -> None:
        self.path = path
        self._busy_timeout_s = busy_timeout_s
        self._lock = threading.Lock()
        #: Operations the database refused since the start (locked, read-only, failing).
        self.failures = 0
        #: Audit entries of what was done while the database refused them, oldest first,
        #: with their wall time; written before anything else the next time it takes a write.
        self.pending_audit: list[tuple[int, AuditEntry]] = []
        self.read_only = False
        self._connection = self._connect()
        self._migrate()

    def close(self) -> None:
        with self._lock:
            if self.pending_audit:
                logger.error(
                    "%d audit entries never reached %s (it refused them): %s",
                    len(self.pending_audit), self.path, self.pending_audit,
                )  # fmt: skip
            self._connection.close()

    def _connect(self) -> sqlite3.Connection:
        """A read-write connection, or — the file on a read-only filesystem, where SQLite
        cannot even read a WAL database — an immutable one (nobody can change it there)."""
        connection = sqlite3.connect(
            self.path, timeout=self._busy_timeout_s, check_same_thread=False,
            isolation_level=None,
        )  # fmt: skip
        try:
            connection.execute("PRAGMA journal_mode=WAL")
            connection.execute("PRAGMA foreign_keys=ON")
            self.read_only = False
            return connection
        except sqlite3.OperationalError:
            connection.close()
            if not self.path.exists() or os.access(self.path.parent, os.W_OK):
                raise
        connection = sqlite3.connect(
            f"{self.path.resolve().as_uri()}?immutable=1", uri=True,
            check_same_thread=False, isolation_level=None,
        )  # fmt: skip
        connection.execute("PRAGMA foreign_keys=ON")
        self.read_only = True
        logger.warning("%s is on a read-only filesystem: reading it, refusing changes", self.path)
        return connection

    @contextmanager
    def _access(self, doing: str, *, write: bool = False) -> Iterator[None]:
        """The lock and the connection for one operation; the database's refusals turned into
        ``DatabaseUnavailableError``. A write first writes the pending audit entries."""
        if not self._lock.acquire(timeout=self._busy_timeout_s):
            raise self._refused(doing, "is busy: another operation has been waiting for it")
        try:
            if write and self.read_only:
                self._reconnect()
            try:
                if write and self.pending_audit:
                    self._write_pending_audit()
                yield
            except sqlite3.OperationalError as error:
                raise self._refused(doing, _cause(error)) from None
        finally:
            self._lock.release()

    def _reconnect(self) -> None:
        try:
            connection = self._connect()
        except sqlite3.OperationalError:
            return  # still unusable: the write itself says so
        self._connection.close()
        self._connection = connection
        if not self.read_only:
            logger.info("%s is writable again", self.path)

    def _refused(self, doing: str, cause: str) -> DatabaseUnavailableError:
        self.failures += 1
        error_type: type[DatabaseUnavailableError] = DatabaseUnavailableError
        if cause.startswith(("is locked", "is busy")):
            error_type = DatabaseLockedError
        elif cause.startswith("is read-only"):
            error_type = DatabaseReadOnlyError
        error = error_type(
            f"cannot {doing}: the database {self.path} {cause}; nothing was changed, try again "
            f"later ({self.failures} database refusal(s) since the control plane started)"
        )
        logger.warning("%s", error)
        return error

    def _migrate(self) -> None:
        with self._lock:
            (version,) = self._connection.execute("PRAGMA user_version").fetchone()
            if version > SCHEMA_VERSION:
                raise DatabaseVersionError(
                    f"{self.path}: schema version {version} is newer than this control plane's "
                    f"{SCHEMA_VERSION}"
                )
            for number in range(version + 1, SCHEMA_VERSION + 1):
                self._connection.executescript(
                    f"BEGIN; {_MIGRATIONS[number - 1]} PRAGMA user_version = {number}; COMMIT;"
                )

    # --- config -------------------------------------------------------------------------------

    def config(self, device: str) -> DeviceConfig | None:
        with self._access(f"read the config of {device!r}"):
            row = self._connection.execute(
                "SELECT document FROM device_config WHERE device = ?", (device,)
            ).fetchone()
        return None if row is None else decode(DeviceConfig, row[0])

    def configured_devices(self) -> list[str]:
        with self._access("list the configured devices"):
            rows = self._connection.execute("SELECT device FROM device_config").fetchall()
        return sorted(row[0] for row in rows)

    def save_config(self, config: DeviceConfig, audit: AuditEntry) -> None:
        """Store ``config`` as its device's current one and audit the change, atomically."""
        with (
            self._access(f"store the config of {config.device!r}", write=True),
            self._transaction(),
        ):
            self._connection.execute(
                "INSERT INTO device_config (device, config_version, document) VALUES (?, ?, ?) "
                "ON CONFLICT (device) DO UPDATE SET config_version = excluded.config_version, "
                "document = excluded.document",
                (config.device, config.config_version, encode(config).decode()),
            )
            self._insert_audit(audit)

    # --- snapshots ----------------------------------------------------------------------------

    def add_snapshot(
        self,
        device: str,
        model: Model,
        *,
        name: str,
        note: str,
        created_by: str,
        automatic: bool,
        audit: AuditEntry | None,
    ) -> SnapshotRow:
        data = json.dumps(
            {
                "format_version": SNAPSHOT_FORMAT_VERSION,
                "model": model.document.model_dump(mode="json"),
            }
        )
        with self._access(f"save a snapshot of {device!r}", write=True), self._transaction():
            cursor = self._connection.execute(
                "INSERT INTO snapshot (device, name, note, created_wall_ns, created_by, automatic,"
                " model_version, oracle_updates, format_version, model)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (device, name, note, time.time_ns(), created_by, int(automatic), model.version,
                 model.document.oracle_updates, SNAPSHOT_FORMAT_VERSION, data),
            )  # fmt: skip
            snapshot_id = cursor.lastrowid
            assert snapshot_id is not None
            if audit is not None:
                self._insert_audit(audit.with_after({**audit.after_dict(), "id": snapshot_id}))
            return self._snapshot_row(snapshot_id)

    def snapshots(self, device: str) -> list[SnapshotRow]:
        with self._access(f"list the snapshots of {device!r}"):
            rows = self._connection.execute(
                f"SELECT {_SNAPSHOT_COLUMNS} FROM snapshot WHERE device = ? ORDER BY id", (device,)
            ).fetchall()
        return [_snapshot_of(row) for row in rows]

    def snapshot(self, snapshot_id: int) -> SnapshotRow:
        with self._access(f"read snapshot {snapshot_id}"):
            return self._snapshot_row(snapshot_id)

    def snapshot_model(self, snapshot_id: int) -> Model:
        """The snapshot's model, validated; ``CorruptSnapshotError`` saying what is wrong."""
        with self._access(f"read snapshot {snapshot_id}"):
            row = self._connection.execute(
                "SELECT format_version, model FROM snapshot WHERE id = ?", (snapshot_id,)
            ).fetchone()
        if row is None:
            raise SnapshotNotFoundError(f"no snapshot {snapshot_id}")
        return _model_of(snapshot_id, row[0], row[1])

    def delete_snapshot(self, snapshot_id: int, audit: AuditEntry) -> SnapshotRow:
        with self._access(f"delete snapshot {snapshot_id}", write=True), self._transaction():
            row = self._snapshot_row(snapshot_id)
            self._connection.execute("DELETE FROM snapshot WHERE id = ?", (snapshot_id,))
            self._insert_audit(audit)
        return row

    def _snapshot_row(self, snapshot_id: int) -> SnapshotRow:
        row = self._connection.execute(
            f"SELECT {_SNAPSHOT_COLUMNS} FROM snapshot WHERE id = ?", (snapshot_id,)
        ).fetchone()
        if row is None:
            raise SnapshotNotFoundError(f"no snapshot {snapshot_id}")
        return _snapshot_of(row)

    # --- threshold suggestions ----------------------------------------------------------------

    def add_threshold_suggestion(
        self, device: str, calibration_id: str, snapshot_id: int, suggestion: ThresholdSuggestion
    ) -> StoredSuggestion:
        document = suggestion.model_dump_json()
        doing = f"store the threshold suggestion of {device!r}"
        with self._access(doing, write=True), self._transaction():
            cursor = self._connection.execute(
                "INSERT INTO threshold_suggestion (device, calibration_id, snapshot_id,"
                " created_wall_ns, document) VALUES (?, ?, ?, ?, ?)",
                (device, calibration_id, snapshot_id, time.time_ns(), document),
            )
            suggestion_id = cursor.lastrowid
            assert suggestion_id is not None
            row = self._connection.execute(
                f"SELECT {_SUGGESTION_COLUMNS} FROM threshold_suggestion WHERE id = ?",
                (suggestion_id,),
            ).fetchone()
        return _suggestion_of(row)

    def latest_threshold_suggestion(self, device: str) -> StoredSuggestion | None:
        """The newest calibration's suggestion for ``device``, or None if it has none."""
        with self._access(f"read the threshold suggestion of {device!r}"):
            row = self._connection.execute(
                f"SELECT {_SUGGESTION_COLUMNS} FROM threshold_suggestion WHERE device = ?"
                " ORDER BY id DESC LIMIT 1",
                (device,),
            ).fetchone()
        return None if row is None else _suggestion_of(row)

    # --- audit --------------------------------------------------------------------------------

    def audit(self, entry: AuditEntry) -> None:
        """Write the audit entry of something already done; never refused nor long: while
        the database refuses it, it waits in ``pending_audit`` (in order) for the next
        write the database takes, and the log says so."""
        self.pending_audit.append((time.time_ns(), entry))
        if not self._lock.acquire(timeout=_AUDIT_PATIENCE_S):
            self._kept(entry, "another operation holds the database")
            return
        try:
            self._connection.execute(f"PRAGMA busy_timeout = {round(_AUDIT_PATIENCE_S * 1000)}")
            self._write_pending_audit()
        except sqlite3.OperationalError as error:
            self.failures += 1
            self._kept(entry, f"the database {_cause(error)}")
        finally:
            self._connection.execute(f"PRAGMA busy_timeout = {round(self._busy_timeout_s * 1000)}")
            self._lock.release()

    def _kept(self, entry: AuditEntry, why: str) -> None:
        logger.warning(
            "audit entry %s of %r kept in memory (%s): %d entries wait for %s",
            entry.action, entry.device, why, len(self.pending_audit), self.path,
        )  # fmt: skip

    def _write_pending_audit(self) -> None:
        """The pending entries, oldest first, in one transaction; forgotten once committed
        (the caller holds the lock)."""
        with self._transaction():
            for wall_time_ns, entry in self.pending_audit:
                self._insert_audit(entry, wall_time_ns)
        self.pending_audit.clear()

    def audit_entries(
        self, *, device: str | None = None, after_id: int = 0, limit: int = 100
    ) -> list[AuditRow]:
        query = f"SELECT {_AUDIT_COLUMNS} FROM audit"
        query += " WHERE id > ?" + (" AND device = ?" if device is not None else "")
        parameters: tuple[Any, ...] = (after_id,) if device is None else (after_id, device)
        with self._access("read the audit log"):
            rows = self._connection.execute(query + " ORDER BY id LIMIT ?", (*parameters, limit))
            fetched = rows.fetchall()
        return [_audit_row_of(row) for row in fetched]

    def latest_audited(self, actions: tuple[str, ...]) -> dict[str, AuditRow]:
        """Per device, its newest audit entry of one of ``actions``."""
        marks = ", ".join("?" for _ in actions)
        query = (
            f"SELECT {_AUDIT_COLUMNS} FROM audit JOIN (SELECT max(id) AS newest FROM audit"
            f" WHERE action IN ({marks}) GROUP BY device) ON id = newest"
        )
        with self._access("read the audit log"):
            fetched = self._connection.execute(query, actions).fetchall()
        return {row.device: row for row in map(_audit_row_of, fetched)}

    def _insert_audit(self, entry: AuditEntry, wall_time_ns: int | None = None) -> None:
        self._connection.execute(
            "INSERT INTO audit (wall_time_ns, who, role, device, action, before, after)"
            " VALUES (?, ?, ?, ?, ?, ?, ?)",
            (time.time_ns() if wall_time_ns is None else wall_time_ns, entry.who, entry.role,
             entry.device, entry.action, json.dumps(entry.before), json.dumps(entry.after)),
        )  # fmt: skip

    def _transaction(self) -> _Transaction:
        return _Transaction(self._connection)


class _Transaction:
    """BEGIN IMMEDIATE … COMMIT, or ROLLBACK on an exception (the caller holds the lock)."""

    def __init__(self, connection: sqlite3.Connection) -> None:
        self._connection = connection

    def __enter__(self) -> None:
        self._connection.execute("BEGIN IMMEDIATE")

    def __exit__(self, exc_type: object, exc: object, traceback: object) -> None:
        if exc_type is None:
            try:
                self._connection.execute("COMMIT")
                return
            except sqlite3.Error:
                self._rollback()
                raise
        self._rollback()

    def _rollback(self) -> None:
        if self._connection.in_transaction:
            try:
                self._connection.execute("ROLLBACK")
            except sqlite3.Error:
                logger.exception("rollback failed")  # SQLite rolls back on its own then


def _cause(error: sqlite3.OperationalError) -> str:
    """What SQLite's refusal means, as the end of "the database <path> ..."."""
    name = getattr(error, "sqlite_errorname", "")
    if name.startswith(("SQLITE_BUSY", "SQLITE_LOCKED")) or "locked" in str(error):
        return f"is locked by another process or connection ({error})"
    if name.startswith("SQLITE_READONLY") or "readonly" in str(error):
        return f"is read-only ({error})"
    return f"failed ({error})"


def _audit_row_of(r: tuple[Any, ...]) -> AuditRow:
    return AuditRow(r[0], r[1], r[2], r[3], json.loads(r[4]), json.loads(r[5]), r[6], r[7])


def _snapshot_of(row: tuple[Any, ...]) -> SnapshotRow:
    return SnapshotRow(
        id=row[0], device=row[1], name=row[2], note=row[3], created_wall_ns=row[4],
        created_by=row[5], automatic=bool(row[6]), model_version=row[7], oracle_updates=row[8],
    )  # fmt: skip


def _suggestion_of(row: tuple[Any, ...]) -> StoredSuggestion:
    try:
        suggestion = ThresholdSuggestion.model_validate_json(row[5])
    except ValidationError as error:
        # The same answer as a damaged snapshot: stored data that fails validation (409).
        raise CorruptSnapshotError(
            f"threshold suggestion {row[0]} of device {row[1]!r} is invalid: {error}"
        ) from None
    return StoredSuggestion(row[0], row[1], row[2], row[3], row[4], suggestion)


def _model_of(snapshot_id: int, format_version: int, data: str) -> Model:
    where = f"snapshot {snapshot_id}"
    if format_version != SNAPSHOT_FORMAT_VERSION:
        raise CorruptSnapshotError(
            f"{where}: stored format version {format_version} is not supported "
            f"(this control plane reads {SNAPSHOT_FORMAT_VERSION})"
        )
    try:
        parsed = json.loads(data)
    except json.JSONDecodeError as error:
        raise CorruptSnapshotError(f"{where}: model data is not JSON: {error}") from None
    if not isinstance(parsed, dict) or parsed.get("format_version") != format_version:
        raise CorruptSnapshotError(f"{where}: model data lacks its format version")
    model = parsed.get("model")
    if not isinstance(model, dict):
        raise CorruptSnapshotError(f"{where}: model data holds no model document")
    try:
        return model_from_dict(model)
    except (ModelFormatError, InvalidInputError) as error:
        raise CorruptSnapshotError(f"{where}: stored model is invalid: {error}") from None
