"""The finalize stage (paper §6): ball-pivoting mesh, UVs, baked maps, export.

Reads ``ctx.results["geometry"]`` (points_board, normals_board), and when present
``["reflectance"]`` (labels, alpha, fit_rms), ``["albedo"]`` (rho_d, seen_count, rho_s)
and ``["environment"]`` (env_equirect). Writes into
``ctx.settings.option("finalize", "output_dir", ctx.workdir / "asset")``:

- ``mesh.obj`` (UVs and normals, board frame, metres) and the EXR maps of ``export.MAP_FILES``;
- ``environment.exr`` when there is an environment;
- ``clusters.json``: per cluster the Ward α and ρs with their standard errors
  (``ward_alpha_sigma``, ``rho_s_sigma``; null where not known), the Principled parameters,
  the point count and the fit residual; a cluster whose α was not fitted (no reflectance result,
  or too few IR samples) says ``"alpha_fitted": false``, ``"fit_residual": null`` and
  why in ``"no_fit_reason"``, and gets the default α.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Generator

import numpy as np

from ..appearance.rgb_labels import labels_in_use
from ..brdf.stage import highlight_seen_leaves
from ..exr import write_exr
from ..session import Progress, StageContext
from .bake import bake_vertex_labels, bake_vertex_values, fill_unseen, rasterize
from .export import MAP_FILES, write_json, write_maps, write_obj
from .mesh import ball_pivot
from .roughness_map import ward_to_principled
from .uv import unwrap

STAGE = "finalize"
DEFAULT_ALPHA = 0.2  # Ward α when there is no reflectance result (a mid gloss)
NO_FIT = -1.0  # fit_residual of a cluster whose α was not fitted (a residual is never negative)


@dataclass
class AssetResult:
    """The asset written to ``output_dir``.

    vertices (A, 3) float32, faces (F, 3) int32, uv (A, 2) float32: the atlas mesh as in
    mesh.obj. Per cluster (K,): ward_alpha, roughness, specular_ior_level, f0, point_count;
    alpha_fitted (bool: ward_alpha is the reflectance stage's fit, else DEFAULT_ALPHA);
    fit_residual (the fit's weighted RMS, NO_FIT where alpha_fitted is False);
    specular_tint (K, 3), rho_s (K, 3). Everything finite.
    files: {name: path} of everything written.
    """

    output_dir: str
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    ward_alpha: np.ndarray
    rho_s: np.ndarray
    roughness: np.ndarray
    specular_ior_level: np.ndarray
    specular_tint: np.ndarray
    f0: np.ndarray
    point_count: np.ndarray
    fit_residual: np.ndarray
    alpha_fitted: np.ndarray
    texture_size: int
    spacing_m: float
    n_charts: int
    n_holes_filled: int
    seen_fraction: float
    has_albedo: bool
    files: dict = field(default_factory=dict)


def output_dir(ctx: StageContext) -> Path:
    default = (ctx.workdir / "asset") if ctx.workdir is not None else None
    out = ctx.settings.option(STAGE, "output_dir", default)
    if out is None:
        raise ValueError("finalize: no output folder; set options['finalize']['output_dir'] or a workdir")
    return Path(out)


def run_finalize(ctx: StageContext) -> Generator[Progress, None, AssetResult | None]:
    geo = ctx.results.get("geometry")
    if geo is None:
        ctx.warn("finalize: no geometry result; nothing to bake")
        yield Progress(STAGE, 1.0, "no geometry: nothing to bake", warnings=list(ctx.warnings))
        return None
    points = np.asarray(geo.points_board, np.float32)
    normals = np.asarray(geo.normals_board, np.float32)
    n = len(points)
    refl, alb, env = ctx.results.get("reflectance"), ctx.results.get("albedo"), ctx.results.get("environment")
    size = int(ctx.settings.texture_size)
    out = output_dir(ctx)
    out.mkdir(parents=True, exist_ok=True)

    if refl is not None:
        labels = labels_in_use(refl, alb)
        which = "cluster labels (reflectance.labels, or albedo.labels after rgb_labels)"
        if labels.shape != (n,):
            raise ValueError(f"{which}: shape {labels.shape}, expected ({n},) for the geometry's points")
        if n and (labels.min() < 0 or labels.max() >= len(refl.alpha)):
            raise ValueError(f"{which}: values outside 0..{len(refl.alpha) - 1}")
        alpha_k, resid_k, fitted, reasons = fitted_alphas(refl)
        alpha_sigma_k = getattr(refl, "alpha_sigma", None)
        for c in np.flatnonzero(~fitted):
            ctx.warn(f"finalize: cluster {c}: no Ward fit, the default alpha {DEFAULT_ALPHA} is used ({reasons[c]})")
    else:
        ctx.warn(f"finalize: no reflectance result; one cluster with Ward alpha {DEFAULT_ALPHA}")
        labels, alpha_k = np.zeros(n, np.int32), np.array([DEFAULT_ALPHA], np.float32)
        resid_k, fitted, reasons = np.array([NO_FIT]), np.zeros(1, bool), ["no reflectance result"]
        alpha_sigma_k = None
    k = len(alpha_k)
    if alb is not None:
        rho_d = np.asarray(alb.rho_d, np.float32)
        seen = np.asarray(alb.seen_count) > 0
        rho_s_k = np.asarray(alb.rho_s, np.float32)
        sigma_k = np.asarray(getattr(alb, "rho_s_sigma", np.zeros((0, 3))), np.float32)
        if rho_d.shape != (n, 3) or seen.shape != (n,):
            raise ValueError(f"albedo.rho_d/seen_count: shapes {rho_d.shape}/{seen.shape}, expected ({n}, 3)/({n},)")
        if rho_s_k.shape != (k, 3):
            raise ValueError(f"albedo.rho_s: shape {rho_s_k.shape}, expected ({k}, 3) for {k} clusters")
    else:
        ctx.warn("finalize: no albedo result (no RGB frames?): roughness only; "
                 "no albedo or specular maps are written")
        rho_d, seen, rho_s_k = None, np.zeros(n, bool), np.zeros((k, 3), np.float32)
        sigma_k = np.zeros((0, 3), np.float32)
    yield Progress(STAGE, 0.02, f"ball pivoting {n} points")

    mesh = ball_pivot(points, normals)
    yield Progress(STAGE, 0.3, f"mesh: {len(mesh.faces)} faces, {mesh.n_holes_filled} filled; unwrapping",
                   preview={"n_faces": len(mesh.faces)})

    atlas = unwrap(mesh.vertices, mesh.faces, size)
    yield Progress(STAGE, 0.55, f"UVs: {atlas.n_charts} charts; rasterising {size}x{size}")

    tmap = rasterize(atlas.uv, atlas.faces, size)
    yield Progress(STAGE, 0.7, "baking maps")

    params = ward_to_principled(alpha_k, rho_s_k)
    pt = mesh.point_index  # mesh vertex -> point
    src = atlas.vertex_source  # atlas vertex -> mesh vertex
    lab_v = labels[pt]
    maps = {
        "alpha": bake_vertex_values(tmap, atlas.faces, alpha_k[lab_v][src]),
        "roughness": bake_vertex_values(tmap, atlas.faces, params.roughness[lab_v][src]),
        "clusters": bake_vertex_labels(tmap, atlas.faces, lab_v[src]).astype(np.float32),
    }
    # Where the cluster was measured rather than voted from neighbours: what to check, and
    # to paint by hand (the clusters panel), on a part no sweep showed at its highlight.
    hl_leaf = highlight_seen_leaves(getattr(refl, "leaf_sums", None), getattr(refl, "w_min", 0.0))
    hl = hl_leaf[refl.leaf_of_point] if hl_leaf is not None else None
    if hl is not None:
        maps["highlight"] = bake_vertex_values(tmap, atlas.faces, hl[pt][src].astype(np.float32))
    seen_v = seen[pt]
    if rho_d is not None:
        rho_d_v = fill_unseen(rho_d[pt], seen_v, mesh.faces)
        maps["albedo"] = bake_vertex_values(tmap, atlas.faces, rho_d_v[src])
        maps["coverage"] = bake_vertex_values(tmap, atlas.faces, seen_v[src].astype(np.float32))
        maps["specular"] = bake_vertex_values(tmap, atlas.faces, rho_s_k[lab_v][src])
        maps["specular_level"] = bake_vertex_values(tmap, atlas.faces, params.specular_ior_level[lab_v][src])
        maps["specular_tint"] = bake_vertex_values(tmap, atlas.faces, params.specular_tint[lab_v][src])
    yield Progress(STAGE, 0.85, "writing mesh and maps")

    files = write_maps(out, maps)
    files["mesh"] = str(write_obj(out / "mesh.obj", mesh.vertices[src], atlas.faces, atlas.uv,
                                  normals[pt][src]))
    if env is not None:
        files["environment"] = str(write_exr(out / "environment.exr", np.asarray(env.env_equirect, np.float32)))
    for stale in set(MAP_FILES) - set(maps):  # a rerun without albedo must not leave old maps
        (out / MAP_FILES[stale]).unlink(missing_ok=True)
    count_k = np.bincount(labels, minlength=k)
    clusters = [{
        "id": int(c), "ward_alpha": float(alpha_k[c]), "rho_s": [float(x) for x in rho_s_k[c]],
        "rho_s_measured": alb is not None,
        "rho_s_sigma": [float(x) for x in sigma_k[c]] if len(sigma_k) == k else None,
        "ward_alpha_sigma": float(alpha_sigma_k[c]) if alpha_sigma_k is not None and fitted[c] else None,
        "point_count": int(count_k[c]),
        "highlight_seen_share": float(hl[labels == c].mean()) if hl is not None and count_k[c] else None,
        "alpha_fitted": bool(fitted[c]), "fit_residual": float(resid_k[c]) if fitted[c] else None,
        **({} if fitted[c] else {"no_fit_reason": reasons[c]}),
        "principled": {"roughness": float(params.roughness[c]),
                       "specular_ior_level": float(params.specular_ior_level[c]),
                       "ior": float(params.ior), "specular_tint": [float(x) for x in params.specular_tint[c]],
                       "f0": float(params.f0[c])},
    } for c in range(k)]
    files["clusters"] = str(write_json(out / "clusters.json", {"clusters": clusters}))
    yield Progress(STAGE, 1.0, f"asset written to {out}", warnings=list(ctx.warnings))

    return AssetResult(
        str(out), mesh.vertices[src], atlas.faces, atlas.uv, alpha_k, rho_s_k,
        params.roughness.astype(np.float32), params.specular_ior_level.astype(np.float32),
        params.specular_tint.astype(np.float32), params.f0.astype(np.float32), count_k.astype(np.int64), resid_k, fitted,
        size, float(mesh.spacing_m), atlas.n_charts, mesh.n_holes_filled,
        float(seen.mean()) if n else 0.0, alb is not None, files)


def fitted_alphas(refl) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """Per cluster of a reflectance result: alpha (K,) float32 (DEFAULT_ALPHA where the fit
    does not hold), fit residual (K,) float64 (NO_FIT there), fitted (K,) bool and the
    reason of each unfitted cluster ("" where fitted): the reflectance stage's message
    about it when there is one."""
    alpha = np.asarray(refl.alpha, np.float32)
    k = len(alpha)
    ok = np.asarray(getattr(refl, "fit_ok", np.ones(k, bool)), bool)
    resid = np.asarray(getattr(refl, "fit_rms", np.full(k, NO_FIT)), np.float64)
    n_samples = np.asarray(getattr(refl, "n_samples", np.zeros(k, np.int64)))
    fitted = ok & np.isfinite(alpha) & np.isfinite(resid) & (resid >= 0)
    said = {m.partition(":")[0]: m.partition(":")[2].strip() for m in getattr(refl, "messages", [])}
    reasons = ["" if fitted[c] else
               said.get(f"cluster {c}", f"the reflectance fit did not hold ({int(n_samples[c])} usable IR entries); "
                                       "scan it from more angles")
               for c in range(k)]
    return (np.where(fitted, alpha, DEFAULT_ALPHA).astype(np.float32), np.where(fitted, resid, NO_FIT),
            fitted, reasons)
