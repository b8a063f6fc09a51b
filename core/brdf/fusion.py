"""BRDF fusion of one IR frame into the BRDF cut's leaf buffers (paper §5.1), one jitted call.

Per seen point the IR count becomes a reflectance value through the IR sensor model
(docs/architecture.md): ``counts = bg + c x^gamma``, ``x = g cos(theta_i) pi f_r / d_e^2``,
so ``v = ((counts - bg))^(1/gamma) d_e^2 / cos(theta_i)`` is ``c^(1/gamma) g pi f_r``:
proportional to the BRDF with the emitter's speckle gain g as multiplicative noise that
averages out in the buffers (the paper's "noisy source"), or, where the white sheet has
measured g per direction (:mod:`..calib.emitter_gain`), divided by it. The unknown gain c
only scales rho_s, never alpha.

With ``bistatic`` the emitter sits where the recording says; without it, at the camera
centre (the paper's wi = wo, so the half vector is the view direction).
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from . import hbsab


# Each padded length compiles fuse_frame once (about 1 s at 100k points on 2 cores): four
# lengths cost at most 3 s more per session than one, and still cut a frame that sees half
# the points by half.
PAD_STEPS = 4


def padded_length(m: int, n: int, steps: int = PAD_STEPS) -> int:
    """How many sample slots a frame with m seen points (of n) is padded to: the next of
    ``steps`` equal steps up to n. Every slot costs the same, seen or not, so this cuts a
    frame's fusion by about the unseen share."""
    step = max(1, -(-int(n) // steps))
    return max(step, min(int(n), -(-int(m) // step) * step))


def counts_to_intensity(counts: jnp.ndarray, bg: float, gamma: float) -> jnp.ndarray:
    """Inverse response: (counts - bg)^(1/gamma), sign kept so zero-mean noise stays zero-mean."""
    s = counts - bg
    return jnp.sign(s) * jnp.abs(s) ** (1.0 / gamma)


@partial(jax.jit, static_argnames=("res", "min_cos", "bistatic"), donate_argnums=(0,))
def fuse_frame(leaf_sums: jnp.ndarray, points: jnp.ndarray, frames: jnp.ndarray, leaf_of_point: jnp.ndarray,
               idx: jnp.ndarray, counts: jnp.ndarray, valid: jnp.ndarray, cam_board: jnp.ndarray,
               emitter_board: jnp.ndarray, bg: jnp.ndarray, gamma: jnp.ndarray,
               res: int, min_cos: float, bistatic: bool, saturation: float = 1023.0,
               gain: jnp.ndarray | None = None) -> jnp.ndarray:
    """Add one frame's samples into the leaves' buffers.

    leaf_sums: (L, res^2, NCH) float32, donated; points (N, 3), frames (N, 3, 3) local
    frames (rows t, b, n) and leaf_of_point (N,) int32 of all points; idx (S,) int32 seen
    points, counts (S,) float32 their IR counts, valid (S,) bool (False = padding);
    cam_board, emitter_board (3,) the receiver and emitter in the board frame;
    bg, gamma: the IR calibration; counts at ``saturation`` are clipped readings; gain (S,)
    the emitter's measured relative gain at each sample (None: not measured).
    """
    p = points[idx]
    F = frames[idx]
    to_o = cam_board[None, :] - p
    wo = to_o / jnp.linalg.norm(to_o, axis=-1, keepdims=True)
    to_i = (emitter_board if bistatic else cam_board)[None, :] - p
    d_i = jnp.linalg.norm(to_i, axis=-1, keepdims=True)
    wi = to_i / d_i
    wo_l = jnp.einsum("sij,sj->si", F, wo)
    wi_l = jnp.einsum("sij,sj->si", F, wi)
    x = counts_to_intensity(counts, bg, gamma)
    v = x * d_i[:, 0] ** 2 / jnp.maximum(wi_l[:, 2], 1e-6)
    if gain is not None:
        v = v / gain
    return hbsab.update(leaf_sums, leaf_of_point[idx], wi_l, wo_l, v, valid, res=res, min_cos=min_cos,
                        saturated=counts >= saturation)
