"""Property-based run of schemathesis over the OpenAPI document of a real server.

Every operation gets generated requests (with the token): no 5xx, and every response's
status, content type, headers and body conform to what the document declares.

The operations are driven through hypothesis directly: schemathesis's pytest plugin
(``from_fixture``) does not work with this pytest version, and loading the schema at
import time would need a server running at collection.
"""

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis import checks as st_checks

from tests.server.conftest import AUTH, Server

CHECKS = [
    st_checks.not_a_server_error,
    st_checks.status_code_conformance,
    st_checks.content_type_conformance,
    st_checks.response_headers_conformance,
    st_checks.response_schema_conformance,
]
EXAMPLES_PER_OPERATION = 40


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    running = Server(tmp_path_factory.mktemp("schemathesis") / "data")
    # Seed records so id 1 exists and generated requests reach past the 404 paths.
    client = running.client
    client.post("/api/subjects", json={"code": "S01", "body_mass_kg": 70, "height_m": 1.7})
    client.post("/api/blind-sessions", json={"subject_id": 1, "seed": 1, "reproducible": True})
    client.post("/api/recordings/start", json={"label": "seed"})
    client.post("/api/recordings/stop")
    client.post("/api/environments", json={"name": "Slime", "g": 9.81, "rho": 1100, "mu": 3})
    yield running
    running.stop()
    assert "Application shutdown complete" in running.output()


def test_every_operation_conforms_to_the_schema(server):
    schema = schemathesis.openapi.from_url(f"{server.base}/openapi.json")
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 30
    failures = []
    for operation in operations:

        @given(case=operation.as_strategy())
        @settings(
            max_examples=EXAMPLES_PER_OPERATION,
            deadline=None,
            database=None,
            suppress_health_check=list(HealthCheck),
        )
        def conforms(case):
            case.call_and_validate(headers=AUTH, checks=CHECKS, timeout=10)

        try:
            conforms()
        except Exception as failure:  # collect every operation's, then report them all
            failures.append(f"{operation.label}: {failure}")
    # The server is still healthy after everything it was sent.
    assert server.client.get("/api/health").json()["status"] == "ok"
    assert not failures, "\n\n".join(failures)
