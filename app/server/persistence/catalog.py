"""Subjects and custom worlds: the things a blind session refers to."""

import json
from collections.abc import Callable
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from app.server.persistence import validation as check
from app.server.persistence.base import StoreBase, utc_now
from app.server.persistence.models import (
    WORLD_NAME_MAX_LEN,
    BlindSession,
    Subject,
    SubjectChange,
    World,
)
from app.server.persistence.records import (
    SESSION_FINISHED,
    SUBJECT_FIELDS,
    ConflictError,
    NotFoundError,
    SubjectChangeRecord,
    SubjectRecord,
    WorldRecord,
)
from exo_core.errors import Collector, check_number
from exo_core.model.environments import PRESETS, Environment

BODY_MASS_RANGE_KG = (20.0, 250.0)
HEIGHT_RANGE_M = (1.0, 2.3)
NOTES_MAX_LEN = 2000
REASON_MAX_LEN = 500

SUBJECT_CHECKS: dict[str, Callable[[Any], Any]] = {
    "code": check.check_subject_code,
    "body_mass_kg": lambda value: check_number("body_mass_kg", value, *BODY_MASS_RANGE_KG, "kg"),
    "height_m": lambda value: check_number("height_m", value, *HEIGHT_RANGE_M, "m"),
    "notes": lambda value: check.check_text("notes", value, NOTES_MAX_LEN),
}
"""Each field's check (it returns the value as stored), for the store and the API's forms."""


def check_reason(value: Any) -> str:
    """Why a subject is edited: 1-500 characters, kept with each change."""
    return check.check_text("reason", value, REASON_MAX_LEN, min_len=1)


def _checked(values: dict[str, Any], errors: Collector) -> dict[str, Any]:
    """``values`` as stored; every wrong field goes to ``errors``, so a form hears of all."""
    checked = {}
    for field, value in values.items():
        with errors.check():
            checked[field] = SUBJECT_CHECKS[field](value)
    return checked


def _as_text(value: str | float) -> str:
    # repr keeps every digit of a float; the audit must show exactly what was stored.
    return value if isinstance(value, str) else repr(value)


