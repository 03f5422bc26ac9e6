"""Blinded sessions over REST, end to end: schedule, trials, guesses, reveal, scoring."""

import pytest

from exo_core.study.blind import DEFAULT_WORLDS, make_schedule, score
from tests.server.conftest import answer, make_subject, presented, start_walking


@pytest.fixture
def database_url(fresh_database_url):
    """The app's database: these routes run on SQLite, then on PostgreSQL."""
    return fresh_database_url


def _create(client, subject_id, **fields):
    # A chosen seed (so the test knows the order) makes the session reproducible.
    body = {
        "subject_id": subject_id,
        "seed": 7,
        "reproducible": True,
        "trial_duration_s": 1.0,
        **fields,
    }
    response = client.post("/api/blind-sessions", json=body)
    assert response.status_code == 201, response.text
    return response.json()


def _scripted_guess(truth: str, n: int) -> str:
    # Right on even trials, a fixed wrong world on odd ones: a known confusion matrix.
    if n % 2 == 0:
        return truth
    return "earth" if truth != "earth" else "moon"


def test_eight_trials_end_to_end_with_a_scripted_guesser(client):
    subject = make_subject(client)
    start_walking(client)
    session = _create(client, subject)
    assert session["worlds"] == list(DEFAULT_WORLDS)
    assert session["seed"] is None  # the seed gives the order away until the end
    assert [t["world"] for t in session["trials"]] == [None] * 8
    truth = make_schedule(DEFAULT_WORLDS, 1, 7)

    for n in range(8):
        trial = client.post(f"/api/blind-sessions/{session['id']}/next")
        assert trial.status_code == 200, trial.text
        assert trial.json()["n"] == n and trial.json()["world"] is None
        assert client.get("/api/session").json()["environment"] is None
        # The presentation lasts trial_duration_s, then the trial awaits its guess.
        presented(client, session["id"], n)
        reply = answer(client, session["id"], n, _scripted_guess(truth[n], n))
        assert reply["world"] == (truth[n] if n == 7 else None)
        assert 1.0 <= reply["exposure_s"] < 2.0
        assert reply["events"] == ([] if n == 7 else None)  # hidden with the world

    done = client.get(f"/api/blind-sessions/{session['id']}").json()
    assert done["status"] == "complete" and done["seed"] == "7" and done["reproducible"]
    assert [t["world"] for t in done["trials"]] == truth
    assert [t["correct"] for t in done["trials"]] == [n % 2 == 0 for n in range(8)]

    results = client.get(f"/api/blind-sessions/{session['id']}/results").json()
    expected = score(
        [(w, _scripted_guess(w, n)) for n, w in enumerate(truth)], DEFAULT_WORLDS
    ).to_dict()
    for key in ("confusion", "success_rate", "accuracy", "p_value", "kappa", "n_trials"):
        assert results[key] == expected[key], key
    assert results["accuracy"] == 0.5
    table = client.get("/api/blind-results", params={"subject_id": subject}).json()
    assert table["session_ids"] == [session["id"]]
    assert table["confusion"] == results["confusion"]
    # Blinding lifted with the session: the world shows again and may be changed.
    assert client.get("/api/session").json()["environment"]["slug"] == truth[-1]
    assert client.put("/api/session/environment", json={"environment": "moon"}).status_code == 200


def test_conflicts_while_a_trial_is_on(client):
    subject = make_subject(client)
    start_walking(client)
    session = _create(
        client, subject, environments=["water", "moon"], trial_duration_s=60.0, min_exposure_s=1.5
    )
    sid = session["id"]
    assert client.post(f"/api/blind-sessions/{sid}/next").status_code == 200
    early = client.post(f"/api/blind-sessions/{sid}/trials/0/guess", json={"environment": "moon"})
    assert early.status_code == 409 and "answers unlock after 1.5 s" in early.json()["detail"]
    unlock = client.get("/api/session").json()["blind"]["answers_unlock_in_s"]
    assert 0.0 < unlock <= 1.5

    again = client.post(f"/api/blind-sessions/{sid}/next")
    assert again.status_code == 409 and "trial 0" in again.json()["detail"]
    change = client.put("/api/session/environment", json={"environment": "honey"})
    assert change.status_code == 409 and "blind session" in change.json()["detail"]
    other = _create(client, subject, environments=["water", "moon"])
    taken = client.post(f"/api/blind-sessions/{other['id']}/next")
    assert taken.status_code == 409 and f"session {sid}" in taken.json()["detail"]
    early = client.get(f"/api/blind-sessions/{sid}/results")
    assert early.status_code == 409

    wrong = client.post(f"/api/blind-sessions/{sid}/trials/0/guess", json={"environment": "mars"})
    assert wrong.status_code == 422 and wrong.json()["detail"].startswith("environment:")
    first = answer(client, sid, 0, "moon")  # after 1.5 s of 60: it ends the presentation
    assert first["status"] == "guessed" and 1.5 <= first["exposure_s"] < 60.0
    second = client.post(f"/api/blind-sessions/{sid}/trials/0/guess", json={"environment": "moon"})
    assert second.status_code == 409 and "already has a guess" in second.json()["detail"]
    corrected = client.post(
        f"/api/blind-sessions/{sid}/trials/0/correction", json={"environment": "water"}
    )
    assert corrected.status_code == 200, corrected.text
    assert (corrected.json()["guess"], corrected.json()["first_guess"]) == ("water", "moon")
    twice = client.post(
        f"/api/blind-sessions/{sid}/trials/0/correction", json={"environment": "moon"}
    )
    assert twice.status_code == 409 and "corrected once" in twice.json()["detail"]
    # at_end: still blinded between trials, the label stays hidden.
    assert client.get("/api/session").json()["blinded"] is True
    assert first["world"] is None

    aborted = client.post(f"/api/blind-sessions/{sid}/abort")
    assert aborted.status_code == 200 and aborted.json()["status"] == "aborted"
    assert client.get("/api/session").json()["blinded"] is False
    assert client.post(f"/api/blind-sessions/{other['id']}/next").status_code == 200


