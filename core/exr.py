"""Single-layer EXR images through the OpenEXR 3 Python API.

Blender reads one layer per image through ``Image.pixels``, so every map is its own
file: RGB maps as channels R, G, B and scalar maps as channel Y. Images are top-down
(row 0 is the top), as everywhere in ``core``.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def write_exr(path: str | Path, image: np.ndarray) -> Path:
    """Write (H, W), (H, W, 1) or (H, W, 3) float data as a float32 ZIP-compressed EXR.

    The file is written beside its target and renamed into place, so a crash never
    leaves a half-written map.
    """
    import OpenEXR

    path = Path(path)
    img = np.asarray(image, np.float32)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim == 2:
        channels = {"Y": np.ascontiguousarray(img)}
    elif img.ndim == 3 and img.shape[2] == 3:
        channels = {"RGB": np.ascontiguousarray(img)}
    else:
        raise ValueError(f"{path}: EXR image must be (H, W) or (H, W, 3), got shape {img.shape}")
    if not np.isfinite(img).all():
        raise ValueError(f"{path}: refusing to write NaN or inf into an EXR map")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    tmp = path.with_name(path.name + ".tmp.exr")
    with OpenEXR.File(header, channels) as f:
        f.write(str(tmp))
    os.replace(tmp, path)
    return path


def read_exr(path: str | Path) -> np.ndarray:
    """Read a single-layer EXR: (H, W, 3) for RGB files, (H, W) for one channel. float32."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such EXR file")
    try:
        with OpenEXR.File(str(path)) as f:
            ch = f.channels()
            if "RGB" in ch:
                return np.asarray(ch["RGB"].pixels, np.float32)
            if "RGBA" in ch:
                return np.asarray(ch["RGBA"].pixels, np.float32)[..., :3]
            if len(ch) == 1:
                return np.asarray(next(iter(ch.values())).pixels, np.float32)
            raise ValueError(f"{path}: expected an RGB or single-channel EXR, found channels {sorted(ch)}")
    except ValueError as e:
        if str(path) in str(e):
            raise
        raise ValueError(f"{path}: not a readable EXR file ({e})") from e
    except (RuntimeError, OSError, TypeError) as e:
        raise ValueError(f"{path}: not a readable EXR file ({e})") from e
