"""Pixel decoders for the Kinect v1 streams, vectorised with numpy.

Depth (11-bit) and IR (10-bit) arrive as MSB-first bit streams: pixel 0 is the top
``nbits`` bits starting at byte 0 (protocol doc section 3.6). Bayer frames are GRBG:
row 0 is G R G R ..., row 1 is B G B G ...
"""
from __future__ import annotations

import numpy as np

DEPTH_NO_VALUE = 2047


def unpack_bits(buf: bytes | np.ndarray, nbits: int, shape: tuple[int, int]) -> np.ndarray:
    """Unpack an MSB-first packed stream of ``nbits``-bit pixels.

    buf: raw bytes, exactly ``prod(shape) * nbits / 8`` long. Returns uint16 ``shape``.
    """
    n_pix = shape[0] * shape[1]
    if n_pix % 8:
        raise ValueError(f"unpack_bits: {n_pix} pixels is not a multiple of 8")
    raw = np.frombuffer(buf, dtype=np.uint8) if not isinstance(buf, np.ndarray) else buf.reshape(-1)
    need = n_pix * nbits // 8
    if raw.size != need:
        raise ValueError(f"unpack_bits: {nbits}-bit {shape[1]}x{shape[0]} frame needs {need} bytes, got {raw.size}")
    # One group of nbits bytes holds 8 pixels. Two big-endian 64-bit windows per group,
    # one at its first byte and one ending at its last, cover every pixel whole, so each
    # pixel is one shift and mask of a machine word.
    groups = raw.reshape(-1, nbits)
    heads = np.ascontiguousarray(groups[:, :8]).view(">u8")[:, 0].astype(np.uint64)
    tails = np.ascontiguousarray(groups[:, nbits - 8:]).view(">u8")[:, 0].astype(np.uint64)
    tail_start = 8 * (nbits - 8)
    out = np.empty((groups.shape[0], 8), dtype=np.uint16)
    mask = np.uint64((1 << nbits) - 1)
    for k in range(8):
        end = (k + 1) * nbits
        word, shift = (heads, 64 - end) if end <= 64 else (tails, 64 - (end - tail_start))
        out[:, k] = (word >> np.uint64(shift)) & mask
    return out.reshape(shape)


def pack_bits(values: np.ndarray, nbits: int) -> bytes:
    """Inverse of :func:`unpack_bits`. values: (H, W) integers below 2**nbits."""
    v = np.asarray(values).reshape(-1).astype(np.uint32)
    if v.size % 8:
        raise ValueError(f"pack_bits: {v.size} pixels is not a multiple of 8")
    if v.size and int(v.max()) >= (1 << nbits):
        raise ValueError(f"pack_bits: value {int(v.max())} does not fit in {nbits} bits")
    shifts = np.arange(nbits - 1, -1, -1, dtype=np.uint32)
    bits = ((v[:, None] >> shifts[None, :]) & 1).astype(np.uint8)
    return np.packbits(bits.reshape(-1)).tobytes()


def unpack_depth11(buf: bytes, width: int = 640, height: int = 480) -> np.ndarray:
    """Raw 11-bit disparity, (H, W) uint16; 2047 means no reading."""
    return unpack_bits(buf, 11, (height, width))


def unpack_ir10(buf: bytes, width: int = 640, height: int = 488) -> np.ndarray:
    """10-bit IR intensity, (H, W) uint16 in 0..1023."""
    return unpack_bits(buf, 10, (height, width))


def bayer_from_bytes(buf: bytes, width: int = 640, height: int = 480) -> np.ndarray:
    """The 8-bit GRBG mosaic as (H, W) uint8."""
    raw = np.frombuffer(buf, dtype=np.uint8)
    if raw.size != width * height:
        raise ValueError(f"bayer frame {width}x{height} needs {width * height} bytes, got {raw.size}")
    return raw.reshape(height, width)


def demosaic_grbg(mosaic: np.ndarray) -> np.ndarray:
    """Bilinear demosaic of a GRBG mosaic. (H, W) uint8 -> (H, W, 3) uint8, RGB order."""
    import cv2

    # OpenCV names Bayer patterns by the second row's first two pixels, so GRBG
    # (row 0 = G R) is its "GB" code.
    return cv2.cvtColor(np.ascontiguousarray(mosaic), cv2.COLOR_BayerGB2RGB)


# (row parity, column parity, channel 0 R / 1 G / 2 B) of the GRBG pattern: row 0 = G R, row 1 = B G.
GRBG = ((0, 0, 1), (0, 1, 0), (1, 0, 2), (1, 1, 1))


def grbg_channels(height: int, width: int) -> np.ndarray:
    """The colour channel (0 R, 1 G, 2 B) each pixel of a GRBG mosaic holds, (H, W) uint8."""
    ch = np.empty((height, width), np.uint8)
    for r, c, k in GRBG:
        ch[r::2, c::2] = k
    return ch