class CatalogMixin(StoreBase):
    """Subjects and custom worlds."""

    def add_subject(
        self, code: str, body_mass_kg: float, height_m: float, notes: str = ""
    ) -> SubjectRecord:
        """Register a subject under a pseudonymous ``code``.

        Raises ParameterError for a field out of range (ParameterErrors for several) and
        ConflictError if ``code`` is taken (codes are compared exactly; "S01" and "s01"
        are different subjects).
        """
        errors = Collector()
        values = _checked(
            {"code": code, "body_mass_kg": body_mass_kg, "height_m": height_m, "notes": notes},
            errors,
        )
        errors.done()
        row = Subject(**values, created_at=utc_now())
        taken = _code_taken(code)
        try:
            with self._writing() as db:
                if db.scalar(select(Subject.id).where(Subject.code == code)) is not None:
                    raise taken
                db.add(row)
        except IntegrityError as error:  # a concurrent insert won the unique index
            raise taken from error
        return _subject_record(row)

    def get_subject(self, subject_id: int) -> SubjectRecord | None:
        """The subject with this id, or None."""
        with self._reading() as db:
            row = db.get(Subject, subject_id)
            return None if row is None else _subject_record(row)

    def list_subjects(self, limit: int | None = None, offset: int = 0) -> list[SubjectRecord]:
        """Subjects in the order they were registered (``limit`` of them from ``offset``)."""
        with self._reading() as db:
            rows = db.scalars(select(Subject).order_by(Subject.id).limit(limit).offset(offset))
            return [_subject_record(row) for row in rows]

    def update_subject(
        self,
        subject_id: int,
        *,
        code: str | None = None,
        body_mass_kg: float | None = None,
        height_m: float | None = None,
        notes: str | None = None,
        reason: str,
    ) -> SubjectRecord:
        """Change the fields given (None: unchanged), checked as :meth:`add_subject` checks
        them, and write one audit row per field whose value changes, with ``reason``, in
        the same transaction. A value equal to the stored one changes nothing.

        ParameterError (ParameterErrors for several) names every wrong field, a missing
        reason and a call that gives no field at all; NotFoundError for an unknown id;
        ConflictError if the new code is another subject's.
        """
        given = {
            field: value
            for field, value in zip(
                SUBJECT_FIELDS, (code, body_mass_kg, height_m, notes), strict=True
            )
            if value is not None
        }
        errors = Collector()
        values = _checked(given, errors)
        with errors.check():
            reason = check_reason(reason)
        if not given:
            errors.add("fields", f"give at least one of {list(SUBJECT_FIELDS)} to change")
        errors.done()
        now = utc_now()
        try:
            with self._writing() as db:
                row = db.scalar(select(Subject).where(Subject.id == subject_id).with_for_update())
                if row is None:
                    raise NotFoundError(f"no subject has id {subject_id!r}")
                changed = {f: v for f, v in values.items() if getattr(row, f) != v}
                clash = select(Subject.id).where(Subject.code == changed.get("code"))
                if "code" in changed and db.scalar(clash) is not None:
                    raise _code_taken(changed["code"])
                for field, value in changed.items():
                    db.add(
                        SubjectChange(
                            subject_id=row.id,
                            field=field,
                            old_value=_as_text(getattr(row, field)),
                            new_value=_as_text(value),
                            reason=reason,
                            changed_at=now,
                        )
                    )
                    setattr(row, field, value)
                return _subject_record(row)
        except IntegrityError as error:  # a concurrent insert took the code first
            raise _code_taken(values.get("code")) from error

    def list_subject_changes(self, subject_id: int) -> list[SubjectChangeRecord]:
        """The subject's audit trail, newest first (empty for an unknown id)."""
        query = (
            select(SubjectChange)
            .where(SubjectChange.subject_id == subject_id)
            .order_by(SubjectChange.id.desc())
        )
        with self._reading() as db:
            return [_change_record(row) for row in db.scalars(query)]

    # --- custom worlds -------------------------------------------------------------

    def add_world(
        self,
        name: str,
        g_m_s2: float,
        rho_kg_m3: float,
        mu_pa_s: float,
        *,
        slug: str | None = None,
    ) -> WorldRecord:
        """Define a custom world; its slug is derived from ``name`` unless given.

        The parameters are checked by building the core's Environment (ParameterError
        with field "g", "rho" or "mu"). ConflictError if the slug or the name would be
        confused with a preset, or the slug is taken, also by a deleted world that past
        sessions used.
        """
        found = Collector()  # the name and the three parameters, each reported
        with found.check():
            name = check.check_text("name", name, WORLD_NAME_MAX_LEN, min_len=1)
            slug = check.slug_from_name(name) if slug is None else check.check_slug(slug)
        with found.check():
            # Checked under a stand-in name when the given one is wrong: its parameters
            # are still judged.
            named = not found.errors
            env = Environment(
                slug if named else "world", name if named else "world", g_m_s2, rho_kg_m3, mu_pa_s
            )
        found.done()
        preset_names = {preset.name.casefold(): preset.slug for preset in PRESETS.values()}
        if slug in PRESETS or name.casefold() in preset_names:
            clash = slug if slug in PRESETS else preset_names[name.casefold()]
            raise ConflictError(
                f"world {name!r} (slug {slug!r}) would be confused with the preset {clash!r}; "
                "choose another name"
            )
        row = World(
            slug=slug,
            name=name,
            g_m_s2=env.g_m_s2,
            rho_kg_m3=env.rho_kg_m3,
            mu_pa_s=env.mu_pa_s,
            created_at=utc_now(),
        )
        taken = ConflictError(f"world slug {slug!r} is already taken; choose another name")
        try:
            with self._writing() as db:
                existing = db.scalar(select(World).where(World.slug == slug))
                if existing is not None:
                    if existing.deleted_at is not None:
                        raise ConflictError(
                            f"world slug {slug!r} belonged to a deleted world that past blind "
                            "sessions used, so it stays reserved; choose another name"
                        )
                    raise taken
                db.add(row)
        except IntegrityError as error:
            raise taken from error
        return _world_record(row)

    def get_world(self, slug: str) -> WorldRecord | None:
        """The custom world ``slug``, or None (also for presets and deleted worlds)."""
        with self._reading() as db:
            row = db.scalar(select(World).where(World.slug == slug, World.deleted_at.is_(None)))
            return None if row is None else _world_record(row)

    def list_worlds(self, limit: int | None = None, offset: int = 0) -> list[WorldRecord]:
        """The custom worlds not deleted, in the order they were defined (``limit`` of them
        from ``offset``)."""
        with self._reading() as db:
            live = select(World).where(World.deleted_at.is_(None)).order_by(World.id)
            rows = db.scalars(live.limit(limit).offset(offset))
            return [_world_record(row) for row in rows]

    def delete_world(self, slug: str) -> bool:
        """Delete the custom world ``slug``; False if there is no such world.

        ConflictError for a preset, or while a pending or running session offers the
        world. A world that only finished sessions used is hidden rather than removed,
        so its slug cannot be reused and relabel their trials.
        """
        if slug in PRESETS:
            raise ConflictError(f"{slug!r} is a preset world; presets cannot be deleted")
        with self._writing() as db:
            row = db.scalar(
                select(World)
                .where(World.slug == slug, World.deleted_at.is_(None))
                .with_for_update()
            )
            if row is None:
                return False
            # LIKE narrows the scan to sessions whose JSON mentions the slug; parsing the
            # JSON then rules out false hits. Portable, unlike JSON operators.
            candidates = db.execute(
                select(BlindSession.id, BlindSession.status, BlindSession.worlds_json).where(
                    BlindSession.worlds_json.contains(json.dumps(slug), autoescape=True)
                )
            ).all()
            users = [c for c in candidates if slug in json.loads(c.worlds_json)]
            unfinished = sorted(c.id for c in users if c.status not in SESSION_FINISHED)
            if unfinished:
                raise ConflictError(
                    f"world {slug!r} is offered by unfinished blind sessions {unfinished}; "
                    "finish or abort them first"
                )
            if users:
                row.deleted_at = utc_now()
            else:
                db.delete(row)
        return True


def _code_taken(code: str | None) -> ConflictError:
    return ConflictError(f"subject code {code!r} is already taken; choose another code")


def _change_record(row: SubjectChange) -> SubjectChangeRecord:
    return SubjectChangeRecord(
        row.id,
        row.subject_id,
        row.field,
        row.old_value,
        row.new_value,
        row.reason,
        row.changed_at,
    )


def _subject_record(row: Subject) -> SubjectRecord:
    return SubjectRecord(
        row.id, row.code, row.body_mass_kg, row.height_m, row.notes, row.created_at
    )


def _world_record(row: World) -> WorldRecord:
    return WorldRecord(
        row.id, row.slug, row.name, row.g_m_s2, row.rho_kg_m3, row.mu_pa_s, row.created_at
    )
