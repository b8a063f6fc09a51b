"""The paper's integrator (§5.3, [NRH03]): S as a Haar-wavelet double product.

Per discretised normal n_j (texel centres of a 2 x Rn^2 sphere map, each with a fixed
tangent frame F_j) the local lighting

    G_j(t) = sum over env texels e landing in local texel t of L_e max(w'_e.z, 0) dw_e

is splatted onto a local hemisphere square (Rl x Rl) in F_j: the environment
"pre-rotated" once after capture. Each G_j is Haar-transformed and only its top k
coefficients (by summed |RGB|) are kept, the non-linear approximation. Per cluster
alpha and discretised view w'_o (texel centres of an Rv x Rv hemisphere square) the
BRDF slice fbar(t) = mean of f_ward(alpha; w', w'_o) over s x s sub-samples of local
texel t is Haar-transformed in full. Then

    S(n, wo) ~= sum_k G^_j[i_k] f^_(alpha, w'_o)[i_k]   (orthonormal: = sum_t G_j(t) fbar(t))

with j the normal texel of n, w'_o = F_j^T wo, and the slice interpolated bilinearly
between the four nearest discretised views. Slices are computed only for the clusters'
alphas. D uses the table of :mod:`.diffuse_table`, as the paper precomputes D over normals.

Memory: slices K * Rv^2 * Rl^2 * 4 B (16.8 MB per alpha at Rv = 32, Rl = 64), lighting
2 Rn^2 * k * 16 B (16.8 MB at Rn = 32, k = 512); the paper's 9.1 GB were 500 alphas.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ..brdf.ward import ward_lobe_h
from .diffuse_table import diffuse_table, read_diffuse
from .environment import EnvTexels, env_texels
from .sphere_lookup import hemi_uv, sphere_texel_of, tangent_frames, texel_directions, texel_of
from .wavelet import haar2d

NORMAL_RES = 32
LOCAL_RES = 64
VIEW_RES = 32
TOP_K = 512
SUBSAMPLE = 4


@partial(jax.jit, static_argnames=("local_res", "chunk"))
def local_lighting(env_dirs, l_cos_dw, frames, local_res: int, chunk: int = 32):
    """Splat the environment into each frame's local hemisphere: (J, 3, 3) -> (J, Rl, Rl, 3)."""
    nl = local_res * local_res

    def one(fr):                                            # (chunk, 3, 3)
        loc = jnp.einsum("td,cdk->ctk", env_dirs, fr)       # (chunk, T, 3) local directions
        z = loc[..., 2]
        idx = texel_of(hemi_uv(loc), local_res) + (jnp.arange(fr.shape[0]) * nl)[:, None]
        val = jnp.where((z > 0)[..., None], l_cos_dw[None] * z[..., None], 0.0)
        g = jax.ops.segment_sum(val.reshape(-1, 3), idx.reshape(-1), num_segments=fr.shape[0] * nl)
        return g.reshape(fr.shape[0], local_res, local_res, 3)

    j = frames.shape[0]
    out = jax.lax.map(one, frames.reshape(j // chunk, chunk, 3, 3))
    return out.reshape(j, local_res, local_res, 3)


def _hemi_texel_dirs(res: int) -> np.ndarray:
    return texel_directions(res)[0]                          # (res, res, 3), z >= 0


@partial(jax.jit, static_argnames=("local_res", "sub"))
def brdf_slices(alpha, views, local_res: int, sub: int):
    """Texel-averaged Ward slices (V, Rl, Rl) for views (V, 3) local, z > 0."""
    fine = jnp.asarray(_hemi_texel_dirs(local_res * sub))   # (Rl*s, Rl*s, 3)

    def one(wo):
        ci = fine[..., 2]
        h = fine + wo
        ch = h[..., 2] / jnp.linalg.norm(h, axis=-1)
        f = jnp.where(ci > 0, ward_lobe_h(alpha, ch, ci * wo[2]), 0.0)
        return f.reshape(local_res, sub, local_res, sub).mean((1, 3))

    return jax.lax.map(one, views)


@jax.jit
def _specular(frames, cidx, cval, slices, n, wo, cluster):
    k_views = slices.shape[1]
    rv = int(round(np.sqrt(k_views)))
    nl = slices.shape[2]
    nres = int(round(np.sqrt(frames.shape[0] // 2)))
    j = sphere_texel_of(n, nres)
    F = frames[j]                                           # (M, 3, 3)
    wl = jnp.einsum("md,mdk->mk", wo, F)
    wl = wl.at[:, 2].set(jnp.maximum(wl[:, 2], 1e-3))
    wl = wl / jnp.linalg.norm(wl, axis=-1, keepdims=True)
    # Bilinear weights over the view grid's texel centres, clamped at the horizon.
    x = hemi_uv(wl) * rv - 0.5
    i0 = jnp.clip(jnp.floor(x).astype(jnp.int32), 0, rv - 2)
    f = jnp.clip(x - i0, 0.0, 1.0)
    v00 = i0[:, 1] * rv + i0[:, 0]
    vidx = jnp.stack([v00, v00 + 1, v00 + rv, v00 + rv + 1], 1)                       # (M, 4)
    vw = jnp.stack([(1 - f[:, 0]) * (1 - f[:, 1]), f[:, 0] * (1 - f[:, 1]),
                    (1 - f[:, 0]) * f[:, 1], f[:, 0] * f[:, 1]], 1)
    ci = cidx[j]                                            # (M, k)
    flat = slices.reshape(-1)
    base = (cluster[:, None] * k_views + vidx) * nl         # (M, 4)
    b = (flat[base[:, :, None] + ci[:, None, :]] * vw[:, :, None]).sum(1)               # (M, k)
    s = (b[..., None] * cval[j]).sum(1)
    return jnp.where(((n * wo).sum(-1) > 0)[:, None], s, 0.0)


@dataclass(frozen=True)
class HaarIntegrator:
    d_table: jnp.ndarray    # padded D over normals, see diffuse_table
    frames: jnp.ndarray     # (2 Rn^2, 3, 3) tangent frames of the discretised normals
    cidx: jnp.ndarray       # (2 Rn^2, k) int32 kept Haar coefficient indices of G_j
    cval: jnp.ndarray       # (2 Rn^2, k, 3) their RGB values
    slices: jnp.ndarray     # (K, Rv^2, Rl^2) Haar coefficients of the BRDF slices
    name: str = "haar"

    @property
    def nbytes(self) -> int:
        return int(self.d_table.nbytes + self.frames.nbytes + self.cidx.nbytes + self.cval.nbytes
                   + self.slices.nbytes)

    def diffuse(self, n: jnp.ndarray) -> jnp.ndarray:
        """D(n) for unit normals (M, 3) -> (M, 3)."""
        return read_diffuse(self.d_table, jnp.asarray(n, jnp.float32))

    def specular(self, n: jnp.ndarray, wo: jnp.ndarray, cluster: jnp.ndarray) -> jnp.ndarray:
        """S(n, wo; alpha[cluster]) for (M, 3), (M, 3), (M,) int -> (M, 3); 0 where n.wo <= 0."""
        return _specular(self.frames, self.cidx, self.cval, self.slices, jnp.asarray(n, jnp.float32),
                         jnp.asarray(wo, jnp.float32), jnp.asarray(cluster, jnp.int32))


def make_haar(env_squares: np.ndarray, alphas: np.ndarray, normal_res: int = NORMAL_RES,
              local_res: int = LOCAL_RES, view_res: int = VIEW_RES, top_k: int = TOP_K,
              subsample: int = SUBSAMPLE) -> HaarIntegrator:
    if not 1 <= top_k <= local_res * local_res:
        raise ValueError(f"haar: top_k={top_k} must be between 1 and local_res^2={local_res ** 2}")
    env = env_texels(env_squares)
    frames = tangent_frames(jnp.asarray(texel_directions(normal_res).reshape(-1, 3)))
    g = local_lighting(env.dirs, env.l_dw, frames, local_res)
    coef = haar2d(jnp.moveaxis(g, -1, 1)).reshape(g.shape[0], 3, -1)        # (J, 3, Rl^2)
    _, cidx = jax.lax.top_k(jnp.abs(coef).sum(1), top_k)
    cval = jnp.take_along_axis(coef, cidx[:, None, :], 2).transpose(0, 2, 1)
    views = jnp.asarray(_hemi_texel_dirs(view_res).reshape(-1, 3))
    slices = jnp.stack([haar2d(brdf_slices(jnp.float32(a), views, local_res, subsample))
                        .reshape(views.shape[0], -1) for a in np.asarray(alphas, np.float32)])
    return HaarIntegrator(diffuse_table(env), frames, cidx.astype(jnp.int32), cval, slices)
