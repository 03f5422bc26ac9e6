"""The API token: where it comes from, and the constant-time check every request passes.

One shared bearer token guards the robot: the console is operated from one clinic room,
so there are no user accounts, only "holds the token" or not. The token is given by
``--token`` / ``EXOWORLDS_TOKEN``, or generated once and kept in ``data_dir/token``
(mode 0600) so a restart keeps the console's bookmarked URL valid.
"""

import os
import secrets
from pathlib import Path

TOKEN_FILE = "token"
TOKEN_MIN_LEN = 16


class TokenError(ValueError):
    """A configured token is unusable; the message says why."""


def resolve_token(configured: str | None, data_dir: Path) -> str:
    """The token to require: ``configured`` if given, else the one kept in ``data_dir``."""
    if configured is not None:
        if len(configured) < TOKEN_MIN_LEN:
            raise TokenError(
                f"token: must be at least {TOKEN_MIN_LEN} characters, got {len(configured)}"
            )
        return configured
    path = data_dir / TOKEN_FILE
    if path.exists():
        token = path.read_text(encoding="ascii").strip()
        if len(token) >= TOKEN_MIN_LEN:
            return token
    data_dir.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(32)
    # Created with mode 0600, so the token is never readable by others, not even briefly.
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as out:
        out.write(token + "\n")
    os.chmod(path, 0o600)  # an existing file keeps its old mode through os.open
    return token


def token_matches(expected: str, presented: str | None) -> bool:
    """Constant-time comparison, so response timing does not reveal a token's prefix."""
    if presented is None:
        return False
    return secrets.compare_digest(expected.encode(), presented.encode())