def test_after_each_reveals_the_world_once_guessed(client):
    subject = make_subject(client)
    start_walking(client)
    sid = _create(client, subject, environments=["honey", "mars"], reveal="after_each")["id"]
    trial = client.post(f"/api/blind-sessions/{sid}/next").json()
    assert client.get("/api/state").json()["blinded"] is True
    reply = answer(client, sid, trial["n"], "honey")
    truth = make_schedule(["honey", "mars"], 1, 7)[0]
    assert reply["world"] == truth and reply["correct"] is (truth == "honey")
    assert client.get("/api/state").json()["blinded"] is False


def test_a_trial_needs_a_walking_subject(client):
    sid = _create(client, make_subject(client))["id"]
    refused = client.post(f"/api/blind-sessions/{sid}/next")
    assert refused.status_code == 409 and "walking" in refused.json()["detail"]


@pytest.mark.parametrize(
    ("fields", "field"),
    [
        ({"environments": ["water"]}, "worlds"),
        ({"environments": ["water", "atlantis"]}, "worlds"),
        ({"repeats": 0}, "repeats"),
        ({"trial_duration_s": 0.1}, "trial_duration_s"),
        ({"reveal": "never"}, "reveal"),
        ({"subject_id": 999}, "subject_id"),
        ({"seed": -1}, "seed"),
    ],
)
def test_invalid_sessions_name_the_field(client, fields, field):
    body = {"subject_id": make_subject(client), **fields}
    response = client.post("/api/blind-sessions", json=body)
    assert response.status_code == 422
    assert field in response.json()["detail"]


def test_a_blind_schedule_comes_from_128_secure_bits_no_caller_can_choose(client):
    subject = make_subject(client)
    body = {"subject_id": subject, "trial_duration_s": 1.0}
    chosen = client.post("/api/blind-sessions", json={**body, "seed": 7})
    assert chosen.status_code == 422
    assert "reproducible: true" in chosen.json()["detail"]
    unseeded = client.post("/api/blind-sessions", json={**body, "reproducible": True})
    assert unseeded.status_code == 422 and "seed" in unseeded.json()["detail"]

    seeds = []
    for _ in range(3):
        created = client.post("/api/blind-sessions", json=body).json()
        assert created["seed"] is None and created["reproducible"] is False
        ended = client.post(f"/api/blind-sessions/{created['id']}/abort").json()
        seed = int(ended["seed"])  # revealed once the session has ended, as text
        assert 0 <= seed < 2**128
        order = [t["world"] for t in ended["trials"]]
        assert order == make_schedule(DEFAULT_WORLDS, 1, seed)
        seeds.append(seed)
    assert len(set(seeds)) == 3 and max(seeds) >= 2**64  # P(fail) = 2**-190
    results = client.get(f"/api/blind-sessions/{created['id']}/results").json()
    assert results["reproducible_sessions"] == []

    # A revealed seed reproduces its order, sent back as the text it was shown as.
    again = {**body, "seed": str(seeds[-1]), "reproducible": True}
    replay = client.post("/api/blind-sessions", json=again)
    assert replay.status_code == 201, replay.text
    replay = client.post(f"/api/blind-sessions/{replay.json()['id']}/abort").json()
    assert replay["seed"] == str(seeds[-1])
    assert [t["world"] for t in replay["trials"]] == make_schedule(DEFAULT_WORLDS, 1, seeds[-1])
    for bad in (2**128, "12a", "-1", 1.5, True):
        refused = client.post("/api/blind-sessions", json={**again, "seed": bad})
        assert refused.status_code == 422 and "2**128 - 1" in refused.json()["detail"], bad


def test_unknown_ids_are_404(client):
    for method, path in [
        ("GET", "/api/blind-sessions/99"),
        ("POST", "/api/blind-sessions/99/next"),
        ("POST", "/api/blind-sessions/99/abort"),
        ("GET", "/api/blind-sessions/99/results"),
        ("GET", "/api/blind-results?subject_id=99"),
    ]:
        response = client.request(method, path)
        assert response.status_code == 404, (path, response.text)
        assert "99" in response.json()["detail"]
    sid = _create(client, make_subject(client))["id"]
    missing = client.post(f"/api/blind-sessions/{sid}/trials/8/guess", json={"environment": "moon"})
    assert missing.status_code == 404 and "0 to 7" in missing.json()["detail"]


def test_deleting_a_world_while_blinded_says_nothing_about_which_is_on(client):
    for name, rho in (("Slime", 1100.0), ("Goo", 1300.0)):
        made = client.post(
            "/api/environments", json={"name": name, "g": 9.81, "rho": rho, "mu": 2.0}
        )
        assert made.status_code == 201, made.text
    subject = make_subject(client)
    start_walking(client)
    sid = _create(client, subject, environments=["slime", "goo"], trial_duration_s=60.0)["id"]
    assert client.post(f"/api/blind-sessions/{sid}/next").status_code == 200
    refusals = [client.delete(f"/api/environments/{slug}") for slug in ("slime", "goo")]
    assert [r.status_code for r in refusals] == [409, 409]
    assert refusals[0].json() == refusals[1].json()  # the on world and the other alike
    assert "slime" not in refusals[0].text and "goo" not in refusals[0].text
    client.post(f"/api/blind-sessions/{sid}/abort")
    assert client.delete("/api/environments/goo").status_code == 204
