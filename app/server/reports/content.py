"""What a session report holds, gathered from the store into plain dataclasses.

Everything here is in SI units and UTC datetimes, unformatted: :mod:`.text` writes it for
people, :mod:`.csv` for spreadsheets. The scores are not recomputed: the caller passes
what the results route answers (``ResultsOut``'s fields), so a report can never disagree
with ``GET /api/blind-sessions/{id}/results``.
"""

from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from typing import Any

from app.server.persistence import BlindSessionRecord, Store, TrialRecord
from app.server.persistence.records import TRIAL_GUESSED, TRIAL_INTERRUPTED, TRIAL_PENDING
from exo_core.model.environments import PRESETS


@dataclass(frozen=True, slots=True)
class Dose:
    """What the subject walked during the session's span (first trial's start to its end).

    The runtime's dose counter fills it; a report without one says "not recorded".
    """

    walking_time_s: float
    strides: int
    distance_m: float
    partial: bool = False  # a restart during the session lost part of the count

    @classmethod
    def of(cls, stored: Mapping[str, Any] | None) -> "Dose | None":
        """From a session record's ``dose`` (a mapping, or None when nothing counted)."""
        if stored is None:
            return None
        return cls(
            walking_time_s=float(stored["walking_time_s"]),
            strides=int(stored["strides"]),
            distance_m=float(stored["distance_m"]),
            partial=bool(stored.get("partial", False)),
        )


@dataclass(frozen=True, slots=True)
class Trial:
    """One row of the trial table; the fields after ``guessed_at`` are None (or empty)
    for trials stored before the trial records had them."""

    n: int
    status: str
    world: str
    intensity: float | None
    guess: str | None
    started_at: datetime | None
    ended_at: datetime | None
    guessed_at: datetime | None
    exposure_s: float | None = None
    events: tuple[str, ...] = ()
    first_guess: str | None = None
    corrected_at: datetime | None = None
    block: int | None = None
    requeued_from: int | None = None

    @property
    def scored(self) -> bool:
        """Whether the trial counts in the statistics (it was answered)."""
        return self.status == TRIAL_GUESSED and self.guess is not None

    @property
    def correct(self) -> bool | None:
        return self.guess == self.world if self.scored else None

    @property
    def corrected(self) -> bool:
        """Whether the subject changed their first answer."""
        return self.first_guess is not None and self.first_guess != self.guess


def trial_of(record: TrialRecord) -> Trial:
    """A :class:`Trial` from a store's trial record."""
    return Trial(
        n=record.n,
        status=record.status,
        world=record.world,
        intensity=record.intensity,
        guess=record.guess,
        started_at=record.started_at,
        ended_at=record.ended_at,
        guessed_at=record.guessed_at,
        exposure_s=record.exposure_s,
        events=record.events,
        first_guess=record.first_guess,
        corrected_at=record.corrected_at,
        block=record.block,
        requeued_from=record.requeued_from,
    )


@dataclass(frozen=True, slots=True)
class Results:
    """The scores of one session or a pool of them, as the results routes give them."""

    session_ids: tuple[int, ...]
    reproducible_sessions: tuple[int, ...]
    labels: tuple[str, ...]
    n_answered: int
    n_unanswered: int
    confusion: tuple[tuple[int, ...], ...]  # rows: true world; columns: the answer
    success_rate: Mapping[str, float | None]
    accuracy: float | None
    chance: float
    p_value: float
    kappa: float | None
    intensities: Mapping[str, tuple[float, ...]]

    @classmethod
    def of(cls, data: Mapping[str, Any]) -> "Results":
        """From ``ResultsOut.model_dump()`` (or the JSON of the results route)."""
        return cls(
            session_ids=tuple(data["session_ids"]),
            reproducible_sessions=tuple(data["reproducible_sessions"]),
            labels=tuple(data["labels"]),
            n_answered=data["n_trials"],
            n_unanswered=data["n_unanswered"],
            confusion=tuple(tuple(row) for row in data["confusion"]["matrix"]),
            success_rate=dict(data["success_rate"]),
            accuracy=data["accuracy"],
            chance=data["chance"],
            p_value=data["p_value"],
            kappa=data["kappa"],
            intensities={k: tuple(v) for k, v in data["intensities"].items()},
        )

    @property
    def n_correct(self) -> int:
        return sum(self.confusion[i][i] for i in range(len(self.labels)))


