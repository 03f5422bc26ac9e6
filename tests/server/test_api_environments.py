"""The world catalogue: presets, custom worlds, and their errors."""

import pytest

from exo_core.model.environments import PRESET_ORDER, PRESETS


@pytest.fixture
def database_url(fresh_database_url):
    """The app's database: these routes run on SQLite, then on PostgreSQL."""
    return fresh_database_url


def test_presets_are_listed_with_table_one_parameters(client):
    listed = client.get("/api/environments").json()
    assert [w["slug"] for w in listed] == list(PRESET_ORDER)
    honey = client.get("/api/environments/honey").json()
    env = PRESETS["honey"]
    assert (honey["g"], honey["rho"], honey["mu"]) == (9.81, 1420.0, 5.0)
    assert honey["re"] == env.re and honey["cd"] == env.cd and honey["preset"] is True


def test_custom_world_lifecycle(client):
    created = client.post(
        "/api/environments", json={"name": "Thick Syrup", "g": 9.81, "rho": 1350, "mu": 12}
    )
    assert created.status_code == 201, created.text
    assert created.json()["slug"] == "thick_syrup" and created.json()["preset"] is False
    assert client.get("/api/environments/thick_syrup").json()["rho"] == 1350.0
    assert "thick_syrup" in [w["slug"] for w in client.get("/api/environments").json()]

    rendered = client.put("/api/session/environment", json={"environment": "thick_syrup"})
    assert rendered.status_code == 200 and rendered.json()["environment"]["slug"] == "thick_syrup"
    busy = client.delete("/api/environments/thick_syrup")
    assert busy.status_code == 409 and "rendered" in busy.json()["detail"]

    client.put("/api/session/environment", json={"environment": "earth"})
    assert client.delete("/api/environments/thick_syrup").status_code == 204
    assert client.get("/api/environments/thick_syrup").status_code == 404
    assert client.delete("/api/environments/thick_syrup").status_code == 404


def test_custom_world_errors_name_the_field_and_range(client):
    cases = [
        (
            {"name": "Heavy", "g": 80, "rho": 1000, "mu": 1},
            "g: must be a finite number in [0, 50] m/s^2",
        ),
        (
            {"name": "Dense", "g": 9.81, "rho": -1, "mu": 1},
            "rho: must be a finite number in [0, 3000] kg/m^3",
        ),
        (
            {"name": "Thin", "g": 9.81, "rho": 1, "mu": 0},
            "mu: must be a finite number in [1e-06, 100000] Pa s",
        ),
        ({"name": "", "g": 9.81, "rho": 1, "mu": 1}, "name: must be 1 to 60 characters"),
        (
            {"name": "X", "g": "heavy", "rho": 1, "mu": 1},
            "g: must be a finite number in [0, 50] m/s^2, got 'heavy'",
        ),
        ({"g": 1, "rho": 1, "mu": 1}, "name: is required"),
        ({"name": "X", "g": 1, "rho": 1, "mu": 1, "colour": "red"}, "colour: Extra inputs"),
    ]
    for body, detail in cases:
        response = client.post("/api/environments", json=body)
        assert response.status_code == 422, body
        assert detail in response.json()["detail"], response.json()


def test_conflicts_and_unknown_worlds(client):
    clash = client.post("/api/environments", json={"name": "Honey", "g": 9.81, "rho": 1, "mu": 1})
    assert clash.status_code == 409 and "preset" in clash.json()["detail"]
    body = {"name": "Slime", "g": 9.81, "rho": 1100, "mu": 3}
    assert client.post("/api/environments", json=body).status_code == 201
    again = client.post("/api/environments", json=body)
    assert again.status_code == 409 and "taken" in again.json()["detail"]
    preset = client.delete("/api/environments/water")
    assert preset.status_code == 409 and "preset" in preset.json()["detail"]
    for slug in ("atlantis", "Not A Slug", "%F0%9F%8D%AF"):
        missing = client.get(f"/api/environments/{slug}")
        assert missing.status_code == 404 and "presets are" in missing.json()["detail"]
    unknown = client.put("/api/session/environment", json={"environment": "atlantis"})
    assert unknown.status_code == 404
