"""The 7-Scenes sample imports as a valid recording with its poses kept as the reference."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from appfusion.core.recording.importer import detect_format, import_source
from appfusion.core.recording.reader import RecordingSource
from appfusion.core.recording.validate import check_groundtruth, validate_recording


@pytest.fixture(scope="module")
def imported(tmp_path_factory, request):
    from conftest import shared_path

    src = shared_path("data", "real", "7scenes-a")
    return src, import_source(src, tmp_path_factory.mktemp("imp") / "7s.afrec")


def test_detects_7scenes(sevenscenes_dir):
    assert detect_format(sevenscenes_dir) == "7scenes"


def test_valid_recording_with_all_frames(imported):
    src, out = imported
    assert validate_recording(out) == []
    rec = RecordingSource(out)
    assert rec.meta["depth"]["encoding"] == "depth-mm" and rec.meta["rgb"]["encoding"] == "rgb"
    assert rec.meta["rgb"]["transfer"] == "srgb"
    np.testing.assert_allclose(rec.meta["depth"]["K"], [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    counts = {s: sum(e["stream"] == s for e in rec.entries) for s in ("depth", "rgb", "ir")}
    assert counts == {"depth": 150, "rgb": 150, "ir": 0}
    fr = {(e["stream"], e["source_frame"]): e for e in rec.entries if e["source_frame"] in (0, 149)}
    d0 = cv2.imread(str(src / "frame-000000.depth.png"), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(rec.read_image(fr[("depth", 0)]), d0)              # millimetres kept exactly
    c = cv2.imread(str(src / "frame-000149.color.jpg"))[..., ::-1]
    assert np.array_equal(rec.read_image(fr[("rgb", 149)]), c)
    assert fr[("depth", 149)]["t"] == fr[("rgb", 149)]["t"] == pytest.approx(149 / 30, abs=1e-6)


def test_poses_kept_as_reference(imported):
    src, out = imported
    rec = RecordingSource(out)
    poses = rec.groundtruth.poses
    assert len(poses) == len(rec.entries)
    problems = [p for p in check_groundtruth(out, rec.meta, rec.entries) if "poses.jsonl" in str(p)]
    assert problems == []                                      # every frame has a rigid pose
    for e in rec.entries[::50]:
        T_src = np.loadtxt(src / f"frame-{e['source_frame']:06d}.pose.txt")
        np.testing.assert_allclose(poses[e["i"]], T_src, atol=2e-4)   # only re-orthonormalised
        np.testing.assert_array_equal(poses[e["i"]][:3, 3], T_src[:3, 3])


def test_unknown_folder_is_refused(tmp_path):
    with pytest.raises(ValueError, match="unknown source format"):
        detect_format(tmp_path)
