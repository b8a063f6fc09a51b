"""Single-layer EXR images through the OpenEXR 3 Python API.

Blender reads one layer per image through ``Image.pixels``, so every map is its own
file: RGB maps as channels R, G, B and scalar maps as channel Y. Images are top-down
(row 0 is the top), as everywhere in ``core``.
"""
from __future__ import annotations

import contextlib
import errno
import os
from pathlib import Path
from typing import Iterator

import numpy as np

# Under this much free space after a failed write, the disk is taken to be full: Blender and
# OpenEXR report a full disk as a RuntimeError with their own wording, or a wrong one.
LOW_SPACE_BYTES = 16 << 20


class DiskFullError(OSError):
    """``path`` could not be written because its disk is full; nothing was left under its name.

    free_bytes: space left after the failure (None: unknown); cause: the writer's own error;
    kept: what the message says is unchanged (default: the previous file of that name).
    """

    def __init__(self, path: str | Path, free_bytes: int | None, cause: str, kept: str | None = None):
        kept = kept or f"the previous {Path(path).name}, if there was one, is unchanged"
        free = "" if free_bytes is None else f", {free_bytes / 2**20:.1f} MiB free"
        super().__init__(errno.ENOSPC, f"the disk is full{free}, so this file was not written and {kept}. "
                         f"Free some space and run again ({cause})", str(path))
        self.free_bytes, self.cause = free_bytes, cause

    def __str__(self) -> str:
        return f"{self.filename}: {self.strerror}"


def free_bytes(folder: Path) -> int | None:
    try:
        st = os.statvfs(folder)
    except OSError:
        return None
    return st.f_bavail * st.f_frsize


def disk_full(e: BaseException, folder: Path) -> bool:
    """Whether ``e``, raised while writing into ``folder``, looks like a full disk."""
    if getattr(e, "errno", None) in (errno.ENOSPC, errno.EDQUOT) or "no space left" in str(e).lower():
        return True
    free = free_bytes(folder)
    return free is not None and free < LOW_SPACE_BYTES


@contextlib.contextmanager
def atomic_write(path: str | Path, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path beside ``path`` for the caller to write; when the block ends, sync
    it and rename it onto ``path``. On any error the temporary file is removed and ``path`` is
    left as it was; a full disk is raised as :class:`DiskFullError` naming ``path``.

    The temporary name is ``path.name + suffix`` (some writers pick the format by extension).
    """
    path = Path(path)
    tmp = path.with_name(path.name + suffix)
    try:
        yield tmp
        if not tmp.is_file():
            raise OSError(f"{tmp}: the writer reported success but left no file")
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)  # a full disk may only show here (delayed allocation, network disks)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(e, Exception) and not isinstance(e, DiskFullError) and disk_full(e, path.parent):
            raise DiskFullError(path, free_bytes(path.parent), f"{type(e).__name__}: {e}") from e
        raise


def write_exr(path: str | Path, image: np.ndarray) -> Path:
    """Write (H, W), (H, W, 1) or (H, W, 3) float data as a float32 ZIP-compressed EXR.

    The file is written beside its target and renamed into place (:func:`atomic_write`), so
    a crash or a full disk never leaves a half-written map.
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
    with atomic_write(path, ".tmp.exr") as tmp, OpenEXR.File(header, channels) as f:
        f.write(str(tmp))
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
