"""Model paths: as given, or relative to the installed package (its shipped ``assets/``)."""

from __future__ import annotations

import hashlib
import json
import pathlib

__all__ = ["PROVENANCE_NAME", "asset_digest", "prior_model_mismatch", "resolve_asset"]

_PACKAGE = pathlib.Path(__file__).resolve().parents[1]

#: the file beside a shipped forest that says what it was fitted on (experiments/fit_prior.py).
PROVENANCE_NAME = "provenance.json"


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


def asset_digest(path) -> str:
    """SHA-256 of a model file, or of a folder's files (relative names and contents, in name
    order): equal digests mean the same parameters."""
    p = pathlib.Path(path)
    if not p.exists():
        raise FileNotFoundError(f"asset_digest: {p} does not exist")
    h = hashlib.sha256()
    files = [p] if p.is_file() else sorted(f for f in p.rglob("*") if f.is_file())
    for f in files:
        h.update(str(f.relative_to(p) if f != p else f.name).encode() + b"\0")
        h.update(f.read_bytes())
    return h.hexdigest()


def prior_model_mismatch(forest_path, **models) -> list[str]:
    """The models a saved forest's skeletons did not come from.

    A forest fitted by ``experiments/fit_prior.py`` has ``provenance.json`` beside it with
    the digests of the detector and pictorial parameters that produced its training
    skeletons; a prior only judges well the skeletons of those models.

    Args:
      forest_path: the forest file.
      models: name → model path now in use (``detector=..., pictorial=...``).

    Returns:
      One line per model whose digest differs from the provenance's (empty when they agree
      or when the forest has no provenance).
    """
    prov_path = pathlib.Path(forest_path).with_name(PROVENANCE_NAME)
    if not prov_path.is_file():
        return []
    try:
        fitted_on = json.loads(prov_path.read_text()).get("models", {})
    except json.JSONDecodeError as exc:
        raise ValueError(f"{prov_path}: not valid JSON ({exc})") from None
    out = []
    for name, path in models.items():
        want = fitted_on.get(name, {}).get("sha256")
        if want is None:
            continue
        have = asset_digest(path)
        if have != want:
            out.append(
                f"{name} {path} (sha256 {have[:12]}) is not the one the prior was fitted "
                f"with ({fitted_on[name].get('path', '?')}, sha256 {want[:12]})"
            )
    return out
