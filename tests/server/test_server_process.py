"""A real ``exoworlds serve`` subprocess: telemetry over a socket, kill -9 and restart."""

import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
from websockets.sync.client import connect

from exo_core.study.blind import DEFAULT_WORLDS, make_schedule
from tests.server.conftest import TOKEN, answer, wait_for
from tests.support import descendants, free_port, gone, stop_process

SEED = 3


def test_serve_prints_the_console_url_and_keeps_a_generated_token_private(serve, tmp_path):
    server = serve(tmp_path / "fresh", token=None)
    token_file = tmp_path / "fresh" / "token"
    token = token_file.read_text().strip()
    assert token_file.stat().st_mode & 0o777 == 0o600
    # Its output is a log here (not a terminal): the URL says where the token is kept.
    output = server.output()
    assert token not in output
    url = re.search(r"http://127\.0\.0\.1:(\d+)/\?token=<the token>", output)
    assert url and url.group(1) == str(server.port)
    assert f"token: in {token_file.resolve()} (mode 0600)" in output
    assert server.client.get("/api/session").status_code == 401  # the fixture's token is wrong
    server.client.headers["Authorization"] = f"Bearer {token}"
    assert server.client.get("/api/session").status_code == 200


def test_an_unusable_data_directory_stops_the_start_with_one_line(tmp_path):
    not_a_dir = tmp_path / "a-file"
    not_a_dir.write_text("")
    result = subprocess.run(
        [sys.executable, "-m", "app.cli", "serve", "--port", "0", "--data-dir", str(not_a_dir)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2 and result.stdout == ""
    assert result.stderr.strip().splitlines() == [
        f"exoworlds serve: error: data directory {not_a_dir} is unusable (File exists); "
        "fix it or pass --data-dir"
    ]


@pytest.mark.parametrize(
    ("args", "env", "line"),
    [
        (
            ["--drive-timeout-ms", "5"],
            {},
            "drive_timeout_ms: must be 10-100 ms, got 5",
        ),
        (
            [],
            {"EXOWORLDS_DRIVE_TIMEOUT_MS": "250"},
            "drive_timeout_ms: must be 10-100 ms, got 250",
        ),
        (
            ["--drive-timeout-ms", "80", "--host-timeout-ms", "80"],
            {},
            "host_timeout_ms (80) must be above drive_timeout_ms (80); allowed drive "
            "timeouts: 10-100 ms",
        ),
    ],
)
def test_timeouts_out_of_range_stop_the_start_with_one_line(tmp_path, args, env, line):
    """A safety limit is a start-up setting: a wrong one starts nothing (no data dir)."""
    data_dir = tmp_path / "data"
    result = subprocess.run(
        [sys.executable, "-m", "app.cli", "serve", "--port", "0", "--data-dir", str(data_dir),
         *args],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, **env},
    )  # fmt: skip
    assert result.returncode == 2 and result.stdout == ""
    assert result.stderr.strip().splitlines() == [f"exoworlds serve: error: {line}"]
    assert not data_dir.exists()


def test_serve_listens_before_its_rig_starts_and_a_taken_port_is_one_line(tmp_path):
    """A browser opened on the printed URL while the rig starts (its loop compiles for a
    minute on a first start) waits for the page instead of being refused."""
    port = free_port()
    command = [sys.executable, "-m", "app.cli", "serve", "--port", str(port), "--no-viewer",
               "--data-dir", str(tmp_path / "data"), "--token", TOKEN]  # fmt: skip
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        lines = []
        for line in process.stdout:
            lines.append(line.decode())
            if "starting the rig" in lines[-1]:
                break
        assert not any("startup complete" in line for line in lines), lines
        # Accepted now, answered once the rig runs.
        socket.create_connection(("127.0.0.1", port), timeout=5.0).close()
        health = httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=120.0)
        assert health.status_code == 200
        taken = subprocess.run(
            [*command[:-4], "--data-dir", str(tmp_path / "other")],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert taken.returncode == 2
        assert f"cannot listen on 127.0.0.1 port {port}" in taken.stderr
    finally:
        stop_process(process)


def test_the_data_directory_and_everything_in_it_are_private(serve, tmp_path):
    data = tmp_path / "data"
    data.mkdir(mode=0o755)
    server = serve(data)
    server.client.post("/api/recordings/start", json={"label": "modes"})
    server.client.post("/api/recordings/stop")
    modes = {
        path.relative_to(data).as_posix(): path.stat().st_mode & 0o777
        for path in [data, *data.rglob("*")]
    }
    assert modes["."] == modes["recordings"] == 0o700, modes
    files = {name: mode for name, mode in modes.items() if (data / name).is_file()}
    assert {"exoworlds.db", "recordings/1.csv"} <= set(files), files
    assert set(files.values()) == {0o600}, files
    url = f"ws://127.0.0.1:{server.port}/api/telemetry?token={TOKEN}"
    with connect(url) as ws:
        first = json.loads(ws.recv(timeout=5))
        frames = [json.loads(ws.recv(timeout=5)) for _ in range(50)]
    # 50 frames at 50 Hz on absolute deadlines, never faster: a second of simulated time,
    # less the first frame's lateness.
    assert frames[-1]["t_s"] - first["t_s"] > 0.7
    assert {"theta", "tau_motor", "safety_state"} <= set(frames[-1])


def test_kill_minus_nine_mid_session_then_restart_on_the_same_data_dir(
    serve, tmp_path, fresh_database_url
):
    data = tmp_path / "data"
    server = serve(data, database_url=fresh_database_url)
    api = server.client
    subject = api.post("/api/subjects", json={"code": "S07", "body_mass_kg": 71, "height_m": 1.8})
    assert api.put("/api/rig/subject", json={"subject_id": subject.json()["id"]}).status_code == 200
    api.post("/api/sim/faults", json={"type": "encoder_frozen", "joint": "knee"})
    fault = wait_for(
        lambda: [e for e in api.get("/api/safety-events").json() if e["to_state"] == "fault"],
        what="the fault in the persisted log",
    )
    api.delete("/api/sim/faults")
    wait_for(lambda: api.post("/api/estop/reset").status_code == 200, what="reset")
    assert api.post("/api/session/start").status_code == 200
    wait_for(lambda: api.get("/api/state").json()["safety_state"] == "active")
    api.post("/api/recordings/start", json={"label": "crash"})
    body = {"subject_id": subject.json()["id"], "seed": SEED, "reproducible": True}
    body["trial_duration_s"] = 60
    body["min_exposure_s"] = 1.5
    sid = api.post("/api/blind-sessions", json=body).json()["id"]
    truth = make_schedule(DEFAULT_WORLDS, 1, SEED)
    guesses = ["water", "moon", "mars"]
    for n, guess in enumerate(guesses):
        assert api.post(f"/api/blind-sessions/{sid}/next").status_code == 200
        answer(api, sid, n, guess)  # durable from here on
    assert api.post(f"/api/blind-sessions/{sid}/next").json()["n"] == 3
    before = api.get(f"/api/blind-sessions/{sid}").json()
    wait_for(lambda: (data / "recordings" / "1.csv").stat().st_size > 1000, what="samples")
    server.kill()

    restarted = serve(data, database_url=fresh_database_url)
    # The servers kept their data in the database they were given.
    assert (data / "exoworlds.db").exists() == fresh_database_url.startswith("sqlite")
    api = restarted.client
    after = api.get(f"/api/blind-sessions/{sid}").json()
    assert after["status"] == "running"
    for n, guess in enumerate(guesses):
        assert after["trials"][n]["status"] == "guessed"
        assert after["trials"][n]["guess"] == guess
        assert after["trials"][n]["guessed_at"] == before["trials"][n]["guessed_at"]
    assert after["trials"][3]["status"] == "interrupted"
    # Its world comes again at the end of the block, as trial 8.
    assert [t["status"] for t in after["trials"][4:]] == ["pending"] * 5
    assert after["trials"][8]["requeued_from"] == 3
    assert "marked 1 running trial(s) interrupted" in restarted.output()
    # Still blinded (reveal at_end); the faults logged before the crash are still there.
    assert api.get("/api/session").json()["blinded"] is True
    logged = api.get("/api/safety-events").json()
    assert fault[0] in logged
    assert any(e["cause"] == "injected by the operator: encoder_frozen" for e in logged)
    recording = api.get("/api/recordings").json()[0]
    assert recording["stopped_at"] is not None and recording["n_samples"] > 0

    # The session goes on with the next pending trial and scores without the lost one.
    assert api.post("/api/session/start").status_code == 200
    wait_for(lambda: api.get("/api/state").json()["safety_state"] == "active")
    for n in (4, 5, 6, 7, 8):
        assert api.post(f"/api/blind-sessions/{sid}/next").json()["n"] == n
        answer(api, sid, n, truth[3] if n == 8 else truth[n])
    results = api.get(f"/api/blind-sessions/{sid}/results").json()
    assert results["n_unanswered"] == 0 and results["n_trials"] == 8  # the lost one not scored
    correct = sum(g == truth[n] for n, g in enumerate(guesses)) + 5
    assert results["accuracy"] == correct / 8
    assert restarted.stop() is not None
    assert "Application shutdown complete" in restarted.output()


def test_example_script_runs_a_blinded_session(serve):
    server = serve()
    done = subprocess.run(
        [
            sys.executable,
            "examples/blind_session.py",
            "--url",
            server.base,
            "--token",
            TOKEN,
            "--worlds",
            "water,moon",
            "--duration",
            "1",
            "--seed",
            "4",
            "--auto-guess",
            "1",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    truth = make_schedule(["water", "moon"], 1, 4)
    assert f"true worlds: {', '.join(truth)}" in done.stdout
    assert "accuracy" in done.stdout and "kappa" in done.stdout
    session = server.client.get("/api/blind-sessions").json()[0]
    assert session["status"] == "complete" and session["guesser"] == "human"  # random, scripted


def test_a_server_killed_mid_walk_with_the_guesser_working_leaves_no_process(serve):
    """SIGKILL runs none of the server's code: each process it started (the rig's fork
    server and rig, the guesser's worker and multiprocessing's resource tracker) ends by
    itself, the rig after ramping its torque to zero."""
    server = serve()
    api = server.client
    subject = api.post("/api/subjects", json={"code": "K9", "body_mass_kg": 70, "height_m": 1.75})
    assert api.put("/api/rig/subject", json={"subject_id": subject.json()["id"]}).status_code == 200
    assert api.post("/api/session/start").status_code == 200
    body = {
        "subject_id": subject.json()["id"],
        "environments": ["water", "jupiter"],
        "seed": 4,
        "reproducible": True,
        "trial_duration_s": 30.0,
        "guesser": "virtual",
    }
    sid = api.post("/api/blind-sessions", json=body).json()["id"]
    # The first trial waits for the familiarization, in the guesser's worker started
    # with the session: seconds, more on a busy machine.
    familiarized = api.post(f"/api/blind-sessions/{sid}/next", timeout=60.0)
    assert familiarized.status_code == 200, familiarized.text
    children = descendants(server.process.pid)
    commands = {pid: Path(f"/proc/{pid}/cmdline").read_bytes() for pid in children}
    assert any(b"spawn_main" in line for line in commands.values()), commands  # the worker
    assert server.rig_pid in children
    server.kill()
    wait_for(
        lambda: all(gone(pid) for pid in children),
        timeout_s=5.0,
        what=f"the server's processes to end: {[p for p in children if not gone(p)]}",
    )
