"""A blind session answered by the virtual subject itself (``"guesser": "virtual"``)."""

from tests.server.conftest import make_subject, start_walking, wait_for


def test_virtual_subject_names_the_worlds_it_feels(client):
    subject = make_subject(client)
    start_walking(client)
    created = client.post(
        "/api/blind-sessions",
        json={
            "subject_id": subject,
            "environments": ["water", "jupiter"],
            "repeats": 1,
            "seed": 4,
            "reproducible": True,
            "reveal": "after_each",
            "trial_duration_s": 4.0,
            "guesser": "virtual",
        },
    )
    assert created.status_code == 201, created.text
    session = created.json()
    assert session["guesser"] == "virtual"
    for n in range(2):
        started = client.post(f"/api/blind-sessions/{session['id']}/next")
        assert started.status_code == 200, started.text
        wait_for(
            lambda n=n: (
                client.get(f"/api/blind-sessions/{session['id']}").json()["trials"][n]["status"]
                == "guessed"
            ),
            timeout_s=30.0,
            what=f"the virtual subject's guess on trial {n}",
        )
    done = client.get(f"/api/blind-sessions/{session['id']}").json()
    assert done["status"] == "complete"
    guesses = [t["guess"] for t in done["trials"]]
    assert set(guesses) <= {"water", "jupiter"}
    # Water nearly floats the leg and Jupiter's gravity is 2.5 Earths': far apart, named right.
    assert guesses == [t["world"] for t in done["trials"]]
    results = client.get(f"/api/blind-sessions/{session['id']}/results").json()
    assert results["accuracy"] == 1.0
