"""Registration data from the camera (doc 6.1) turned into recording metadata.

- zero plane (GET_FIXED_PARAMS) -> depth focal length f = Z0 / (2 P) px at 640x480 (P refers
  to the 1280-wide sensor) and the disparity-to-depth model. libfreenect's raw->mm formula
  ``mm = 10 Z0 E / (E - P (raw/4 - C - 0.375))`` is exactly inverse-linear in raw, so it is
  stored as ``1/z[m] = a raw + b`` with ``a = -25 P / (Z0 E)``, ``b = 100/Z0 + 100 P (C + 0.375) / (Z0 E)``.
- reg_info -> the per-pixel depth->RGB rectification table (the device's fixed-point
  forward-difference recurrence, doc 6.2 step 3), fitted by an affine map per axis. With the
  depth-dependent shift of doc 6.2 step 2 this gives an RGB pinhole ``K`` and
  ``T_depth_rgb``: a pure x translation of the baseline ``10 R`` mm (R = dcmos_rcmos distance).
"""
from __future__ import annotations

import struct

import numpy as np

REG_INFO_FIELDS = (
    "dx_center", "ax", "bx", "cx", "dx", "dx_start", "ay", "by", "cy", "dy", "dy_start",
    "dx_beta_start", "dy_beta_start", "rollout_blank", "rollout_size", "dx_beta_inc", "dy_beta_inc",
    "dxdx_start", "dxdy_start", "dydx_start", "dydy_start", "dxdxdx_start", "dydxdx_start",
    "dxdxdy_start", "dydxdy_start", "back_comp1", "dydydx_start", "back_comp2", "dydydy_start",
)
ZERO_PLANE_FIELDS = ("dcmos_emitter_distance_cm", "dcmos_rcmos_distance_cm",
                     "reference_distance_mm", "reference_pixel_size_mm")
ZERO_PLANE_OFFSET = 94
# OpenNI's value, which libfreenect uses in place of the device's (typically 2.3)
RCMOS_DISTANCE_CM = 2.4
DEFAULT_ZERO_PLANE = {"dcmos_emitter_distance_cm": 7.5, "dcmos_rcmos_distance_cm": 2.3,
                      "reference_distance_mm": 120.0, "reference_pixel_size_mm": 0.1042}


def parse_reg_info(payload: bytes) -> dict[str, int]:
    """ALGORITHM_PARAMS 0x40 reply payload (118 bytes) -> the 29 named int32 fields."""
    need = 2 + 4 * len(REG_INFO_FIELDS)
    if len(payload) < need:
        raise ValueError(f"registration info reply has {len(payload)} bytes, needs {need}")
    return dict(zip(REG_INFO_FIELDS, struct.unpack_from(f"<{len(REG_INFO_FIELDS)}i", payload, 2)))


def pack_reg_info(reg: dict[str, int]) -> bytes:
    return b"\0\0" + struct.pack(f"<{len(REG_INFO_FIELDS)}i", *(int(reg.get(k, 0)) for k in REG_INFO_FIELDS))


def parse_pad_info(payload: bytes) -> dict[str, int]:
    if len(payload) < 8:
        raise ValueError(f"pad info reply has {len(payload)} bytes, needs 8")
    return dict(zip(("start_lines", "end_lines", "cropping_lines"), struct.unpack_from("<3H", payload, 2)))


def pack_pad_info(start_lines: int, end_lines: int, cropping_lines: int) -> bytes:
    return struct.pack("<4H", 0, start_lines, end_lines, cropping_lines)


def parse_const_shift(payload: bytes) -> int:
    if len(payload) < 4:
        raise ValueError(f"const shift reply has {len(payload)} bytes, needs 4")
    return struct.unpack_from("<H", payload, 2)[0]


def parse_zero_plane(payload: bytes) -> dict[str, float]:
    need = ZERO_PLANE_OFFSET + 16
    if len(payload) < need:
        raise ValueError(f"fixed-params (zero plane) reply has {len(payload)} bytes, needs {need}")
    return dict(zip(ZERO_PLANE_FIELDS, (float(v) for v in struct.unpack_from("<4f", payload, ZERO_PLANE_OFFSET))))


def pack_fixed_params(zp: dict[str, float], size: int) -> bytes:
    out = bytearray(size)
    struct.pack_into("<4f", out, ZERO_PLANE_OFFSET, *(zp[k] for k in ZERO_PLANE_FIELDS))
    return bytes(out)


def disparity_to_depth(zp: dict[str, float], const_shift: int) -> dict:
    """The inverse-linear model of libfreenect's raw->mm conversion (module docstring)."""
    P, Z0, E = zp["reference_pixel_size_mm"], zp["reference_distance_mm"], zp["dcmos_emitter_distance_cm"]
    if not (P > 0 and Z0 > 0 and E > 0):
        raise ValueError(f"zero-plane parameters must be positive, got {zp}")
    return {"model": "inverse-linear", "a": -25.0 * P / (Z0 * E),
            "b": 100.0 / Z0 + 100.0 * P * (const_shift + 0.375) / (Z0 * E)}


def _s32(v: float) -> int:
    x = int(v) & 0xFFFFFFFF
    return x - (1 << 32) if x & 0x80000000 else x


