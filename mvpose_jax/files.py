"""Atomic JSON writes: a reader sees the previous file or the new one, never a partial one."""

from __future__ import annotations

import json
import os
import pathlib

import numpy as np

__all__ = ["json_default", "write_json", "write_json_atomic"]


def write_json(path, data, *, indent: int = 1) -> pathlib.Path:
    """Writes a result (metrics, provenance, a benchmark) as JSON: the one writer.

    Atomic (:func:`write_json_atomic`), indented, NumPy values converted
    (:func:`json_default`).
    """
    return write_json_atomic(path, data, indent=indent, default=json_default)


def json_default(x):
    """``json.dumps`` fallback: NumPy scalars and arrays as Python values, the rest as str."""
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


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
