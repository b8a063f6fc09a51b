"""The reference integrator: eq. 4's two integrals as brute-force sums over the env texels.

    D(n)        = 1/pi sum_e L_e max(n.w_e, 0) dw_e
    S(n, wo; a) = sum_e L_e f_ward(a; w_e, wo) max(n.w_e, 0) dw_e

with the lobe written in world terms: cos_i = n.w, cos_o = n.wo and
cos_h = n.(w + wo) / |w + wo| = (cos_i + cos_o) / |w + wo|. Then

    f_ward cos_i = exp((1 - |w + wo|^2 / (cos_i + cos_o)^2) / a^2) sqrt(cos_i)
                   / (4 pi a^2 sqrt(cos_o)),

:func:`..brdf.ward.ward_lobe_h` with tan^2 = 1 / cos_h^2 - 1 and the cos_i under the
root cancelled, so a (query, texel) pair costs one exp, one division and one square
root. Queries go in chunks of CHUNK rows (a chunk's (CHUNK, T) temporaries stay in
cache); the cosines are element-wise products with the texel directions' rows (XLA's
dot is slow for an inner size of 3) and the sum over texels is one fused reduction.
Cost: M * T lobe evaluations, about 1 ns each on one core.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .environment import EnvTexels, env_texels
from .fused import fused_sums

CHUNK = 128


def chunked(fn, args: tuple, start=0, stop=None) -> jnp.ndarray:
    """fn over CHUNK-row slices of args (each (m, ...), m a multiple of CHUNK) -> (m, ...).

    Only the chunks that hold rows start..stop-1 are computed (start, stop may be traced
    values, so one compiled shape serves any count); every other row of the result is 0.
    """
    m = args[0].shape[0]
    if m % CHUNK:
        raise ValueError(f"chunked: {m} rows is not a multiple of CHUNK={CHUNK}")
    stop = m if stop is None else stop
    rows = jnp.arange(CHUNK)

    def body(k, out):
        a = k * CHUNK
        got = fn(*(jax.lax.dynamic_slice_in_dim(x, a, CHUNK) for x in args))
        inside = ((rows + a >= start) & (rows + a < stop)).reshape((CHUNK,) + (1,) * (got.ndim - 1))
        return jax.lax.dynamic_update_slice_in_dim(out, jnp.where(inside, got, 0.0), a, 0)

    shape = jax.eval_shape(fn, *(jax.ShapeDtypeStruct((CHUNK,) + x.shape[1:], x.dtype) for x in args))
    out = jnp.zeros((m,) + shape.shape[1:], shape.dtype)
    return jax.lax.fori_loop(start // CHUNK, (stop + CHUNK - 1) // CHUNK, body, out)


def _pad_rows(args: tuple) -> tuple:
    pad = (-args[0].shape[0]) % CHUNK
    return tuple(jnp.pad(a, [(0, pad)] + [(0, 0)] * (a.ndim - 1)) for a in args)


def texel_rows(dirs: jnp.ndarray, l_dw: jnp.ndarray) -> tuple[tuple, tuple]:
    """Texel directions (T, 3) and L*dw (T, C) as tuples of (T,) rows for the chunk kernels.

    Split before the chunk loop: rows sliced inside the loop body make XLA's fused loop
    2x slower.
    """
    return tuple(dirs.T), tuple(l_dw.T)


def _cosines(d_rows: tuple, v: jnp.ndarray) -> jnp.ndarray:
    """v (c, 3) against the texel directions' rows d_rows (3 x (T,)) -> (c, T)."""
    return v[:, 0:1] * d_rows[0] + v[:, 1:2] * d_rows[1] + v[:, 2:3] * d_rows[2]


def _weighted_sums(w: jnp.ndarray, l_cols: tuple) -> jnp.ndarray:
    """w (c, T) against C columns l_cols (C x (T,)) -> (c, C): a fused reduction, since a
    dot would first write w out (30 % of the kernel)."""
    return jnp.stack(fused_sums(w * col for col in l_cols), -1)


def specular_chunk(d_rows: tuple, l_cols: tuple, n: jnp.ndarray, wo: jnp.ndarray,
                   alpha: jnp.ndarray) -> jnp.ndarray:
    """S for c queries n, wo (c, 3), alpha (c,) over the texels of :func:`texel_rows` -> (c, C)."""
    ci = _cosines(d_rows, n)
    co = (n * wo).sum(-1, keepdims=True)
    # |w + wo|^2 as a sum of squares: 2 + 2 w.wo cancels catastrophically near the mirror
    # direction of a grazing view, where the lobe lies.
    hh = sum((d_rows[k] + wo[:, k:k + 1]) ** 2 for k in range(3))
    inv_a2 = (1.0 / (alpha * alpha))[:, None]
    lobe = jnp.exp(inv_a2 - inv_a2 * hh / (ci + co) ** 2)
    w = jnp.where(ci > 0, lobe * jnp.sqrt(jnp.maximum(ci, 0.0)), 0.0)
    scale = inv_a2 / (4.0 * jnp.pi) * jax.lax.rsqrt(jnp.maximum(co, 1e-12))
    return jnp.where(co > 0, _weighted_sums(w, l_cols) * scale, 0.0)


@jax.jit
def diffuse_sum(dirs: jnp.ndarray, l_dw: jnp.ndarray, n: jnp.ndarray) -> jnp.ndarray:
    """D for normals n (M, 3), given texel dirs (T, 3) and L*dw (T, C) -> (M, C)."""
    d_rows, l_cols = texel_rows(dirs, l_dw)

    def one(nc):
        return _weighted_sums(jnp.maximum(_cosines(d_rows, nc), 0.0), l_cols) / jnp.pi
    return chunked(one, _pad_rows((n,)))[:n.shape[0]]


@jax.jit
def specular_sum(dirs: jnp.ndarray, l_dw: jnp.ndarray, n: jnp.ndarray, wo: jnp.ndarray,
                 alpha: jnp.ndarray) -> jnp.ndarray:
    """S for n, wo (M, 3) unit and alpha (M,), given dirs (T, 3) and L*dw (T, C) -> (M, C)."""
    return chunked(partial(specular_chunk, *texel_rows(dirs, l_dw)), _pad_rows((n, wo, alpha)))[:n.shape[0]]


@dataclass(frozen=True)
class ExactIntegrator:
    """Brute force over the texels of ``env``; alphas (K,) Ward alpha per cluster."""

    env: EnvTexels
    alphas: jnp.ndarray
    name: str = "exact"

    @property
    def nbytes(self) -> int:
        return int(self.env.dirs.nbytes + self.env.radiance.nbytes + self.env.d_omega.nbytes)

    def diffuse(self, n: jnp.ndarray) -> jnp.ndarray:
        """D(n) for unit normals (M, 3) -> (M, C)."""
        return diffuse_sum(self.env.dirs, self.env.l_dw, jnp.asarray(n, jnp.float32))

    def specular(self, n: jnp.ndarray, wo: jnp.ndarray, cluster: jnp.ndarray) -> jnp.ndarray:
        """S(n, wo; alpha[cluster]) for (M, 3), (M, 3), (M,) int -> (M, C); 0 where n.wo <= 0."""
        a = self.alphas[jnp.asarray(cluster)]
        return specular_sum(self.env.dirs, self.env.l_dw, jnp.asarray(n, jnp.float32),
                            jnp.asarray(wo, jnp.float32), a)


def make_exact(env_squares: np.ndarray, alphas: np.ndarray) -> ExactIntegrator:
    return ExactIntegrator(env_texels(env_squares), jnp.asarray(alphas, jnp.float32))
