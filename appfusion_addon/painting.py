"""Manual cluster refinement (paper §5.2) with Blender's own brush.

:func:`begin` puts the cluster labels on a paintable mesh (``<scan>_paint``: the fused
surface, whose vertices take the label of their nearest sample point) as the colour
attribute ``af_clusters``: one palette colour per cluster, plus one more for "a new
cluster". The user paints it (Vertex Paint, or Sculpt's paint brush). :func:`apply` reads
it back: each vertex snaps to the nearest palette colour, each sample point takes the
label of its nearest vertex, and the points whose label changed are moved with
``core.brdf.refine.reassign``, which refits alpha of the clusters concerned from the BRDF
cut's buffers, with no rescanning.

rho_s is per cluster in the albedo result and its eq. 8 sums are not kept per point, so a
cluster's new rho_s is the point-count-weighted mean of its points' former clusters'
rho_s (exact when a cluster gains or loses points of one material; the albedo stage
refits it exactly when run again), and its standard error that of the mix, the former
clusters' errors taken as independent. When the albedo stage relabelled points from the RGB
frames (its option ``rgb_labels``), painting starts from those labels, and once applied the
painted labels are the reflectance result's and the albedo result's own are dropped.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import bpy
import numpy as np

from .preview import cluster_palette, ensure_surface, rgba

PAINT_ATTR = "af_clusters"


def nearest(query: np.ndarray, data: np.ndarray) -> np.ndarray:
    """Index into ``data`` (M, 3) of the nearest point to each of ``query`` (Q, 3): (Q,) int64."""
    import open3d as o3d

    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(np.ascontiguousarray(data, np.float32)))
    nns.knn_index()
    idx, _ = nns.knn_search(o3d.core.Tensor(np.ascontiguousarray(query, np.float32)), 1)
    return idx.numpy().ravel().astype(np.int64)


@dataclass
class PaintMap:
    """point_of_vertex (V,), vertex_of_point (N,): the nearest-neighbour links; k: clusters painted."""

    point_of_vertex: np.ndarray
    vertex_of_point: np.ndarray
    k: int


def paint_palette(k: int) -> np.ndarray:
    """The k cluster colours and, last, the colour of a new cluster (white): (k + 1, 3)."""
    return np.concatenate([cluster_palette(k), np.ones((1, 3), np.float32)])


def _surface(geo):
    faces = getattr(geo, "mesh_faces", None)
    if faces is None or not len(faces):
        raise ValueError("painting needs the geometry stage's fused surface (mesh_faces is empty)")
    return np.asarray(geo.mesh_vertices_board, np.float32), np.asarray(faces, np.int32)


def begin(scene, live):
    """Create the paint mesh with ``af_clusters`` from the current labels; returns the object."""
    from ..core.appearance.rgb_labels import labels_in_use

    geo, refl = live.session.results.get("geometry"), live.session.results.get("reflectance")
    if geo is None or refl is None:
        raise ValueError("painting clusters needs the geometry and reflectance stages finished")
    verts, faces = _surface(geo)
    pts = np.asarray(geo.points_board, np.float32)
    pm = PaintMap(nearest(verts, pts), nearest(pts, verts), len(refl.alpha))
    obj = ensure_surface(scene, f"{scene.appfusion.scan_name}_paint", verts, faces)
    mesh = obj.data
    attr = mesh.color_attributes.get(PAINT_ATTR) or mesh.color_attributes.new(PAINT_ATTR, "FLOAT_COLOR", "POINT")
    labels_v = labels_in_use(refl, live.session.results.get("albedo")).astype(np.int64)[pm.point_of_vertex]
    attr.data.foreach_set("color", rgba(paint_palette(pm.k)[labels_v]).ravel())
    mesh.color_attributes.active_color = attr
    mesh.update()
    live.paint = pm
    scene.appfusion.painting = True
    return obj


def read_labels(obj, k: int) -> np.ndarray:
    """Per-vertex cluster of the painted attribute: the nearest of the k + 1 palette colours, (V,)."""
    attr = obj.data.color_attributes.get(PAINT_ATTR)
    if attr is None:
        raise ValueError(f"{obj.name} has no {PAINT_ATTR} attribute: start painting with the paint operator")
    if attr.domain != "POINT":
        raise ValueError(f"{obj.name}: {PAINT_ATTR} must be on vertices (POINT), it is on {attr.domain}")
    col = np.empty(len(attr.data) * 4, np.float32)
    attr.data.foreach_get("color", col)
    col = col.reshape(-1, 4)[:, :3]
    pal = paint_palette(k)
    return np.argmin(((col[:, None, :] - pal[None]) ** 2).sum(-1), axis=1)


def refit(refl, alb, new_labels: np.ndarray):
    """Move every point whose label differs to its new cluster through ``refine.reassign``.

    new_labels (N,) int in 0..K (K: a new cluster). Returns (reflectance, albedo or None,
    number of points moved)."""
    from ..core.appearance.rgb_labels import labels_in_use
    from ..core.brdf.refine import reassign

    old = labels_in_use(refl, alb).astype(np.int64)
    k_old = len(refl.alpha)
    moved = np.flatnonzero(new_labels != old)
    # The points to move are those whose painted label differs from the reflectance result's,
    # which includes the ones the albedo stage relabelled and the user left as they were.
    to_move = np.flatnonzero(new_labels != np.asarray(refl.labels, np.int64))
    out = refl
    for c in np.unique(new_labels[to_move]):
        ids = to_move[new_labels[to_move] == c]
        # a new cluster is appended once; later targets are existing clusters by then
        out = reassign(out, ids, int(c) if c < k_old else len(out.alpha))
    if alb is None or not len(moved):
        return out, alb, len(moved)
    k_new = len(out.alpha)
    mix = np.zeros((k_new, k_old))
    np.add.at(mix, (np.asarray(out.labels, np.int64), old), 1.0)
    rs_old = np.asarray(alb.rho_s, np.float64)
    share = mix / np.maximum(mix.sum(1, keepdims=True), 1.0)
    rho_s = share @ rs_old
    sigma = np.asarray(getattr(alb, "rho_s_sigma", np.zeros((0, 3))), np.float64)
    # the mix's error, the former clusters' errors taken as independent
    sigma = np.sqrt((share ** 2) @ sigma ** 2) if len(sigma) == k_old else np.zeros((0, 3))
    alb = dataclasses.replace(alb, rho_s=rho_s.astype(np.float32), rho_s_sigma=sigma.astype(np.float32),
                              labels=np.zeros(0, np.int32))
    return out, alb, len(moved)


def apply(scene, live) -> int:
    """Read the painted labels back, refit, save the results; returns the points moved."""
    from ..core.session import result_to_dict, save_arrays
    from . import results as results_mod

    name = f"{scene.appfusion.scan_name}_paint"
    obj = bpy.data.objects.get(name)
    if obj is None:
        raise ValueError(f"no paint mesh {name!r}: start painting with the paint operator first")
    sess = live.session
    refl, alb = sess.results.get("reflectance"), sess.results.get("albedo")
    pm = live.paint
    if pm is None or len(pm.point_of_vertex) != len(obj.data.vertices):
        geo = sess.results["geometry"]
        verts, _ = _surface(geo)
        pts = np.asarray(geo.points_board, np.float32)
        pm = PaintMap(nearest(verts, pts), nearest(pts, verts), len(refl.alpha))
    labels_v = read_labels(obj, pm.k)
    new_refl, new_alb, n = refit(refl, alb, labels_v[pm.vertex_of_point])
    if n:
        sess.results["reflectance"] = new_refl
        if new_alb is not None:
            sess.results["albedo"] = new_alb
        if sess.workdir is not None:
            save_arrays(sess.workdir / "state" / "reflectance", result_to_dict(new_refl))
            if new_alb is not None:
                save_arrays(sess.workdir / "state" / "albedo", result_to_dict(new_alb))
    results_mod.reflectance_view(scene, live, new_refl)
    for msg in getattr(new_refl, "messages", []) or []:
        from .runner import add_warning

        add_warning(scene.appfusion, "reflectance", msg)
    live.paint = None
    scene.appfusion.painting = False
    return n
