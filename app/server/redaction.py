"""The blinding boundary: what may leave the server while a blinded trial is on.

Everything that depends on which world is rendered leaves through this module: the
snapshot (``GET /api/state``, every telemetry frame), the session view, the world
catalogue, trial labels, safety causes and every log line of the server's loggers.

Rule, during a blinded trial (one running or awaiting its guess, and for ``reveal:
at_end`` the whole session until it ends):

- the rendered world's name and slug are withheld (``environment: null``), and so are its
  intensity (fixed per world when the session was made, so it would name the world) and
  the blend factor, which would tell whether the world changed;
- the per-component torques (gravity, buoyancy, drag) are withheld; only totals remain;
- so is ``render_limited``: at the default speed only peanut butter's drag reaches the
  actuators' soft limit, so the flag alone would name it;
- no world's parameters (g, rho, mu, Re, C_D) are served, not even the catalogue's, since
  matching totals against them would identify the world;
- world slugs and names appear only as the full list of choices the subject answers from
  (the catalogue, a session's offered worlds), which is the same for every trial and so
  says nothing about the current one;
- free text (safety causes, log lines) has the offered worlds' names, slugs and parameter
  values replaced by ``[blinded]``.

Why explicit views rather than one scrubber over every JSON body: a scrubber cannot tell
the list of choices (needed to answer) from the answer itself; the views can.
"""

import logging
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from app.server.persistence import BlindSessionRecord, TrialRecord
from app.server.persistence.records import SESSION_FINISHED, TRIAL_GUESSED
from exo_core.model.environments import Environment

BLINDED = "[blinded]"
ACCESS_LOGGER = "uvicorn.access"
# Snapshot keys withheld while blinded: the world's identity, its parts of the torque,
# and whether rendering it reached the soft limit (which only the thickest world does).
SNAPSHOT_WITHHELD = (
    "environment",
    "intensity",
    "blend",
    "gravity",
    "buoyancy",
    "drag",
    "air",
    "grf",
    "render_limited",
)
# Withheld as well for the whole of an operator-blind session: every torque and angle
# (the ankle positions too, which give the angles back). Pairs stay pairs of None.
OPERATOR_WITHHELD_PAIRS = (
    "theta",
    "omega",
    "tau_int",
    "tau_ref",
    "tau_motor",
    "tau_muscle",
    "ankle_target_m",
    "ankle_actual_m",
)
OPERATOR_WITHHELD = (*OPERATOR_WITHHELD_PAIRS, "grf_n")
# What the subject's display needs, and all it is sent (see Redactor.subject_view).
SUBJECT_VIEW = ("t_s", "walking", "gait_phase", "ankle_target_m", "ankle_actual_m")
# A number rounded to fewer digits than this is too common ("1", "5.0") to scrub from text.
_MIN_ROUNDED_DIGITS = 3
_NUMBER = re.compile(r"(?<![\w.])[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?(?![\w.])")


@dataclass(frozen=True, slots=True)
class BlindScope:
    """A blinded period: the session, the trial on (or None between trials), the choices."""

    session_id: int
    trial_n: int | None
    worlds: tuple[Environment, ...]
    operator_blind: bool = False  # torques and angles withheld too, all session long


def finite(value: Any) -> Any:
    """``value`` with every NaN or infinity replaced by None, lists for tuples.

    JSON has no NaN: a faulty load cell's reading would otherwise make the response
    unserialisable (a 500) exactly when the operator most needs to see the state.
    """
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {key: finite(item) for key, item in value.items()}
    if isinstance(value, Sequence) and not isinstance(value, str):
        return [finite(item) for item in value]
    return value


def trial_label_visible(session: BlindSessionRecord, trial: TrialRecord) -> bool:
    """Whether the true world of ``trial`` may be shown, by the session's reveal policy.

    Everything shows once the session is complete or aborted; with ``after_each`` a
    trial's world shows as soon as it has its guess. An interrupted trial's world stays
    hidden until the end, since the next trials' worlds would otherwise be narrowed down.
    """
    if session.status in SESSION_FINISHED:
        return True
    return session.reveal == "after_each" and trial.status == TRIAL_GUESSED


