"""Shared fixtures. The repository is importable as the package ``appfusion``
(``./appfusion setup`` links it into the venv), so tests import ``appfusion.core...``."""
from __future__ import annotations

import os
from pathlib import Path

import tempfile

import pytest

# Blender reads this at `import bpy`: keep the user's own config, scripts and extensions
# out of every test, whichever test imports bpy first.
os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="appfusion-blender-"))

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


@pytest.fixture(scope="session")
def blender():
    """bpy with the add-on enabled from this checkout (as the package ``appfusion``).

    One Blender session per process: factory settings are read once; each test that
    needs a clean scene uses the ``empty_scene`` fixture.
    """
    bpy = pytest.importorskip("bpy")
    import addon_utils

    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon_utils.enable("appfusion", default_set=True, handle_error=None)
    yield bpy
    addon_utils.disable("appfusion", default_set=True, handle_error=None)


@pytest.fixture
def empty_scene(blender):
    blender.ops.wm.read_homefile(use_empty=True)
    return blender.context.scene
