"""``exoworlds db``: the database's schema revision, upgrades and backups, for operators.

The server upgrades its database itself when it starts; these are for doing it by hand
(before a start, on a copy, from a script) and for seeing where a database stands.
"""

import sys

from app.server.persistence import Store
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
        return _act(args.action, store)
    except SchemaError as error:
        print(f"exoworlds db {args.action}: error: {error}", file=sys.stderr)
        return 2
    finally:
        store.close()


def _act(action: str, store: Store) -> int:
    head = head_revision()
    if action == "current":
        revision = current_revision(store.engine)
        shown = revision or "none (an empty database, or one made before migrations)"
        state = "up to date" if revision == head else "to be upgraded"
        print(f"database: {store!r}\nrevision: {shown}; head {head}: {state}")
    elif action == "upgrade":
        outcome = store.upgrade()
        if not outcome.changed:
            print(f"already at the head revision {head}")
        else:
            print(f"upgraded {outcome.before or 'unversioned'} -> {outcome.after}")
            if outcome.backup is not None:
                print(f"backup of the database before: {outcome.backup}")
    elif action == "backup":
        print(backup(store.engine, store.data_dir))
    return 0
