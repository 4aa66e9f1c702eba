"""Shared fixtures: the real data beside the checkout, and the repository root."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _shared_data_dir() -> Path:
    env = os.environ.get("SLC2_SHARED_DATA")
    return Path(env) if env else ROOT.parent / "shared" / "data"


def shared_path(*parts: str) -> Path:
    """Path below ../shared/data; skips the test where it is absent, fails under SLC2_REQUIRE_SHARED_DATA=1."""
    path = _shared_data_dir().joinpath(*parts)
    if not path.exists():
        msg = f"shared data not found: {path} (see ../shared/data/README.md)"
        if os.environ.get("SLC2_REQUIRE_SHARED_DATA") == "1":
            pytest.fail(msg + " and SLC2_REQUIRE_SHARED_DATA=1")
        pytest.skip(msg)
    return path


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return ROOT


@pytest.fixture(scope="session")
def redkitchen() -> Path:
    return shared_path("7scenes-redkitchen")


@pytest.fixture(scope="session")
def posegraph_dir() -> Path:
    return shared_path("posegraph")
