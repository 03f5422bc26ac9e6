"""A disk that fills up under a running server: every error is JSON, the e-stop works,
and nothing acknowledged (a guess, a safety event, a recorded sample) is lost."""

import csv
import errno
import itertools
import resource
import sqlite3
import subprocess
import time
from pathlib import Path

import pytest

from tests.support import wait_for

DISK_SIZE = "16m"


class FullDisk:
    """A small file system the test fills and frees.

    A tmpfs where the test may mount one (root with CAP_SYS_ADMIN): filled by a file to
    the last byte, writes then fail with ENOSPC. Where it may not (a container without
    that capability), the server process gets a file-size limit of 0 instead, so every
    write that grows a file fails (EFBIG) as it would on a full disk.
    """

    def __init__(self, root: Path):
        root.mkdir()
        self.root = root
        mount = ["mount", "-t", "tmpfs", "-o", f"size={DISK_SIZE},mode=0700", "tmpfs", str(root)]
        self.mounted = subprocess.run(mount, capture_output=True).returncode == 0
        self._filler = root / "filler"
        self._pid: int | None = None

    def watch(self, pid: int) -> None:
        self._pid = pid

    def fill(self) -> None:
        if not self.mounted:
            assert self._pid is not None
            hard = resource.prlimit(self._pid, resource.RLIMIT_FSIZE)[1]
            resource.prlimit(self._pid, resource.RLIMIT_FSIZE, (0, hard))
            return
        with self._filler.open("wb", buffering=0) as filler:
            for chunk in (1 << 20, 1 << 12, 1):
                try:
                    while True:
                        filler.write(b"\0" * chunk)
                except OSError as error:
                    assert error.errno == errno.ENOSPC

    def free(self) -> None:
        if not self.mounted:
            assert self._pid is not None
            hard = resource.prlimit(self._pid, resource.RLIMIT_FSIZE)[1]
            resource.prlimit(self._pid, resource.RLIMIT_FSIZE, (resource.RLIM_INFINITY, hard))
            return
        self._filler.unlink()

    def remove(self) -> None:
        """Unmount, once the server's last processes (its forkserver) have let go."""
        if self.mounted:
            wait_for(
                lambda: (
                    subprocess.run(["umount", str(self.root)], capture_output=True).returncode == 0
                ),
                what=f"{self.root} to unmount",
            )


@pytest.fixture
def disk(tmp_path):
    made = FullDisk(tmp_path / "disk")
    yield made
    made.remove()


def _refused_as_json(response, status: int = 503) -> str:
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == "application/json"
    return response.json()["detail"]


def test_a_full_disk_loses_nothing_acknowledged_and_every_error_is_json(disk, serve):
    # (disk first: its file system is removed after the server on it has stopped)
    server = serve(disk.root / "data")
    disk.watch(server.process.pid)
    api = server.client
    subject = api.post(
        "/api/subjects", json={"code": "S01", "body_mass_kg": 70.0, "height_m": 1.75}
    ).json()["id"]
    assert api.put("/api/rig/subject", json={"subject_id": subject}).status_code == 200
    assert api.post("/api/session/start").status_code == 200
    wait_for(lambda: api.get("/api/state").json()["walking"], what="walking")
    recording = api.post(
        "/api/recordings/start", json={"label": "full disk", "sample_rate_hz": 1000}
    ).json()
    body = {"subject_id": subject, "seed": 2, "reproducible": True, "trial_duration_s": 1.0}
    sid = api.post("/api/blind-sessions", json=body).json()["id"]
    trials = f"/api/blind-sessions/{sid}"
    assert api.post(f"{trials}/next").status_code == 200
    wait_for(lambda: api.get(trials).json()["trials"][0]["status"] == "awaiting_guess")
    guessed = api.post(f"{trials}/trials/0/guess", json={"environment": "moon"})
    assert guessed.status_code == 200  # acknowledged: it must survive what follows
    assert api.post(f"{trials}/next").status_code == 200  # trial 1 runs for 1 s

    disk.fill()
    detail = _refused_as_json(
        api.post("/api/subjects", json={"code": "S02", "body_mass_kg": 60.0, "height_m": 1.6})
    )
    assert detail.startswith("storage failed (") and "retry" in detail
    assert api.post("/api/estop").json()["applied"]  # the e-stop needs no disk
    events = wait_for(
        lambda: [e for e in api.get("/api/safety-events").json() if e["to_state"] == "estop"],
        what="the e-stop in the safety log (from memory)",
    )
    assert events[0]["cause"].startswith("operator")
    time.sleep(1.5)  # the e-stop cut trial 1, and its interruption cannot be stored
    assert api.get(trials).json()["trials"][1]["status"] == "running"
    listed = wait_for(lambda: (r := api.get("/api/recordings").json()[0])["write_error"] and r)
    assert listed["id"] == recording["id"]
    assert api.get("/api/session").status_code == 200  # reads still work
    assert _refused_as_json(api.post("/api/recordings/stop")).startswith("storage failed")

    disk.free()
    wait_for(
        lambda: api.get(trials).json()["trials"][1]["status"] == "interrupted",
        what="trial 1's interruption, retried once the disk takes it",
    )
    stopped = api.post("/api/recordings/stop")
    assert stopped.status_code == 200, stopped.text
    stopped = stopped.json()
    assert stopped["write_error"] is None and stopped["incomplete"] == (stopped["lost_samples"] > 0)
    refused = api.post(f"{trials}/trials/1/guess", json={"environment": "mars"})
    assert refused.status_code == 409  # an interrupted trial takes no answer
    assert api.get(trials).json()["trials"][-1]["requeued_from"] == 1  # its world comes again
    rows = list(csv.reader((disk.root / "data" / "recordings" / f"{recording['id']}.csv").open()))
    assert all(len(row) == len(rows[0]) for row in rows)  # no row cut off by the full disk
    assert stopped["n_samples"] == len(rows) - 1 >= 1000
    times = [float(row[0]) for row in rows[1:]]
    assert all(b > a for a, b in itertools.pairwise(times))  # nothing written twice

    server.stop()
    db = sqlite3.connect(disk.root / "data" / "exoworlds.db")
    try:
        guesses = db.execute("SELECT n, guess FROM trials WHERE session_id = ? ORDER BY n", (sid,))
        assert list(guesses)[:2] == [(0, "moon"), (1, None)]
        causes = [c for (c,) in db.execute("SELECT cause FROM safety_events")]
    finally:
        db.close()
    assert sum(cause.startswith("operator") for cause in causes) == 1  # stored once
