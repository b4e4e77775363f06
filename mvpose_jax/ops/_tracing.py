"""Trace counters: each jitted kernel body bumps its counter when JAX traces it."""

from __future__ import annotations

import collections

_COUNTS: collections.Counter[str] = collections.Counter()


def count_trace(name: str) -> None:
    """Records one trace of the kernel ``name`` (called from inside traced code)."""
    _COUNTS[name] += 1


def trace_counts() -> dict[str, int]:
    """Returns a snapshot {kernel name: number of traces so far}."""
    return dict(_COUNTS)
