"""Shared fixtures: the reference data in ../shared, which the product itself never reads,
and the databases the store's tests run on; and the suite's guard against processes
that outlive it."""

import contextlib
import os
import re
import signal
import subprocess
import time
import uuid
from collections import Counter
from collections.abc import Iterator
from multiprocessing import forkserver, resource_tracker
from pathlib import Path

import pytest

from app.server.persistence.base import default_url
from tests.postgres import PostgresCluster, server_bindir
from tests.support import gone

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
OPENSIM = SHARED / "reference" / "opensim"


@pytest.fixture(scope="session")
def opensim_dir() -> Path:
    if not OPENSIM.is_dir():
        pytest.fail(f"reference data missing: {OPENSIM} (CI lays shared/ beside the clone)")
    return OPENSIM


@pytest.fixture(scope="session")
def postgres_cluster() -> Iterator[PostgresCluster]:
    """This test process's own PostgreSQL server (tests/postgres.py), started on first use.
    Without PostgreSQL installed the tests that need it fail; they are never skipped."""
    with PostgresCluster.running() as cluster:
        yield cluster


@pytest.fixture
def postgres_url(postgres_cluster) -> Iterator[str]:
    """The SQLAlchemy URL of an empty PostgreSQL database made for this test."""
    with postgres_cluster.new_database() as url:
        yield url


@pytest.fixture(params=["sqlite", "postgresql"])
def fresh_database_url(request, tmp_path) -> str:
    """The SQLAlchemy URL of an empty database made for this test, once on each backend:
    SQLite at its default place in the data dir ``tmp_path / "data"``, then PostgreSQL."""
    if request.param == "postgresql":
        return request.getfixturevalue("postgres_url")
    data_dir = tmp_path / "data"
    # SQLite makes the file but not its folder (the store makes it only for its default).
    data_dir.mkdir(exist_ok=True)
    return default_url(data_dir)


# Tests that drive Chromium run one at a time, on one pytest-xdist worker (--dist
# loadgroup): two browsers rendering in software beside each other would each take
# seconds per redraw on this machine's two cores. Everything else runs beside them.
ONE_BROWSER_AT_A_TIME = ("tests/browser/", "tests/cli/test_bench.py")


@pytest.hookimpl(tryfirst=True)  # before pytest-xdist's own reads the marks
def pytest_collection_modifyitems(items) -> None:
    for item in items:
        if item.nodeid.startswith(ONE_BROWSER_AT_A_TIME):
            item.add_marker(pytest.mark.xdist_group("browser"))


BACKEND_IN_ID = re.compile(r"[\[-](sqlite|postgresql)[\]-]")


def pytest_terminal_summary(terminalreporter) -> None:
    """How many tests passed on each database, and which PostgreSQL server they ran on,
    so that the log shows both backends without -v; and the protective stops the
    machine caused (tests/browser/conftest.py), each with its figures."""
    _report_host_stalls(terminalreporter)
    passed = Counter(
        match.group(1)
        for report in terminalreporter.stats.get("passed", [])
        if (match := BACKEND_IN_ID.search(report.nodeid))
    )
    if not passed:
        return
    line = f"databases: {passed['sqlite']} tests passed on SQLite, {passed['postgresql']} on "
    line += "PostgreSQL"
    # Only then is a server sure to be installed (server_bindir fails without one).
    if passed["postgresql"]:
        version = subprocess.run(
            [server_bindir() / "postgres", "--version"], capture_output=True, text=True
        ).stdout.strip()
        line += f" ({version}, a throwaway cluster of this run)"
    terminalreporter.write_line(line)


def _report_host_stalls(terminalreporter) -> None:
    stops = [
        (report.nodeid, value)
        for reports in terminalreporter.stats.values()
        for report in reports
        for name, value in getattr(report, "user_properties", ())
        if name == "host_stall_stop"
    ]
    if not stops:
        return
    terminalreporter.write_line(
        f"host stalls: {len(stops)} protective stop(s) caused by the machine, not the rig:"
    )
    for nodeid, stop in stops:
        terminalreporter.write_line(f"  {nodeid}: {stop}")


# Every process the suite starts inherits this variable (servers, rigs, workers,
# Chromium, PostgreSQL clusters, commands), so one that outlives the suite is found by
# it, even orphaned; the part after ":" is the pytest process that set it.
RUN_MARKER = "EXOWORLDS_TEST_RUN"
LEFTOVER_GRACE_S = 10.0  # a server's processes end within a second of it


def pytest_configure(config) -> None:
    inherited = os.environ.get(RUN_MARKER, "")
    run = inherited.split(":")[0] if hasattr(config, "workerinput") and inherited else None
    os.environ[RUN_MARKER] = f"{run or uuid.uuid4().hex}:{os.getpid()}"


@pytest.hookimpl(trylast=True)  # after xdist has stopped its workers
def pytest_sessionfinish(session) -> None:
    """Fail the run, naming them, if any process it started is still alive; stop them."""
    if hasattr(session.config, "workerinput"):
        return  # the controller checks once every worker has ended
    run = os.environ[RUN_MARKER].split(":")[0]
    # This process's own multiprocessing helpers end only when it does, after the check:
    # the fork server of the rigs its in-process apps started (in a run without xdist)
    # and the resource tracker a spawning pool started (a test's Dask cluster).
    forkserver._forkserver._stop()
    resource_tracker._resource_tracker._stop()
    deadline = time.monotonic() + LEFTOVER_GRACE_S
    while (left := _started_by(run)) and time.monotonic() < deadline:
        time.sleep(0.2)
    if not left:
        return
    for pid in left:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    reporter.write_line(
        f"processes the suite started outlived it ({len(left)}; now killed):", red=True
    )
    for pid, command in left.items():
        reporter.write_line(f"  {pid}: {command}", red=True)
    session.exitstatus = pytest.ExitCode.TESTS_FAILED


def _started_by(run: str) -> dict[int, str]:
    """The live processes carrying this run's marker, but this one: pid -> command."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            environ = (entry / "environ").read_bytes()
            command = (entry / "cmdline").read_bytes()
        except (FileNotFoundError, ProcessLookupError, PermissionError):
            continue
        if f"{RUN_MARKER}={run}:".encode() in environ and not gone(int(entry.name)):
            found[int(entry.name)] = command.replace(b"\0", b" ").decode(errors="replace")[:160]
    return found
