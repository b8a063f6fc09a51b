"""Several sums over one axis as a single XLA reduction.

XLA's CPU backend turns a dot or a reduction with a tiny output (a (c, T) @ (T, 3)
product, the 3 x 3 normal matrix J^T W J of a fit) into slow loops, and reducing each
term on its own recomputes their shared producer. One variadic reduction over the
contiguous axis instead runs fused and vectorised (10-30x faster in the fit's LM step).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def fused_sums(terms, axis: int = -1) -> tuple[jnp.ndarray, ...]:
    """Sums of each array in ``terms`` (same shape, float32) over ``axis``, in one reduction."""
    terms = tuple(terms)
    axis = axis % terms[0].ndim
    return jax.lax.reduce(terms, (np.float32(0),) * len(terms),
                          lambda a, b: tuple(x + y for x, y in zip(a, b)), (axis,))
