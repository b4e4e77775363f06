"""Atomic JSON writes: a reader sees the previous file or the new one, never a partial one."""

from __future__ import annotations

import json
import os
import pathlib

__all__ = ["write_json_atomic"]


def write_json_atomic(path, data, **dumps_kwargs) -> pathlib.Path:
    """Writes ``json.dumps(data, **dumps_kwargs)`` to ``path`` through a temporary file.

    The text goes to a temporary file in the same folder, which ``os.replace`` then renames
    onto ``path`` (atomic on POSIX file systems). Missing parent folders are created.

    Args:
      path: the destination.
      data: anything ``json.dumps`` accepts with ``dumps_kwargs`` (e.g. ``indent``,
        ``default``).

    Returns:
      ``path`` as a ``pathlib.Path``.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(data, **dumps_kwargs)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