def _words(env: Environment) -> list[str]:
    return [env.slug, env.name, env.slug.replace("_", " ")]


def _parameters(env: Environment) -> list[float]:
    return [env.g_m_s2, env.rho_kg_m3, env.mu_pa_s, env.re, env.cd]


def _matches(token: str, value: float) -> bool:
    """True if ``token`` is ``value`` written exactly or rounded to 3+ significant digits."""
    try:
        number = float(token)
    except ValueError:
        return False
    if not math.isfinite(number):
        return False
    if math.isclose(number, value, rel_tol=1e-9):
        return True
    mantissa = token.lstrip("+-").split("e")[0].split("E")[0].replace(".", "").lstrip("0")
    digits = len(mantissa)
    if digits < _MIN_ROUNDED_DIGITS or value == 0.0:
        return False
    return float(f"{value:.{digits - 1}e}") == float(f"{number:.{digits - 1}e}")


class Redactor:
    """Holds the current blinded period (if any) and builds every world-dependent view.

    The runtime sets the scope; request threads, the telemetry task and log handlers read
    it. The scope is one immutable object swapped by assignment, so readers never see a
    half-updated state and need no lock.
    """

    def __init__(self) -> None:
        self._scope: BlindScope | None = None
        self._word_pattern: re.Pattern[str] | None = None
        self._numbers: tuple[float, ...] = ()

    @property
    def scope(self) -> BlindScope | None:
        """The blinded period in force, or None."""
        return self._scope

    @property
    def blinded(self) -> bool:
        """True while a blinded trial (or an at_end session between trials) is on."""
        return self._scope is not None

    def set_scope(self, scope: BlindScope | None) -> None:
        """Enter, change or (None) leave the blinded period."""
        if scope is None:
            self._scope = None
            return
        words = sorted({w for env in scope.worlds for w in _words(env)}, key=len, reverse=True)
        # Patterns and numbers first, scope last: a reader that sees the scope sees them too.
        self._word_pattern = re.compile("|".join(re.escape(w) for w in words), re.IGNORECASE)
        self._numbers = tuple(v for env in scope.worlds for v in _parameters(env))
        self._scope = scope

    def text(self, message: str | None) -> str | None:
        """``message`` with the offered worlds' names, slugs and parameters blinded."""
        if message is None or self._scope is None:
            return message
        words, numbers = self._word_pattern, self._numbers
        if words is not None:
            message = words.sub(BLINDED, message)

        def number(match: re.Match[str]) -> str:
            token = match.group(0)
            return BLINDED if any(_matches(token, v) for v in numbers) else token

        return _NUMBER.sub(number, message)

    def snapshot(self, snap: Any) -> dict[str, Any]:
        """A snapshot (``exo_core.rig.rig.Snapshot``) as a JSON-ready dict, redacted if blinded."""
        data = finite(snap.to_dict())
        # The rig names states like the enum ("ACTIVE"); the API uses the values ("active").
        data["safety_state"] = data["safety_state"].lower()
        scope = self._scope
        data["blinded"] = scope is not None
        data["operator_blind"] = scope is not None and scope.operator_blind
        if scope is not None:
            for key in SNAPSHOT_WITHHELD:
                data[key] = None
            data["safety_cause"] = self.text(data.get("safety_cause"))
            if scope.operator_blind:
                for key in OPERATOR_WITHHELD_PAIRS:
                    data[key] = [None, None]
                data["grf_n"] = None
        return data

    @property
    def operator_blind(self) -> bool:
        """True while an operator-blind session runs."""
        scope = self._scope
        return scope is not None and scope.operator_blind

    def subject_view(self, snap: Any) -> dict[str, Any]:
        """What the subject's display draws (the ankle's target and where it is), and
        nothing else: it is the same in every world and shown during operator-blind
        sessions too, on the subject's screen."""
        data = finite(snap.to_dict())
        view = {key: data[key] for key in SUBJECT_VIEW}
        view["safety_state"] = data["safety_state"].lower()
        return view

    def world(self, env: Environment | None) -> Environment | None:
        """The rendered world, or None while blinded."""
        return None if self._scope is not None else env

    def environment(self, env: Environment) -> dict[str, Any]:
        """A catalogue entry: slug and name always, parameters only when not blinded."""
        entry: dict[str, Any] = {"slug": env.slug, "name": env.name, "preset": env.preset}
        hidden = self._scope is not None
        for key, value in (
            ("g", env.g_m_s2),
            ("rho", env.rho_kg_m3),
            ("mu", env.mu_pa_s),
            ("re", env.re),
            ("cd", env.cd),
        ):
            entry[key] = None if hidden else value
        entry["parameters_hidden"] = hidden
        return entry

    def trial(self, session: BlindSessionRecord, trial: TrialRecord) -> dict[str, Any]:
        """A trial as shown: its true world only once the reveal policy allows."""
        visible = trial_label_visible(session, trial)
        return {
            "n": trial.n,
            "status": trial.status,
            "world": trial.world if visible else None,
            "intensity": trial.intensity if visible else None,
            "guess": trial.guess,
            "correct": (trial.guess == trial.world) if visible and trial.guess else None,
            "started_at": trial.started_at,
            "ended_at": trial.ended_at,
            "guessed_at": trial.guessed_at,
            "block": trial.block,
            "requeued_from": trial.requeued_from,
            "exposure_s": trial.exposure_s,
            # A limit's cause names torques the world produced: shown with the world.
            "events": list(trial.events) if visible else None,
            "first_guess": trial.first_guess,
            "corrected_at": trial.corrected_at,
            "calibration_id": trial.calibration_id,
        }

    def log_filter(self) -> logging.Filter:
        """A filter that blinds log records in place (attach it to each logger that logs)."""
        return _RedactingFilter(self)