def mosaic_grbg(rgb: np.ndarray) -> np.ndarray:
    """Sample an (H, W, 3) RGB image onto a GRBG mosaic, (H, W) same dtype."""
    out = np.empty(rgb.shape[:2], dtype=rgb.dtype)
    for r, c, k in GRBG:
        out[r::2, c::2] = rgb[r::2, c::2, k]
    return out


def photosite_means(mosaic: np.ndarray, uv: np.ndarray, channels: tuple[int, ...], sigma_px: float,
                    lut: np.ndarray | None = None) -> np.ndarray:
    """Each of ``channels`` (0 R, 1 G, 2 B) from the photosites of a GRBG mosaic (H, W, both even)
    around each subpixel position uv (M, 2) (col, row; pixel centres at integers): their mean
    with Gaussian weights of ``sigma_px`` (at least 0.2) on the distance, or at 0 the nearest
    one. The codes go through ``lut`` (256,) first when given. Returns (M, len(channels)) float32.

    The candidates are the four corners of the channel's lattice cell (2 px) that holds the
    position, for G on both of its lattices. A site beyond them is at least 2 px away on one
    axis: at sigma_px 0.7 it weighs at most 1.7 % of the nearest (a 3 x 3 neighbourhood read
    the saved sessions' rho_d the same to 1e-4). The mosaic is mirrored at its border, which
    keeps the pattern, and positions outside it read its border.

    A registered sample read this way is that channel's own measurement. For R or B, the
    bilinear demosaic read at the nearest pixel averages photosites up to 1.9 px from the
    position: per axis a blur of 0.58 px^2 and a noise variance of 0.56 of one photosite's.
    The nearest photosite gives 0.33 and 1.0, sigma_px 0.5 0.39 and 0.77, 0.7 0.53 and 0.57
    (each averaged over where the position falls in the lattice).
    """
    import cv2

    h, w = mosaic.shape
    if h % 2 or w % 2:
        raise ValueError(f"photosite_means: a GRBG mosaic has an even size, got {w}x{h}")
    if 0 < sigma_px < 0.2:
        # the nearest site's weight would underflow float32
        raise ValueError(f"photosite_means: sigma_px={sigma_px} must be 0 (the nearest) or at least 0.2")
    pad = 2                                  # a cell's far corner may lie 2 px out
    # Mirrored without repeating the edge (OpenCV's REFLECT_101), an even pad keeps the pattern.
    padded = cv2.copyMakeBorder(np.ascontiguousarray(mosaic), pad, pad, pad, pad, cv2.BORDER_REFLECT_101)
    # One look-up per pixel, not one per candidate (up to 8 per point); OpenCV's is 4x numpy's.
    flat = (cv2.LUT(padded, np.asarray(lut, np.float32)) if lut is not None else padded.astype(np.float32)).reshape(-1)
    wp = w + 2 * pad
    u = np.clip(uv[:, 0], 0, w - 1).astype(np.float32)
    v = np.clip(uv[:, 1], 0, h - 1).astype(np.float32)
    k2 = np.float32(-0.5 / sigma_px ** 2) if sigma_px > 0 else None
    # Per column (row) parity of a lattice: its cell's left (top) corner, the position's offset
    # from it in [0, 2), and the two corners' weights. The four lattices share them.
    cells = {}
    for axis, x in (("col", u), ("row", v)):
        for parity in (0, 1):
            corner = 2 * np.floor((x - parity) / 2) + parity
            d = x - corner
            w01 = (np.exp(k2 * d ** 2), np.exp(k2 * (2 - d) ** 2)) if k2 is not None else None
            cells[axis, parity] = (corner.astype(np.int64) + pad, d, w01)
    num = {ch: np.zeros(len(u), np.float32) for ch in channels}
    den = {ch: np.zeros(len(u), np.float32) for ch in channels}
    best = {ch: np.full(len(u), np.inf, np.float32) for ch in channels}
    for r, c, ch in GRBG:
        if ch not in num:
            continue
        (col, dc, wc), (row, dr, wr) = cells["col", c], cells["row", r]
        at = row * wp + col
        if k2 is None:
            near_c, near_r = dc > 1, dr > 1                  # the nearer corner on each axis
            d2 = np.where(near_c, 2 - dc, dc) ** 2 + np.where(near_r, 2 - dr, dr) ** 2
            closer = d2 < best[ch]
            best[ch] = np.where(closer, d2, best[ch])
            num[ch] = np.where(closer, flat[at + 2 * near_c + 2 * wp * near_r], num[ch])
            den[ch][:] = 1.0
            continue
        # Separable: corner (row + 2 i, col + 2 j) weighs wr_i wc_j. One vector per corner
        # (numpy sums a short last axis ten times slower than it adds rows).
        num[ch] += wr[0] * (wc[0] * flat[at] + wc[1] * flat[at + 2]) + wr[1] * (wc[0] * flat[at + 2 * wp] + wc[1] * flat[at + 2 * wp + 2])
        den[ch] += (wr[0] + wr[1]) * (wc[0] + wc[1])
    return np.stack([num[ch] / den[ch] for ch in channels], 1)
