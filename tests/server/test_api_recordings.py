"""Recordings: CSV at >= 200 Hz with units in the header, how each began in the lines
before it (blinded trials withheld), and their errors."""

import csv
import itertools
from datetime import UTC, datetime
from importlib import metadata

import pytest

from app.server.persistence import RecordingRecord, RecordingSetup
from app.server.recorder import HIDDEN, comment_lines, merged_rows, recording_metadata
from tests.server.conftest import make_subject, record_in_a_blinded_trial, start_walking, wait_for

HEADER_KEYS = [
    "exoworlds_recording",
    "label",
    "subject",
    "subject_id",
    "world",
    "intensity",
    "speed_m_s",
    "body_weight_support",
    "started_at",
    "sample_rate_hz",
    "calibration",
    "calibrated_at",
    "exoworlds_version",
]


@pytest.fixture
def database_url(fresh_database_url):
    """The app's database: these routes run on SQLite, then on PostgreSQL."""
    return fresh_database_url


def read_download(text: str) -> tuple[dict[str, str], list[list[str]]]:
    """A download: its ``# key: value`` lines, then its rows (the column names first)."""
    lines = text.splitlines(keepends=True)
    setup = {}
    while lines and lines[0].startswith("#"):
        key, _, value = lines.pop(0)[1:].strip().partition(": ")
        setup[key] = value
    return setup, list(csv.reader(lines))


def _numbers(row: list[str]):
    for value in row:
        try:
            yield float(value)
        except ValueError:
            continue


def test_recording_at_250_hz_has_units_and_every_sample(client):
    start_walking(client)
    started = client.post("/api/recordings/start", json={"label": "walk in water"})
    assert started.status_code == 201, started.text
    record = started.json()
    assert record["sample_rate_hz"] == 250.0 and record["stopped_at"] is None
    assert client.get("/api/session").json()["recording_id"] == record["id"]
    t0 = client.get("/api/state").json()["t_s"]
    wait_for(lambda: client.get("/api/state").json()["t_s"] > t0 + 0.5)
    stopped = client.post("/api/recordings/stop").json()
    assert stopped["n_samples"] >= 100 and stopped["stopped_at"]

    response = client.get(record["csv_url"])
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/csv")
    setup, rows = read_download(response.text)
    assert list(setup) == HEADER_KEYS and setup["subject"] == "none"
    header = rows[0]
    for column in (
        "t_s",
        "theta_hip_rad",
        "omega_knee_rad_s",
        "tau_int_hip_nm",
        "gravity_knee_nm",
        "ankle_target_x_m",
        "grf_n",
        "environment",
    ):
        assert column in header
    assert len(rows) - 1 == stopped["n_samples"]
    assert stopped["lost_samples"] == 0  # the ring holds 8 s: nothing was lost
    states = {row[header.index("safety_state")] for row in rows[1:]}
    assert states == {"active"}  # as the API names states
    numbers = [number for row in rows[1:] for number in _numbers(row)]
    assert len(numbers) > 1000
    assert not [v for v in numbers if 0.0 < abs(v) < 1e-300]  # no denormals
    times = [float(row[0]) for row in rows[1:]]
    steps = {round(b - a, 6) for a, b in itertools.pairwise(times)}
    assert steps == {0.004}  # every fourth tick of the 1 kHz loop, none missed
    assert [r["id"] for r in client.get("/api/recordings").json()] == [record["id"]]


def test_recording_conflicts_and_errors(client):
    assert client.post("/api/recordings/stop").status_code == 409
    first = client.post("/api/recordings/start", json={"label": "a", "sample_rate_hz": 1000})
    assert first.status_code == 201
    second = client.post("/api/recordings/start", json={"label": "b"})
    assert second.status_code == 409 and "running" in second.json()["detail"]
    assert client.get(first.json()["csv_url"]).status_code == 200  # readable while running
    assert client.post("/api/recordings/stop").status_code == 200
    slow = client.post("/api/recordings/start", json={"label": "c", "sample_rate_hz": 50})
    assert slow.status_code == 422 and "sample_rate_hz" in slow.json()["detail"]
    empty = client.post("/api/recordings/start", json={"label": "  "})
    assert empty.status_code == 422 and "label" in empty.json()["detail"]
    assert client.get("/api/recordings/99.csv").status_code == 404


def test_a_download_starts_with_how_the_recording_began(client):
    subject = make_subject(client, "S01")
    start_walking(client)
    world = client.put("/api/session/environment", json={"environment": "water", "intensity": 0.5})
    assert world.status_code == 200, world.text
    started = client.post(
        "/api/recordings/start", json={"label": "water\nat half", "subject_id": subject}
    ).json()
    assert (started["subject_id"], started["subject_code"]) == (subject, "S01")
    assert (started["world"], started["intensity"], started["world_hidden"]) == (
        "water",
        0.5,
        False,
    )
    t0 = client.get("/api/state").json()["t_s"]
    wait_for(lambda: client.get("/api/state").json()["t_s"] > t0 + 0.2)
    stopped = client.post("/api/recordings/stop").json()
    # A later edit of the code does not rewrite what the recording says.
    client.patch(f"/api/subjects/{subject}", json={"code": "P-01", "reason": "study code"})

    setup, rows = read_download(client.get(started["csv_url"]).text)
    assert list(setup) == HEADER_KEYS
    assert setup["exoworlds_recording"] == str(started["id"])
    assert setup["label"] == "water at half"  # one line
    assert (setup["subject"], setup["subject_id"]) == ("S01", str(subject))
    assert (setup["world"], setup["intensity"]) == ("water", "0.5")
    assert float(setup["speed_m_s"]) == started["walking_speed_m_s"] > 0
    assert float(setup["body_weight_support"]) == started["body_weight_support"] == 0.9
    assert setup["sample_rate_hz"] == "250.0"
    # No calibration of S01 was in force: the controller used the table's estimate.
    assert (setup["calibration"], setup["calibrated_at"]) == ("anthropometric", "none")
    assert setup["exoworlds_version"] == metadata.version("exoworlds")
    began = datetime.fromisoformat(setup["started_at"])
    assert began == datetime.fromisoformat(started["started_at"].replace("Z", "+00:00"))
    assert began.utcoffset().total_seconds() == 0
    assert rows[0][0] == "t_s" and len(rows) - 1 == stopped["n_samples"]
    listed = client.get("/api/recordings").json()[0]
    assert listed["subject_code"] == "S01" and listed["world"] == "water"


