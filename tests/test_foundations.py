"""Known answers for the shared building blocks: decoders, depth, sphere map, EXR, accuracy."""
import numpy as np
import pytest

from appfusion.core import accuracy, sphere_map
from appfusion.core.calib.depth import depth_to_metres, metres_to_disparity
from appfusion.core.exr import read_exr, write_exr
from appfusion.core.kinect import decode

DEPTH_META = {"encoding": "kinect-disparity-11",
              "disparity_to_depth": {"model": "inverse-linear", "a": -0.0030711016, "b": 3.3309495161}}


def test_unpack_known_bits():
    # Pixels 0..7 = 1, 2, 4, ..., 128 packed MSB-first in 11 bits each.
    vals = np.array([[1 << k for k in range(8)]], np.uint16)
    packed = decode.pack_bits(vals, 11)
    bits = "".join(format(int(v), "011b") for v in vals[0])
    assert packed == int(bits, 2).to_bytes(11, "big")
    assert np.array_equal(decode.unpack_bits(packed, 11, (1, 8)), vals)


@pytest.mark.parametrize("nbits", [10, 11])
def test_pack_unpack_round_trip(nbits):
    rng = np.random.default_rng(nbits)
    v = rng.integers(0, 1 << nbits, (48, 64)).astype(np.uint16)
    assert np.array_equal(decode.unpack_bits(decode.pack_bits(v, nbits), nbits, v.shape), v)


def test_unpack_rejects_wrong_length():
    with pytest.raises(ValueError, match="needs 422400 bytes"):
        decode.unpack_depth11(b"\0" * 1000)


def test_real_frames_decode(real_raw_dir):
    depth = decode.unpack_depth11((real_raw_dir / "depth.11bit.raw").read_bytes())
    valid = depth[depth < 2047]
    assert 700 < valid.min() and valid.max() < 1100  # a living room at 0.8-4 m
    # No bit slip: neighbouring rows agree far better than random rows would.
    assert np.median(np.abs(np.diff(depth.astype(int), axis=0))[depth[1:] < 2047]) <= 2
    ir = decode.unpack_ir10((real_raw_dir / "infrared.10bit.raw").read_bytes())
    assert ir.max() <= 1023 and 5 < ir.mean() < 200
    rgb = decode.demosaic_grbg(decode.bayer_from_bytes((real_raw_dir / "bayer.raw").read_bytes()))
    assert rgb.shape == (480, 640, 3)


def test_mosaic_then_demosaic_keeps_sampled_channels():
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (12, 12, 3)).astype(np.uint8)
    back = decode.demosaic_grbg(decode.mosaic_grbg(img))
    inner = (slice(2, -2), slice(2, -2))  # OpenCV treats the one-pixel border differently
    assert np.array_equal(back[0::2, 1::2, 0][inner], img[0::2, 1::2, 0][inner])  # R sites keep R
    assert np.array_equal(back[1::2, 0::2, 2][inner], img[1::2, 0::2, 2][inner])  # B sites keep B


def test_photosite_means_known_answers():
    m = np.arange(48, dtype=np.uint8).reshape(6, 8)          # GRBG: R at (even row, odd col), B at (odd, even)
    uv = np.array([[0.4, 0.3], [3.2, 2.9], [7.4, 5.4], [-3.0, -3.0], [2.0, 1.0]])   # (col, row)
    near = decode.photosite_means(m, uv, (0, 1, 2), 0.0)
    # (row, col): R (0, 1), (2, 3), (6, 7) mirrored to (4, 7), the corner's; G on either lattice
    # (0, 0), (3, 3), (5, 7); B (1, 0), (3, 4), (5, 8) mirrored to (5, 6)
    np.testing.assert_array_equal(near[:4], [[1, 0, 8], [19, 27, 28], [39, 47, 46], [1, 0, 8]])
    # (2, 1) is the centre of the R cell (rows 0 and 2, columns 1 and 3): the mean of its corners
    assert decode.photosite_means(m, uv[4:], (0,), 0.5)[0, 0] == pytest.approx((1 + 3 + 17 + 19) / 4, rel=1e-6)
    # from (3.2, 2.9), G's candidates are the corners of its cell on both lattices, (col, row):
    sites = np.array([(2, 2), (4, 2), (2, 4), (4, 4), (3, 1), (5, 1), (3, 3), (5, 3)], float)
    w = np.exp(-((sites - uv[1]) ** 2).sum(1) / (2 * 0.5 ** 2))
    expect = (w * (sites[:, 1] * 8 + sites[:, 0])).sum() / w.sum()
    assert decode.photosite_means(m, uv[1:2], (1,), 0.5)[0, 0] == pytest.approx(expect, rel=1e-5)
    lut = np.linspace(0, 1, 256, dtype=np.float32) ** 2
    np.testing.assert_allclose(decode.photosite_means(m, uv, (2,), 0.0, lut)[:, 0], lut[near[:, 2].astype(int)])
    with pytest.raises(ValueError, match="even size"):
        decode.photosite_means(m[:5], uv, (0,), 0.0)
    with pytest.raises(ValueError, match="sigma_px=0.1"):
        decode.photosite_means(m, uv, (0,), 0.1)


