"""The machine a benchmark ran on, stored once in every benchmark JSON (key ``"cpu"``).

Timings and float rounding both depend on the CPU (vector width, AVX-512 or not), so each
result file says which one produced it: the model name and feature flags from Linux's
``/proc/cpuinfo`` (``platform.processor()`` elsewhere), the logical core count, the OS and
the JAX / jaxlib / NumPy versions.
"""

from __future__ import annotations

import json
import os
import pathlib
import platform

from mvpose_jax import files

__all__ = ["cpu_info", "stamp_json", "write_json"]


def cpu_info(cpuinfo: str | os.PathLike = "/proc/cpuinfo") -> dict:
    """``{"model", "flags", "cores", "machine", "platform", "versions"}`` of this machine.

    ``model`` and ``flags`` (a sorted list) come from the first processor entry of
    ``cpuinfo``; where that file is missing, ``model`` is ``platform.processor()`` and
    ``flags`` is empty.
    """
    model, flags = "", []
    try:
        for line in pathlib.Path(cpuinfo).read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key == "model name" and not model:
                model = value.strip()
            elif key in ("flags", "Features") and not flags:  # x86 / ARM spellings
                flags = sorted(value.split())
            if model and flags:
                break
    except OSError:
        pass
    versions = {}
    for name in ("jax", "jaxlib", "numpy"):
        try:
            versions[name] = __import__(name).__version__
        except ImportError:
            versions[name] = None
    return {
        "model": model or platform.processor() or platform.machine(),
        "flags": flags,
        "cores": os.cpu_count(),
        "machine": platform.machine(),
        "platform": platform.platform(),
        "versions": versions,
    }


def stamp_json(path: str | os.PathLike) -> bool:
    """Adds ``"cpu": cpu_info()`` to the JSON object in ``path`` unless it has one.

    Returns:
      True when the file was rewritten.
    """
    path = pathlib.Path(path)
    data = json.loads(path.read_text())
    if not isinstance(data, dict) or "cpu" in data:
        return False
    files.write_json(path, {"cpu": cpu_info(), **data}, indent=2)
    return True


def write_json(path: str | os.PathLike, data: dict, indent: int = 2) -> pathlib.Path:
    """Writes a benchmark's result object with ``"cpu"`` (unless it already has one)."""
    path = pathlib.Path(path)
    out = data if "cpu" in data else {"cpu": cpu_info(), **data}
    return files.write_json(path, out, indent=indent)
