"""D(n) tabulated over normals, as the paper does: exact at the texel centres of a
two-square grid of normals, read bilinearly. D is the environment convolved with a
clamped cosine, smooth enough that 2 x 32^2 normals (24 KB) stay within 0.2 % of the
exact sum on average (benchmarks/bench_shading.py)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .environment import EnvTexels
from .exact import diffuse_sum
from .sphere_lookup import pad_squares, sphere_bilinear, texel_directions

D_RES = 32


def diffuse_table(env: EnvTexels, res: int = D_RES) -> jnp.ndarray:
    """Padded table (2, res+2, res+2, 3) of D at the normals of a two-square texel grid."""
    nd = texel_directions(res).reshape(-1, 3)
    d = np.asarray(diffuse_sum(env.dirs, env.l_dw, nd))
    return jnp.asarray(pad_squares(d.reshape(2, res, res, 3)))


read_diffuse = jax.jit(sphere_bilinear)
