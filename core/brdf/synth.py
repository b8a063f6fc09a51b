"""Synthetic IR scans of sample points, for tests and benchmarks of the BRDF cut.

Samples follow the IR sensor model of docs/architecture.md directly at the points (no
images, no registration): an orbit of cameras with the emitter 7.5 cm beside them, the
emitter's shifted-Gamma speckle gain, counts = bg + c x^gamma + noise. The virtual
Kinect (core/simulate) is the end-to-end reference; this is the quick one.
"""
from __future__ import annotations

from typing import Iterator

import numpy as np

from .ward import ward_brdf

BG, GAIN_C, GAMMA = 8.0, 700.0, 0.9


def sphere_cap(n: int, radius_m: float = 0.06, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """n points (n, 3) and normals (n, 3) on the upper part of a sphere at the origin."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:, 2] = np.abs(d[:, 2]) * 0.9 + 0.1
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return (radius_m * d).astype(np.float32), d.astype(np.float32)


def ir_frames(points: np.ndarray, normals: np.ndarray, frames_local: np.ndarray, alpha: np.ndarray,
              n_frames: int, seed: int = 0, rho_d: float = 0.3, rho_s: float = 0.15,
              distance_m: float = 0.5) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Per frame: (seen point ids (M,), their counts (M,) float32, camera (3,), emitter (3,)).

    frames_local (N, 3, 3): the points' local frames (rows t, b, n); alpha (N,) per point.
    """
    import jax.numpy as jnp

    rng = np.random.default_rng(seed)
    a = jnp.asarray(alpha, jnp.float32)
    for _ in range(n_frames):
        az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(10, 85))
        cam = distance_m * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        em = cam + 0.075 * np.array([-np.sin(az), np.cos(az), 0.0])
        wo = cam - points
        wo /= np.linalg.norm(wo, axis=1, keepdims=True)
        wi = em - points
        d_e = np.linalg.norm(wi, axis=1)
        wi /= d_e[:, None]
        seen = np.flatnonzero((normals * wo).sum(1) > 0.1)
        F = frames_local[seen]
        wil = np.einsum("nij,nj->ni", F, wi[seen])
        wol = np.einsum("nij,nj->ni", F, wo[seen])
        fr = np.asarray(ward_brdf(rho_d, rho_s, a[seen], jnp.asarray(wil), jnp.asarray(wol)))
        g = (rng.gamma(1.6, 2.8, len(seen)) + 3.4) / 57.7
        x = g * np.clip(wil[:, 2], 0, None) * np.pi * fr / d_e[seen] ** 2
        counts = np.clip(np.rint(BG + GAIN_C * x ** GAMMA + rng.normal(0, 1, len(seen))), 0, 1023)
        yield seen, counts.astype(np.float32), cam.astype(np.float32), em.astype(np.float32)
