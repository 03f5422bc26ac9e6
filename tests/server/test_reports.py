"""Session reports (HTML, PDF) and CSV exports over REST, against a real app and rig.

The expected numbers are worked out here from the session's own trials as the API shows
them once it has ended, not from the report code, and compared with what each file says.
"""

import csv
import io
import re
from datetime import datetime
from html import unescape
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pypdfium2 as pdfium

from app.server.reports.csv import _write as write_csv
from app.server.reports.text import NOT_RECORDED
from exo_core.model.environments import PRESET_ORDER, PRESETS
from exo_core.study.blind import make_schedule
from tests.server.conftest import ON_BOTH_STORES, make_subject, start_walking, wait_for

ROOT = Path(__file__).resolve().parents[2]
SCREENSHOTS = ROOT / "artifacts" / "screenshots"
WORLDS = ["water", "honey", "moon"]
SEED = 5
TIMEOUT_S = 20.0


class Tables(HTMLParser):
    """Every <table>'s cell texts by row, keyed by its id or its section's id."""

    def __init__(self, page: str):
        super().__init__()
        self.tables: dict[str, list[list[str]]] = {}
        self._section = self._key = None
        self._rows = self._row = self._cell = None
        self.feed(page)

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "section":
            self._section = attrs.get("id")
        elif tag == "table":
            self._key, self._rows = attrs.get("id") or self._section, []
        elif tag == "tr" and self._rows is not None:
            self._row = []
        elif tag in ("td", "th") and self._row is not None:
            self._cell = []

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self._row.append("".join(self._cell).strip())
            self._cell = None
        elif tag == "tr" and self._row is not None:
            self._rows.append(self._row)
            self._row = None
        elif tag == "table" and self._rows is not None:
            self.tables[self._key] = self._rows
            self._rows = None


def _create(client, subject, **fields):
    body = {
        "subject_id": subject,
        "environments": WORLDS,
        "seed": SEED,
        "reproducible": True,  # a chosen seed, so the test knows the order
        "trial_duration_s": 1.0,
        **fields,
    }
    response = client.post("/api/blind-sessions", json=body)
    assert response.status_code == 201, response.text
    return response.json()


def _session(client, sid):
    return client.get(f"/api/blind-sessions/{sid}").json()


def _next(client, sid):
    """Start the next trial; after an interruption the rig may refuse (409) while the
    world blends out, so this retries those."""
    answers = []

    def started():
        answers.append(client.post(f"/api/blind-sessions/{sid}/next"))
        return answers[-1].status_code == 200

    wait_for(started, timeout_s=TIMEOUT_S, what=f"a trial to start ({answers[-1:]})")
    return answers[-1].json()


def _presented(client, sid, n):
    """Wait until trial n's presentation is over; its status then."""

    def over():
        status = _session(client, sid)["trials"][n]["status"]
        return status if status != "running" else None

    return wait_for(over, timeout_s=TIMEOUT_S, what=f"trial {n} to end")


def _answer(worlds: list[str], truth: list[str], n: int) -> str:
    # Right on even trials, the next world along on odd ones; a requeued trial (beyond the
    # schedule) is answered with the first world.
    if n >= len(truth):
        return worlds[0]
    return truth[n] if n % 2 == 0 else worlds[(worlds.index(truth[n]) + 1) % len(worlds)]


def _run(client, sid, worlds, estop_at: int | None = None) -> dict:
    """Present and answer every trial; an e-stop during trial ``estop_at``."""
    session = _session(client, sid)
    truth = make_schedule(worlds, session["repeats"], SEED)
    while _session(client, sid)["status"] not in ("complete", "aborted"):
        trial = _next(client, sid)
        n = trial["n"]
        if n == estop_at:
            assert client.post("/api/estop", json={"cause": "report test"}).status_code == 200
            wait_for(
                lambda: client.post("/api/estop/reset").status_code == 200,
                timeout_s=TIMEOUT_S,
                what="the e-stop's reset",
            )
            start_walking(client)
        if _presented(client, sid, n) == "awaiting_guess":
            guess = client.post(
                f"/api/blind-sessions/{sid}/trials/{n}/guess",
                json={"environment": _answer(worlds, truth, n)},
            )
            assert guess.status_code == 200, guess.text
    return _session(client, sid)