@dataclass(frozen=True, slots=True)
class WorldRow:
    """One row of Table III: a world's presentations and how often it was named."""

    slug: str
    name: str
    intensities: tuple[float, ...]  # as rendered in its trials (0 to 1)
    presented: int  # trials started, interrupted ones included
    interrupted: int  # presented in part, not scored (the world was queued again)
    answered: int
    correct: int
    success_rate: float | None  # correct / answered; None when none was answered
    answers: tuple[int, ...]  # the confusion row: answers per label

    @property
    def unanswered(self) -> int:
        """Presented in full but never answered (scored as unanswered)."""
        return max(0, self.presented - self.interrupted - self.answered)


def world_names(store: Store, slugs: Iterable[str]) -> dict[str, str]:
    """Each slug's display name: the preset's, the custom world's, else the slug (a
    deleted custom world keeps its slug in old sessions but its name is gone)."""
    names = {}
    for slug in slugs:
        if slug in PRESETS:
            names[slug] = PRESETS[slug].name
        else:
            world = store.get_world(slug)
            names[slug] = slug if world is None else world.name
    return names


def table_iii(
    results: Results, sessions: Sequence[BlindSessionRecord], names: Mapping[str, str]
) -> tuple[WorldRow, ...]:
    """Table III's rows, one per label of ``results``, counting the ``sessions``' trials."""
    presented = Counter(t.world for s in sessions for t in s.trials if t.status != TRIAL_PENDING)
    interrupted = Counter(
        t.world for s in sessions for t in s.trials if t.status == TRIAL_INTERRUPTED
    )
    fixed: dict[str, set[float]] = {}
    for s in sessions:
        for slug, value in s.intensities.items():
            fixed.setdefault(slug, set()).add(value)
    rows = []
    for i, slug in enumerate(results.labels):
        answers = results.confusion[i]
        # The intensities scored, else (a world never answered) the ones it was set to.
        intensities = results.intensities.get(slug) or tuple(sorted(fixed.get(slug, ())))
        rows.append(
            WorldRow(
                slug=slug,
                name=names.get(slug, slug),
                intensities=tuple(intensities),
                presented=presented[slug],
                interrupted=interrupted[slug],
                answered=sum(answers),
                correct=answers[i],
                success_rate=results.success_rate.get(slug),
                answers=tuple(answers),
            )
        )
    return tuple(rows)


@dataclass(frozen=True, slots=True)
class SafetyEntry:
    """A safety event, or a run of identical ones in a row (``count`` of them)."""

    first_at: datetime
    last_at: datetime
    kind: str
    joint: str | None
    from_state: str
    to_state: str
    cause: str
    count: int


@dataclass(frozen=True, slots=True)
class SafetySummary:
    """The safety log between ``start`` and ``end`` (None: no trial was presented)."""

    start: datetime | None
    end: datetime | None
    total: int
    by_kind: tuple[tuple[str, int], ...]  # most frequent first
    entries: tuple[SafetyEntry, ...]
    # The log listed reached back less far than the span: older events may be missing.
    incomplete: bool


def _utc(moment: datetime) -> datetime:
    return moment if moment.tzinfo is not None else moment.replace(tzinfo=UTC)


def _what(entry: SafetyEntry) -> tuple:
    return (entry.kind, entry.joint, entry.from_state, entry.to_state, entry.cause)


