"""Blinded perception sessions: schedule, trials, guesses and their scoring (Table III).

Trial labels and the schedule's seed (from which the schedule can be re-derived) are
shown only once the reveal policy allows, through :mod:`app.server.redaction`.
"""

import secrets
from datetime import datetime
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Path, Query, status
from pydantic import BaseModel, BeforeValidator, Field

from app.server.api.schemas import (
    ID_MAX,
    BodyId,
    CheckedInteger,
    CheckedNumber,
    Model,
    RecordId,
    Text,
    decimal_digits,
    errors,
    intensity_value,
)
from app.server.deps import RedactorDep, RuntimeDep, StoreDep
from app.server.persistence import BlindSessionRecord, ConflictError, NotFoundError, Store
from app.server.persistence.models import RIG_ID_MAX_LEN
from app.server.persistence.records import SEED_BITS, SEED_MAX, SESSION_FINISHED
from app.server.persistence.validation import RIG_ID_CHARS
from app.server.redaction import Redactor
from app.server.runtime import Runtime
from exo_core.errors import ParameterError
from exo_core.model.environments import PRESET_ORDER
from exo_core.rig.feasibility import AUTO, choose_intensity
from exo_core.study.blind import DEFAULT_WORLDS, MAX_WORLDS, score

router = APIRouter(tags=["blind"])

TrialN = Annotated[
    int,
    Path(ge=0, le=ID_MAX, description="trial number, from 0"),
    BeforeValidator(decimal_digits),
]


def _seed(value: Any) -> int | None:
    """A seed as a number or as decimal text (so no digit is lost on its way)."""
    if value is None:
        return None
    if isinstance(value, str) and value.isascii() and value.isdigit():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= SEED_MAX:
        raise ValueError(
            f"must be a whole number from 0 to 2**128 - 1, or its decimal digits as a "
            f"string, got {str(value)[:60]!r}"
        )
    return value


def _intensities(value: Any) -> Any:
    """ "auto", or a map slug -> intensity, each checked as one intensity is."""
    if isinstance(value, dict):
        checked = {}
        for slug, item in value.items():
            try:
                checked[slug] = intensity_value(item)
            except ValueError as error:
                raise ValueError(f"{str(slug)[:40]!r}: {error}") from None
        return checked
    if intensity_value(value) != "auto":
        raise ValueError('must be "auto" or a map of world slug to intensity')
    return "auto"


class BlindSessionIn(Model):
    subject_id: BodyId
    environments: list[Text] = Field(
        list(DEFAULT_WORLDS),
        max_length=MAX_WORLDS,
        description=f"world slugs offered (2 to {MAX_WORLDS}, distinct)",
    )
    repeats: CheckedInteger = Field(1, description="blocks of permuted worlds, 1 to 50")
    seed: Annotated[int | str | None, BeforeValidator(_seed)] = Field(
        None,
        description="schedule seed, only with reproducible: true: a whole number from 0 to "
        "2**128 - 1, as a JSON number or as a string of decimal digits (beyond 2**53, where "
        "JavaScript's numbers lose digits, send the string; a revealed seed is one); "
        "default: 128 bits drawn from the operating system's secure random source",
    )
    operator_blind: bool = Field(
        False,
        description="withhold every torque and angle from the operator's channels (state, "
        "telemetry, viewer, recordings) for the whole session; the subject display keeps "
        "the ankle target and position",
    )
    reproducible: bool = Field(
        False,
        description="the caller chooses the seed, so the order can be known in advance: "
        "the session is marked not blind, in its record and in the results",
    )
    reveal: Literal["at_end", "after_each"] = "at_end"
    trial_duration_s: CheckedNumber = Field(30.0, description="presentation per trial, 1 to 600 s")
    min_exposure_s: CheckedNumber | None = Field(
        None,
        description="answers unlock this long into a presentation (an answer then ends it): "
        "from 1.5 s (the world's blend) to trial_duration_s; null (default): only when the "
        "presentation ends",
    )
    guesser: Literal["human", "virtual"] = "human"
    intensities: Annotated[str | dict[str, float | str], BeforeValidator(_intensities)] = Field(
        "auto",
        description='each offered world\'s intensity, 0 to its a_max: "auto" for all (each '
        'world at min(1, a_max)), or a map slug -> number or "auto" (a world left out is '
        "auto); fixed now, at the current speed and support, which stay locked while the "
        "session runs",
    )