def _labels(session) -> list[str]:
    return [slug for slug in PRESET_ORDER if slug in session["worlds"]]


def _table_iii(session) -> dict[str, list[str]]:
    """Table III's rows as the report should print them, from the trials."""
    rows = {}
    for slug in _labels(session):
        trials = [t for t in session["trials"] if t["world"] == slug]
        presented = [t for t in trials if t["status"] != "pending"]
        interrupted = [t for t in trials if t["status"] == "interrupted"]
        answered = [t for t in trials if t["status"] == "guessed"]
        correct = [t for t in answered if t["guess"] == slug]
        rate = f"{100 * len(correct) / len(answered):.1f}" if answered else "–"
        name = PRESETS[slug].name
        rows[name] = [
            name,
            f"{100 * session['intensities'][slug]:.1f}",
            str(len(presented)),
            str(len(interrupted)),
            str(len(answered)),
            str(len(correct)),
            rate,
        ]
    return rows


def _confusion(session) -> list[list[int]]:
    labels = _labels(session)
    matrix = [[0] * len(labels) for _ in labels]
    for t in session["trials"]:
        if t["status"] == "guessed":
            matrix[labels.index(t["world"])][labels.index(t["guess"])] += 1
    return matrix


def _when(iso: str) -> datetime:
    return datetime.fromisoformat(iso)


def _rows(response) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(response.text)))


def _downloads(client, sid) -> dict[str, str]:
    return {
        what: f"/api/blind-sessions/{sid}/{what}"
        for what in ("report.html", "report.pdf", "trials.csv", "results.csv")
    }


