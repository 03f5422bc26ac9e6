"""Input checks the store runs in Python before anything reaches the database.

Each failure is an :class:`~exo_core.errors.ParameterError` naming the field and what is
allowed, so the API can answer 422 with a message a person can act on; a database
constraint error would name a column and a constraint nobody chose.
"""

import math
import re
import socket
import unicodedata
from collections.abc import Collection
from datetime import UTC, datetime
from enum import Enum
from typing import Any

from app.server.persistence.models import RIG_ID_MAX_LEN, SLUG_MAX_LEN
from exo_core.errors import ParameterError

SUBJECT_CODE_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,32}")
SLUG_PATTERN = re.compile(rf"[a-z0-9_]{{1,{SLUG_MAX_LEN}}}")
RIG_ID_CHARS = "A-Za-z0-9._-"  # a rig id: 1-64 of these (settings and the API say it too)
RIG_ID_PATTERN = re.compile(rf"[{RIG_ID_CHARS}]{{1,{RIG_ID_MAX_LEN}}}")

SAFETY_EVENT_FIELDS: tuple[str, ...] = (
    "t_s",
    "wall_time",
    "kind",
    "from_state",
    "to_state",
    "joint",
    "cause",
)
"""Field order of a safety event given as a tuple."""


def check_text(field: str, value: Any, max_len: int, *, min_len: int = 0) -> str:
    """Return ``value`` stripped of surrounding whitespace, ``min_len``-``max_len`` chars."""
    if not isinstance(value, str):
        raise ParameterError(field, f"must be a string, got {value!r}")
    text = value.strip()
    if not min_len <= len(text) <= max_len:
        raise ParameterError(
            field, f"must be {min_len} to {max_len} characters long, got {len(text)}"
        )
    return text


def check_choice(field: str, value: Any, choices: Collection[str]) -> str:
    """Return ``value`` if it is one of ``choices``."""
    if not isinstance(value, str) or value not in choices:
        raise ParameterError(field, f"must be one of {list(choices)}, got {value!r}")
    return value


def check_subject_code(value: Any) -> str:
    """A pseudonymous subject code: 1-32 characters from A-Z, a-z, 0-9, '_' and '-'."""
    if not isinstance(value, str) or not SUBJECT_CODE_PATTERN.fullmatch(value):
        raise ParameterError(
            "code", f"must be 1 to 32 characters from A-Z, a-z, 0-9, '_' and '-', got {value!r}"
        )
    return value


def check_slug(value: Any) -> str:
    """A world slug: 1-40 characters from a-z, 0-9 and '_'."""
    if not isinstance(value, str) or not SLUG_PATTERN.fullmatch(value):
        raise ParameterError(
            "slug",
            f"must be 1 to {SLUG_MAX_LEN} characters from a-z, 0-9 and '_', got {value!r}",
        )
    return value


def check_rig_id(value: Any) -> str:
    """A rig's id: 1-64 characters from A-Z, a-z, 0-9, '.', '_' and '-'."""
    if not isinstance(value, str) or not RIG_ID_PATTERN.fullmatch(value):
        raise ParameterError(
            "rig_id",
            f"must be 1 to {RIG_ID_MAX_LEN} characters from A-Z, a-z, 0-9, '.', '_' and '-', "
            f"got {value!r}",
        )
    return value


def default_rig_id() -> str:
    """The host's name, as far as it is a valid rig id (the part before the first dot)."""
    name = re.sub(rf"[^{RIG_ID_CHARS}]", "-", socket.gethostname().split(".")[0])
    return name[:RIG_ID_MAX_LEN] or "rig"


def slug_from_name(name: str) -> str:
    """Derive a slug from a world's display name: "Thick Honey (40 C)" -> "thick_honey_40_c".

    Accents are folded to ASCII first so "Crème" gives "creme" rather than "cr_me".
    """
    ascii_name = unicodedata.normalize("NFKD", name).encode("ascii", "ignore").decode()
    slug = re.sub(r"[^a-z0-9]+", "_", ascii_name.lower()).strip("_")
    slug = slug[:SLUG_MAX_LEN].rstrip("_")
    if not slug:
        raise ParameterError(
            "name", f"must contain a letter or digit to make a slug from, got {name!r}"
        )
    return slug


def check_aware(field: str, value: Any) -> datetime:
    """Return ``value`` in UTC; naive datetimes are refused since their zone is a guess."""
    if not isinstance(value, datetime) or value.utcoffset() is None:
        raise ParameterError(field, f"must be a timezone-aware datetime, got {value!r}")
    return value.astimezone(UTC)


def _state_name(field: str, value: Any) -> str:
    # The supervisor hands over SafetyState members; the log stores their names.
    if isinstance(value, Enum):
        value = value.value
    if not isinstance(value, str) or not 1 <= len(value) <= 32:
        raise ParameterError(field, f"must be a state name of 1 to 32 characters, got {value!r}")
    return value


def safety_event_values(event: Any, position: int, now: datetime) -> dict[str, Any]:
    """Column values for one safety event, checked.

    ``event`` is either an object with the attributes of :data:`SAFETY_EVENT_FIELDS`
    (``exo_core.rig.safety.SafetyEvent`` has all but ``wall_time``) or a tuple in that order.
    A missing or None ``wall_time`` becomes ``now``: the supervisor's events carry only
    the robot clock and are stored within a control period or two of happening.
    """
    if hasattr(event, "t_s"):
        raw = {name: getattr(event, name, None) for name in SAFETY_EVENT_FIELDS}
    elif isinstance(event, tuple | list) and len(event) == len(SAFETY_EVENT_FIELDS):
        raw = dict(zip(SAFETY_EVENT_FIELDS, event, strict=True))
    else:
        raise ParameterError(
            "events",
            f"event {position} is {event!r}; give an object with attributes or a tuple "
            f"of {list(SAFETY_EVENT_FIELDS)}",
        )
    prefix = f"events[{position}]."
    t_s = raw["t_s"]
    if isinstance(t_s, bool) or not isinstance(t_s, int | float) or not math.isfinite(t_s):
        raise ParameterError(prefix + "t_s", f"must be a finite number of seconds, got {t_s!r}")
    wall_time = raw["wall_time"]
    joint = raw["joint"]
    if joint is not None and (not isinstance(joint, str) or not 1 <= len(joint) <= 16):
        raise ParameterError(
            prefix + "joint", f"must be None or a joint name of 1 to 16 characters, got {joint!r}"
        )
    kind = raw["kind"]
    if not isinstance(kind, str) or not 1 <= len(kind) <= 32:
        raise ParameterError(prefix + "kind", f"must be 1 to 32 characters, got {kind!r}")
    cause = raw["cause"]
    if not isinstance(cause, str):
        raise ParameterError(prefix + "cause", f"must be a string, got {cause!r}")
    return {
        "t_s": float(t_s),
        "wall_time": now if wall_time is None else check_aware(prefix + "wall_time", wall_time),
        "kind": kind,
        "from_state": _state_name(prefix + "from_state", raw["from_state"]),
        "to_state": _state_name(prefix + "to_state", raw["to_state"]),
        "joint": joint,
        "cause": cause,
    }
