"""Weighted, masked k-means over HBSABs (jax), for BRDF clustering (paper §5.2).

A buffer is a vector of E entries ``x`` with per-entry weights ``W`` (0 = unobserved).
The distance of a buffer to a centre ``c`` (with its own observed mask ``m``) is the
weighted mean squared difference over the entries both observe::

    d(x, c) = sum_e W_e m_e (x_e - c_e)^2 / sum_e W_e m_e

and a centre is the weight-averaged buffer of its members, i.e. the mean of the pooled
HBSAB of the cluster. Written as three matrix products so it stays fast at thousands of
buffers. Shapes are static: pad the buffers to a capacity and mark the real ones.
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

_BIG = 1e30


def distances(x: jnp.ndarray, wx: jnp.ndarray, c: jnp.ndarray, mc: jnp.ndarray) -> jnp.ndarray:
    """x, wx: (n, E); c, mc: (K, E) centres and their 0/1 masks -> (n, K) distances (BIG: no overlap)."""
    cm = c * mc
    num = (wx * x * x) @ mc.T - 2.0 * (wx * x) @ cm.T + wx @ (cm * c).T
    den = wx @ mc.T
    return jnp.where(den > 0, jnp.maximum(num, 0.0) / jnp.where(den > 0, den, 1.0), _BIG)


def centres(x: jnp.ndarray, wx: jnp.ndarray, onehot: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Weighted centres (K, E) and masks (K, E) of members onehot (n, K)."""
    sw = onehot.T @ wx
    swx = onehot.T @ (wx * x)
    m = (sw > 0).astype(x.dtype)
    return swx / jnp.where(sw > 0, sw, 1.0), m


KMAX = 16  # centres are padded to this many, so a change of k never recompiles


def _lloyd(x, wx, valid, c, m, active, iters):
    def near(c, m):
        return jnp.where(active[None, :], distances(x, wx, c, m), _BIG)

    def step(_, cm):
        c, m = cm
        lab = jnp.argmin(near(c, m), -1)
        oh = jax.nn.one_hot(lab, c.shape[0], dtype=x.dtype) * valid[:, None]
        cn, mn = centres(x, wx, oh)
        # An emptied cluster keeps its old centre rather than collapsing to zero.
        alive = oh.sum(0) > 0
        return jnp.where(alive[:, None], cn, c), jnp.where(alive[:, None], mn, m)

    c, m = jax.lax.fori_loop(0, iters, step, (c, m))
    d = near(c, m)
    lab = jnp.argmin(d, -1)
    inertia = jnp.sum(jnp.where(valid > 0, jnp.min(d, -1), 0.0))
    return c, m, lab, inertia


def _plusplus(key, x, wx, valid, k):
    """k-means++ seeding (k dynamic, at most KMAX) restricted to valid buffers."""
    n, e = x.shape
    p0 = valid / jnp.sum(valid)
    key, sub = jax.random.split(key)
    first = jax.random.choice(sub, n, p=p0)
    c = jnp.zeros((KMAX, e), x.dtype).at[0].set(x[first])
    m = jnp.zeros((KMAX, e), x.dtype).at[0].set((wx[first] > 0).astype(x.dtype))

    def pick(i, state):
        key, c, m = state
        d = distances(x, wx, c, m)
        used = jnp.arange(KMAX) < i
        dmin = jnp.min(jnp.where(used[None, :], d, _BIG), -1)
        dmin = jnp.where((valid > 0) & (dmin < _BIG), dmin, 0.0)
        p = jnp.where(jnp.sum(dmin) > 0, dmin / jnp.maximum(jnp.sum(dmin), 1e-30), p0)
        key, sub = jax.random.split(key)
        j = jax.random.choice(sub, n, p=p)
        return key, c.at[i].set(x[j]), m.at[i].set((wx[j] > 0).astype(x.dtype))

    _, c, m = jax.lax.fori_loop(1, k, pick, (key, c, m))
    return c, m


@partial(jax.jit, static_argnames=("restarts", "iters"))
def _kmeans(x, wx, valid, key, k, restarts, iters):
    validf = valid.astype(x.dtype)
    active = jnp.arange(KMAX) < k

    def one(kk):
        c, m = _plusplus(kk, x, wx, validf, k)
        return _lloyd(x, wx, validf, c, m, active, iters)

    c, m, lab, inertia = jax.vmap(one)(jax.random.split(key, restarts))
    best = jnp.argmin(inertia)
    return lab[best], c[best], m[best]


def kmeans(x: jnp.ndarray, wx: jnp.ndarray, valid: jnp.ndarray, key: jax.Array, k: int,
           restarts: int = 8, iters: int = 30) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """k-means++ with ``restarts`` seeds, the lowest inertia wins (1 <= k <= KMAX).

    x, wx: (n, E) buffers and entry weights; valid: (n,) bool. Returns labels (n,),
    centres (k, E) and their masks (k, E).
    """
    if not 1 <= int(k) <= KMAX:
        raise ValueError(f"kmeans: k={k} must be between 1 and {KMAX}")
    lab, c, m = _kmeans(x, wx, valid, key, jnp.int32(k), restarts, iters)
    return lab, c[:k], m[:k]


@partial(jax.jit, static_argnames=("iters",))
def _kmeans_from(x, wx, valid, c, m, active, iters):
    return _lloyd(x, wx, valid.astype(x.dtype), c, m, active, iters)


def _padk(a) -> np.ndarray:
    """a (k, ...) with zero rows up to KMAX, on the host (eager jax ops cost a dispatch each)."""
    a = np.asarray(a)
    out = np.zeros((KMAX,) + a.shape[1:], a.dtype)
    out[: a.shape[0]] = a
    return out


def kmeans_from(x: jnp.ndarray, wx: jnp.ndarray, valid: jnp.ndarray, c: jnp.ndarray, m: jnp.ndarray,
                iters: int = 10) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Lloyd iterations warm-started from centres c, masks m (k, E): labels, centres, masks, inertia."""
    k = c.shape[0]
    c2, m2, lab, inertia = _kmeans_from(x, wx, valid, _padk(c), _padk(m),
                                        np.arange(KMAX) < k, iters)
    return lab, c2[:k], m2[:k], inertia


@jax.jit
def _assign(x, wx, c, m, active):
    d = jnp.where(active[None, :], distances(x, wx, c, m), _BIG)
    return jnp.argmin(d, -1), jnp.min(d, -1)


def assign(x: jnp.ndarray, wx: jnp.ndarray, c: jnp.ndarray, m: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Nearest centre (n,) and its distance (n,) (BIG where no entry overlaps)."""
    k = c.shape[0]
    return _assign(x, wx, _padk(c), _padk(m), np.arange(KMAX) < k)
