"""Shared test fixtures: the read-only ../shared folder (skipped cleanly when absent)."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


@pytest.fixture
def plus_reference() -> Path:
    """../shared/plus-reference, or skip the test when it is absent."""
    path = SHARED / "plus-reference"
    if not (path / "SpinePhantomFreehand.igs.mha").is_file():
        pytest.skip("../shared/plus-reference is absent")
    return path
