"""Shared pytest fixtures: where the reference material lives, and skips when it is absent."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

import ftjax  # noqa: F401  (enables float64 before any test builds arrays)
import ftjax.runtime

# the CLI's JAX set-up: two CPU devices, so the mapper's walks run on the second (the one-device path, which a GPU
# takes, is compared with it in tests/mapping/test_mapping_batched.py)
ftjax.runtime.configure_cpu(2)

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


@pytest.fixture(scope="session")
def ohm_ref():
    """The sequential NumPy reading of OHM (../shared/reference/ohm_ref.py), the mapping test oracle."""
    path = shared_path("reference", "ohm_ref.py")
    spec = importlib.util.spec_from_file_location("ohm_ref", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
