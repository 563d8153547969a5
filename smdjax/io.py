"""JSON results on disk: atomic writes, reads that name the file they fail on.

Results (episode summaries, sweep instances, evaluation records) are written with
:func:`write_json_atomic`: the text goes to a temporary file in the same folder, is flushed to
disk, and replaces the target in one ``os.replace``, so an interrupted run leaves either the old
file or the new one, never a truncated one. :func:`read_json` raises :class:`ResultFileError`
naming the path when a file is missing, unreadable or not valid JSON.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path


class ResultFileError(ValueError):
    """A stored result cannot be read; ``path`` names the file."""

    def __init__(self, path: str | os.PathLike, reason: str):
        self.path = Path(path)
        super().__init__(f"{self.path}: {reason}")


def write_json_atomic(path: str | os.PathLike, data, indent: int | None = 2) -> Path:
    """Write ``data`` as JSON to ``path`` atomically (parent folders are created); returns the path.

    Values JSON does not know (numpy scalars, paths) are written with ``str``; NaN and infinity
    are written as JSON's ``NaN`` / ``Infinity`` (Python's ``json`` reads them back).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(data, indent=indent, default=_to_json)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def read_json(path: str | os.PathLike):
    """The JSON value stored at ``path``; raises :class:`ResultFileError` naming the file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ResultFileError(path, "no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ResultFileError(path, f"cannot be read ({err})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise ResultFileError(path, f"is not valid JSON ({err.msg} at line {err.lineno}, column {err.colno})") from None


def _to_json(value):
    """JSON form of values ``json`` does not know: numpy scalars and arrays become numbers and lists."""
    if hasattr(value, "tolist"):
        return value.tolist()
    return str(value)
