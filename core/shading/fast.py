"""The fast integrator: a diffuse table over normals and filtered importance sampling for S.

D: the table of :mod:`.diffuse_table`.

S, for clusters with alpha >= COARSE_MIN_ALPHA (0.15): the exact sum of :mod:`.exact`
over the 2 x 32^2 level of the environment's box mip pyramid (2048 texels instead of
32768); a broad lobe hardly changes over a 32^2 texel, so the sum stays within 0.5 %
of the full one on average (bench).

S, for sharper lobes: filtered importance sampling of the Ward lobe. N fixed half vectors per alpha,
h_k at tan(theta_h) = alpha sqrt(-ln u_k), phi_k = 2 pi v_k (a stratified lattice),
are placed in the frame of (n, plane of wo) and reflected about h_k to w_k. With the
Ward sampling density the estimator's weight is smooth,

    S ~= 1/N sum_k Lbar(w_k) sqrt(cos_i / cos_o) (wo . h_k) cos^3(theta_h,k),

and each radiance Lbar is read from a box-filtered mip pyramid of the environment
(2 x 128^2 down to 2 x 4^2, one copy for all clusters) at the level whose texel matches
the sample's share 1 / (N pdf(w_k)) of the lobe, blending two levels. Split-sum
prefiltering was tried first and missed the target badly at grazing views (the lobe
is anisotropic and clipped by the surface's horizon there); see docs/appearance.md.

The lights are summed exactly, not sampled: 32 samples cannot resolve a sharp lobe
crossing the edge of a lamp 30 times brighter than the room. Each texel's luminance
above PEAK_FACTOR x the environment's 90th percentile (at most MAX_PEAKS texels, the
brightest) is split off (:func:`split_peaks`); the sampled estimate runs on the
clipped environment, whose contrast is now bounded, and the excess texels go through
the exact sum of :mod:`.exact`. Broad lobes keep the whole environment at 32^2.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ..sphere_map import hemi_texel_solid_angles
from .environment import EnvTexels, env_texels
from .diffuse_table import diffuse_table, read_diffuse
from .exact import chunked, specular_chunk, specular_sum, texel_rows
from .sphere_lookup import bilinear_flat_uv, hemi_uv, pad_squares, tangent_frames

N_RINGS = 4
N_PER_RING = 8
N_COS = 64
MIN_RES = 4
LEVEL_BIAS = -0.5
COARSE_MIN_ALPHA = 0.15
COARSE_RES = 32
PEAK_FACTOR = 4.0
MAX_PEAKS = 4096


def lobe_samples(alpha: float, rings: int = N_RINGS, per_ring: int = N_PER_RING) -> np.ndarray:
    """Half vectors (rings * per_ring, 3) in the local frame, x along the plane of incidence.

    Rings at the mid-quantiles u_j of the Ward half-angle density (tan = alpha sqrt(-ln u)),
    azimuths evenly spaced and closed under phi -> -phi, alternate rings offset by half a
    step: the set is symmetric about the plane of incidence, like the lobe, and its
    centroid is exact, which a sequence such as the golden-ratio one is not.
    """
    j, a = np.meshgrid(np.arange(rings), np.arange(per_ring), indexing="ij")
    u = (j + 0.5) / rings
    th = np.arctan(alpha * np.sqrt(-np.log(u)))
    ph = 2 * np.pi * (a + 0.5 * (j % 2)) / per_ring
    h = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
    return h.reshape(-1, 3).astype(np.float32)


def box_down(level: np.ndarray) -> np.ndarray:
    """(2, R, R, C) -> (2, R/2, R/2, C): solid-angle-weighted means of 2 x 2 texels."""
    r = level.shape[1]
    dw = hemi_texel_solid_angles(r)[None, :, :, None]
    num = (level * dw).reshape(2, r // 2, 2, r // 2, 2, -1).sum((2, 4))
    return num / dw.reshape(1, r // 2, 2, r // 2, 2, 1).sum((2, 4))


def env_pyramid(env_squares: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Solid-angle-weighted 2x2 box mips of (2, R, R, 3) down to MIN_RES, padded and flattened.

    Returns flat (P, 3), res (L,) int32 and offset (L,) int32 of each level in ``flat``.
    """
    level = np.asarray(env_squares, np.float64)
    parts, res, off, at = [], [], [], 0
    while True:
        r = level.shape[1]
        p = pad_squares(level).reshape(-1, 3)
        parts.append(p)
        res.append(r)
        off.append(at)
        at += p.shape[0]
        if r <= MIN_RES or r % 2:
            break
        level = box_down(level)
    return (np.concatenate(parts).astype(np.float32), np.asarray(res, np.int32),
            np.asarray(off, np.int32))


