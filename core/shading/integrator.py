"""One interface over the three integrators of eq. 4, selected by ``Settings.integrator``.

An integrator is built once per session from the captured environment and the
clusters' Ward alphas, then answers

- ``diffuse(n (M, 3)) -> D (M, 3)``
- ``specular(n (M, 3), wo (M, 3), cluster (M,) int) -> S (M, 3)`` (0 where n.wo <= 0)

for unit normals and unit directions toward the viewer, both in the environment's
(board) frame, as jax arrays that may still be computing (jax dispatches asynchronously;
``np.asarray`` waits). ``nbytes`` is its precomputed memory.
"""
from __future__ import annotations

from typing import Protocol

import numpy as np

from .exact import make_exact
from .fast import make_fast
from .haar import make_haar

BUILDERS = {"exact": make_exact, "haar": make_haar, "fast": make_fast}


class Integrator(Protocol):
    name: str

    @property
    def nbytes(self) -> int: ...

    def diffuse(self, n): ...

    def specular(self, n, wo, cluster): ...


def make_integrator(name: str, env_squares: np.ndarray, alphas: np.ndarray, **options) -> Integrator:
    """Build integrator ``name`` ("exact", "haar" or "fast") over env_squares (2, R, R, 3).

    alphas (K,): Ward alpha per cluster (> 0). options go to the builder (e.g. haar's top_k).
    """
    if name not in BUILDERS:
        raise ValueError(f"integrator={name!r}: must be one of {', '.join(BUILDERS)}")
    a = np.asarray(alphas, np.float32).reshape(-1)
    if a.size == 0 or not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise ValueError(f"integrator {name}: alphas must be finite and > 0, got {a.tolist()}")
    return BUILDERS[name](env_squares, a, **options)
