"""Fuzz of the EXR reader (core/exr.py ``read_exr``) on random, truncated and bit-flipped files:
it returns a finite-shaped float32 array or raises ValueError, never another exception type."""
from __future__ import annotations

import tempfile
from functools import lru_cache
from pathlib import Path

import numpy as np
from hypothesis import given, strategies as st

from appfusion.benchmarks.fuzz_long import fuzz_settings, tried
from appfusion.core.exr import read_exr, write_exr

_DIR = Path(tempfile.mkdtemp(prefix="appfusion-fuzz-exr-"))


@lru_cache(maxsize=None)
def valid_exr(kind: str) -> bytes:
    img = np.random.default_rng(0).random((5, 7, 3) if kind == "rgb" else (5, 7)).astype(np.float32)
    return write_exr(_DIR / f"valid-{kind}.exr", img).read_bytes()


def read_bytes_as_exr(data: bytes):
    p = _DIR / "fuzz.exr"
    p.write_bytes(data)
    try:
        img = read_exr(p)
    except ValueError as e:
        return e
    assert img.dtype == np.float32 and img.ndim in (2, 3)
    return img


@fuzz_settings(200)
@given(st.binary(max_size=512))
def test_fuzz_exr_random_bytes(data):
    tried("exr_random")
    read_bytes_as_exr(data)


@fuzz_settings(200)
@given(st.sampled_from(["rgb", "y"]), st.data())
def test_fuzz_exr_truncated_and_flipped(kind, data):
    tried("exr_mutated")
    b = bytearray(valid_exr(kind))
    if data.draw(st.booleans()):
        b = b[:data.draw(st.integers(0, len(b) - 1))]
    for _ in range(data.draw(st.integers(0, 4))):
        if b:
            j = data.draw(st.integers(0, len(b) - 1))
            b[j] ^= data.draw(st.integers(1, 255))
    read_bytes_as_exr(bytes(b))


def test_exr_error_names_the_file():
    e = read_bytes_as_exr(valid_exr("rgb")[:-10])   # cut inside the pixel data
    assert isinstance(e, ValueError) and "fuzz.exr" in str(e)
