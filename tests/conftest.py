"""Shared fixtures. The repository is importable as the package ``appfusion``
(``./appfusion setup`` links it into the venv), so tests import ``appfusion.core...``."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

# Keep the two cores for the test itself rather than XLA's and OpenMP's pools.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
os.environ.setdefault("OMP_NUM_THREADS", "2")

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


def shared_path(*parts: str) -> Path:
    """A path under ../shared, or skip the test with the reason when it is absent."""
    p = SHARED.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"{p} is absent (a user's own clone has no ../shared data)")
    return p


@pytest.fixture
def real_raw_dir() -> Path:
    return shared_path("data", "real", "kinect-v1-raw")


@pytest.fixture
def sevenscenes_dir() -> Path:
    return shared_path("data", "real", "7scenes-a")


@pytest.fixture
def meshes_dir() -> Path:
    return shared_path("data", "meshes")
