"""Registration data: parsing the camera's replies, the rectification recurrence, and the
recording metadata (intrinsics, disparity model, T_depth_rgb) they turn into."""
from __future__ import annotations

import numpy as np
import pytest

from appfusion.core.calib.depth import depth_to_metres
from appfusion.core.kinect import registration as R
from appfusion.core.kinect.device import KinectDevice
from appfusion.core.kinect.emulator import EmulatedKinect
from appfusion.core.kinect.errors import KinectError
from appfusion.core.kinect.live import recording_meta
from appfusion.core.recording.validate import check_meta


def test_disparity_model_matches_libfreenect_formula():
    m = R.disparity_to_depth(R.DEFAULT_ZERO_PLANE, 200)
    zp, raw = R.DEFAULT_ZERO_PLANE, np.array([[600, 800, 1000, 2047]], np.uint16)
    P, Z0, E = zp["reference_pixel_size_mm"], zp["reference_distance_mm"], zp["dcmos_emitter_distance_cm"]
    mm = 10 * Z0 * E / (E - P * ((raw[0, :3].astype(float) - 4 * 200) / 4 - 0.375))   # doc 6.2 step 1
    z = depth_to_metres(raw, {"encoding": "kinect-disparity-11", "disparity_to_depth": m})
    np.testing.assert_allclose(z[0, :3], mm / 1000, rtol=1e-6)
    np.testing.assert_allclose(z[0, :3], [0.706, 1.194, 3.864], atol=1e-3)   # doc 6.4 agreement table
    assert z[0, 3] == 0


def test_rectification_table_known_answers():
    x, y = R.rectification_table({})
    assert np.array_equal(x, np.arange(640)[None, :] + 1 + 0 * y) and (y == np.arange(480)[:, None] + 1).all()
    x, y = R.rectification_table({"dx_start": 768, "dy_start": -512})
    np.testing.assert_allclose(x - np.arange(640), 4.0)      # +3 px shift, +1 libfreenect offset
    np.testing.assert_allclose(y - np.arange(480)[:, None], -1.0)
    x, _ = R.rectification_table({"dxdx_start": 1638})        # linear growth across columns
    np.testing.assert_allclose(np.diff(x, axis=1), 1 + 4 * 1638 / 2**17)


def test_rgb_calibration_from_tables():
    K0, T0 = R.rgb_calibration({}, R.DEFAULT_ZERO_PLANE)
    f = 120 / (2 * 0.1042)
    assert K0[0][0] == pytest.approx(f) and T0[0][3] == pytest.approx(0.024)
    assert K0[0][2] == pytest.approx(320 + 1 + 2.4 / (2 * 0.1042) + 0.375)
    K1, T1 = R.rgb_calibration({"dxdx_start": 1638}, R.DEFAULT_ZERO_PLANE)
    s = 1 + 4 * 1638 / 2**17
    assert K1[0][0] == pytest.approx(s * f) and T1[0][3] == pytest.approx(0.024 / s)


def test_reg_info_round_trip_and_short_replies():
    reg = {k: i * 7 - 50 for i, k in enumerate(R.REG_INFO_FIELDS)}
    assert R.parse_reg_info(R.pack_reg_info(reg)) == reg
    with pytest.raises(ValueError, match="registration info reply has 20 bytes"):
        R.parse_reg_info(bytes(20))
    with pytest.raises(ValueError, match="zero plane"):
        R.parse_zero_plane(bytes(100))


@pytest.mark.parametrize("model", ["1414", "1473"])
def test_device_registration_into_recording_meta(model):
    zp = dict(R.DEFAULT_ZERO_PLANE, reference_pixel_size_mm=0.1052)
    emu = EmulatedKinect({}, model=model, zero_plane=zp, pad_info=(2, 3, 4), const_shift=210)
    try:
        meta = recording_meta(KinectDevice(emu.transport(), model, source="emulator"))
    finally:
        emu.close()
    assert check_meta(meta) == []
    kr = meta["kinect_registration"]
    assert kr["pad_info"] == {"start_lines": 2, "end_lines": 3, "cropping_lines": 4} and kr["const_shift"] == 210
    assert kr["zero_plane"]["reference_pixel_size_mm"] == pytest.approx(0.1052)
    assert meta["depth"]["K"][0][0] == pytest.approx(120 / (2 * 0.1052), rel=1e-6)
    assert meta["device"]["model"] == model


def test_zero_plane_length_must_match_model():
    emu = EmulatedKinect({}, model="1473")
    try:
        with pytest.raises(KinectError, match="322"):
            KinectDevice(emu.transport(), "1414").read_registration()
    finally:
        emu.close()
