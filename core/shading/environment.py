"""The captured environment as a list of texels: direction, radiance and solid angle."""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import jax.numpy as jnp
import numpy as np

from ..sphere_map import hemi_texel_solid_angles
from .sphere_lookup import texel_directions


@dataclass(frozen=True)
class EnvTexels:
    """dirs (T, 3) unit, radiance (T, 3) linear RGB, d_omega (T,) sr; T = 2 R^2, board frame."""

    dirs: jnp.ndarray
    radiance: jnp.ndarray
    d_omega: jnp.ndarray

    @cached_property
    def l_dw(self) -> jnp.ndarray:
        """radiance * d_omega (T, 3), each texel's share of an integral. Kept: every S query
        needs it, and an eager jax product costs about 0.5 ms a call."""
        return self.radiance * self.d_omega[:, None]

    @property
    def res(self) -> int:
        return int(round(np.sqrt(self.dirs.shape[0] // 2)))

    def with_radiance(self, radiance: np.ndarray) -> "EnvTexels":
        """The same texels carrying other values (T, C), e.g. a white or a directional probe."""
        return EnvTexels(self.dirs, jnp.asarray(radiance, jnp.float32), self.d_omega)


def env_texels(env_squares: np.ndarray) -> EnvTexels:
    """env_squares (2, R, R, 3) radiance over the two-square sphere map -> EnvTexels."""
    e = np.asarray(env_squares)
    if e.ndim != 4 or e.shape[0] != 2 or e.shape[1] != e.shape[2] or e.shape[3] != 3:
        raise ValueError(f"env_squares: expected (2, R, R, 3), got {e.shape}")
    if not np.all(np.isfinite(e)) or e.min() < 0:
        raise ValueError("env_squares: radiance must be finite and non-negative")
    res = e.shape[1]
    dw = np.tile(hemi_texel_solid_angles(res).reshape(-1), 2)
    return EnvTexels(jnp.asarray(texel_directions(res).reshape(-1, 3)),
                     jnp.asarray(e.reshape(-1, 3), jnp.float32), jnp.asarray(dw, jnp.float32))
