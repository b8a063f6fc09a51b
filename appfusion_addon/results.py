"""A finished stage's result shown in Blender (main thread): what the scene keeps of it.

geometry: the fused surface (``<scan>_surface``) and the sample points; reflectance: the
cluster rows, cluster colours on the points, and ``af_highlight``, where the IR saw each
point's own highlight (elsewhere its cluster was voted from neighbours); albedo: rho_d on
the points and rho_s in the cluster rows; finalize: the scan's mesh, material, camera and
world through the writers. Bulk data stays in the session folder; the scene holds these views of it.
"""
from __future__ import annotations

import numpy as np

from .preview import ensure_preview, ensure_surface, label_colors, set_colors, show_attribute


def apply(scene, live, stage: str, result) -> None:
    fn = {"geometry": _geometry, "reflectance": _reflectance, "albedo": _albedo, "finalize": _finalize}.get(stage)
    if fn is not None:
        fn(scene, live, result)


def _points_object(scene, live, points):
    obj = ensure_preview(scene, f"{scene.appfusion.scan_name}_preview", points)
    show_attribute(obj, live.preview.view)
    return obj


def _geometry(scene, live, geo) -> None:
    name = scene.appfusion.scan_name
    faces = getattr(geo, "mesh_faces", None)
    if faces is not None and len(faces):
        ensure_surface(scene, f"{name}_surface", geo.mesh_vertices_board, faces)
    pts = np.asarray(geo.points_board)
    if len(pts):
        set_colors(_points_object(scene, live, pts), "af_preview", np.full((len(pts), 3), 0.7, np.float32))
    if not getattr(geo, "board_found", True):
        from .runner import add_warning

        add_warning(scene.appfusion, "geometry", "markers not seen: the board was never found, poses are relative")
    lost = len(getattr(geo, "lost_frame_ids", ()))
    if lost:
        from .runner import add_warning

        add_warning(scene.appfusion, "geometry", f"tracking lost in {lost} frames (they are skipped)")


def reflectance_view(scene, live, refl) -> None:
    """Cluster rows and label colours from a ReflectanceResult (also after painting)."""
    from .runner import set_clusters

    from ..core.appearance.rgb_labels import labels_in_use

    alb = live.session.results.get("albedo")
    labels = labels_in_use(refl, alb).astype(np.int64)
    k = len(refl.alpha)
    rho_s = getattr(alb, "rho_s", None)
    fits = rho_s is not None and len(rho_s) == k
    set_clusters(scene.appfusion, refl.alpha, np.bincount(labels, minlength=k), rho_s if fits else None,
                 getattr(alb, "rho_s_sigma", None) if fits else None)
    geo = live.session.results.get("geometry")
    if geo is not None and len(geo.points_board) == len(labels):
        set_colors(_points_object(scene, live, geo.points_board), "af_preview", label_colors(labels, k))


def _reflectance(scene, live, refl) -> None:
    reflectance_view(scene, live, refl)
    from .runner import add_warning

    geo = live.session.results.get("geometry")
    from ..core.brdf.stage import highlight_seen_leaves

    seen = highlight_seen_leaves(getattr(refl, "leaf_sums", None), getattr(refl, "w_min", 0.0))
    if seen is not None and geo is not None and len(geo.points_board) == len(refl.leaf_of_point):
        from .colors import HIGHLIGHT_ATTR, highlight_colors

        set_colors(_points_object(scene, live, geo.points_board), HIGHLIGHT_ATTR,
                   highlight_colors(seen[refl.leaf_of_point]))

    for k, (ok, n) in enumerate(zip(getattr(refl, "fit_ok", []), getattr(refl, "n_samples", []))):
        if not ok:
            add_warning(scene.appfusion, "reflectance", f"too few samples in cluster {k} ({int(n)}): scan it more")


def _albedo(scene, live, alb) -> None:
    props = scene.appfusion
    for c, rs in zip(props.clusters, alb.rho_s):
        c.rho_s = [float(x) for x in rs]
    sigma = getattr(alb, "rho_s_sigma", np.zeros((0, 3)))
    if len(sigma) == len(alb.rho_s) == len(props.clusters):
        from .runner import set_rho_s_sigma

        set_rho_s_sigma(props, alb.rho_s, sigma)
    geo = live.session.results.get("geometry")
    if geo is not None and len(geo.points_board) == len(alb.rho_d):
        obj = _points_object(scene, live, geo.points_board)
        set_colors(obj, "af_preview", alb.rho_d)
        from .preview import coverage_colors

        set_colors(obj, "af_coverage", coverage_colors(alb.seen_count))
        unseen = int((np.asarray(alb.seen_count) == 0).sum())
        if unseen > 0.2 * len(alb.rho_d):
            from .runner import add_warning

            add_warning(props, "albedo", f"too few samples: {unseen} points never seen in RGB (see the coverage view)")


def _finalize(scene, live, asset) -> None:
    from .writers.scene import write_scan

    write_scan(scene.appfusion.scan_name, asset.output_dir)
