"""The real Kinect 1414 frames in ../shared/data/real/kinect-v1-raw decode with pinned
statistics, and the checks that pin them catch a bit slip. Also: the real frames survive
the emulator -> packets -> assembler -> decode round trip unchanged."""
from __future__ import annotations

import numpy as np
import pytest

from appfusion.core.kinect.assembler import FrameAssembler
from appfusion.core.kinect.decode import bayer_from_bytes, demosaic_grbg, unpack_depth11, unpack_ir10
from appfusion.core.kinect.modes import BAYER, DEPTH_11, IR_10
from appfusion.core.kinect.packets import EOF, MOF, SOF, make_packet


def read(d, name):
    return (d / name).read_bytes()


def neighbour_jump(img: np.ndarray, valid: np.ndarray) -> float:
    """Mean |difference| between horizontal neighbours that both hold a reading."""
    dx = np.abs(np.diff(img.astype(np.int32), axis=1))
    return float(dx[valid[:, 1:] & valid[:, :-1]].mean())


def row_stripe(img: np.ndarray, valid: np.ndarray) -> float:
    """Largest jump of a row's mean from the median of its two neighbours' means."""
    m = np.array([img[y][valid[y]].mean() if valid[y].sum() > 10 else np.nan for y in range(img.shape[0])])
    mid = np.nanmedian(np.stack([m[:-2], m[2:]]), axis=0)
    return float(np.nanmax(np.abs(m[1:-1] - mid)))


def slip(raw: bytes, bits: int) -> bytes:
    b = np.unpackbits(np.frombuffer(raw, np.uint8))
    return np.packbits(np.roll(b, -bits)).tobytes()


def test_depth_frame(real_raw_dir):
    raw = read(real_raw_dir, "depth.11bit.raw")
    d = unpack_depth11(raw)
    v = d < 2047
    assert d.shape == (480, 640) and d.dtype == np.uint16
    assert (int(d[v].min()), int(d[v].max())) == (812, 1018)
    assert (~v).mean() == pytest.approx(0.0659, abs=5e-4)
    assert np.median(d[v]) == 1007
    assert neighbour_jump(d, v) < 1.0 and row_stripe(d, v) < 3.0
    for b in (1, 8, 3):      # any misalignment either breaks the range or makes stripes/noise
        ds = unpack_depth11(slip(raw, b))
        vs = ds < 2047
        assert not (812 <= ds[vs].min() and ds[vs].max() <= 1018 and neighbour_jump(ds, vs) < 1.0)


def test_ir_frame(real_raw_dir):
    raw = read(real_raw_dir, "infrared.10bit.raw")
    ir = unpack_ir10(raw)
    ok = np.ones(ir.shape, bool)
    assert ir.shape == (488, 640) and (int(ir.min()), int(ir.max())) == (2, 1022)
    assert ir.mean() == pytest.approx(28.64, abs=0.01) and np.median(ir) == 21
    assert neighbour_jump(ir, ok) < 20 and row_stripe(ir, ok) < 8
    assert neighbour_jump(unpack_ir10(slip(raw, 8)), ok) > 200


def test_bayer_frame_is_grbg_with_plausible_colours(real_raw_dir):
    b = bayer_from_bytes(read(real_raw_dir, "bayer.raw"))
    g1, r, bl, g2 = b[0::2, 0::2].mean(), b[0::2, 1::2].mean(), b[1::2, 0::2].mean(), b[1::2, 1::2].mean()
    assert g1 == pytest.approx(g2, rel=0.01)           # the two green sites of GRBG agree
    assert abs(r - g1) > 1.5 and abs(bl - g1) > 1     # and differ from red and blue
    assert b.mean() == pytest.approx(13.21, abs=0.01) and b.max() == 228
    rgb = demosaic_grbg(b)
    mean = rgb.reshape(-1, 3).mean(0)
    assert mean[0] > mean[1] > mean[2]                 # warm indoor light: R > G > B
    assert mean == pytest.approx([15.35, 13.07, 11.68], abs=0.05)
    assert row_stripe(rgb[..., 1], np.ones(b.shape, bool)) < 3


@pytest.mark.parametrize("mode,name", [(DEPTH_11, "depth.11bit.raw"), (IR_10, "infrared.10bit.raw"),
                                       (BAYER, "bayer.raw")])
def test_real_frame_through_packets(real_raw_dir, mode, name):
    data, n, P = read(real_raw_dir, name), mode.packets_per_frame, mode.payload_bytes
    out = []
    asm = FrameAssembler(mode, out.append)
    for j in range(n):
        kind = SOF if j == 0 else EOF if j == n - 1 else MOF
        asm.feed(make_packet(mode.flag, kind, 77 + j, 123456, data[j * P:(j + 1) * P]))
    assert len(out) == 1 and out[0].data == data and not out[0].damaged
