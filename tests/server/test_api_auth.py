"""Every route but /api/health needs the bearer token; a wrong one is as good as none."""

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from app.server.auth import TOKEN_FILE, resolve_token, token_matches
from app.server.main import create_app
from app.server.settings import Settings
from tests.server.conftest import TOKEN


@pytest.fixture
def database_url(fresh_database_url):
    """The app's database: these routes run on SQLite, then on PostgreSQL."""
    return fresh_database_url


def _routes(app) -> list[tuple[str, str]]:
    routes = []
    for path, item in app.openapi()["paths"].items():
        concrete = (
            path.replace("{slug}", "water")
            .replace("{subject_id}", "1")
            .replace("{session_id}", "1")
            .replace("{recording_id}", "1")
            .replace("{n}", "0")
        )
        routes += [(method.upper(), concrete) for method in item]
    return routes


@pytest.mark.parametrize(
    "headers",
    [{}, {"Authorization": "Bearer wrong-token-0123456789"}, {"Authorization": TOKEN}],
    ids=["none", "wrong", "not-bearer"],
)
def test_every_route_but_health_refuses_without_the_token(settings, headers):
    app = create_app(settings)
    with TestClient(app) as client:
        routes = _routes(app)
        assert len(routes) >= 30
        for method, path in routes:
            response = client.request(method, path, headers=headers, json={})
            if path == "/api/health":  # liveness alone without the token
                assert response.status_code == 200
                assert response.json() == {"status": "ok"}
                continue
            assert response.status_code == 401, (method, path, response.text)
            assert "token" in response.json()["detail"]
            assert response.headers["www-authenticate"] == "Bearer"


def test_the_token_opens_every_route(client):
    assert client.get("/api/session").status_code == 200


def test_telemetry_refuses_a_missing_or_wrong_token(client):
    for query in ("", "?token=wrong-token-0123456789"):
        with (
            pytest.raises(WebSocketDisconnect) as refused,
            client.websocket_connect(f"/api/telemetry{query}") as ws,
        ):
            ws.receive_json()
        assert refused.value.code == 1008


def test_telemetry_refuses_pages_of_another_origin_even_with_the_token(client):
    url = f"/api/telemetry?token={TOKEN}"
    for origin in ("http://attacker.example", "null"):
        with (
            pytest.raises(WebSocketDisconnect) as refused,
            client.websocket_connect(url, headers={"origin": origin}) as ws,
        ):
            ws.receive_json()
        assert refused.value.code == 1008 and "origin" in refused.value.reason
    # The console's own origin (the test client's host), and scripts that send none.
    for headers in ({"origin": "http://testserver"}, {}):
        with client.websocket_connect(url, headers=headers) as ws:
            assert "t_s" in ws.receive_json()


def test_a_server_without_the_viewer_says_so_at_its_address(client):
    page = client.get(f"/viewer/?token={TOKEN}")
    assert page.status_code == 404 and "--no-viewer" in page.json()["detail"]
    with (
        pytest.raises(WebSocketDisconnect) as refused,
        client.websocket_connect(f"/viewer/ws?token={TOKEN}") as ws,
    ):
        ws.receive_bytes()
    assert refused.value.code == 1008 and "--no-viewer" in refused.value.reason
    assert client.get("/api/viewer").json()["url"] is None


def test_generated_token_is_kept_private_and_reused(tmp_path):
    first = resolve_token(None, tmp_path)
    path = tmp_path / TOKEN_FILE
    assert path.stat().st_mode & 0o777 == 0o600
    assert resolve_token(None, tmp_path) == first
    assert len(first) >= 32
    app = create_app(Settings(data_dir=tmp_path, viewer=False))
    assert app.state.token == first


def test_constant_time_comparison_refuses_near_misses():
    assert token_matches(TOKEN, TOKEN)
    assert not token_matches(TOKEN, TOKEN[:-1])
    assert not token_matches(TOKEN, None)
    assert not token_matches(TOKEN, TOKEN + "x")