def test_depth_conversion_known_values():
    raw = np.array([[600, 800, 2047]], np.uint16)
    m = depth_to_metres(raw, DEPTH_META)
    np.testing.assert_allclose(m[0, :2], [0.672, 1.144], atol=2e-3)  # protocol doc §6.4 table
    assert m[0, 2] == 0
    assert np.array_equal(metres_to_disparity(m, DEPTH_META)[0, :2], raw[0, :2])
    np.testing.assert_allclose(depth_to_metres(np.array([[1500]], np.uint16), {"encoding": "depth-mm"}), 1.5)
    with pytest.raises(ValueError, match="depth.encoding"):
        depth_to_metres(raw, {"encoding": "weird"})


def test_sphere_map_round_trip_and_measure():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    face, uv = sphere_map.sphere_to_squares(d)
    np.testing.assert_allclose(sphere_map.squares_to_sphere(face, uv), d, atol=1e-12)
    assert abs(sphere_map.hemi_texel_solid_angles(32).sum() - 2 * np.pi) < 1e-6
    assert abs(sphere_map.equirect_solid_angles(32, 64).sum() - 4 * np.pi) < 1e-9
    # The pole maps to the square's centre, the equator to its border.
    np.testing.assert_allclose(sphere_map.hemi_to_square(np.array([0.0, 0, 1])), [0.5, 0.5])


def test_equirect_convention():
    d = sphere_map.equirect_directions(4, 8)
    np.testing.assert_allclose(d[0, :, 2].min(), np.sin(np.pi / 2 - np.pi / 8))  # top row is +z
    row, col = sphere_map.directions_to_equirect_pixel(np.array([0.0, 1.0, 0.0]), 4, 8)
    assert (row, col) == (2.0, 6.0)  # +y is azimuth +pi/2, three quarters across


def test_equirect_to_squares_preserves_integral():
    E = sphere_map.equirect_directions(128, 256)
    f = (1.0 + E[..., 2] + 0.5 * E[..., 0])[..., None]
    sq = sphere_map.equirect_to_squares(f, 64)
    w = sphere_map.hemi_texel_solid_angles(64)
    total = (sq[..., 0] * w).sum()
    assert abs(total - 4 * np.pi) / (4 * np.pi) < 2e-3


def test_exr_round_trip(tmp_path):
    rgb = np.random.default_rng(2).random((5, 7, 3)).astype(np.float32) * 10
    y = rgb[..., 0].copy()
    assert np.array_equal(read_exr(write_exr(tmp_path / "a.exr", rgb)), rgb)
    assert np.array_equal(read_exr(write_exr(tmp_path / "b.exr", y)), y)
    with pytest.raises(ValueError, match="NaN"):
        write_exr(tmp_path / "c.exr", np.full((2, 2), np.nan))
    (tmp_path / "bad.exr").write_bytes(b"not an exr")
    with pytest.raises(ValueError, match="bad.exr"):
        read_exr(tmp_path / "bad.exr")


def test_ate_and_alignment():
    rng = np.random.default_rng(3)
    T = np.tile(np.eye(4), (10, 1, 1))
    T[:, :3, 3] = rng.normal(size=(10, 3))
    A = np.eye(4)
    A[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    A[:3, 3] = [1, 2, 3]
    assert accuracy.ate_rmse_m(A @ T, T) < 1e-9
    assert accuracy.ate_rmse_m(A @ T, T, align=False) > 0.5


def test_label_matching():
    truth = np.array([0, 0, 1, 1, 2, 2])
    est = np.array([2, 2, 0, 0, 1, 0])
    mapping, acc = accuracy.best_label_matching(est, truth, 3, 3)
    assert mapping == {2: 0, 0: 1, 1: 2} and acc == pytest.approx(5 / 6)


def test_spread_label_oracle():
    # Six groups on a line, materials 0 0 0 1 1 1; groups 0 and 5 seen. Spread by nearness,
    # groups 1 and 2 take material 0 (right, wrong), 3 and 4 material 1 (right, right)...
    x = np.repeat(np.arange(6.0), 2)
    P = np.c_[x, np.zeros_like(x), np.zeros_like(x)]
    truth = np.repeat([0, 0, 1, 1, 1, 1], 2)
    group = np.repeat(np.arange(6), 2)
    seen = np.array([True, False, False, False, False, True])
    # ...group 2 (x = 2) is nearer group 0 and wrong: 10 of 12 points right.
    assert accuracy.spread_label_oracle(P, truth, group, seen) == pytest.approx(10 / 12)
    # A seen group's own points count right even when mixed, and its majority (a tie: the
    # lower label) is what spreads: group 5 reads (1, 0), so groups 3 and 4 take 0.
    truth2 = truth.copy()
    truth2[11] = 0
    assert accuracy.spread_label_oracle(P, truth2, group, seen) == pytest.approx(6 / 12)
    assert accuracy.spread_label_oracle(P, truth, group, np.zeros(6, bool)) == 0.0


def test_board_symmetry_removes_a_quarter_turn():
    rng = np.random.default_rng(4)
    T = np.tile(np.eye(4), (6, 1, 1))
    T[:, :3, 3] = rng.normal(size=(6, 3))
    Rz = np.eye(4)
    Rz[:2, :2] = [[0, 1], [-1, 0]]  # the estimate's "circle 1" is the truth's circle 2
    S = accuracy.board_symmetry(Rz @ T, T)
    assert accuracy.ate_rmse_m(S @ Rz @ T, T, align=False) < 1e-12