def split_peaks(env_squares: np.ndarray) -> tuple[np.ndarray, EnvTexels]:
    """(2, R, R, 3) -> the clipped environment (2, R, R, 3) and the excess over it as
    the texels that carry any (P, with P <= MAX_PEAKS; P = 0 for an even environment)."""
    env = np.asarray(env_squares, np.float64)
    lum = env.mean(-1)
    flat = np.sort(lum.ravel())
    t = PEAK_FACTOR * np.percentile(flat, 90)
    if flat.size > MAX_PEAKS:
        t = max(t, flat[-MAX_PEAKS - 1])
    clipped = env * np.minimum(1.0, t / np.maximum(lum, 1e-30))[..., None]
    tex = env_texels((env - clipped).astype(np.float32))
    keep = np.flatnonzero(lum.ravel() > t)
    return clipped.astype(np.float32), EnvTexels(tex.dirs[keep], tex.radiance[keep], tex.d_omega[keep])


def lobe_albedo(alpha: float, env: EnvTexels) -> np.ndarray:
    """Directional albedo (N_COS,) of the Ward lobe, int f cos dw, at cos_o = linspace(0, 1, N_COS).

    Computed with the exact integrator over ``env``'s texels under a white probe, so it
    matches the reference's own quadrature.
    """
    co = np.maximum(np.linspace(0.0, 1.0, N_COS), 1e-3)
    wo = np.stack([np.sqrt(1 - co * co), np.zeros_like(co), co], -1).astype(np.float32)
    nz = np.tile(np.float32([0, 0, 1]), (N_COS, 1))
    out = specular_sum(env.dirs, env.d_omega[:, None], nz, wo, jnp.full(N_COS, alpha, jnp.float32))
    return np.asarray(out[:, 0])


def _interp(table: jnp.ndarray, co: jnp.ndarray) -> jnp.ndarray:
    """Linear read of per-query rows table (M, N_COS) over cos_o in [0, 1] at co (M,)."""
    x = jnp.clip(co, 0.0, 1.0) * (N_COS - 1)
    i0 = jnp.clip(jnp.floor(x).astype(jnp.int32), 0, N_COS - 2)
    f = x - i0
    a = jnp.take_along_axis(table, i0[:, None], 1)[:, 0]
    b = jnp.take_along_axis(table, i0[:, None] + 1, 1)[:, 0]
    return a + (b - a) * f


def sample_levels(samples: np.ndarray, alphas: np.ndarray, res0: int) -> np.ndarray:
    """The part of each lobe sample's mip level that depends on the sample alone, (K, N):
    0.5 log2(1 / (N pdf_h omega0)) + LEVEL_BIAS, with pdf_h the Ward half-vector density
    and omega0 a texel of the finest level (2 x res0^2 texels)."""
    ch = samples[..., 2].astype(np.float64)
    a = np.asarray(alphas, np.float64)[:, None]
    tan2 = (1.0 - ch * ch) / (ch * ch)
    pdf_h = np.exp(-tan2 / (a * a)) / (np.pi * a * a * ch ** 3)
    omega0 = 4.0 * np.pi / (2.0 * res0 ** 2)
    return (0.5 * np.log2(1.0 / (samples.shape[1] * pdf_h * omega0)) + LEVEL_BIAS).astype(np.float32)