def test_a_recording_begun_in_a_blinded_trial_names_no_world_until_the_reveal(client, settings):
    subject, sid, hidden, started = record_in_a_blinded_trial(client)
    shown = [
        started,
        client.get("/api/recordings").json()[0],
        client.get(f"/api/subjects/{subject}/history").json()["recordings"][0],
    ]
    for recording in shown:
        assert recording["world_hidden"] is True
        assert recording["world"] is None and recording["intensity"] is None
        assert hidden not in str(recording)
        assert recording["subject_code"] == "S01"  # who walked is no secret
    assert client.get(started["csv_url"]).status_code == 409
    csv_path = settings.data_dir / "recordings" / f"{started['id']}.csv"
    wait_for(lambda: len(csv_path.read_text().splitlines()) > 10, what="samples on disk")
    assert hidden not in csv_path.read_text()

    client.post(f"/api/blind-sessions/{sid}/abort")  # the reveal
    wait_for(lambda: client.get("/api/state").json()["blinded"] is False)
    client.post("/api/recordings/stop")
    intensity = client.get(f"/api/blind-sessions/{sid}").json()["intensities"][hidden]
    listed = client.get("/api/recordings").json()[0]
    assert (listed["world"], listed["intensity"], listed["world_hidden"]) == (
        hidden,
        intensity,
        False,
    )
    setup, rows = read_download(client.get(started["csv_url"]).text)
    assert (setup["world"], float(setup["intensity"])) == (hidden, intensity)
    # The header is revealed with the samples: both name the world now.
    assert rows[1][rows[0].index("environment")] == hidden


def test_a_sealed_header_withholds_world_and_intensity():
    record = RecordingRecord(
        7, "trial", 250.0, datetime(2025, 1, 2, tzinfo=UTC), None, None, rig_id="rig-a"
    )
    setup = RecordingSetup(1, "S01", "honey", 0.75, 0.56, 0.9, True, "0.1.0")
    sealed = comment_lines(recording_metadata(record, setup, hidden=True))
    assert f"# world: {HIDDEN}\r\n" in sealed and f"# intensity: {HIDDEN}\r\n" in sealed
    assert "honey" not in sealed and "0.75" not in sealed and "# subject: S01\r\n" in sealed
    revealed = comment_lines(recording_metadata(record, setup, hidden=False))
    assert "# world: honey\r\n" in revealed and "# intensity: 0.75\r\n" in revealed
    # A recording made before setups were kept says so rather than guess.
    before = comment_lines(recording_metadata(record, RecordingSetup(), hidden=False))
    assert "# world: unknown\r\n" in before and "# subject: unknown\r\n" in before


def test_a_recording_made_in_a_stop_says_it_holds_no_walk(client):
    start_walking(client)
    walked = client.post("/api/recordings/start", json={"label": "walk"})
    assert walked.status_code == 201, walked.text
    t0 = client.get("/api/state").json()["t_s"]
    wait_for(lambda: client.get("/api/state").json()["t_s"] > t0 + 0.3)
    client.post("/api/estop", json={"cause": "test"})
    wait_for(lambda: client.get("/api/state").json()["safety_state"] == "estop")
    t0 = client.get("/api/state").json()["t_s"]
    wait_for(lambda: client.get("/api/state").json()["t_s"] > t0 + 0.2)
    first = client.post("/api/recordings/stop").json()
    assert first["id"] == walked.json()["id"] and 0 < first["stopped_samples"] < first["n_samples"]
    assert not first["all_stopped"]

    assert client.post("/api/recordings/start", json={"label": "stopped"}).status_code == 201
    wait_for(lambda: client.get("/api/recordings").json()[0]["stopped_samples"] >= 20)
    stopped = client.post("/api/recordings/stop").json()
    assert stopped["all_stopped"] and stopped["stopped_samples"] == stopped["n_samples"] > 0
    listed = client.get("/api/recordings").json()
    assert [r["all_stopped"] for r in listed] == [True, False]


def test_a_running_recordings_download_ends_at_the_rows_written_when_it_began(tmp_path):
    """A recorder may write faster than a client reads: a download chasing it would
    never end. It gives the complete rows there were when it began."""
    path = tmp_path / "running.csv"
    path.write_text("t_s,x\n0.000,1\n0.001,2\n0.002,")  # the last row is being written
    rows = merged_rows(path, tmp_path / "none.sealed.csv")
    assert next(rows) == ["t_s", "x"]
    with path.open("a") as recorder:
        recorder.write("3\n" + "".join(f"0.{n:03d},{n}\n" for n in range(3, 100)))
    assert list(rows) == [["0.000", "1"], ["0.001", "2"]]
    assert len(list(merged_rows(path, tmp_path / "none.sealed.csv"))) == 101
