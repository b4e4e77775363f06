"""Loading a config file outside absl's flags (notebooks, tests, benchmarks)."""

from __future__ import annotations

import importlib.util
import pathlib


def load_config(path, variant: str | None = None):
    """Loads ``get_config(variant)`` of a config file (``configs/<name>.py``).

    The scripts use absl's ``config_flags``; this is the same for notebooks and tests.
    ``path`` may carry the variant after a colon (``"configs/pipeline.py:smoke"``).
    """
    path = str(path)
    if variant is None and ":" in pathlib.Path(path).name:
        path, variant = path.rsplit(":", 1)
    p = pathlib.Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"config file not found: {p}")
    spec = importlib.util.spec_from_file_location(f"_mvpose_config_{p.stem}", p)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.get_config(variant)