def _sampled(flat, res, off, samples, levels, albedo, n, wo, cluster):
    """S by filtered importance sampling for n, wo (c, 3), cluster (c,) -> (c, 3)."""
    co = (n * wo).sum(-1)
    # Frame (e1, e2, n) with e1 along wo's tangential part: the lattice then turns with
    # the plane of incidence, so S is smooth in wo. Straight-on views fall back to any tangent.
    tw = wo - co[:, None] * n
    tl = jnp.linalg.norm(tw, axis=-1, keepdims=True)
    e1 = jnp.where(tl > 1e-4, tw / jnp.maximum(tl, 1e-9), tangent_frames(n)[..., 0])
    e2 = jnp.cross(n, e1)
    hl = samples[cluster]                                   # (M, N, 3)
    h = hl[..., 0:1] * e1[:, None] + hl[..., 1:2] * e2[:, None] + hl[..., 2:3] * n[:, None]
    oh = (h * wo[:, None]).sum(-1)                          # (M, N)
    w = 2.0 * oh[..., None] * h - wo[:, None]
    ch = hl[..., 2]
    ci = 2.0 * oh * ch - co[:, None]
    # The level whose texel matches the sample's share 1 / (N pdf_w) of the lobe, with
    # pdf_w = pdf_h / (4 wo.h): the pdf_h part is per sample (sample_levels).
    lev = jnp.clip(levels[cluster] + 0.5 * jnp.log2(jnp.maximum(4.0 * oh, 1e-6)), 0.0, res.shape[0] - 1.0)
    l0 = jnp.minimum(jnp.floor(lev).astype(jnp.int32), res.shape[0] - 2)
    fl = (lev - l0)[..., None]
    uv, lower = hemi_uv(w), w[..., 2] < 0
    L = (bilinear_flat_uv(flat, res[l0], off[l0], uv, lower) * (1 - fl)
         + bilinear_flat_uv(flat, res[l0 + 1], off[l0 + 1], uv, lower) * fl)
    wt = jnp.where((ci > 0) & (oh > 0), jnp.sqrt(jnp.maximum(ci, 0.0) / jnp.maximum(co, 1e-6)[:, None])
                   * oh * ch ** 3, 0.0)
    # Self-normalised: the samples only average the radiance over the lobe; its exact
    # energy comes from the albedo table, so a uniform environment is reproduced exactly.
    s = (L * wt[..., None]).sum(1) / jnp.maximum(wt.sum(1), 1e-12)[:, None]
    return jnp.where((co > 0)[:, None], s * _interp(albedo[cluster], co)[:, None], 0.0)


def _sharp(flat, res, off, samples, levels, albedo, alphas, peak_rows, n, wo, cluster):
    """S of a sharp lobe for (c, 3), (c, 3), (c,): sampled over the clipped environment
    plus the exact sum over the split-off peaks (peak_rows from texel_rows)."""
    return (_sampled(flat, res, off, samples, levels, albedo, n, wo, cluster)
            + specular_chunk(*peak_rows, n, wo, alphas[cluster]))


@jax.jit
def _specular(flat, res, off, samples, levels, alphas, albedo, coarse_dirs, coarse_l_dw, peak_dirs, peak_l_dw,
              n, wo, cluster, n_broad, n_rows):
    """S for rows sorted broad lobes first: rows < n_broad by the exact sum over the coarse
    level (coarse_dirs (T, 3), coarse_l_dw (T, 3)), rows n_broad..n_rows-1 by :func:`_sharp`
    (peak_dirs (P, 3), peak_l_dw (P, 3)), the rest 0.

    n, wo (M, 3), cluster (M,), M a multiple of CHUNK; the counts are traced, so one
    compiled shape serves every split and each path runs only over its own chunks.
    """
    coarse = chunked(partial(specular_chunk, *texel_rows(coarse_dirs, coarse_l_dw)), (n, wo, alphas[cluster]),
                     0, n_broad)
    sampled = chunked(partial(_sharp, flat, res, off, samples, levels, albedo, alphas,
                              texel_rows(peak_dirs, peak_l_dw)), (n, wo, cluster), n_broad, n_rows)
    return coarse + sampled


