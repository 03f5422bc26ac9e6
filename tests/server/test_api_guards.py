"""What every request passes before its route: HEAD, body size, duplicate keys, and
bounded lists with readable errors."""

import pytest

from tests.server.conftest import make_subject


@pytest.fixture
def database_url(fresh_database_url):
    """The app's database: these routes run on SQLite, then on PostgreSQL."""
    return fresh_database_url


def test_head_on_a_guarded_route_is_answered_as_get(client):
    assert client.head("/api/session").status_code == 200
    assert client.head("/api/session", headers={"Authorization": ""}).status_code == 401
    assert client.head("/api/subjects/999").status_code == 404


def test_a_json_body_with_a_key_twice_is_refused(client):
    response = client.put(
        "/api/session/settings",
        content=b'{"walking_speed_m_s": 0.5, "walking_speed_m_s": 1.5}',
        headers={"Content-Type": "application/json"},
    )
    assert response.status_code == 422
    assert response.json()["detail"] == "body: the key 'walking_speed_m_s' appears twice"
    nested = client.post(
        "/api/subjects",
        content=b'{"code": "S1", "body_mass_kg": 70, "height_m": 1.7, "code": "S2"}',
        headers={"Content-Type": "application/json"},
    )
    assert nested.status_code == 422
    assert client.get("/api/subjects").json() == []  # nothing was stored


def test_a_body_beyond_a_megabyte_is_refused_with_json(client):
    response = client.post("/api/subjects", content=b"{" + b" " * 1_000_001 + b"}")
    assert response.status_code == 413
    assert response.json()["detail"] == "body: at most 1000000 bytes"


def test_thirty_thousand_slugs_are_refused_at_once_without_echoing_them(client):
    subject = make_subject(client)
    slugs = [f"world_{n}" for n in range(30_000)]
    response = client.post(
        "/api/blind-sessions", json={"subject_id": subject, "environments": slugs}
    )
    assert response.status_code == 422
    assert len(response.text) < 500
    assert "at most 64" in response.json()["detail"]
    unknown = [f"world_{n}" for n in range(40)]
    response = client.post(
        "/api/blind-sessions", json={"subject_id": subject, "environments": unknown}
    )
    assert response.status_code == 422
    detail = response.json()["detail"]
    assert "world_4'] and 35 more" in detail and "world_39" not in detail


def test_lists_come_a_page_at_a_time(client):
    ids = [make_subject(client, f"S{n:02d}") for n in range(5)]
    page = client.get("/api/subjects", params={"limit": 2, "offset": 1}).json()
    assert [s["id"] for s in page] == ids[1:3]
    assert len(client.get("/api/subjects").json()) == 5  # the default page holds 1000
    for bad in ({"limit": 0}, {"limit": 1001}, {"offset": -1}):
        response = client.get("/api/subjects", params=bad)
        assert response.status_code == 422 and next(iter(bad)) in response.json()["detail"]
    made = client.post("/api/environments", json={"name": "Syrup", "g": 9.81, "rho": 1300, "mu": 5})
    assert made.status_code == 201, made.text
    worlds = client.get("/api/environments", params={"limit": 3}).json()
    assert [w["slug"] for w in worlds] == ["water", "olive_oil", "honey"]
    custom = client.get("/api/environments", params={"offset": 8}).json()
    assert [w["slug"] for w in custom] == ["syrup"]
    assert len(client.get("/api/environments", params={"offset": 6, "limit": 3}).json()) == 3


def test_a_record_has_one_address_in_decimal_digits(client):
    subject = make_subject(client)
    assert client.get(f"/api/subjects/{subject}").status_code == 200
    for alias in (f"{subject}.0", f"0{subject}", f"+{subject}", f"{subject}_0", "1e0"):
        response = client.get(f"/api/subjects/{alias}")
        assert response.status_code == 422, alias
        assert "decimal digits" in response.json()["detail"], alias
    guess = client.post("/api/blind-sessions/1/trials/1.0/guess", json={"environment": "moon"})
    assert guess.status_code == 422 and "decimal digits" in guess.json()["detail"]
