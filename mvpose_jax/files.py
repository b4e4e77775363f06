"""Atomic JSON writes: a reader sees the previous file or the new one, never a partial one."""

from __future__ import annotations

import json
import os
import pathlib

__all__ = ["write_json_atomic"]


def write_json_atomic(path, data, *, fsync: bool = False, **dumps_kwargs) -> pathlib.Path:
    """Writes ``json.dumps(data, **dumps_kwargs)`` to ``path`` through a temporary file.

    The text goes to a temporary file in the same folder, which ``os.replace`` then renames
    onto ``path`` (atomic on POSIX file systems). Missing parent folders are created.

    Args:
      path: the destination.
      data: anything ``json.dumps`` accepts with ``dumps_kwargs`` (e.g. ``indent``,
        ``default``).
      fsync: flush the temporary file to the disk before the rename, so that the new file
        also survives a crash of the machine.

    Returns:
      ``path`` as a ``pathlib.Path``.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(data, **dumps_kwargs)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w") as f:
            f.write(text)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