@dataclass(frozen=True)
class FastIntegrator:
    d_table: jnp.ndarray    # padded D over normals, see diffuse_table
    flat: jnp.ndarray       # (F, 3) mip pyramid of the clipped env, padded levels end to end
    res: jnp.ndarray        # (L,) level resolutions
    off: jnp.ndarray        # (L,) level offsets into flat
    samples: jnp.ndarray    # (K, N, 3) local half vectors per cluster
    levels: jnp.ndarray     # (K, N) their mip level offsets, see sample_levels
    alphas: jnp.ndarray     # (K,)
    albedo: jnp.ndarray     # (K, N_COS) directional albedo of the lobe over cos_o in [0, 1]
    coarse: EnvTexels       # the COARSE_RES level of the whole env, for broad lobes
    peaks: EnvTexels        # (P,) texels of the excess over the clipped env, see split_peaks
    name: str = "fast"

    @property
    def nbytes(self) -> int:
        return int(self.d_table.nbytes + self.flat.nbytes + self.samples.nbytes + self.levels.nbytes + self.albedo.nbytes
                   + sum(t.dirs.nbytes + t.radiance.nbytes + t.d_omega.nbytes for t in (self.coarse, self.peaks)))

    def diffuse(self, n: jnp.ndarray) -> jnp.ndarray:
        """D(n) for unit normals (M, 3) -> (M, 3)."""
        return read_diffuse(self.d_table, jnp.asarray(n, jnp.float32))

    def specular(self, n: jnp.ndarray, wo: jnp.ndarray, cluster: jnp.ndarray) -> jnp.ndarray:
        """S(n, wo; alpha[cluster]) for (M, 3), (M, 3), (M,) int -> (M, 3); 0 where n.wo <= 0.

        Rows are padded to a power of two (>= 256, few compiled shapes) after sorting the
        broad lobes first, then the sharp ones, then the rows facing away (S = 0); only the
        chunks holding rows of the first two kinds are computed, so a caller may pad its own
        blocks with rows facing away at no cost. The rows are put back in order on the
        device, so the result is not waited for here (jax dispatches asynchronously): a
        caller can register the next frame meanwhile.
        """
        n, wo = np.asarray(n, np.float32), np.asarray(wo, np.float32)
        cluster = np.asarray(cluster, np.int32)
        m = len(n)
        front = (n * wo).sum(1) > 0
        kind = np.where(front, np.where(np.asarray(self.alphas)[cluster] >= COARSE_MIN_ALPHA, 0, 1), 2)
        order = np.argsort(kind, kind="stable")
        cap = max(256, 1 << max(m - 1, 0).bit_length())
        pad = ((0, cap - m), (0, 0))
        c, p = self.coarse, self.peaks
        got = _specular(self.flat, self.res, self.off, self.samples, self.levels, self.alphas, self.albedo,
                        c.dirs, c.l_dw, p.dirs, p.l_dw,
                        np.pad(n[order], pad),
                        np.pad(wo[order], pad), np.pad(cluster[order], (0, cap - m)), int((kind == 0).sum()),
                        int(front.sum()))
        back = np.empty(m, np.int32)
        back[order] = np.arange(m, dtype=np.int32)
        return got[back]


def _coarse(env_squares: np.ndarray) -> EnvTexels:
    level = np.asarray(env_squares, np.float64)
    while level.shape[1] > COARSE_RES:
        level = box_down(level)
    return env_texels(level.astype(np.float32))


def make_fast(env_squares: np.ndarray, alphas: np.ndarray) -> FastIntegrator:
    env = env_texels(env_squares)
    clipped, peaks = split_peaks(env_squares)
    flat, res, off = env_pyramid(clipped)
    a = np.asarray(alphas, np.float32)
    samples = np.stack([lobe_samples(float(x)) for x in a])
    return FastIntegrator(diffuse_table(env), jnp.asarray(flat),
                          jnp.asarray(res), jnp.asarray(off), jnp.asarray(samples),
                          jnp.asarray(sample_levels(samples, a, int(res[0]))), jnp.asarray(a),
                          jnp.asarray(np.stack([lobe_albedo(float(x), env) for x in a])), _coarse(env_squares), peaks)
