"""The two backends behind :class:`~a4d_edge.discovery.store.DiscoveryStore`, and every dialect difference.

- :class:`SQLiteBackend`: one file, embedded, the default. WAL mode with ``synchronous=FULL``;
  writers take the file's lock up front (``BEGIN IMMEDIATE``) and wait up to ``busy_timeout_s``.
  The schema version is ``PRAGMA user_version``.
- :class:`PostgresBackend`: ``store = "postgresql://…"`` (psycopg 3, the ``postgres`` extra), a
  database several peers share. The schema version lives in the table ``a4d_store_meta``;
  statements that must not interleave across peers (migrations, vocabulary upserts, acks) take a
  transaction-level advisory lock (:meth:`PostgresBackend.serialize`); the learner's lock is a
  session-level advisory lock on a connection of its own (:class:`LeaderLock`). The store's
  connection outlives a database restart (:class:`PgConnection`): a lost connection is re-opened
  with backoff for up to ``busy_timeout_s``, a statement outside a transaction is sent again, and
  a transaction the loss cut short raises :class:`TransactionLost`, which the store answers by
  running the whole transaction again (``base.replayed``).

The table modules write their SQL once, with ``?`` placeholders; this module is where the
dialects differ: the placeholder style, the column types of the migrations
(:func:`postgres_statement`), how an inserted id comes back, conflicts on a unique key, and how
an untyped ``object_id`` keeps an int an int (JSONB in PostgreSQL).
"""

from __future__ import annotations

import logging
import os
import re
import sqlite3
import time
from collections.abc import Iterator
from contextlib import contextmanager
from hashlib import sha256
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit, urlunsplit

from ...errors import UserInputError
from .migrations import APPLICATION_ID

log = logging.getLogger("a4d_edge.discovery.store")

URL_SCHEMES = ("postgresql://", "postgres://")


def is_database_url(location: str | os.PathLike) -> bool:
    """Whether ``store`` names a PostgreSQL database rather than an SQLite file."""
    return str(location).startswith(URL_SCHEMES)


def open_backend(location: str | os.PathLike, *, create: bool,
                 busy_timeout_s: float) -> SQLiteBackend | PostgresBackend:
    if is_database_url(location):
        return PostgresBackend(str(location), busy_timeout_s=busy_timeout_s)
    return SQLiteBackend(Path(location), create=create, busy_timeout_s=busy_timeout_s)


def lock_key(name: str) -> int:
    """A stable signed 64-bit advisory-lock key for ``name`` (the same in every peer)."""
    return int.from_bytes(sha256(f"a4d-edge:{name}".encode()).digest()[:8], "big", signed=True)


class TransactionLost(Exception):
    """The connection to the database went away inside a transaction: the server rolled it back.

    The store runs the transaction again, as a whole, on the re-opened connection. A COMMIT cut
    short this way may have committed; the replay then finds its rows (a crop comes back as
    already stored), never a half of them.
    """


class AlwaysLeader:
    """The learner's lock on a store no other peer shares (an SQLite file): always held."""

    held = True

    def try_acquire(self) -> bool:
        return True

    def release(self) -> None:
        pass


# ---------------------------------------------------------------- SQLite

