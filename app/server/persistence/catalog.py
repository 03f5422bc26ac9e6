"""Subjects and custom worlds: the things a blind session refers to."""

import json

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from app.server.persistence import validation as check
from app.server.persistence.base import StoreBase, utc_now
from app.server.persistence.models import WORLD_NAME_MAX_LEN, BlindSession, Subject, World
from app.server.persistence.records import (
    SESSION_FINISHED,
    ConflictError,
    SubjectRecord,
    WorldRecord,
)
from exo_core.errors import check_number
from exo_core.model.environments import PRESETS, Environment

BODY_MASS_RANGE_KG = (20.0, 250.0)
HEIGHT_RANGE_M = (1.0, 2.3)
NOTES_MAX_LEN = 2000


class CatalogMixin(StoreBase):
    """Subjects and custom worlds."""

    def add_subject(
        self, code: str, body_mass_kg: float, height_m: float, notes: str = ""
    ) -> SubjectRecord:
        """Register a subject under a pseudonymous ``code``.

        Raises ParameterError for a field out of range and ConflictError if ``code`` is
        taken (codes are compared exactly; "S01" and "s01" are different subjects).
        """
        row = Subject(
            code=check.check_subject_code(code),
            body_mass_kg=check_number("body_mass_kg", body_mass_kg, *BODY_MASS_RANGE_KG, "kg"),
            height_m=check_number("height_m", height_m, *HEIGHT_RANGE_M, "m"),
            notes=check.check_text("notes", notes, NOTES_MAX_LEN),
            created_at=utc_now(),
        )
        taken = ConflictError(f"subject code {code!r} is already taken; choose another code")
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
        name = check.check_text("name", name, WORLD_NAME_MAX_LEN, min_len=1)
        slug = check.slug_from_name(name) if slug is None else check.check_slug(slug)
        env = Environment(slug, name, g_m_s2, rho_kg_m3, mu_pa_s)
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


def _subject_record(row: Subject) -> SubjectRecord:
    return SubjectRecord(
        row.id, row.code, row.body_mass_kg, row.height_m, row.notes, row.created_at
    )


def _world_record(row: World) -> WorldRecord:
    return WorldRecord(
        row.id, row.slug, row.name, row.g_m_s2, row.rho_kg_m3, row.mu_pa_s, row.created_at
    )