class TrialOut(BaseModel):
    session_id: int
    n: int
    status: str
    world: str | None = Field(description="the true world; null until revealed")
    intensity: float | None = Field(
        description="the world's intensity as rendered; null until revealed"
    )
    guess: str | None
    correct: bool | None = Field(description="null until the world is revealed")
    started_at: datetime | None
    ended_at: datetime | None
    guessed_at: datetime | None
    block: int = Field(description="the block (repeat) it belongs to; presented by block, then n")
    requeued_from: int | None = Field(
        description="the interrupted trial whose world this one presents again"
    )
    exposure_s: float | None = Field(
        description="how long the world was really presented, s (null until it ends; an "
        "interruption by a restart leaves it unknown)"
    )
    events: list[str] | None = Field(
        description="safety events during the presentation; null until the world is revealed"
    )
    first_guess: str | None = Field(description="the answer before its one correction")
    corrected_at: datetime | None
    calibration_id: int | None = Field(
        description="the subject's calibration in force when presented; null: the "
        "anthropometric estimate"
    )


class DoseOut(BaseModel):
    walking_time_s: float = Field(description="time walked with the drives active, s")
    strides: int
    distance_m: float = Field(description="belt speed times time walked, m")
    partial: bool = Field(description="a restart during the session lost part of the count")


class BlindSessionOut(BaseModel):
    id: int
    subject_id: int
    rig_id: str = Field(
        description="the rig that runs it: only that rig's console can change it; the "
        "others list it read-only (GET /api/health gives this console's rig_id)"
    )
    worlds: list[str] = Field(description="the choices offered, in the order given")
    repeats: int
    seed: str | None = Field(
        description="null until the session ends (it gives the order); decimal digits, "
        "since a drawn seed has 128 bits"
    )
    reproducible: bool = Field(description="the seed was chosen by the caller: not blind")
    operator_blind: bool = Field(description="torques and angles withheld while it runs")
    intensities: dict[str, float] | None = Field(
        description="each offered world's intensity, fixed at creation; null while a blinded "
        "trial is on (like the worlds' parameters) and for sessions made before intensities"
    )
    walking_speed_m_s: float | None = Field(description="the speed the intensities are for")
    body_weight_support: float | None = Field(description="the support they are for")
    reveal: str
    trial_duration_s: float
    min_exposure_s: float | None = Field(
        description="answers unlock this long into a presentation; null: when it ends"
    )
    guesser: str
    status: str
    created_at: datetime
    finished_at: datetime | None
    dose: DoseOut | None = Field(description="what the subject walked during it, once finished")
    calibration_id: int | None = Field(
        description="the subject's calibration the controller used; null: anthropometric"
    )
    trials: list[TrialOut]


class GuessIn(Model):
    environment: Text = Field(description="the world the subject names (one offered)")


class ConfusionOut(BaseModel):
    labels: list[str]
    matrix: list[list[int]] = Field(description="rows: true world; columns: the guess")


class ResultsOut(BaseModel):
    session_ids: list[int]
    reproducible_sessions: list[int] = Field(
        description="sessions whose seed the caller chose: not blind (empty for a blind study)"
    )
    labels: list[str]
    n_trials: int = Field(description="answered trials, which the statistics are over")
    n_unanswered: int
    confusion: ConfusionOut
    success_rate: dict[str, float | None]
    accuracy: float | None
    chance: float
    p_value: float = Field(description="exact one-sided binomial test against chance")
    kappa: float | None = Field(description="Cohen's kappa")
    intensities: dict[str, list[float]] = Field(
        description="per world, the intensities its scored trials were rendered at"
    )


def session_out(session: BlindSessionRecord, redactor: Redactor) -> BlindSessionOut:
    finished = session.status in SESSION_FINISHED
    return BlindSessionOut(
        id=session.id,
        subject_id=session.subject_id,
        rig_id=session.rig_id,
        worlds=list(session.worlds),
        repeats=session.repeats,
        seed=str(session.seed) if finished else None,
        reproducible=session.reproducible,
        operator_blind=session.operator_blind,
        intensities=None
        if redactor.blinded or not session.intensities
        else dict(session.intensities),
        walking_speed_m_s=session.walking_speed_m_s,
        body_weight_support=session.body_weight_support,
        reveal=session.reveal,
        trial_duration_s=session.trial_duration_s,
        min_exposure_s=session.min_exposure_s,
        guesser=session.guesser,
        status=session.status,
        created_at=session.created_at,
        finished_at=session.finished_at,
        dose=None if session.dose is None else DoseOut(**session.dose),
        calibration_id=session.calibration_id,
        trials=[trial_out(session, trial.n, redactor) for trial in session.trials],
    )


