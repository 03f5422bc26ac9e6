"""The report's words and numbers as people read them, shared by the HTML and the PDF.

Numbers stay SI in :mod:`.content`; here they get their units and a precision a reader
needs. Tables come as a header and rows of strings so both renderings lay out the same
columns; a table's unit is in its header ("Intensity (%)"), not in every cell.
"""

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, date, datetime

from app.server.persistence.records import (
    SESSION_ABORTED,
    SESSION_COMPLETE,
    TRIAL_AWAITING_GUESS,
    TRIAL_GUESSED,
    TRIAL_INTERRUPTED,
    TRIAL_PENDING,
    TRIAL_RUNNING,
)
from app.server.reports.content import SessionReport, Trial

TITLE = "exoworlds session report"
DASH = "–"  # an empty cell: nothing to show, not zero
NOT_RECORDED = "not recorded"

TRIAL_STATUS = {
    TRIAL_GUESSED: "answered",
    TRIAL_INTERRUPTED: "interrupted (not scored)",
    TRIAL_PENDING: "not presented",
    TRIAL_RUNNING: "running",
    TRIAL_AWAITING_GUESS: "awaiting the answer",
}
SESSION_STATUS = {
    SESSION_COMPLETE: "complete",
    SESSION_ABORTED: "aborted before its last trial",
}
REVEAL = {"at_end": "at the end of the session", "after_each": "after each answer"}
GUESSER = {"human": "the subject", "virtual": "simulated subject (protocol test)"}
NOT_BLIND = (
    "Reproducible session, NOT BLIND: the schedule's seed was chosen by the caller, so the "
    "order of the worlds could be known in advance. Do not pool it with blind results."
)
TABLE_III_NOTE = (
    "Success rate: correct answers of the answered trials of that world. An interrupted "
    "trial (its presentation cut short by a fault or a restart) is not scored."
)
HEATMAP_NOTE = (
    "Rows are the world presented, columns the answer given; darker cells hold more "
    "trials, outlined cells are the correct answers. Trials not scored are not counted."
)
TRIALS_NOTE = (
    "Times are UTC, on the session's day unless dated. Trials are numbered from 1, as the "
    "console shows them (the API and the CSV count n from 0); greyed rows are not scored."
)
DOSE_NOT_RECORDED = (
    f"Walking time, strides and distance: {NOT_RECORDED} (no dose was counted for this session)."
)
SAFETY_INCOMPLETE = (
    "The safety log read does not reach back to the session's start: earlier events may be missing."
)


