"""Shared fixtures: where the shared test data lives, and skips when it is absent."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` beside the checkout; tests that need it skip when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared test data not found at {SHARED_DATA} (only present beside the repo)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def example_room(shared_data: Path) -> Path:
    """The Mitsuba-rendered example room (bundle/, truth.json, truth_*.exr)."""
    path = shared_data / "scenes" / "example-room"
    if not (path / "bundle" / "scene.json").is_file():
        pytest.skip(f"example-room scene not found at {path}")
    return path
