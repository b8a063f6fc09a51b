"""Orthonormal 2D Haar wavelets (non-standard decomposition) on 2^k x 2^k squares.

Each level replaces the current s x s low-pass block by its half-size averages and the
three detail bands (horizontal, vertical, diagonal), all with weights +-1/2, so the
transform is orthonormal: <haar2d(a), haar2d(b)> = <a, b>, the identity behind
[NRH03]'s double products.
"""
from __future__ import annotations

import jax.numpy as jnp


def _check(res: int) -> None:
    if res < 1 or res & (res - 1):
        raise ValueError(f"haar2d: the square's side must be a power of two, got {res}")


def haar2d(x: jnp.ndarray) -> jnp.ndarray:
    """Forward transform over the last two axes, (..., R, R) -> (..., R, R)."""
    res = x.shape[-1]
    _check(res)
    out = jnp.asarray(x)
    s = res
    while s > 1:
        a = out[..., :s, :s]
        x00, x01 = a[..., 0::2, 0::2], a[..., 0::2, 1::2]
        x10, x11 = a[..., 1::2, 0::2], a[..., 1::2, 1::2]
        top = jnp.concatenate([x00 + x01 + x10 + x11, x00 - x01 + x10 - x11], -1)
        bot = jnp.concatenate([x00 + x01 - x10 - x11, x00 - x01 - x10 + x11], -1)
        out = out.at[..., :s, :s].set(0.5 * jnp.concatenate([top, bot], -2))
        s //= 2
    return out


def ihaar2d(c: jnp.ndarray) -> jnp.ndarray:
    """Inverse of :func:`haar2d`."""
    res = c.shape[-1]
    _check(res)
    out = jnp.asarray(c)
    s = 2
    while s <= res:
        h = s // 2
        avg, dh = out[..., :h, :h], out[..., :h, h:s]
        dv, dd = out[..., h:s, :h], out[..., h:s, h:s]
        blk = jnp.zeros(out.shape[:-2] + (s, s), out.dtype)
        blk = blk.at[..., 0::2, 0::2].set(0.5 * (avg + dh + dv + dd))
        blk = blk.at[..., 0::2, 1::2].set(0.5 * (avg - dh + dv - dd))
        blk = blk.at[..., 1::2, 0::2].set(0.5 * (avg + dh - dv - dd))
        blk = blk.at[..., 1::2, 1::2].set(0.5 * (avg - dh - dv + dd))
        out = out.at[..., :s, :s].set(blk)
        s *= 2
    return out
