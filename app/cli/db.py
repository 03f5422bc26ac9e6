"""``exoworlds db``: the database's schema revision, upgrades, backups and the study's
archive, for operators.

The server upgrades its database itself when it starts; these are for doing it by hand
(before a start, on a copy, from a script) and for seeing where a database stands.
``export`` writes every table as CSV with a data dictionary, and the recordings, to one
ZIP file; ``import`` loads such a file into an empty database.
"""

import sys
from pathlib import Path

from app.server.persistence import ConflictError, Store
from app.server.persistence.archive import export_archive, import_archive
from app.server.persistence.schema import SchemaError, backup, current_revision, head_revision
from app.server.persistence.schema import history as revisions
from app.server.settings import Settings


def _store(args) -> Store:
    given = {"data_dir": args.data_dir, "database_url": args.database_url, "rig_id": args.rig_id}
    settings = Settings(**{key: value for key, value in given.items() if value is not None})
    return Store(settings.database_url, data_dir=settings.data_dir, rig_id=settings.rig_id)


def run(args) -> int:
    if args.action == "history":
        head = head_revision()
        for revision in revisions():
            mark = "  (head)" if revision.id == head else ""
            print(f"{revision.id}  {revision.summary}{mark}")
        return 0
    store = _store(args)
    try:
        return _act(args, store)
    except (SchemaError, ConflictError, ValueError) as error:  # ValueError: ArchiveError
        print(f"exoworlds db {args.action}: error: {error}", file=sys.stderr)
        return 2
    finally:
        store.close()


def _act(args, store: Store) -> int:
    action, head = args.action, head_revision()
    if action == "current":
        revision = current_revision(store.engine)
        shown = revision or "none (an empty database, or one made before migrations)"
        state = "up to date" if revision == head else "to be upgraded"
        print(f"database: {store!r}\nrevision: {shown}; head {head}: {state}")
    elif action == "upgrade":
        outcome = store.upgrade()
        if not outcome.changed:
            print(f"already at the head revision {head}")
        elif outcome.created:
            print(f"an empty database: its schema made at revision {outcome.after}")
        else:
            print(f"upgraded {outcome.before or 'unversioned'} -> {outcome.after}")
            if outcome.backup is not None:
                print(f"backup of the database before: {outcome.backup}")
    elif action == "backup":
        print(backup(store.engine, store.data_dir))
    elif action == "export":
        if args.out is None:
            raise ValueError("export needs --out FILE.zip")
        if Path(args.out).exists():
            raise ValueError(f"{args.out} exists; remove it or choose another name")
        print(export_archive(store.engine, store.data_dir, args.out))
    elif action == "import":
        if args.archive is None:
            raise ValueError("import needs the archive: exoworlds db import FILE.zip")
        store.upgrade()  # an empty database gets the schema the archive is loaded into
        print(import_archive(store.engine, store.data_dir, args.archive))
    return 0
