"""Shared pytest fixtures: where the reference material lives, and skips when it is absent."""
from __future__ import annotations

from pathlib import Path

import pytest

import ftjax  # noqa: F401  (enables float64 before any test builds arrays)

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


def shared_path(*parts: str) -> Path:
    """A path under ../shared, or skip the test (with the reason) when a user's clone has no shared/."""
    p = SHARED.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"reference data {p} is absent (only the project's CI and developers have ../shared)")
    return p


@pytest.fixture(scope="session")
def shared():
    return shared_path
