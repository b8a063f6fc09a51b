"""The reference integrator: eq. 4's two integrals as brute-force sums over the env texels.

    D(n)        = 1/pi sum_e L_e max(n.w_e, 0) dw_e
    S(n, wo; a) = sum_e L_e f_ward(a; w_e, wo) max(n.w_e, 0) dw_e

with the lobe written in world terms: cos_i = n.w, cos_o = n.wo and
cos_h = n.(w + wo) / |w + wo| = (cos_i + cos_o) / sqrt(2 + 2 w.wo), so each chunk of
queries costs two (c, T) matrix products and element-wise work, never a (c, T, 3) array.
Cost: M * T lobe evaluations (T = 2 * 128^2 = 32768), about 1 s per 10^3 queries on 2 cores.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ..brdf.ward import ward_lobe_h
from .environment import EnvTexels, env_texels

CHUNK = 128


def _chunked(fn, args: tuple, m: int) -> jnp.ndarray:
    """Apply fn to CHUNK-row slices of args (each (m, ...)), padding m up to a multiple."""
    pad = (-m) % CHUNK
    args = tuple(jnp.pad(a, [(0, pad)] + [(0, 0)] * (a.ndim - 1)) for a in args)
    out = jax.lax.map(lambda a: fn(*a), tuple(a.reshape((-1, CHUNK) + a.shape[1:]) for a in args))
    return out.reshape((-1,) + out.shape[2:])[:m]


@jax.jit
def diffuse_sum(dirs: jnp.ndarray, l_dw: jnp.ndarray, n: jnp.ndarray) -> jnp.ndarray:
    """D for normals n (M, 3), given texel dirs (T, 3) and L*dw (T, C) -> (M, C)."""
    def one(nc):
        return jnp.maximum(nc @ dirs.T, 0.0) @ l_dw / jnp.pi
    return _chunked(one, (n,), n.shape[0])


@jax.jit
def specular_sum(dirs: jnp.ndarray, l_dw: jnp.ndarray, n: jnp.ndarray, wo: jnp.ndarray,
                 alpha: jnp.ndarray) -> jnp.ndarray:
    """S for n, wo (M, 3) unit and alpha (M,), given dirs (T, 3) and L*dw (T, C) -> (M, C)."""
    def one(nc, oc, ac):
        ci = nc @ dirs.T
        co = (nc * oc).sum(-1, keepdims=True)
        cio = oc @ dirs.T
        ch = (ci + co) * jax.lax.rsqrt(jnp.maximum(2.0 + 2.0 * cio, 1e-12))
        f = ward_lobe_h(ac[:, None], ch, ci * co)
        w = jnp.where((ci > 0) & (co > 0), f * ci, 0.0)
        return w @ l_dw
    return _chunked(one, (n, wo, alpha), n.shape[0])


@dataclass(frozen=True)
class ExactIntegrator:
    """Brute force over the texels of ``env``; alphas (K,) Ward alpha per cluster."""

    env: EnvTexels
    alphas: jnp.ndarray
    name: str = "exact"

    @property
    def nbytes(self) -> int:
        return int(self.env.dirs.nbytes + self.env.radiance.nbytes + self.env.d_omega.nbytes)

    def _l_dw(self) -> jnp.ndarray:
        return self.env.radiance * self.env.d_omega[:, None]

    def diffuse(self, n: jnp.ndarray) -> jnp.ndarray:
        """D(n) for unit normals (M, 3) -> (M, C)."""
        return diffuse_sum(self.env.dirs, self._l_dw(), jnp.asarray(n, jnp.float32))

    def specular(self, n: jnp.ndarray, wo: jnp.ndarray, cluster: jnp.ndarray) -> jnp.ndarray:
        """S(n, wo; alpha[cluster]) for (M, 3), (M, 3), (M,) int -> (M, C); 0 where n.wo <= 0."""
        a = self.alphas[jnp.asarray(cluster)]
        return specular_sum(self.env.dirs, self._l_dw(), jnp.asarray(n, jnp.float32),
                            jnp.asarray(wo, jnp.float32), a)


def make_exact(env_squares: np.ndarray, alphas: np.ndarray) -> ExactIntegrator:
    return ExactIntegrator(env_texels(env_squares), jnp.asarray(alphas, jnp.float32))
