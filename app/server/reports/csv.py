"""CSV exports: a session's trial table, and the results (Table III with the confusion
matrix and the statistics) of a session or a pool of them.

Values are as the API gives them, for a program to read: intensities and rates as
fractions (0 to 1), times in ISO 8601 with their UTC offset, ``true``/``false``, an empty
cell for none, trials counted from n = 0. Every column is always there, filled or not,
so a script reading the files does not depend on the version that wrote them.
"""

import csv
import io
from collections.abc import Iterable, Sequence
from datetime import datetime
from typing import Any

from app.server.reports.content import Results, SessionReport, WorldRow

TRIAL_COLUMNS = (
    "session_id",
    "n",
    "status",
    "world",
    "world_name",
    "intensity",
    "guess",
    "guess_name",
    "correct",
    "scored",
    "started_at",
    "ended_at",
    "guessed_at",
    "exposure_s",
    "events",
    "first_guess",
    "corrected_at",
    "block",
    "requeued_from",
)
ALL_WORLDS = "all"  # the results' last row: every world together
# A spreadsheet runs a cell that starts with one of these as a formula; a subject code,
# a world's name or a safety cause could, so such text gets a leading apostrophe.
FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def _cell(value: Any) -> str | int | float:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return value  # the csv module writes floats with repr: every digit survives
    if isinstance(value, datetime):
        return value.isoformat()
    text = str(value)
    return f"'{text}" if text.startswith(FORMULA_START) else text


def _write(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(header)
    for row in rows:
        writer.writerow([_cell(value) for value in row])
    return buffer.getvalue()


def trials_csv(report: SessionReport) -> str:
    """One row per trial of the session, in presentation order."""
    rows = [
        (
            report.session_id,
            t.n,
            t.status,
            t.world,
            report.name(t.world),
            t.intensity,
            t.guess,
            report.name(t.guess) if t.guess is not None else None,
            t.correct,
            t.scored,
            t.started_at,
            t.ended_at,
            t.guessed_at,
            t.exposure_s,
            "; ".join(t.events) if t.events else None,
            t.first_guess,
            t.corrected_at,
            t.block,
            t.requeued_from,
        )
        for t in report.trials
    ]
    return _write(TRIAL_COLUMNS, rows)


def results_csv(results: Results, table: Sequence[WorldRow]) -> str:
    """Table III, one row per world with its confusion row (``answer_<slug>``: how often
    it was answered as that world), then a row ``all`` with the totals and statistics."""
    answer_columns = [f"answer_{slug}" for slug in results.labels]
    header = [
        "world",
        "world_name",
        "intensities",
        "presented",
        "interrupted",
        "answered",
        "correct",
        "unanswered",
        "success_rate",
        *answer_columns,
        "chance",
        "p_value",
        "kappa",
        "sessions",
        "not_blind_sessions",
    ]
    rows: list[list[Any]] = []
    for row in table:
        rows.append(
            [
                row.slug,
                row.name,
                "; ".join(repr(v) for v in row.intensities) or None,
                row.presented,
                row.interrupted,
                row.answered,
                row.correct,
                row.unanswered,
                row.success_rate,
                *row.answers,
                None,
                None,
                None,
                None,
                None,
            ]
        )
    totals = [sum(column) for column in zip(*results.confusion, strict=True)]
    rows.append(
        [
            ALL_WORLDS,
            "all worlds",
            None,
            sum(row.presented for row in table),
            sum(row.interrupted for row in table),
            results.n_answered,
            results.n_correct,
            results.n_unanswered,
            results.accuracy,
            *totals,
            results.chance,
            results.p_value,
            results.kappa,
            "; ".join(map(str, results.session_ids)) or None,
            "; ".join(map(str, results.reproducible_sessions)) or None,
        ]
    )
    return _write(header, rows)