def rectification_table(reg: dict[str, int], width: int = 640, height: int = 480) -> tuple[np.ndarray, np.ndarray]:
    """Where each depth pixel lands in the RGB image before the depth-dependent shift.

    Returns (new_x, new_y), each (H, W) float64 pixels, from the fixed-point recurrence of
    doc 6.2 step 3 (rows run sequentially; columns are vectorised over rows).
    """
    g = {k: int(reg.get(k, 0)) for k in REG_INFO_FIELDS}
    X0 = _s32(g["dx_start"] * 2**13) >> 4
    Y0 = _s32(g["dy_start"] * 2**13) >> 4
    Xx, Xy = _s32(g["dxdx_start"] * 2**11) >> 3, _s32(g["dxdy_start"] * 2**11) >> 3
    Yx, Yy = _s32(g["dydx_start"] * 2**11) >> 3, _s32(g["dydy_start"] * 2**11) >> 3
    Xxx, Yxx = _s32(g["dxdxdx_start"] * 2**8), _s32(g["dydxdx_start"] * 2**8)
    Xxy, Yxy = _s32(g["dxdxdy_start"] * 2**8), _s32(g["dydxdy_start"] * 2**8)
    Yyx, Yyy = _s32(g["dydydx_start"] * 2**8), _s32(g["dydydy_start"] * 2**8)
    rows = np.zeros((6, height), np.int64)   # per row: cX, cXx, cXxx, cY, cYx, cYxx
    for y in range(height):
        Xxx += g["cx"]; Xx += Yxx >> 8; Yxx += g["dx"]
        X0 += Yx >> 6; Yx += Yyx >> 8; Yyx += g["bx"]
        Xxy += g["cy"]; Xy += Yxy >> 8; Yxy += g["dy"]
        Y0 += Yy >> 6; Yy += Yyy >> 8; Yyy += g["by"]
        rows[:, y] = (X0, Xx, Xxx, Y0, Xy, Xxy)
    cX, cXx, cXxx, cY, cYx, cYxx = (r.copy() for r in rows)
    dx = np.empty((height, width), np.float64)
    dy = np.empty((height, width), np.float64)
    ax, ay = g["ax"], g["ay"]
    for x in range(width):
        dx[:, x] = cX / 2**17
        dy[:, x] = cY / 2**17
        cX += cXx >> 6; cXx += cXxx >> 8; cXxx += ax
        cY += cYx >> 6; cYx += cYxx >> 8; cYxx += ay
    xs = np.arange(width, dtype=np.float64)[None, :]
    ys = np.arange(height, dtype=np.float64)[:, None]
    return xs + dx + 1, ys + dy + 1


def depth_intrinsics(zp: dict[str, float], width: int = 640, height: int = 480) -> list[list[float]]:
    """Depth camera K: f = Z0 / (2 P); principal point at (W/2, H/2) as libfreenect assumes."""
    f = zp["reference_distance_mm"] / (2 * zp["reference_pixel_size_mm"]) * width / 640
    return [[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]]


def rgb_calibration(reg: dict[str, int], zp: dict[str, float], width: int = 640,
                    height: int = 480) -> tuple[list[list[float]], list[list[float]]]:
    """(K_rgb, T_depth_rgb) from the rectification table fitted affinely, plus the shift."""
    Kd = np.asarray(depth_intrinsics(zp, width, height))
    nx, ny = rectification_table(reg, width, height)
    xs = np.broadcast_to(np.arange(width, dtype=np.float64)[None, :], nx.shape).ravel()
    ys = np.broadcast_to(np.arange(height, dtype=np.float64)[:, None], ny.shape).ravel()
    ax_, bx_ = np.polyfit(xs, nx.ravel(), 1)
    ay_, by_ = np.polyfit(ys, ny.ravel(), 1)
    P = zp["reference_pixel_size_mm"]
    shift0 = RCMOS_DISTANCE_CM / (2 * P) + 0.375
    fx, fy = ax_ * Kd[0, 0], ay_ * Kd[1, 1]
    K = [[fx, 0.0, bx_ + ax_ * Kd[0, 2] + shift0], [0.0, fy, by_ + ay_ * Kd[1, 2]], [0.0, 0.0, 1.0]]
    tx_m = RCMOS_DISTANCE_CM * 0.01 / ax_
    T = [[1.0, 0.0, 0.0, tx_m], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
    return K, T


def registration_meta(reg: dict[str, int], pad: dict[str, int], zp: dict[str, float], const_shift: int) -> dict:
    """The recording.json pieces: depth/ir/rgb K, disparity model, T_depth_rgb, raw device data."""
    Kd = depth_intrinsics(zp)
    Kir = depth_intrinsics(zp, 640, 480)
    Kir[1][2] = 488 / 2
    K_rgb, T = rgb_calibration(reg, zp)
    return {
        "depth": {"K": Kd, "disparity_to_depth": disparity_to_depth(zp, const_shift)},
        "ir": {"K": Kir},
        "rgb": {"K": K_rgb, "T_depth_rgb": T},
        "kinect_registration": {"reg_info": reg, "pad_info": pad, "zero_plane": zp, "const_shift": const_shift,
                                "rcmos_distance_cm_used": RCMOS_DISTANCE_CM},
    }
