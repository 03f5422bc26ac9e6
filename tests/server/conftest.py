"""Fixtures for the server's tests: a real app (lifespan on) in a temporary data dir."""

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

from app.server.main import create_app
from app.server.settings import Settings
from exo_core.study.blind import make_schedule
from tests.support import (
    free_port,
    gone,
    rig_pid,
    server_up,
    stop_process,
    wait_for,
)

TOKEN = "test-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture
def database_url(request) -> str | None:
    """The app's database: None, the default (SQLite in the data dir). A module whose
    routes should be tested on PostgreSQL too overrides this with ``fresh_database_url``;
    a test does so with ``@ON_BOTH_STORES``."""
    if getattr(request, "param", "sqlite") == "postgresql":
        return request.getfixturevalue("postgres_url")
    return None


# A test that runs on SQLite, then on PostgreSQL (its app's database_url, above).
ON_BOTH_STORES = pytest.mark.parametrize("database_url", ["sqlite", "postgresql"], indirect=True)


@pytest.fixture
def settings(tmp_path, database_url) -> Settings:
    # The rig's timing at the product's defaults, as users run it.
    return Settings(
        data_dir=tmp_path / "data", database_url=database_url, token=TOKEN, viewer=False
    )


@pytest.fixture
def client(settings):
    with TestClient(create_app(settings), headers=AUTH) as test_client:
        yield test_client


def make_subject(client: TestClient, code: str = "S01", on_rig: bool = True) -> int:
    """A registered subject, put on the rig (as a session for it would, and as it must be
    before it walks into one) unless ``on_rig`` is false."""
    response = client.post(
        "/api/subjects", json={"code": code, "body_mass_kg": 70.2, "height_m": 1.746}
    )
    assert response.status_code == 201, response.text
    subject_id = response.json()["id"]
    if on_rig:
        placed = client.put("/api/rig/subject", json={"subject_id": subject_id})
        assert placed.status_code == 200, placed.text
    return subject_id


def start_walking(client: TestClient) -> None:
    assert client.post("/api/session/start").status_code == 200
    wait_for(lambda: client.get("/api/state").json()["walking"], what="walking")


def record_in_a_blinded_trial(client: TestClient) -> tuple[int, int, str, dict]:
    """A subject walking into a blinded trial (honey or water, seed 3) with a recording
    begun in it: (subject id, session id, the hidden world, the recording as started)."""
    subject = make_subject(client)
    start_walking(client)
    worlds = ["honey", "water"]
    body = {
        "subject_id": subject,
        "environments": worlds,
        "seed": 3,
        "reproducible": True,
        "trial_duration_s": 1.5,
    }
    session = client.post("/api/blind-sessions", json=body).json()["id"]
    hidden = make_schedule(worlds, 1, 3)[0]
    assert client.post(f"/api/blind-sessions/{session}/next").status_code == 200
    started = client.post(
        "/api/recordings/start", json={"label": "in a trial", "subject_id": subject}
    ).json()
    return subject, session, hidden, started


class Server:
    """A real ``exoworlds serve`` subprocess on 127.0.0.1 and a free port."""

    def __init__(
        self,
        data_dir: Path,
        *extra: str,
        token: str | None = TOKEN,
        database_url: str | None = None,
    ):
        self.data_dir = data_dir
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.log = data_dir.parent / f"server-{self.port}.log"
        command = [
            sys.executable,
            "-m",
            "app.cli",
            "serve",
            "--port",
            str(self.port),
            "--data-dir",
            str(data_dir),
            "--no-viewer",
            *extra,
        ]
        if token is not None:
            command += ["--token", token]
        data_dir.parent.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ)
        if database_url is not None:
            env["EXOWORLDS_DATABASE_URL"] = database_url
        with self.log.open("wb") as out:
            self.process = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, env=env)
        try:
            wait_for(self._up, timeout_s=60.0, what=f"the server on port {self.port}")
        except BaseException:  # pytest.fail's too: a server too slow to start is not left running
            stop_process(self.process)
            raise
        self.client = httpx.Client(base_url=self.base, headers=AUTH, timeout=10.0)
        self.token = token or (data_dir / "token").read_text().strip()
        self.rig_pid = rig_pid(self.base, self.token)

    def _up(self) -> bool:
        return server_up(self.process, self.base, self.log)

    def output(self) -> str:
        return self.log.read_text()

    def kill(self) -> None:
        """SIGKILL: no shutdown code runs, as in a crash or power cut."""
        self.client.close()
        self.process.kill()
        self.process.wait(10.0)

    def stop(self) -> int:
        """SIGTERM, the clean stop; returns the exit code."""
        self.client.close()
        return stop_process(self.process)


@pytest.fixture
def serve(tmp_path):
    """Start servers on ``tmp_path/data`` (or another dir) and the default database (or
    ``database_url``); all are stopped at the end."""
    started: list[Server] = []

    def start(
        data_dir: Path | None = None,
        *extra: str,
        token: str | None = TOKEN,
        database_url: str | None = None,
    ) -> Server:
        server = Server(
            data_dir or tmp_path / "data", *extra, token=token, database_url=database_url
        )
        started.append(server)
        return server

    yield start
    for server in started:
        if server.process.poll() is None:
            server.stop()
        # No process outlives its server, whichever way the server ended.
        wait_for(lambda s=server: gone(s.rig_pid), timeout_s=5.0, what="the rig to exit")


def presented(client: TestClient, session_id: int, n: int, timeout_s: float = 10.0) -> None:
    """Wait for trial ``n``'s presentation to end: only then does it take an answer."""
    wait_for(
        lambda: (
            client.get(f"/api/blind-sessions/{session_id}").json()["trials"][n]["status"]
            == "awaiting_guess"
        ),
        timeout_s,
        what=f"trial {n} of session {session_id} to await its guess",
    )


def answer(client: Any, session_id: int, n: int, world: str, timeout_s: float = 10.0) -> dict:
    """Answer trial ``n`` as soon as it takes answers (a 409 says it does not yet)."""

    def attempt():
        reply = client.post(
            f"/api/blind-sessions/{session_id}/trials/{n}/guess", json={"environment": world}
        )
        if reply.status_code == 409 and "answers unlock" in reply.json()["detail"]:
            return None
        assert reply.status_code == 200, reply.text
        return reply.json()

    return wait_for(attempt, timeout_s, what=f"trial {n} of session {session_id} to take answers")