TOKEN_HIDDEN = "[token]"
_TOKEN_QUERY = re.compile(r"(?<=[?&]token=)[^&#\s\"']*")


class TokenFilter(logging.Filter):
    """Takes the API token out of every log record, blinded or not: uvicorn's access
    log prints each request's path with its query, and the console and the telemetry
    WebSocket bring the token as ``?token=``, so ``docker logs`` would carry it."""

    def __init__(self, token: str):
        super().__init__()
        self._token = token

    def _scrub(self, text: str) -> str:
        return _TOKEN_QUERY.sub(TOKEN_HIDDEN, text).replace(self._token, TOKEN_HIDDEN)

    def filter(self, record: logging.LogRecord) -> bool:
        if record.name == ACCESS_LOGGER and isinstance(record.args, tuple):
            record.args = tuple(self._scrub(a) if isinstance(a, str) else a for a in record.args)
            return True
        message = record.getMessage()
        if "token=" in message or self._token in message:
            record.msg, record.args = self._scrub(message), None
        return True


class _RedactingFilter(logging.Filter):
    def __init__(self, redactor: Redactor):
        super().__init__()
        self._redactor = redactor

    def filter(self, record: logging.LogRecord) -> bool:
        if not self._redactor.blinded:
            return True
        text = self._redactor.text
        if record.exc_info and not record.exc_text:
            # A traceback's messages may name the world: format it now, blinded (the
            # handler's formatter uses exc_text when it is set).
            record.exc_text = text(logging.Formatter().formatException(record.exc_info))
        if record.name == ACCESS_LOGGER and isinstance(record.args, tuple):
            # uvicorn's access formatter unpacks the arguments (client, method, path,
            # version, status) itself: blind each one, keep the shape.
            record.args = tuple(text(a) if isinstance(a, str) else a for a in record.args)
            return True
        # Format once, then blind the result: arguments may carry the world too.
        record.msg = text(record.getMessage())
        record.args = None
        return True
