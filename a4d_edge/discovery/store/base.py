"""The store's connection, transactions and migrations, whatever the backend (``backends.py``)."""

from __future__ import annotations

import functools
import logging
import os
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, TypeVar

from ...errors import UserInputError
from .backends import TransactionLost, open_backend
from .migrations import MIGRATIONS, SCHEMA_VERSION

log = logging.getLogger("a4d_edge.discovery.store")

F = TypeVar("F", bound=Callable[..., Any])
REPLAYS = 3  # a store call whose transaction the database's loss cut short runs again at most this often


def replayed(fn: F) -> F:
    """A store method run again, as a whole, when its transaction was lost with the connection.

    Only on PostgreSQL (:class:`~.backends.TransactionLost`): the server has rolled the
    transaction back, the connection is re-opened by the next statement, and nothing the
    method returns was reported before its COMMIT, so running it again is what a caller sees
    as one call. A method called inside another leaves the replay to the outermost one.
    """

    @functools.wraps(fn)
    def call(self: StoreBase, *args: Any, **kwargs: Any) -> Any:
        local = self._calls
        outer = not getattr(local, "depth", 0)
        local.depth = getattr(local, "depth", 0) + 1
        try:
            for attempt in range(REPLAYS + 1):
                try:
                    return fn(self, *args, **kwargs)
                except TransactionLost as e:
                    if not outer or attempt == REPLAYS:
                        if outer and e.__cause__ is not None:
                            raise e.__cause__ from None
                        raise
                    log.debug("%s: %s runs again on the re-opened connection", self.path, fn.__name__)
            raise AssertionError("unreachable")
        finally:
            local.depth -= 1

    return call  # type: ignore[return-value]


class StoreBase:
    """One connection behind a re-entrant lock; write and read transactions; migrations at open."""

    def __init__(self, path: str | os.PathLike, *, max_crops: int | None = None, create: bool = True,
                 busy_timeout_s: float = 30.0, keep_acks: int | None = None):
        if max_crops is not None and (isinstance(max_crops, bool) or not isinstance(max_crops, int) or max_crops < 1):
            raise UserInputError(f"max_crops must be a positive integer or None, got {max_crops!r}")
        if keep_acks is not None and (isinstance(keep_acks, bool) or not isinstance(keep_acks, int) or keep_acks < 1):
            raise UserInputError(f"keep_acks must be a positive integer or None, got {keep_acks!r}")
        self.max_crops = max_crops
        self.keep_acks = keep_acks
        self.busy_timeout_s = float(busy_timeout_s)
        self.evicted = 0  # crops evicted by this object (the store keeps the total)
        self._db = open_backend(path, create=create, busy_timeout_s=self.busy_timeout_s)
        self.path: Any = self._db.location  # the SQLite file's Path, or the database URL without its password
        self._lock = threading.RLock()
        self._calls = threading.local()  # how deep this thread is in replayed store methods
        self._conn: Any = self._db.store_connection()
        try:
            self._migrate()
        except BaseException:
            self._conn.close()
            raise

    @property
    def backend(self) -> str:
        """``sqlite`` or ``postgresql``."""
        return self._db.name

    @property
    def shared(self) -> bool:
        """Whether other peers may write this store at the same time (PostgreSQL)."""
        return self._db.shared

    def leader_lock(self, lineage: str, owner: str = "") -> Any:
        """The lock that lets one peer at a time learn, sign and push ``lineage`` (``try_acquire`` / ``release``).

        On PostgreSQL a session-level advisory lock on a connection of its own (named
        ``a4d-edge leader <owner>`` in ``pg_stat_activity``); on SQLite always held.
        """
        return self._db.leader(f"lineage:{lineage}", owner)

    @replayed
    def _migrate(self) -> None:
        db = self._db
        with self._lock, db.exclusive(self._conn, "migrate"):  # peers opening one database at once: one migrates
            version = db.schema_version(self._conn)
            if version > SCHEMA_VERSION:
                raise UserInputError(f"{self.path}: store schema version {version} is newer than this code knows "
                                     f"({SCHEMA_VERSION}); upgrade a4d-edge to open it")
            if version == SCHEMA_VERSION:
                return
            with self._write() as c:
                version = db.schema_version(c)  # another process may have won
                if version == 0:
                    db.claim_empty(c)
                for i in range(version, SCHEMA_VERSION):
                    for stmt in MIGRATIONS[i]:
                        sql = db.statement(stmt)
                        if sql is not None:
                            c.execute(sql)
                    db.set_schema_version(c, i + 1)
                    log.info("%s: migrated store schema to version %d", self.path, i + 1)

    @contextmanager
    def _write(self) -> Iterator[Any]:
        """One write transaction: committed (durably) when the block ends, rolled back on error."""
        with self._lock:
            c = self._conn
            c.execute(self._db.begin_write)
            try:
                yield c
                c.execute("COMMIT")
            except BaseException:
                if self._db.in_transaction(c):
                    c.execute("ROLLBACK")
                raise

    @contextmanager
    def _read(self) -> Iterator[Any]:
        """A read transaction: several SELECTs see one snapshot even if another process writes."""
        with self._lock:
            c = self._conn
            c.execute(self._db.begin_read)
            try:
                yield c
            finally:
                if self._db.in_transaction(c):
                    c.execute("COMMIT")

    @property
    def schema_version(self) -> int:
        with self._lock:
            return self._db.schema_version(self._conn)

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    def __enter__(self) -> Any:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def bump(c: Any, name: str, n: int) -> None:
    c.execute("INSERT INTO counters (name, value) VALUES (?, ?) "
              "ON CONFLICT (name) DO UPDATE SET value = counters.value + excluded.value", (name, int(n)))


def counter(c: Any, name: str) -> int:
    r = c.execute("SELECT value FROM counters WHERE name = ?", (name,)).fetchone()
    return 0 if r is None else int(r[0])