@ON_BOTH_STORES
def test_a_finished_session_has_its_report_and_exports(client):
    subject = make_subject(client, "P-07")
    start_walking(client)
    session = _create(client, subject, repeats=2)
    sid = session["id"]
    truth = make_schedule(WORLDS, 2, SEED)

    # Pending, then running: nothing names the hidden worlds yet.
    for path in _downloads(client, sid).values():
        refused = client.get(path)
        assert refused.status_code == 409, path
        assert "once it is complete" in refused.json()["detail"]
    _next(client, sid)
    assert _presented(client, sid, 0) == "awaiting_guess"
    refused = client.get(f"/api/blind-sessions/{sid}/report.pdf")
    assert refused.status_code == 409 and "reveal" in refused.json()["detail"]
    client.post(f"/api/blind-sessions/{sid}/trials/0/guess", json={"environment": truth[0]})

    done = _run(client, sid, WORLDS, estop_at=2)
    assert done["status"] == "complete"
    results = client.get(f"/api/blind-sessions/{sid}/results").json()
    assert results["confusion"]["matrix"] == _confusion(done)

    # HTML: title, Table III's rows, the heat map's counts, the statistics.
    page = client.get(f"/api/blind-sessions/{sid}/report.html")
    assert page.status_code == 200
    assert page.headers["content-type"].startswith("text/html")
    assert page.headers["content-disposition"] == (
        f'attachment; filename="exoworlds-session-{sid}-P-07-report.html"'
    )
    assert "script-src" not in page.headers["content-security-policy"]  # none allowed
    html = unescape(page.text)  # the text as a reader sees it
    assert "<title>exoworlds session report" in html
    assert "Reproducible session, NOT BLIND" in html
    tables = Tables(page.text).tables
    expected = _table_iii(done)
    body = tables["table-iii"][1:-1]  # without the header and the totals
    assert {row[0]: row for row in body} == expected
    assert [row[0] for row in body] == list(expected)  # in the paper's order
    answered = sum(int(row[4]) for row in expected.values())
    assert tables["table-iii"][-1][4] == str(answered) == str(results["n_trials"])
    heat = tables["confusion"]
    assert heat[0][1:] == [PRESETS[slug].name for slug in _labels(done)]
    counts = [[int(c) if c else 0 for c in row[1:]] for row in heat[1:]]
    assert counts == _confusion(done)
    correct = sum(counts[i][i] for i in range(len(counts)))
    assert f"{100 * correct / answered:.1f} % ({correct} of {answered})" in html
    # The subject walked through the session: its dose is counted, not "not recorded".
    assert "Walking time" in html and NOT_RECORDED not in html

    # The e-stop during trial 2 is in the safety summary; nothing from before the
    # first trial or after the end is.
    started = min(_when(t["started_at"]) for t in done["trials"] if t["started_at"])
    events = [
        e
        for e in client.get("/api/safety-events", params={"limit": 10_000}).json()
        if started <= _when(e["wall_time"]) <= _when(done["finished_at"])
    ]
    assert any("report test" in e["cause"] for e in events)
    counted = {0: "No safety event", 1: "1 safety event"}.get(
        len(events), f"{len(events)} safety events"
    )
    assert f"{counted} between the first trial's start and the session's end" in html
    assert any("report test" in row[4] for row in tables["safety"][1:])

    # The trial table: every trial in presentation order (by block, then n), its status,
    # world and answer.
    trial_rows = tables["trials"][1:]
    order = sorted(done["trials"], key=lambda t: (t.get("block", 0), t["n"]))
    assert [row[0] for row in trial_rows] == [str(t["n"] + 1) for t in order]
    by_n = {int(row[0]) - 1: row for row in trial_rows}
    for t in done["trials"]:
        row = by_n[t["n"]]
        assert row[2] == PRESETS[t["world"]].name
        if t["status"] == "interrupted":
            assert row[1] == "interrupted (not scored)"
        else:
            assert row[1] == "answered" and row[4] == PRESETS[t["guess"]].name
            assert row[5] == ("yes" if t["correct"] else "no")

    # PDF: page 1 holds the title, Table III and every world's row.
    pdf = client.get(f"/api/blind-sessions/{sid}/report.pdf")
    assert pdf.status_code == 200 and pdf.headers["content-type"] == "application/pdf"
    assert pdf.headers["content-disposition"].endswith('-P-07-report.pdf"')
    document = pdfium.PdfDocument(pdf.content)
    try:
        assert len(document) >= 3  # summary, heat map and safety, trials
        first = document[0]
        text = first.get_textpage().get_text_range()
        assert "exoworlds session report" in text
        assert "Table III" in text
        for row in expected.values():
            assert re.search(r"\s+".join(map(re.escape, row)), text), row
        bitmap = first.render(scale=2).to_pil()
        SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        bitmap.save(SCREENSHOTS / "report-page1.png")
        pixels = np.asarray(bitmap.convert("L"), dtype=float)
        assert pixels.std() > 20  # text and rules on white, not a blank page
        assert (pixels < 128).mean() > 0.01
    finally:
        document.close()

    # CSVs: the trials as the API lists them; the results as the results route gives them.
    trials_csv = client.get(f"/api/blind-sessions/{sid}/trials.csv")
    assert trials_csv.headers["content-type"].startswith("text/csv")
    assert trials_csv.headers["content-disposition"].endswith('-P-07-trials.csv"')
    listed = {int(row["n"]): row for row in _rows(trials_csv)}
    assert sorted(listed) == [t["n"] for t in done["trials"]]
    for t in done["trials"]:
        row = listed[t["n"]]
        assert (row["status"], row["world"], row["guess"]) == (
            t["status"],
            t["world"],
            t["guess"] or "",
        )
        assert row["correct"] == {True: "true", False: "false", None: ""}[t["correct"]]
        assert row["scored"] == ("true" if t["status"] == "guessed" else "false")
        assert float(row["intensity"]) == t["intensity"]
        assert row["started_at"].startswith(t["started_at"][:19])
    _check_results_csv(client.get(f"/api/blind-sessions/{sid}/results.csv"), results, done)


