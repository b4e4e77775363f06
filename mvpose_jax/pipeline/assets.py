"""Model paths: as given, or relative to the installed package (its shipped ``assets/``)."""

from __future__ import annotations

import pathlib

__all__ = ["resolve_asset"]

_PACKAGE = pathlib.Path(__file__).resolve().parents[1]


def resolve_asset(path: str) -> str:
    """A model path: as given when it exists, else relative to the installed package."""
    if not path:
        raise ValueError("resolve_asset: empty model path")
    p = pathlib.Path(path).expanduser()
    if p.exists():
        return str(p)
    pkg = _PACKAGE
    for cand in (pkg / path, pkg.parent / path):
        if cand.exists():
            return str(cand)
    raise FileNotFoundError(
        f"model file or folder {path!r} not found (looked in the current folder and in {pkg})"
    )
