"""A real PostgreSQL server for the shared-store tests: ``initdb`` + ``pg_ctl`` in a temp dir on loopback.

The server (Debian's ``postgresql`` package, ``/usr/lib/postgresql/<v>/bin``) runs as the
``postgres`` system user when the tests run as root (PostgreSQL refuses root), listens on a
free ``127.0.0.1`` port only, keeps its unix socket in its own temp dir, and is stopped when
the session ends. ``postgres_url`` gives each test a database of its own on it.

Without the binaries (or psycopg) the tests skip with the reason; under ``make test``
(``A4D_REQUIRE_POSTGRES=1``) they fail instead, naming the package to install.
"""

from __future__ import annotations

import glob
import itertools
import logging
import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from a4d_edge.zenoh_config import free_loopback_port

log = logging.getLogger("tests.postgres")

_dbs = itertools.count()


def pg_bin() -> Path | None:
    """The newest installed PostgreSQL's bin folder that has ``initdb``, or None."""
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=lambda p: int(Path(p).parts[-3])
                   if Path(p).parts[-3].isdigit() else 0)
    return Path(found[-1]).parent if found else None


def _missing(what: str) -> None:
    msg = f"the shared-store tests need {what}"
    if os.environ.get("A4D_REQUIRE_POSTGRES") == "1":
        pytest.fail(msg + " (make test sets A4D_REQUIRE_POSTGRES=1)", pytrace=False)
    pytest.skip(msg)


class PostgresServer:
    """One server in ``root`` (data, socket, log) on ``127.0.0.1:port``."""

    def __init__(self, bindir: Path, root: Path):
        self.bindir, self.root = bindir, root
        self.data, self.sock, self.log = root / "data", root / "sock", root / "server.log"
        self.port = free_loopback_port()
        self._as = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []

    def _run(self, *cmd: str, timeout: float = 120.0) -> None:
        r = subprocess.run([*self._as, *cmd], capture_output=True, text=True, timeout=timeout)
        if r.returncode:
            tail = self.log.read_text()[-2000:] if self.log.exists() else ""
            raise RuntimeError(f"{' '.join(cmd[:2])} failed ({r.returncode}): {r.stdout}{r.stderr}{tail}")

    def start(self) -> None:
        self.sock.mkdir()
        if self._as:
            shutil.chown(self.root, "postgres", "postgres")
            shutil.chown(self.sock, "postgres", "postgres")
        self._run(str(self.bindir / "initdb"), "-D", str(self.data), "-U", "postgres", "-A", "trust", "-E", "UTF8",
                  "--no-sync")
        opts = (f"-c listen_addresses=127.0.0.1 -p {self.port} -k {self.sock} -c fsync=off "
                "-c synchronous_commit=off -c max_connections=100")
        self._run(str(self.bindir / "pg_ctl"), "-D", str(self.data), "-l", str(self.log), "-w", "-t", "60",
                  "-o", opts, "start")

    def restart(self) -> None:
        """``pg_ctl restart -m fast``: every session is terminated, the server is back (same port) on return."""
        self._run(str(self.bindir / "pg_ctl"), "-D", str(self.data), "-l", str(self.log), "-m", "fast", "-w",
                  "-t", "60", "restart", timeout=120.0)

    def stop(self) -> None:
        try:
            self._run(str(self.bindir / "pg_ctl"), "-D", str(self.data), "-m", "fast", "-w", "-t", "30", "stop",
                      timeout=60.0)
        except Exception:  # noqa: BLE001 - the temp dir goes anyway
            log.warning("pg_ctl stop failed", exc_info=True)

    def url(self, db: str = "postgres") -> str:
        return f"postgresql://postgres@127.0.0.1:{self.port}/{db}"

    def new_database(self) -> str:
        import psycopg

        name = f"a4d_test_{os.getpid()}_{next(_dbs)}"
        with psycopg.connect(self.url(), autocommit=True) as c:
            c.execute(f"CREATE DATABASE {name}")
        return self.url(name)


@pytest.fixture(scope="session")
def postgres_server() -> Iterator[PostgresServer]:
    bindir = pg_bin()
    if bindir is None:
        _missing("Debian's postgresql package (apt-get install postgresql: initdb under /usr/lib/postgresql/*/bin)")
    try:
        import psycopg  # noqa: F401
    except ImportError:
        _missing("psycopg 3 (pip install 'a4d-edge[postgres]')")
    assert bindir is not None
    root = Path(tempfile.mkdtemp(prefix="a4d-pg-"))  # outside pytest's 0700 tmp: the postgres user reads it
    server = PostgresServer(bindir, root)
    try:
        server.start()
        yield server
    finally:
        server.stop()
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture
def postgres_url(postgres_server: PostgresServer) -> str:
    """A fresh, empty database on the session's server."""
    return postgres_server.new_database()
