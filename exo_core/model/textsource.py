"""Reading a data file given as a path or as its text, with bounded size and clear errors."""

import os


def read_text_source(
    source: str | os.PathLike, *, kind: str, error: type[Exception], max_bytes: int
) -> tuple[str, str]:
    """``(text, name)`` of ``source``: a str holding a line break is the file's text (named
    ``<text>``), anything else a path. ``kind`` names the file in messages ("EMG file");
    every failure raises ``error`` saying what was wrong."""
    if isinstance(source, str) and ("\n" in source or "\r" in source):
        return source, "<text>"
    if not isinstance(source, str | os.PathLike):
        raise error(f"expected a file path or the file's text, got {type(source).__name__}")
    name = os.fsdecode(source)
    try:
        with open(source, "rb") as handle:
            data = handle.read(max_bytes + 1)
    except (OSError, ValueError) as exc:
        raise error(f"cannot read {kind} {name!r}: {exc}") from None
    if len(data) > max_bytes:
        raise error(f"{name}: larger than {max_bytes} bytes; not a {kind}")
    try:
        return data.decode("utf-8-sig"), name
    except UnicodeDecodeError as exc:
        raise error(f"{name}: not a text file (byte {exc.start} is not UTF-8)") from None
