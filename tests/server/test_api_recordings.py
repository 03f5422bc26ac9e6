"""Recordings: CSV at >= 200 Hz with units in the header, and their errors."""

import csv
import io
import itertools

from tests.server.conftest import start_walking, wait_for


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
    rows = list(csv.reader(io.StringIO(response.text)))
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
