"""Session reports (HTML, PDF) and CSV exports of blind sessions and their results.

A session's report and exports exist once it is finished (complete or aborted): they
name every trial's world, which, earlier, would tell the operator (and through them the
subject) what is still hidden. Each answer is a download (``Content-Disposition:
attachment``); the console fetches it with the token in the header and saves the blob.
"""

import re
from dataclasses import replace
from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import HTMLResponse, Response

# The scores exactly as the results routes give them, so a report never disagrees.
from app.server.api.blind import blind_results_of, finished_session
from app.server.api.schemas import ID_MAX, RecordId, errors
from app.server.deps import RuntimeDep, StoreDep
from app.server.persistence import BlindSessionRecord, NotFoundError, Store
from app.server.persistence.records import SESSION_FINISHED
from app.server.reports.content import Results, SessionReport, gather, table_iii, world_names
from app.server.reports.csv import results_csv, trials_csv
from app.server.runtime import Runtime

router = APIRouter(tags=["reports"])

# The safety log's summary reads at most this many of the latest events (the most the
# log lists at once); a report of an old session past that says events may be missing.
SAFETY_EVENTS_READ = 10_000


class PDFResponse(Response):
    media_type = "application/pdf"


class CSVResponse(Response):
    media_type = "text/csv"


def _document(kind: str, description: str) -> dict:
    """The file as 200, and the errors as the JSON they are: FastAPI would file an error's
    model under the route's own media type (text/html, ...), which the errors are not."""
    failures = {
        code: {
            "description": spec["description"],
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorOut"}}},
        }
        for code, spec in errors(404, 409).items()
    }
    return {200: {"content": {kind: {}}, "description": description}, **failures}


def _finished(store: Store, session_id: int) -> BlindSessionRecord:
    return finished_session(
        store,
        session_id,
        "its report and exports are made",
        ", since they name every trial's world and would reveal the ones still hidden",
    )


def _safe(text: str) -> str:
    """A subject code as a file name's part: letters, digits, - and _ only."""
    return re.sub(r"[^A-Za-z0-9_-]+", "-", text).strip("-")[:40] or "subject"


def _filename(session_id: int, subject_code: str, what: str) -> str:
    return f"exoworlds-session-{session_id}-{_safe(subject_code)}-{what}"


def _attachment(filename: str) -> dict[str, str]:
    return {"Content-Disposition": f'attachment; filename="{filename}"'}


def _report(runtime: Runtime, session: BlindSessionRecord, safety: bool = True) -> SessionReport:
    """The session's report; ``safety=False`` leaves the safety log unread (the trial
    table does not show it)."""
    store = runtime.store
    events = runtime.safety_events(SAFETY_EVENTS_READ) if safety else []
    # Causes pass the blinding filter as on the safety log's route: another session may
    # be blinded now (this one, finished, names nothing hidden).
    text = runtime.redactor.text
    shown = [replace(e, cause=text(e.cause) or "") for e in events]
    return gather(
        store,
        session,
        blind_results_of(store, [session]).model_dump(),
        shown,
        log_limit_reached=len(events) >= SAFETY_EVENTS_READ,
    )


@router.get(
    "/api/blind-sessions/{session_id}/report.html",
    response_class=HTMLResponse,
    responses=_document("text/html", "the report as one printable, self-contained page"),
)
def report_html(session_id: RecordId, runtime: RuntimeDep) -> HTMLResponse:
    """The session's report: settings, trials, Table III, the confusion heat map, the
    statistics, the safety and dose summaries."""
    # The renderers draw with matplotlib (and the PDF with reportlab): a second of every
    # server's start if imported with this module, so imported on the first report.
    from app.server.reports.html import CSP, render_html

    report = _report(runtime, _finished(runtime.store, session_id))
    headers = {
        **_attachment(_filename(report.session_id, report.subject_code, "report.html")),
        "Content-Security-Policy": CSP,
    }
    return HTMLResponse(render_html(report), headers=headers)


@router.get(
    "/api/blind-sessions/{session_id}/report.pdf",
    response_class=PDFResponse,
    responses=_document("application/pdf", "the report as an A4 PDF"),
)
def report_pdf(session_id: RecordId, runtime: RuntimeDep) -> PDFResponse:
    """The same report as a PDF."""
    from app.server.reports.pdf import render_pdf  # (as above)

    report = _report(runtime, _finished(runtime.store, session_id))
    return PDFResponse(
        render_pdf(report),
        headers=_attachment(_filename(report.session_id, report.subject_code, "report.pdf")),
    )


@router.get(
    "/api/blind-sessions/{session_id}/trials.csv",
    response_class=CSVResponse,
    responses=_document("text/csv", "one row per trial, n from 0"),
)
def trials(session_id: RecordId, runtime: RuntimeDep) -> CSVResponse:
    """The session's trials: world, intensity, answer, correct, times."""
    report = _report(runtime, _finished(runtime.store, session_id), safety=False)
    return CSVResponse(
        trials_csv(report),
        headers=_attachment(_filename(report.session_id, report.subject_code, "trials.csv")),
    )


@router.get(
    "/api/blind-sessions/{session_id}/results.csv",
    response_class=CSVResponse,
    responses=_document("text/csv", "Table III with the confusion rows, then the statistics"),
)
def session_results_csv(session_id: RecordId, store: StoreDep) -> CSVResponse:
    """The session's results as ``GET /api/blind-sessions/{id}/results`` gives them."""
    session = _finished(store, session_id)
    results = Results.of(blind_results_of(store, [session]).model_dump())
    names = world_names(store, results.labels)
    subject = store.get_subject(session.subject_id)
    code = subject.code if subject is not None else ""
    return CSVResponse(
        results_csv(results, table_iii(results, [session], names)),
        headers=_attachment(_filename(session.id, code, "results.csv")),
    )


@router.get(
    "/api/blind-results.csv",
    response_class=CSVResponse,
    responses=_document("text/csv", "the pooled Table III and statistics"),
)
def pooled_results_csv(
    store: StoreDep, subject_id: Annotated[int | None, Query(ge=0, le=ID_MAX)] = None
) -> CSVResponse:
    """Every finished session's results pooled (or one subject's), as
    ``GET /api/blind-results`` gives them."""
    subject = None
    if subject_id is not None:
        subject = store.get_subject(subject_id)
        if subject is None:
            raise NotFoundError(f"no subject has id {subject_id}")
    sessions = [s for s in store.list_blind_sessions(subject_id) if s.status in SESSION_FINISHED]
    results = Results.of(blind_results_of(store, sessions).model_dump())
    names = world_names(store, results.labels)
    scope = "all-subjects" if subject is None else f"subject-{_safe(subject.code)}"
    return CSVResponse(
        results_csv(results, table_iii(results, sessions, names)),
        headers=_attachment(f"exoworlds-blind-results-{scope}.csv"),
    )