class SQLiteBackend:
    name = "sqlite"
    shared = False  # one peer per file (an a4d-edge label session may write beside it)
    begin_write = "BEGIN IMMEDIATE"
    begin_read = "BEGIN"
    tiebreak = "rowid DESC"  # the newest row among bundles of one version and time
    integrity_errors: tuple[type[BaseException], ...] = (sqlite3.IntegrityError,)
    transient_errors: tuple[type[BaseException], ...] = ()  # the file's lock is taken up front

    def __init__(self, path: Path, *, create: bool, busy_timeout_s: float):
        self.path = path
        self.busy_timeout_s = busy_timeout_s
        if not path.exists():
            if not create:
                raise UserInputError(f"{path}: no such discovery store")
            path.parent.mkdir(parents=True, exist_ok=True)
        elif path.is_dir():
            raise UserInputError(f"{path}: is a directory, not a discovery store file")

    @property
    def location(self) -> Path:
        return self.path

    def connect(self) -> sqlite3.Connection:
        try:
            conn = sqlite3.connect(str(self.path), timeout=self.busy_timeout_s, isolation_level=None,
                                   check_same_thread=False)
        except sqlite3.Error as e:
            raise UserInputError(f"{self.path}: cannot open the store ({e})") from None
        try:
            conn.execute(f"PRAGMA busy_timeout = {int(self.busy_timeout_s * 1000)}")
            mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise UserInputError(f"{self.path}: the store needs WAL mode, the file system gave {mode!r}")
            conn.execute("PRAGMA synchronous = FULL")
            conn.execute("PRAGMA foreign_keys = ON")
        except sqlite3.DatabaseError as e:
            conn.close()
            raise UserInputError(f"{self.path}: not a discovery store ({e})") from None
        except BaseException:
            conn.close()
            raise
        return conn

    def store_connection(self) -> sqlite3.Connection:
        """The store object's own connection."""
        return self.connect()

    def snapshot_connection(self) -> sqlite3.Connection:
        """A second connection for one long read (an export) that does not block this store's writers."""
        return sqlite3.connect(str(self.path), timeout=self.busy_timeout_s, isolation_level=None)

    @staticmethod
    def in_transaction(conn: Any) -> bool:
        return bool(conn.in_transaction)

    @staticmethod
    def insert(c: Any, sql: str, args: Any) -> int:
        return int(c.execute(sql, args).lastrowid or 0)

    def insert_new(self, c: Any, sql: str, args: Any, unique: str) -> int | None:
        """Insert unless a row with the same ``unique`` column exists (None). The write lock excludes races."""
        return self.insert(c, sql, args)

    def serialize(self, c: Any, what: str) -> None:
        """Nothing to do: ``BEGIN IMMEDIATE`` already serialises every writer of the file."""

    @contextmanager
    def exclusive(self, conn: Any, what: str) -> Iterator[None]:
        """Nothing to do: the write transaction inside serialises (see :meth:`PostgresBackend.exclusive`)."""
        yield

    @staticmethod
    def schema_version(c: Any) -> int:
        return int(c.execute("PRAGMA user_version").fetchone()[0])

    def claim_empty(self, c: Any) -> None:
        app = int(c.execute("PRAGMA application_id").fetchone()[0])
        tables = c.execute("SELECT count(*) FROM sqlite_master WHERE type = 'table'").fetchone()[0]
        if tables or app not in (0, APPLICATION_ID):
            raise UserInputError(f"{self.path}: an SQLite file that is not a discovery store")

    @staticmethod
    def set_schema_version(c: Any, version: int) -> None:
        c.execute(f"PRAGMA user_version = {int(version)}")

    @staticmethod
    def statement(stmt: str) -> str | None:
        return stmt

    @staticmethod
    def object_id(value: Any) -> Any:
        return value

    def leader(self, name: str, owner: str = "") -> AlwaysLeader:
        return AlwaysLeader()


# ---------------------------------------------------------------- PostgreSQL

_PG_TYPES = [  # SQLite's column types → PostgreSQL's, in this order (the first two name the ids)
    (re.compile(r"\bINTEGER PRIMARY KEY AUTOINCREMENT\b"), "BIGINT GENERATED BY DEFAULT AS IDENTITY PRIMARY KEY"),
    (re.compile(r"\bid INTEGER PRIMARY KEY\b"), "id BIGINT GENERATED BY DEFAULT AS IDENTITY PRIMARY KEY"),
    (re.compile(r"\bINTEGER\b"), "BIGINT"),  # nanosecond stamps overflow PostgreSQL's 32-bit INTEGER
    (re.compile(r"\bBLOB\b"), "BYTEA"),
    (re.compile(r"\bREAL\b"), "DOUBLE PRECISION"),
    (re.compile(r"\bobject_id,"), "object_id JSONB,"),  # untyped in SQLite: an int stays an int, a str a str
    (re.compile(r"\) GROUP BY oracle, hour"), ") AS usage GROUP BY oracle, hour"),  # a subquery needs a name
]