def safety_summary(
    events: Iterable[Any],
    start: datetime | None,
    end: datetime | None,
    *,
    log_limit_reached: bool = False,
) -> SafetySummary:
    """Summarise the events (``SafetyEventRecord``-like, any order) whose ``wall_time``
    falls in ``[start, end]``; ``log_limit_reached`` says ``events`` is only the latest
    part of the log."""
    listed = sorted(events, key=lambda e: (_utc(e.wall_time), e.id))
    if start is None or end is None:
        return SafetySummary(start, end, 0, (), (), incomplete=False)
    start, end = _utc(start), _utc(end)
    incomplete = log_limit_reached and bool(listed) and _utc(listed[0].wall_time) > start
    inside = [e for e in listed if start <= _utc(e.wall_time) <= end]
    entries: list[SafetyEntry] = []
    for event in inside:
        at = _utc(event.wall_time)
        what = (event.kind, event.joint, event.from_state, event.to_state, event.cause)
        if entries and _what(entries[-1]) == what:
            entries[-1] = replace(entries[-1], last_at=at, count=entries[-1].count + 1)
        else:
            entries.append(SafetyEntry(at, at, *what, count=1))
    kinds = Counter(e.kind for e in inside)
    by_kind = tuple(sorted(kinds.items(), key=lambda item: (-item[1], item[0])))
    return SafetySummary(start, end, len(inside), by_kind, tuple(entries), incomplete)


@dataclass(frozen=True, slots=True)
class SessionReport:
    """Everything one session's report shows (a finished session: nothing is hidden)."""

    generated_at: datetime
    session_id: int
    subject_id: int
    subject_code: str
    status: str
    guesser: str
    created_at: datetime
    started_at: datetime | None  # the first trial's start
    finished_at: datetime | None
    worlds: tuple[str, ...]  # offered, in the order given
    names: Mapping[str, str]
    repeats: int
    reveal: str
    trial_duration_s: float
    min_exposure_s: float | None  # answers unlock this long in; None: when it ends
    intensities: Mapping[str, float]  # fixed at creation; empty for old sessions (all 1)
    walking_speed_m_s: float | None
    body_weight_support: float | None
    operator_blind: bool
    reproducible: bool
    seed: int
    trials: tuple[Trial, ...]  # in presentation order: by block, then n
    table: tuple[WorldRow, ...]
    results: Results
    safety: SafetySummary
    dose: Dose | None

    @property
    def labels(self) -> tuple[str, ...]:
        return self.results.labels

    def name(self, slug: str | None) -> str:
        return "" if slug is None else self.names.get(slug, slug)


def gather(
    store: Store,
    session: BlindSessionRecord,
    results: Results | Mapping[str, Any],
    safety_events: Iterable[Any],
    *,
    dose: Dose | None = None,
    log_limit_reached: bool = False,
    now: datetime | None = None,
) -> SessionReport:
    """The report of ``session`` (finished; the caller checks).

    ``results`` is what the results route answers for the session; ``safety_events``
    the safety log (the summary keeps those inside the session's span); ``dose`` what
    the subject walked in that span (default: what the session stored, if anything).
    """
    if not isinstance(results, Results):
        results = Results.of(results)
    if dose is None:
        dose = Dose.of(session.dose)
    subject = store.get_subject(session.subject_id)
    # A requeued trial has a later n but is presented at the end of its own block.
    trials = tuple(sorted((trial_of(t) for t in session.trials), key=lambda t: (t.block or 0, t.n)))
    names = world_names(store, dict.fromkeys([*session.worlds, *results.labels]))
    starts = [t.started_at for t in trials if t.started_at is not None]
    started_at = min(starts) if starts else None
    return SessionReport(
        generated_at=now or datetime.now(UTC),
        session_id=session.id,
        subject_id=session.subject_id,
        subject_code=f"#{session.subject_id}" if subject is None else subject.code,
        status=session.status,
        guesser=session.guesser,
        created_at=session.created_at,
        started_at=started_at,
        finished_at=session.finished_at,
        worlds=tuple(session.worlds),
        names=names,
        repeats=session.repeats,
        reveal=session.reveal,
        trial_duration_s=session.trial_duration_s,
        min_exposure_s=session.min_exposure_s,
        intensities=dict(session.intensities),
        walking_speed_m_s=session.walking_speed_m_s,
        body_weight_support=session.body_weight_support,
        operator_blind=session.operator_blind,
        reproducible=session.reproducible,
        seed=session.seed,
        trials=trials,
        table=table_iii(results, [session], names),
        results=results,
        safety=safety_summary(
            safety_events,
            started_at,
            session.finished_at,
            log_limit_reached=log_limit_reached,
        ),
        dose=dose,
    )