def trial_out(session: BlindSessionRecord, n: int, redactor: Redactor) -> TrialOut:
    return TrialOut(session_id=session.id, **redactor.trial(session, session.trials[n]))


def blind_results_of(store: Store, sessions: list[BlindSessionRecord]) -> ResultsOut:
    ids = sorted(s.id for s in sessions)
    offered = {slug for s in sessions for slug in s.worlds}
    # Presets in the paper's order, then custom worlds alphabetically: a stable layout
    # for comparing tables across subjects.
    labels = [slug for slug in PRESET_ORDER if slug in offered]
    labels += sorted(offered - set(PRESET_ORDER))
    if len(labels) < 2:
        labels = list(DEFAULT_WORLDS)
    # Each trial with the number of worlds its own session offered: pooled sessions that
    # offered 8, 3 and 2 worlds have three chance levels, not 1/8.
    scored = store.session_trials_for_scoring(ids) if ids else []
    trials = [(world, guess) for world, guess, _ in scored]
    choices = [offered for _, _, offered in scored]
    reproducible = sorted(s.id for s in sessions if s.reproducible)
    rendered: dict[str, set[float]] = {}
    for s in sessions:
        for t in s.trials:
            if t.intensity is not None and t.guess is not None:
                rendered.setdefault(t.world, set()).add(t.intensity)
    return ResultsOut(
        session_ids=ids,
        reproducible_sessions=reproducible,
        intensities={slug: sorted(rendered[slug]) for slug in labels if slug in rendered},
        **score(trials, labels, choices).to_dict(),
    )


def _fixed_intensities(body: BlindSessionIn, runtime: Runtime) -> dict[str, float]:
    """Each offered world's intensity, "auto" evaluated now at the current settings."""
    requested = body.intensities
    if isinstance(requested, dict):
        stray = [slug for slug in requested if slug not in body.environments]
        if stray:
            raise ParameterError(
                "intensities", f"names worlds not offered: {stray[:5]}; offered are "
                f"{body.environments}"
            )  # fmt: skip
    fixed = {}
    for slug in dict.fromkeys(body.environments):
        wanted = requested.get(slug, AUTO) if isinstance(requested, dict) else AUTO
        try:
            world = runtime.resolve_world(slug)
        except NotFoundError:
            continue  # the store refuses the session, naming every unknown world
        feasibility = runtime.feasibility(world)
        try:
            fixed[slug] = choose_intensity(wanted, feasibility)
        except ParameterError as error:
            raise ParameterError(f"intensities.{slug}", error.reason) from None
    return fixed


@router.post(
    "/api/blind-sessions",
    response_model=BlindSessionOut,
    status_code=status.HTTP_201_CREATED,
    responses=errors(409, 422),
)
def create_session(body: BlindSessionIn, runtime: RuntimeDep):
    """A pending session for the subject, which is put on the rig with its latest
    calibration (so the session records it, and its worlds' intensities are fixed for its
    leg). 409 if another subject is on the rig and walking, or while a calibration runs."""
    store, redactor = runtime.store, runtime.redactor
    if body.seed is not None and not body.reproducible:
        raise ParameterError(
            "seed",
            "a chosen seed lets anyone who knows it derive the hidden order; omit it (the "
            "server draws 128 bits) or send reproducible: true (the session is then marked "
            "not blind)",
        )
    if body.reproducible and body.seed is None:
        raise ParameterError("seed", "a reproducible session needs the seed it reproduces")
    seed = secrets.randbits(SEED_BITS) if body.seed is None else int(body.seed)
    # The subject's own leg and calibration on the rig before its intensities are fixed:
    # what the actuators can render depends on the leg (409 while another subject walks).
    on_rig = runtime.load_subject(body.subject_id) if store.get_subject(body.subject_id) else None
    intensities = _fixed_intensities(body, runtime)
    settings = runtime.settings()
    session = store.create_blind_session(
        body.subject_id,
        body.environments,
        body.repeats,
        seed,
        body.reveal,
        body.trial_duration_s,
        body.guesser,
        reproducible=body.reproducible,
        operator_blind=body.operator_blind,
        intensities=intensities,
        walking_speed_m_s=settings["walking_speed_m_s"],
        body_weight_support=settings["body_weight_support"],
        min_exposure_s=body.min_exposure_s,
        calibration_id=None if on_rig is None else on_rig.calibration_id,
    )
    if body.guesser == "virtual":
        runtime.blind.prepare_virtual_subject()
    return session_out(session, redactor)