def postgres_statement(stmt: str) -> str | None:
    """One migration statement in PostgreSQL's dialect; None for what only SQLite has (PRAGMA)."""
    if stmt.lstrip().upper().startswith("PRAGMA"):
        return None
    for pattern, repl in _PG_TYPES:
        stmt = pattern.sub(repl, stmt)
    return stmt


def _placeholders(sql: str) -> str:
    return sql.replace("%", "%%").replace("?", "%s")


def redact(url: str) -> str:
    """The URL without its password, for messages and the status."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    host = parts.hostname or ""
    netloc = f"{parts.username}:***@{host}" + (f":{parts.port}" if parts.port else "")
    return urlunsplit((parts.scheme, netloc, parts.path, parts.query, parts.fragment))


def _psycopg() -> Any:
    try:
        import psycopg
    except ImportError:
        raise UserInputError("a PostgreSQL store needs the 'postgres' extra: "
                             "pip install 'a4d-edge[postgres]'") from None
    return psycopg


class PgConnection:
    """A psycopg connection that takes the store's ``?`` placeholders (autocommit; BEGIN/COMMIT explicit).

    With ``backend`` (the store's own connection) it outlives the database: when the connection is
    lost (the server restarted, the network dropped it) it is re-opened, retrying with backoff
    (0.05 s doubling to 1 s) for up to the backend's ``reconnect_s``. A statement outside a
    transaction (a BEGIN, a lone SELECT) is then sent again; inside one, the loss raises
    :class:`TransactionLost` (the server has rolled the transaction back) and the caller runs it
    again. One WARNING when the database goes away, one INFO when it is back.
    """

    def __init__(self, raw: Any, backend: PostgresBackend | None = None, application_name: str = ""):
        self.raw = raw
        self._backend, self._application_name = backend, application_name
        self._tx = False  # a BEGIN has been sent and no COMMIT/ROLLBACK yet
        self._down_since: float | None = None

    def execute(self, sql: str, args: Any = ()) -> Any:
        q, a = _placeholders(sql), (tuple(args) if args else None)
        if self._backend is None:
            return self.raw.execute(q, a)
        head = sql.lstrip()[:8].upper()
        if self._tx:
            if head.startswith(("COMMIT", "ROLLBACK")):
                self._tx = False
            try:
                return self.raw.execute(q, a)
            except self._backend.connection_errors as e:
                if not self.raw.closed:
                    raise
                raise self._lost_in_transaction(e) from e
        cur = self._send_again(q, a)
        if head.startswith("BEGIN"):
            self._tx = True
        return cur

    def _send_again(self, q: str, a: Any) -> Any:
        """Outside a transaction nothing is lost with the connection: re-open it and send ``q`` again."""
        backend = self._backend
        assert backend is not None
        deadline: float | None = None
        delay = 0.05
        while True:
            try:
                if self.raw.closed:
                    self.raw = backend.raw_connect(self._application_name)
                cur = self.raw.execute(q, a)
            except backend.connection_errors as e:
                if not self.raw.closed:  # an error of the statement itself, on a live connection
                    raise
                self._went_away(e)
                now = time.monotonic()
                deadline = now + backend.reconnect_s if deadline is None else deadline
                if now >= deadline:
                    raise
                time.sleep(min(delay, max(0.0, deadline - now)))
                delay = min(1.0, delay * 2)
                continue
            if self._down_since is not None:
                log.info("%s: the database is back after %.1f s", backend.path, time.monotonic() - self._down_since)
                self._down_since = None
            return cur

    def _lost_in_transaction(self, e: BaseException) -> TransactionLost:
        """The transaction is gone with the connection (the server rolled it back): what the caller raises."""
        assert self._backend is not None
        self._tx = False
        self._went_away(e)
        return TransactionLost(f"{self._backend.path}: the connection was lost inside a transaction "
                               f"({str(e).strip()})")

    def _went_away(self, e: BaseException) -> None:
        if self._down_since is None:
            self._down_since = time.monotonic()
            assert self._backend is not None
            log.warning("%s: lost the connection to the database (%s); re-opening it (each call waits up to "
                        "%.0f s)", self._backend.path, str(e).strip().splitlines()[0] if str(e).strip() else
                        type(e).__name__, self._backend.reconnect_s)

    def executemany(self, sql: str, seq: Any) -> None:
        try:
            with self.raw.cursor() as cur:
                cur.executemany(_placeholders(sql), list(seq))
        except Exception as e:
            if self._backend is None or not self._tx or not isinstance(e, self._backend.connection_errors) \
                    or not self.raw.closed:
                raise
            raise self._lost_in_transaction(e) from e

    @property
    def closed(self) -> bool:
        return bool(self.raw.closed)

    def close(self) -> None:
        self.raw.close()


class LeaderLock:
    """A session-level advisory lock on a connection of its own: held until released or the session dies.

    :meth:`try_acquire` never blocks: it returns whether this process holds the lock now (and,
    while it does, that its session is still alive). A peer that dies (``kill -9``, a lost
    network) loses its session, and with it the lock, so another peer's next try gets it.
    """

    def __init__(self, backend: PostgresBackend, name: str, owner: str = ""):
        self._backend, self.name, self.key, self.owner = backend, name, lock_key(name), owner
        self._conn: PgConnection | None = None
        self.held = False

    def try_acquire(self) -> bool:
        psycopg = _psycopg()
        try:
            if self._conn is None or self._conn.closed:
                self.held = False
                self._conn = self._backend.connect(application_name=f"a4d-edge leader {self.owner}".strip())
            if self.held:
                self._conn.execute("SELECT 1")  # the lock lives as long as this session does
            else:
                self.held = bool(self._conn.execute("SELECT pg_try_advisory_lock(?)", (self.key,)).fetchone()[0])
                if self.held:
                    log.info("took the lock of %s", self.name)
        except (psycopg.Error, UserInputError) as e:
            if self.held:
                log.warning("lost the lock of %s: %s", self.name, e)
            self.held = False
            self._drop()
        return self.held

    def release(self) -> None:
        if self._conn is not None and self.held:
            try:
                self._conn.execute("SELECT pg_advisory_unlock(?)", (self.key,))
            except Exception:  # noqa: BLE001 - the session's end releases it anyway
                log.debug("advisory unlock", exc_info=True)
        self.held = False
        self._drop()

    def _drop(self) -> None:
        if self._conn is not None:
            try:
                self._conn.close()
            except Exception:  # noqa: BLE001
                log.debug("closing the leader connection", exc_info=True)
        self._conn = None


class PostgresBackend:
    name = "postgresql"
    shared = True  # several peers on one database
    begin_write = "BEGIN"
    begin_read = "BEGIN ISOLATION LEVEL REPEATABLE READ"  # several SELECTs see one snapshot
    tiebreak = "bundle_id DESC"

    def __init__(self, url: str, *, busy_timeout_s: float):
        self.url = url
        self.busy_timeout_s = busy_timeout_s
        self.path = redact(url)
        psycopg = _psycopg()
        self.reconnect_s = float(busy_timeout_s)  # how long a call waits for a lost database to come back
        self.integrity_errors: tuple[type[BaseException], ...] = (psycopg.errors.IntegrityError,)
        self.transient_errors: tuple[type[BaseException], ...] = (psycopg.errors.DeadlockDetected,
                                                                   psycopg.errors.SerializationFailure)
        # what a lost connection raises (it is closed afterwards; a statement's own errors leave it open)
        self.connection_errors: tuple[type[BaseException], ...] = (psycopg.OperationalError, psycopg.InterfaceError)

    @property
    def location(self) -> str:
        return self.path

    def raw_connect(self, application_name: str) -> Any:
        """A psycopg connection (autocommit, the store's lock timeout); psycopg's error if none."""
        raw = _psycopg().connect(self.url, autocommit=True, connect_timeout=max(1, int(self.busy_timeout_s)),
                                 application_name=application_name)
        try:
            raw.execute(f"SET lock_timeout = {int(self.busy_timeout_s * 1000)}")
        except BaseException:
            raw.close()
            raise
        return raw

    def connect(self, application_name: str = "a4d-edge store", *, reconnect: bool = False) -> PgConnection:
        """A connection; with ``reconnect``, one re-opened when the database goes away (:class:`PgConnection`)."""
        psycopg = _psycopg()
        try:
            raw = self.raw_connect(application_name)
        except psycopg.Error as e:
            raise UserInputError(f"{self.path}: cannot connect to the store ({str(e).strip()})") from None
        return PgConnection(raw, self if reconnect else None, application_name)

    def store_connection(self) -> PgConnection:
        """The store object's own connection, which outlives a restart of the database."""
        return self.connect(reconnect=True)

    def snapshot_connection(self) -> PgConnection:
        return self.connect(application_name="a4d-edge export")

    @staticmethod
    def in_transaction(conn: Any) -> bool:
        """Whether a transaction is open on ``conn`` (not on a connection that was lost: nothing to roll back)."""
        from psycopg.pq import TransactionStatus

        if conn.raw.closed:
            return False
        return bool(conn.raw.info.transaction_status != TransactionStatus.IDLE)

    @staticmethod
    def insert(c: Any, sql: str, args: Any) -> int:
        return int(c.execute(sql + " RETURNING id", args).fetchone()[0])

    @staticmethod
    def insert_new(c: Any, sql: str, args: Any, unique: str) -> int | None:
        """Insert unless a row with the same ``unique`` column exists, committed by another peer meanwhile (None)."""
        row = c.execute(f"{sql} ON CONFLICT ({unique}) DO NOTHING RETURNING id", args).fetchone()
        return None if row is None else int(row[0])

    @staticmethod
    def serialize(c: Any, what: str) -> None:
        """Writers of ``what`` in every peer take turns until this transaction ends."""
        c.execute("SELECT pg_advisory_xact_lock(?)", (lock_key(f"store:{what}"),))

    @contextmanager
    def exclusive(self, conn: Any, what: str) -> Iterator[None]:
        """Other peers wait for ``what`` (a session lock, taken before a transaction begins, so that the
        transaction that follows sees what the previous holder committed, the catalog included)."""
        key = lock_key(f"store:{what}")
        conn.execute("SELECT pg_advisory_lock(?)", (key,))
        try:
            yield
        finally:
            conn.execute("SELECT pg_advisory_unlock(?)", (key,))

    @staticmethod
    def _has_meta(c: Any) -> bool:
        return c.execute("SELECT count(*) FROM pg_catalog.pg_tables WHERE schemaname = current_schema() "
                         "AND tablename = 'a4d_store_meta'").fetchone()[0] > 0

    def schema_version(self, c: Any) -> int:
        if not self._has_meta(c):
            return 0
        r = c.execute("SELECT value FROM a4d_store_meta WHERE name = 'user_version'").fetchone()
        return 0 if r is None else int(r[0])

    def claim_empty(self, c: Any) -> None:
        if self._has_meta(c):
            app = c.execute("SELECT value FROM a4d_store_meta WHERE name = 'application_id'").fetchone()
            if app is None or int(app[0]) != APPLICATION_ID:
                raise UserInputError(f"{self.path}: a PostgreSQL database that is not a discovery store")
            return
        n = int(c.execute("SELECT count(*) FROM information_schema.tables "
                          "WHERE table_schema = current_schema()").fetchone()[0])
        if n:
            raise UserInputError(f"{self.path}: a PostgreSQL database with {n} other table(s), not a discovery "
                                 "store; give the store a database (or schema) of its own")
        c.execute("CREATE TABLE a4d_store_meta (name TEXT PRIMARY KEY, value BIGINT NOT NULL)")
        c.execute("INSERT INTO a4d_store_meta (name, value) VALUES ('application_id', ?)", (APPLICATION_ID,))

    @staticmethod
    def set_schema_version(c: Any, version: int) -> None:
        c.execute("INSERT INTO a4d_store_meta (name, value) VALUES ('user_version', ?) "
                  "ON CONFLICT (name) DO UPDATE SET value = excluded.value", (int(version),))

    @staticmethod
    def statement(stmt: str) -> str | None:
        return postgres_statement(stmt)

    @staticmethod
    def object_id(value: Any) -> Any:
        from psycopg.types.json import Jsonb

        return None if value is None else Jsonb(value)

    def leader(self, name: str, owner: str = "") -> LeaderLock:
        return LeaderLock(self, name, owner)