def when(moment: datetime | None) -> str:
    """A date and time in UTC, to the second."""
    if moment is None:
        return DASH
    return moment.astimezone(UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def clock(moment: datetime | None, day: date | None) -> str:
    """The time of day alone when it falls on ``day`` (the session's), else date and time."""
    if moment is None:
        return DASH
    moment = moment.astimezone(UTC)
    if day is not None and moment.date() == day:
        return moment.strftime("%H:%M:%S")
    return moment.strftime("%Y-%m-%d %H:%M:%S")


def percent(fraction: float | None, decimals: int = 1, unit: bool = True) -> str:
    if fraction is None:
        return DASH
    text = f"{100.0 * fraction:.{decimals}f}"
    return f"{text} %" if unit else text


def duration(seconds: float | None) -> str:
    """``42.5 s``, ``12 min 05 s``, ``1 h 02 min``."""
    if seconds is None:
        return DASH
    if seconds < 60.0:
        return f"{seconds:.1f} s" if seconds % 1 else f"{seconds:.0f} s"
    whole = round(seconds)
    hours, rest = divmod(whole, 3600)
    minutes, secs = divmod(rest, 60)
    if hours:
        return f"{hours} h {minutes:02d} min"
    return f"{minutes} min {secs:02d} s"


def distance(metres: float) -> str:
    return f"{metres / 1000.0:.2f} km" if metres >= 1000.0 else f"{metres:.0f} m"


SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def p_value(p: float) -> str:
    """Four decimals, as the console shows it; below 0.0001 as a power of ten."""
    if p >= 1e-4:
        return f"{p:.4f}"
    if p == 0.0:  # below the smallest float: only the exact p in the CSV says how small
        return "< 10⁻³⁰⁷"
    mantissa, exponent = f"{p:.1e}".split("e")
    return f"{mantissa} × 10{str(int(exponent)).translate(SUPERSCRIPT)}"


def kappa(value: float | None) -> str:
    return (
        "undefined (one world presented and named every time)"
        if value is None
        else (f"{value:.2f}")
    )


def intensities(values: Sequence[float]) -> str:
    """The intensities (0 to 1) a world was rendered at, in percent without the unit."""
    return ", ".join(percent(v, unit=False) for v in values) if values else DASH


def yes_no(flag: bool) -> str:
    return "yes" if flag else "no"


@dataclass(frozen=True, slots=True)
class Table:
    """A table as text: its header, its rows, and which columns hold numbers (so they
    are aligned right)."""

    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    numeric: frozenset[int] = frozenset()
    footer: tuple[str, ...] | None = None  # a totals row, set apart
    muted: frozenset[int] = frozenset()  # rows that do not count (trials not scored)


def session_day(report: SessionReport) -> date:
    return (report.started_at or report.created_at).astimezone(UTC).date()


def session_items(report: SessionReport) -> list[tuple[str, str]]:
    """Who, when and how it ended."""
    span = None
    if report.started_at is not None and report.finished_at is not None:
        span = (report.finished_at - report.started_at).total_seconds()
    return [
        ("Subject", report.subject_code),
        ("Session", f"#{report.session_id}"),
        ("Status", SESSION_STATUS.get(report.status, report.status)),
        ("Answers by", GUESSER.get(report.guesser, report.guesser)),
        ("Created", when(report.created_at)),
        ("First trial", when(report.started_at)),
        ("Finished", when(report.finished_at)),
        ("Duration", duration(span) if span is not None else DASH),
    ]


def settings_items(report: SessionReport) -> list[tuple[str, str]]:
    """The settings the session was run with (each world's intensity is in Table III)."""
    speed = report.walking_speed_m_s
    support = report.body_weight_support
    return [
        ("Worlds offered", f"{len(report.worlds)}: " + ", ".join(map(report.name, report.worlds))),
        ("Repeats", f"{report.repeats} (blocks of permuted worlds)"),
        ("Trials", str(len(report.trials))),
        ("Trial duration", duration(report.trial_duration_s)),
        (
            "Answers unlock",
            "when the presentation ends"
            if report.min_exposure_s is None
            else f"after {duration(report.min_exposure_s)} of presentation",
        ),
        ("Reveal", REVEAL.get(report.reveal, report.reveal)),
        ("Walking speed", DASH if speed is None else f"{speed:.2f} m/s"),
        ("Body-weight support", percent(support, 0)),
        ("Operator blind", yes_no(report.operator_blind)),
        ("Blind", "NO: reproducible, seed chosen" if report.reproducible else "yes"),
        ("Schedule seed", str(report.seed)),
    ]


def table_iii(report: SessionReport) -> Table:
    """Success rate per world, as the paper's Table III, with the trial counts."""
    rows = tuple(
        (
            row.name,
            intensities(row.intensities),
            str(row.presented),
            str(row.interrupted),
            str(row.answered),
            str(row.correct),
            percent(row.success_rate, unit=False),
        )
        for row in report.table
    )
    results = report.results
    footer = (
        "All worlds",
        "",
        str(sum(row.presented for row in report.table)),
        str(sum(row.interrupted for row in report.table)),
        str(results.n_answered),
        str(results.n_correct),
        percent(results.accuracy, unit=False),
    )
    header = (
        "World",
        "Intensity (%)",
        "Presented",
        "Interrupted",
        "Answered",
        "Correct",
        "Success rate (%)",
    )
    return Table(header, rows, frozenset({1, 2, 3, 4, 5, 6}), footer)


def statistics_items(report: SessionReport) -> list[tuple[str, str]]:
    results = report.results
    correct = f" ({results.n_correct} of {results.n_answered})" if results.n_answered else ""
    interrupted = sum(row.interrupted for row in report.table)
    return [
        ("Answered (scored)", str(results.n_answered)),
        ("Unanswered", str(results.n_unanswered)),
        ("Interrupted", f"{interrupted} (not scored)"),
        ("Accuracy", percent(results.accuracy) + correct),
        ("Chance", percent(results.chance) + f" (1 of {len(results.labels)} worlds)"),
        ("p value", p_value(results.p_value)),
        ("Cohen's kappa", kappa(results.kappa)),
    ]


def _notes(report: SessionReport, trial: Trial, day: date | None) -> str:
    """What else happened in a trial: a repeat, a corrected answer, safety events."""
    notes = []
    if trial.requeued_from is not None:
        notes.append(f"presents trial {trial.requeued_from + 1}'s world again")
    if trial.corrected:
        at = f" at {clock(trial.corrected_at, day)}" if trial.corrected_at is not None else ""
        notes.append(f"answer corrected from {report.name(trial.first_guess)}{at}")
    if trial.events:
        notes.append("events: " + "; ".join(trial.events))
    return ". ".join(note[0].upper() + note[1:] for note in notes)


def trial_table(report: SessionReport) -> Table:
    """The trials in presentation order. Exposure and notes (repeats, corrections, safety
    events) are columns only when some trial has them: older sessions did not record them."""
    day = session_day(report)
    trials = report.trials
    header = ["Trial", "Status", "World", "Intensity (%)", "Answer", "Correct", "Started", "Ended"]
    numeric = {0, 3}
    exposure = any(t.exposure_s is not None for t in trials)
    notes = [_notes(report, t, day) for t in trials]
    if exposure:
        numeric.add(len(header))
        header.append("Exposure (s)")
    if any(notes):
        header.append("Notes")
    rows = []
    for t, note in zip(trials, notes, strict=True):
        correct = DASH if t.correct is None else yes_no(t.correct)
        row = [
            str(t.n + 1),  # numbered from 1, as the console shows them
            TRIAL_STATUS.get(t.status, t.status),
            report.name(t.world),
            percent(t.intensity, unit=False),
            report.name(t.guess) or DASH,
            correct,
            clock(t.started_at, day),
            clock(t.ended_at, day),
        ]
        if exposure:
            row.append(DASH if t.exposure_s is None else f"{t.exposure_s:.1f}")
        if any(notes):
            row.append(note)
        rows.append(tuple(row))
    muted = frozenset(i for i, t in enumerate(trials) if not t.scored)
    return Table(tuple(header), tuple(rows), frozenset(numeric), muted=muted)


def safety_counts(report: SessionReport) -> str:
    safety = report.safety
    if safety.start is None:
        return "No trial was presented, so the session has no span to report on."
    if not safety.total:
        return "No safety event between the first trial's start and the session's end."
    kinds = ", ".join(f"{count} {kind}" for kind, count in safety.by_kind)
    events = "1 safety event" if safety.total == 1 else f"{safety.total} safety events"
    return f"{events} between the first trial's start and the session's end: {kinds}."


def safety_table(report: SessionReport) -> Table:
    day = session_day(report)
    rows = []
    for entry in report.safety.entries:
        at = clock(entry.first_at, day)
        if entry.count > 1:
            at += f" to {clock(entry.last_at, day)}"
        rows.append(
            (
                at,
                entry.kind,
                entry.joint or DASH,
                f"{entry.from_state} → {entry.to_state}",
                entry.cause,
                f"×{entry.count}" if entry.count > 1 else "",
            )
        )
    header = ("Time (UTC)", "Kind", "Joint", "State", "Cause", "Repeats")
    return Table(header, tuple(rows), frozenset({5}))


def dose_items(report: SessionReport) -> list[tuple[str, str]] | None:
    """Walking time, strides and distance in the session's span; None when not recorded."""
    dose = report.dose
    if dose is None:
        return None
    return [
        ("Walking time", duration(dose.walking_time_s)),
        ("Strides", str(dose.strides)),
        ("Distance", distance(dose.distance_m)),
    ]


def dose_note(report: SessionReport) -> str | None:
    if report.dose is not None and report.dose.partial:
        return "Partial: a restart of the rig during the session lost part of the count."
    return None


STATISTICS_NOTE = (
    "p: exact one-sided binomial test of the accuracy against guessing at chance. Cohen's "
    "kappa: agreement between the world presented and the answer beyond chance (1: every "
    "answer right; 0: no better than chance)."
)


def subtitle(report: SessionReport) -> str:
    return f"Blinded perception session #{report.session_id} · subject {report.subject_code}"


def generated(report: SessionReport) -> str:
    return f"Generated {when(report.generated_at)}"