@router.get("/api/blind-sessions", response_model=list[BlindSessionOut], responses=errors(422))
def list_sessions(
    store: StoreDep,
    redactor: RedactorDep,
    subject_id: Annotated[int | None, Query(ge=0, le=ID_MAX)] = None,
    rig_id: Annotated[
        str | None,
        Query(min_length=1, max_length=RIG_ID_MAX_LEN, pattern=rf"^[{RIG_ID_CHARS}]+$"),
    ] = None,
) -> list[BlindSessionOut]:
    """Every rig's sessions on this database (newest first), or one subject's or rig's."""
    sessions = store.list_blind_sessions(subject_id, rig_id=rig_id)
    return [session_out(s, redactor) for s in sessions]


@router.get(
    "/api/blind-sessions/{session_id}", response_model=BlindSessionOut, responses=errors(404)
)
def get_session(session_id: RecordId, store: StoreDep, redactor: RedactorDep):
    session = store.get_blind_session(session_id)
    if session is None:
        raise NotFoundError(f"no blind session has id {session_id}")
    return session_out(session, redactor)


@router.post(
    "/api/blind-sessions/{session_id}/next",
    response_model=TrialOut,
    responses=errors(404, 409, 503),
)
def next_trial(session_id: RecordId, runtime: RuntimeDep) -> TrialOut:
    """Start the next trial: its world blends in, hidden; it runs ``trial_duration_s``."""
    session, trial = runtime.blind.next_trial(session_id)
    return trial_out(session, trial.n, runtime.redactor)


@router.post(
    "/api/blind-sessions/{session_id}/trials/{n}/guess",
    response_model=TrialOut,
    responses=errors(404, 409, 422),
)
def guess(session_id: RecordId, n: TrialN, body: GuessIn, runtime: RuntimeDep) -> TrialOut:
    """Record the subject's answer; it is committed when this returns 200."""
    session, trial = runtime.blind.guess(session_id, n, body.environment)
    return trial_out(session, trial.n, runtime.redactor)


@router.post(
    "/api/blind-sessions/{session_id}/trials/{n}/correction",
    response_model=TrialOut,
    responses=errors(404, 409, 422),
)
def correct(session_id: RecordId, n: TrialN, body: GuessIn, runtime: RuntimeDep) -> TrialOut:
    """Correct the latest answer, once, before the next trial (sessions revealing at their
    end only); the first answer is kept as ``first_guess``."""
    session, trial = runtime.blind.correct(session_id, n, body.environment)
    return trial_out(session, trial.n, runtime.redactor)


@router.post(
    "/api/blind-sessions/{session_id}/abort",
    response_model=BlindSessionOut,
    responses=errors(404, 409),
)
def abort(session_id: RecordId, runtime: RuntimeDep) -> BlindSessionOut:
    return session_out(runtime.blind.abort(session_id), runtime.redactor)


@router.get(
    "/api/blind-sessions/{session_id}/results",
    response_model=ResultsOut,
    responses=errors(404, 409),
)
def session_results(session_id: RecordId, store: StoreDep) -> ResultsOut:
    return blind_results_of(store, [finished_session(store, session_id, "results are given")])


def finished_session(store: Store, session_id: int, what: str, why: str = "") -> BlindSessionRecord:
    """The session if it has ended (404 unknown, 409 still open): its results, reports
    and exports name the worlds, so none is given while one could still be hidden."""
    session = store.get_blind_session(session_id)
    if session is None:
        raise NotFoundError(f"no blind session has id {session_id}")
    if session.status not in SESSION_FINISHED:
        raise ConflictError(
            f"session {session_id} is {session.status}; {what} once it is complete (or "
            f"aborted){why}"
        )
    return session


@router.get("/api/blind-results", response_model=ResultsOut, responses=errors(404, 422))
def blind_results(
    store: StoreDep, subject_id: Annotated[int | None, Query(ge=0, le=ID_MAX)] = None
) -> ResultsOut:
    """Scores over every finished session (or one subject's): the paper's Table III."""
    if subject_id is not None and store.get_subject(subject_id) is None:
        raise NotFoundError(f"no subject has id {subject_id}")
    sessions = [s for s in store.list_blind_sessions(subject_id) if s.status in SESSION_FINISHED]
    return blind_results_of(store, sessions)
