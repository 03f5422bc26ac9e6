"""A throwaway PostgreSQL cluster for the tests: made with ``initdb`` in a temporary
directory, started with ``pg_ctl`` on 127.0.0.1 and a free port, and removed afterwards.

Each pytest process (each xdist worker) starts its own, so nothing is shared between
workers, and every test gets a database of its own (:meth:`PostgresCluster.new_database`).
"""

import contextlib
import glob
import itertools
import os
import pwd
import shlex
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path

import psycopg
import pytest
from sqlalchemy import URL

from tests.support import free_port

INSTALL_HINT = (
    "run scripts/test.sh (it installs Debian's postgresql) or install the PostgreSQL server"
)
# PostgreSQL refuses to run as root; root runs the cluster as the service user instead.
SERVICE_USER = "postgres"
SUPERUSER = "postgres"
START_ATTEMPTS = 5  # another process may take the free port before the server binds it
# Nothing here has to survive a crash of the machine, only of the client processes the
# tests kill: a commit is durable once the server has it, whether or not it is on disk.
# That makes commits and CREATE DATABASE fast.
SERVER_OPTIONS = {
    "listen_addresses": "127.0.0.1",
    "fsync": "off",
    "synchronous_commit": "off",
    "full_page_writes": "off",
    "shared_buffers": "32MB",  # one cluster per xdist worker: keep each small
}


class ClusterError(pytest.fail.Exception):
    """The throwaway cluster could not be made or started: the tests that need it fail
    (never skip) with this message alone."""

    def __init__(self, message: str):
        super().__init__(message, pytrace=False)


def server_bindir() -> Path:
    """Where ``initdb`` and ``pg_ctl`` are: pg_config's bindir, else Debian's newest
    /usr/lib/postgresql/*/bin (Debian keeps them off PATH), else PATH."""
    candidates = []
    if pg_config := shutil.which("pg_config"):
        # libpq-dev alone has a pg_config too: its bindir then lacks the server.
        bindir = subprocess.run([pg_config, "--bindir"], capture_output=True, text=True)
        if bindir.returncode == 0 and bindir.stdout.strip():
            candidates.append(Path(bindir.stdout.strip()))
    versions = map(Path, glob.glob("/usr/lib/postgresql/*/bin"))
    candidates += sorted(versions, key=_version_of, reverse=True)
    if initdb := shutil.which("initdb"):
        candidates.append(Path(initdb).parent)
    for bindir in candidates:
        if (bindir / "initdb").is_file() and (bindir / "pg_ctl").is_file():
            return bindir
    raise ClusterError(f"no PostgreSQL server (initdb, pg_ctl) is installed: {INSTALL_HINT}")


def _version_of(bindir: Path) -> tuple[int, ...]:
    """15 of /usr/lib/postgresql/15/bin, so that 15 sorts above 9.6."""
    return tuple(int(part) for part in bindir.parent.name.split(".") if part.isdigit())


class PostgresCluster:
    """A private cluster whose superuser connects over TCP without a password (trust)."""

    def __init__(self, bindir: Path, root: Path, as_user: list[str]):
        self._bindir = bindir
        self._root = root
        self._as_user = as_user
        self._data = root / "cluster"
        self._log = root / "server.log"
        self.port = 0
        self._admin: psycopg.Connection | None = None
        self._names = itertools.count(1)

    @classmethod
    @contextlib.contextmanager
    def running(cls) -> Iterator["PostgresCluster"]:
        """A new cluster, started; stopped and deleted on exit."""
        bindir = server_bindir()
        root = Path(tempfile.mkdtemp(prefix="exoworlds-postgres-"))
        as_user: list[str] = []
        if os.geteuid() == 0:
            try:
                service = pwd.getpwnam(SERVICE_USER)
            except KeyError:
                shutil.rmtree(root)
                message = f"no {SERVICE_USER!r} user to run it as: {INSTALL_HINT}"
                raise ClusterError(message) from None
            os.chown(root, service.pw_uid, service.pw_gid)
            as_user = ["runuser", "-u", SERVICE_USER, "--"]
        cluster = cls(bindir, root, as_user)
        try:
            cluster._start()
            yield cluster
        finally:
            cluster._stop()
            shutil.rmtree(root, ignore_errors=True)

    def url(self, database: str) -> str:
        return URL.create(
            "postgresql+psycopg",
            username=SUPERUSER,
            host="127.0.0.1",
            port=self.port,
            database=database,
        ).render_as_string(hide_password=False)

    @contextlib.contextmanager
    def new_database(self) -> Iterator[str]:
        """An empty database of its own (its URL), dropped on exit even while connections
        to it remain: a store left open, a backend still ending after its client was killed."""
        assert self._admin is not None
        name = f"test_{next(self._names)}"
        self._admin.execute(f'CREATE DATABASE "{name}"')
        try:
            yield self.url(name)
        finally:
            self._admin.execute(f'DROP DATABASE "{name}" WITH (FORCE)')

    def _run(self, program: str, *arguments: str) -> subprocess.CompletedProcess:
        # The service user cannot enter root's working directory: run from the cluster's.
        return subprocess.run(
            [*self._as_user, str(self._bindir / program), *arguments],
            cwd=self._root,
            capture_output=True,
            text=True,
            timeout=60,
        )

    def _start(self) -> None:
        made = self._run(
            "initdb",
            "--pgdata",
            str(self._data),
            "--username",
            SUPERUSER,
            "--auth",
            "trust",
            "--encoding",
            "UTF8",
            "--locale",
            "C",
            "--no-sync",  # a throwaway cluster: skip the fsync of every file it writes
        )
        if made.returncode != 0:
            raise ClusterError(f"initdb failed:\n{made.stdout}{made.stderr}")
        for _ in range(START_ATTEMPTS):
            self.port = free_port()
            # The socket goes in the cluster's own directory: /run/postgresql may not exist
            # or may belong to another server.
            options = {**SERVER_OPTIONS, "port": self.port, "unix_socket_directories": self._root}
            started = self._run(
                "pg_ctl",
                "start",
                "--pgdata",
                str(self._data),
                "--log",
                str(self._log),
                "--wait",
                "--options",
                " ".join(f"-c {key}={shlex.quote(str(value))}" for key, value in options.items()),
            )
            if started.returncode == 0:
                self._admin = psycopg.connect(
                    host="127.0.0.1",
                    port=self.port,
                    user=SUPERUSER,
                    dbname="postgres",
                    autocommit=True,
                )
                return
            if "could not bind" not in self._server_log():
                break
        raise ClusterError(f"pg_ctl start failed:\n{started.stderr}{self._server_log()}")

    def _server_log(self) -> str:
        return self._log.read_text() if self._log.exists() else ""

    def _stop(self) -> None:
        if self._admin is not None:
            self._admin.close()
        if (self._data / "postmaster.pid").exists():
            # Immediate: the cluster is deleted next, nothing in it needs to be kept.
            self._run("pg_ctl", "stop", "--pgdata", str(self._data), "--mode", "immediate")
