"""Spatially varying materials: per-vertex diffuse albedo patterns and specular clusters.

A material is the paper's eq. 1 per point: rho_d (RGB, per vertex) plus one of K
clusters, each with a Ward alpha, an RGB rho_s and an IR specular intensity. The IR
diffuse albedo is per vertex too.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Cluster:
    """One specular material. rho_s = 0 makes it Lambertian."""

    name: str
    alpha: float
    rho_s: tuple[float, float, float]
    rho_s_ir: float

    def to_json(self) -> dict:
        if max(self.rho_s) == 0 and self.rho_s_ir == 0:
            return {"model": "lambertian", "name": self.name, "rho_s": [0.0, 0.0, 0.0]}
        return {"model": "ward", "name": self.name, "alpha": self.alpha, "rho_s": list(self.rho_s),
                "rho_s_ir": self.rho_s_ir}


@dataclass
class Material:
    """Per-vertex material of an object mesh with V vertices."""

    rho_d: np.ndarray       # (V, 3) linear RGB diffuse albedo
    rho_d_ir: np.ndarray    # (V,) IR diffuse albedo
    cluster: np.ndarray     # (V,) int32 index into clusters
    clusters: list[Cluster]

    def vertex_arrays(self) -> dict[str, np.ndarray]:
        """rho_s (V,3), alpha (V,), rho_s_ir (V,) spread from the clusters."""
        alpha = np.array([c.alpha if max(c.rho_s) > 0 or c.rho_s_ir > 0 else 0.0 for c in self.clusters])
        return {"rho_s": np.array([c.rho_s for c in self.clusters], np.float64)[self.cluster],
                "alpha": alpha[self.cluster],
                "rho_s_ir": np.array([c.rho_s_ir for c in self.clusters])[self.cluster]}


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    c = np.asarray(c, np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def sectors(vertices: np.ndarray, k: int, phase: float = 0.0) -> np.ndarray:
    """Cluster index by azimuth sector around the vertical axis through the centroid, (V,)."""
    c = vertices.mean(0)
    az = np.arctan2(vertices[:, 1] - c[1], vertices[:, 0] - c[0]) - phase
    return (np.floor((az % (2 * np.pi)) / (2 * np.pi) * k).astype(np.int32)) % k


def bands_from_direction(vertices: np.ndarray, direction, edges_deg) -> np.ndarray:
    """Cluster index by the angle between (vertex - centroid) and a direction: the paper's
    Fig. 7 ball, sprayed from one side. edges_deg: increasing inner edges, (K-1,)."""
    d = np.asarray(direction, np.float64)
    d /= np.linalg.norm(d)
    r = vertices - vertices.mean(0)
    ang = np.degrees(np.arccos(np.clip((r @ d) / np.maximum(np.linalg.norm(r, axis=1), 1e-12), -1, 1)))
    return np.searchsorted(np.asarray(edges_deg, np.float64), ang).astype(np.int32)


def height_bands(vertices: np.ndarray, fractions) -> np.ndarray:
    """Cluster index by height, split at the given fractions of the object height, (V,)."""
    z = vertices[:, 2]
    f = (z - z.min()) / max(np.ptp(z), 1e-12)
    return np.searchsorted(np.asarray(fractions, np.float64), f).astype(np.int32)


def base_colours(cluster: np.ndarray, colours) -> np.ndarray:
    """A colour per cluster spread to vertices, (V, 3)."""
    return np.asarray(colours, np.float64)[cluster]


def checker(vertices: np.ndarray, cell_m: float, contrast: float) -> np.ndarray:
    """A 3D checker modulation in [1 - contrast, 1], (V,)."""
    k = np.floor(vertices / cell_m).astype(np.int64).sum(1) & 1
    return 1.0 - contrast * k


def waves(vertices: np.ndarray, scale_m: float, contrast: float, seed: int) -> np.ndarray:
    """A smooth marble-like modulation in [1 - contrast, 1], (V,)."""
    rng = np.random.default_rng(seed)
    dirs = rng.normal(size=(5, 3))
    ph = rng.uniform(0, 2 * np.pi, 5)
    s = np.sin(vertices @ dirs.T / scale_m + ph).sum(1)
    return 1.0 - contrast * (0.5 + 0.5 * np.sin(s))


def texture(uv: np.ndarray, image_srgb: np.ndarray) -> np.ndarray:
    """Linear albedo (V, 3) read (bilinear) from an sRGB texture (H, W, 3) uint8 RGB at uv
    (V, 2), v = 0 at the image's bottom row (OBJ convention)."""
    img = srgb_to_linear(image_srgb / 255.0)
    H, W = img.shape[:2]
    x = np.clip(uv[:, 0] % 1.0 * W - 0.5, 0, W - 1.001)
    y = np.clip((1.0 - uv[:, 1] % 1.0) * H - 0.5, 0, H - 1.001)
    x0, y0 = x.astype(int), y.astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    return ((img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx) * (1 - fy)
            + (img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx) * fy)


def ir_albedo(rho_d: np.ndarray) -> np.ndarray:
    """IR diffuse albedo from the visible one, (V,): dyes matter less in the near IR, so it
    follows the mean visible albedo only partly."""
    return 0.25 + 0.5 * rho_d.mean(1)
