"""Shared pytest fixtures."""

from __future__ import annotations

from pathlib import Path

import pytest

#: ``../shared/mvor_sample`` next to the repository root (not part of the repository).
MVOR_SAMPLE_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "mvor_sample"
MVOR_SAMPLE_JSON = MVOR_SAMPLE_DIR / "camma_mvor_sample.json"


@pytest.fixture
def mvor_sample() -> Path:
    """Path of the three-frame MVOR annotation sample; skips the test when it is absent."""
    if not MVOR_SAMPLE_JSON.is_file():
        pytest.skip(f"MVOR annotation sample not found at {MVOR_SAMPLE_JSON}")
    return MVOR_SAMPLE_JSON