def _check_results_csv(response, results, *sessions):
    assert response.status_code == 200, response.text
    assert response.headers["content-type"].startswith("text/csv")
    rows = _rows(response)
    labels = results["labels"]
    assert [row["world"] for row in rows] == [*labels, "all"]
    for i, slug in enumerate(labels):
        row = rows[i]
        matrix_row = results["confusion"]["matrix"][i]
        assert int(row["answered"]) == sum(matrix_row)
        assert int(row["correct"]) == matrix_row[i]
        assert [int(row[f"answer_{s}"]) for s in labels] == matrix_row
        rate = results["success_rate"][slug]
        assert (float(row["success_rate"]) if row["success_rate"] else None) == rate
        presented = sum(
            t["world"] == slug and t["status"] != "pending" for s in sessions for t in s["trials"]
        )
        assert int(row["presented"]) == presented
    total = rows[-1]
    assert int(total["answered"]) == results["n_trials"]
    assert int(total["unanswered"]) == results["n_unanswered"]
    assert float(total["chance"]) == results["chance"]
    assert float(total["p_value"]) == results["p_value"]  # every digit, not a rounding
    assert (float(total["kappa"]) if total["kappa"] else None) == results["kappa"]
    assert (float(total["success_rate"]) if total["success_rate"] else None) == results["accuracy"]
    assert total["sessions"] == "; ".join(map(str, results["session_ids"]))


@ON_BOTH_STORES
def test_an_aborted_session_shows_its_interrupted_trial_and_pools(client):
    subject = make_subject(client, "-S_09")
    start_walking(client)
    first = _create(client, subject, environments=["mars", "earth"])
    finished = _run(client, first["id"], ["mars", "earth"])
    assert finished["status"] == "complete"

    second = _create(client, subject, trial_duration_s=60.0)
    sid = second["id"]
    _next(client, sid)
    assert client.get(f"/api/blind-sessions/{sid}/trials.csv").status_code == 409
    aborted = client.post(f"/api/blind-sessions/{sid}/abort").json()
    assert aborted["status"] == "aborted"
    assert aborted["trials"][0]["status"] == "interrupted"

    page = client.get(f"/api/blind-sessions/{sid}/report.html")
    assert page.status_code == 200
    assert page.headers["content-disposition"] == (
        f'attachment; filename="exoworlds-session-{sid}-S_09-report.html"'
    )
    rows = Tables(page.text).tables["trials"][1:]
    assert rows[0][1] == "interrupted (not scored)"
    assert {row[1] for row in rows[1:]} == {"not presented"}
    assert "aborted" in page.text
    listed = _rows(client.get(f"/api/blind-sessions/{sid}/trials.csv"))
    assert (listed[0]["status"], listed[0]["scored"], listed[0]["guess"]) == (
        "interrupted",
        "false",
        "",
    )
    assert client.get(f"/api/blind-sessions/{sid}/report.pdf").status_code == 200

    # Pooled over the subject's finished sessions, and over everyone's: the numbers of
    # GET /api/blind-results.
    sessions = [finished, _session(client, sid)]
    for params in ({"subject_id": subject}, {}):
        pooled = client.get("/api/blind-results.csv", params=params)
        expected = client.get("/api/blind-results", params=params).json()
        _check_results_csv(pooled, expected, *sessions)
    named = client.get("/api/blind-results.csv", params={"subject_id": subject})
    assert named.headers["content-disposition"].endswith(
        '"exoworlds-blind-results-subject-S_09.csv"'
    )

    assert client.get("/api/blind-sessions/999/report.html").status_code == 404
    assert client.get("/api/blind-results.csv", params={"subject_id": 999}).status_code == 404
    unauthorised = client.get(
        f"/api/blind-sessions/{sid}/report.pdf", headers={"Authorization": ""}
    )
    assert unauthorised.status_code == 401


def test_text_a_spreadsheet_would_run_as_a_formula_is_quoted():
    # A custom world's name, a subject code or a safety cause could start with these.
    written = _cell_texts(["=HYPERLINK(1)", "+1", "-S_09", "@x", "Honey", -1.5, 2])
    assert written == ["'=HYPERLINK(1)", "'+1", "'-S_09", "'@x", "Honey", "-1.5", "2"]


def _cell_texts(values):
    written = write_csv(["x"] * len(values), [values])
    return next(csv.reader(io.StringIO(written.splitlines()[1])))
