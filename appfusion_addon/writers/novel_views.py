"""Render PSNR at novel views and lighting: a scan's scene.blend against the true object.

The issue-8 acceptance: the scanned mesh with its material, appended from the asset's
``scene.blend``, and the virtual Kinect's true object (``scene.build_groundtruth_object``:
its true materials as Principled BSDF through the same Ward mapping) are each rendered in
Cycles in a scene of their own, read fresh from the empty home file, so the two never
share a frame and get identical render settings. Both see the same cameras and the same
World, neither of them used by the scan:

- views at elevations off every sweep of the simulator (its orbits span 15-75 degrees,
  ``core/simulate/presets.py: _scan_phases``; azimuth is swept all round, so only the
  elevation can be new), framed on the true object's bounding sphere;
- lighting from ``novel_environment``: a procedural sky, ground and two lamps placed by a
  fixed seed, not the office or outdoor maps the sessions were lit by.

PSNR (``core/bake/compare.psnr``, peak = the truth's maximum there) is taken over the
pixels the true object covers fully (its render's alpha). The board frame is defined only
up to a quarter turn about z (four identical circles), so the scan is first turned by the
quarter turn that lays its poses on the true ones, as ``core/report.py`` does.
"""
from __future__ import annotations

import contextlib
import json
import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...core import accuracy
from ...core.bake.compare import psnr

# (azimuth, elevation) in degrees about the object's centre: below and above the sweeps.
VIEWS_DEG = ((30.0, 8.0), (150.0, 82.0), (270.0, 10.0))
SIZE_PX = (160, 160)
SAMPLES = 64
ENV_SEED = 11
ENV_HEIGHT = 128
MASK_ALPHA = 0.99


@dataclass
class NovelViewScore:
    """Per view: ``psnr_db``, ``mask_px`` (pixels compared), ``peak`` (the truth's maximum
    there); ``mean_db`` over the views; ``quarter_turns`` applied to the scan about z."""

    psnr_db: list[float]
    mean_db: float
    mask_px: list[int]
    peak: list[float]
    quarter_turns: int
    views_deg: list[tuple[float, float]]

    def figures(self) -> dict:
        """The keys ``./appfusion evaluate`` reports (docs/accuracy.md)."""
        return {"render_psnr_db": self.mean_db, "render_psnr_views_db": list(self.psnr_db),
                "render_mask_px": list(self.mask_px)}


# ----------------------------------------------------------------- plain helpers (no bpy)

def equirect_directions(height: int) -> np.ndarray:
    """Unit directions (H, 2H, 3) of an equirect's texel centres as Blender's Environment
    Texture reads it: row 0 is the top (+z), column u looks along azimuth pi (1 - 2u) from +x."""
    el = np.pi * (0.5 - (np.arange(height) + 0.5) / height)
    az = np.pi * (1.0 - 2.0 * (np.arange(2 * height) + 0.5) / (2 * height))
    el, az = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)


def novel_environment(seed: int = ENV_SEED, height: int = ENV_HEIGHT) -> np.ndarray:
    """A lighting no session uses, (H, 2H, 3) float32 linear radiance, top-down.

    A blue sky brightening toward the zenith, a dim warm ground, a key lamp (10 degrees
    across, 30-60 degrees up) and a broad cool fill low on the far side, placed by ``seed``.
    The lamps are a few times the sky, not a sun: the PSNR's peak is the truth's brightest
    pixel, and a tiny, very bright highlight would make every other error look small.
    """
    rng = np.random.default_rng(seed)
    d = equirect_directions(height)
    up = np.clip(d[..., 2:3], 0.0, 1.0)
    env = np.where(d[..., 2:3] >= 0.0, (0.35 + 0.45 * up) * np.array([0.55, 0.70, 1.0]),
                   0.12 * np.array([0.9, 0.75, 0.6]))
    key_az, key_el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(30, 60))
    fill_az, fill_el = key_az + np.pi + rng.uniform(-0.5, 0.5), np.radians(rng.uniform(5, 25))
    for az, el, radius_deg, radiance in ((key_az, key_el, 10.0, (6.0, 5.6, 5.0)),
                                         (fill_az, fill_el, 25.0, (1.0, 1.15, 1.4))):
        c = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        ang = np.degrees(np.arccos(np.clip(d @ c, -1.0, 1.0)))
        # A soft edge one texel and a half wide, so the map's resolution does not alias the lamp.
        w = np.clip((radius_deg - ang) / (1.5 * 180.0 / height) + 0.5, 0.0, 1.0)
        env = env + w[..., None] * np.asarray(radiance)
    return env.astype(np.float32)


def board_quarter_turn(asset_dir: str | Path, groundtruth_dir: str | Path) -> tuple[np.ndarray, int]:
    """The quarter turn about z (4, 4) that maps the scan's board frame onto the truth's,
    from the asset's ``poses.jsonl`` and the ground truth's, and how many quarter turns it is.
    Identity when either file is absent or they share fewer than 3 frames."""
    def poses(path: Path) -> dict[int, np.ndarray]:
        if not path.is_file():
            return {}
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        return {int(r["i"]): np.asarray(r["T_board_depth"], np.float64) for r in rows}

    est, gt = poses(Path(asset_dir) / "poses.jsonl"), poses(Path(groundtruth_dir) / "poses.jsonl")
    common = sorted(set(est) & set(gt))
    if len(common) < 3:
        return np.eye(4), 0
    S = accuracy.board_symmetry(np.stack([est[i] for i in common]), np.stack([gt[i] for i in common]))
    turns = int(round(np.degrees(np.arctan2(S[1, 0], S[0, 0])) / 90.0)) % 4
    return S, turns


def bounding_sphere(vertices: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre (3,) of the box of ``vertices (V, 3)`` and the largest distance from it."""
    v = np.asarray(vertices, np.float64)
    center = 0.5 * (v.min(0) + v.max(0))
    return center, float(np.linalg.norm(v - center, axis=1).max())


def compare_views(scan_rgba: list[np.ndarray], truth_rgba: list[np.ndarray]) -> tuple[list, list, list]:
    """Per view PSNR (dB), mask size and peak over the pixels the truth covers fully.

    scan_rgba, truth_rgba: (H, W, 4) linear renders with a transparent film. A scan pixel
    the scan does not cover counts as the black it renders to: missing geometry is an error.
    """
    scores, counts, peaks = [], [], []
    for k, (a, b) in enumerate(zip(scan_rgba, truth_rgba)):
        mask = b[..., 3] > MASK_ALPHA
        if not mask.any():
            raise ValueError(f"novel view {k}: the true object covers no pixel (camera framing)")
        scores.append(psnr(a[..., :3], b[..., :3], mask))
        counts.append(int(mask.sum()))
        peaks.append(float(b[..., :3][mask].max()))
    return scores, counts, peaks


def _srgb8(img: np.ndarray) -> np.ndarray:
    x = np.clip(img, 0.0, 1.0)
    x = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(255 * x).astype(np.uint8)


def write_strips(folder: Path, scan_rgba: list[np.ndarray], truth_rgba: list[np.ndarray]) -> list[Path]:
    """For inspection: one PNG per view, scan | truth | 4x |difference| (sRGB, clipped)."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for k, (a, b) in enumerate(zip(scan_rgba, truth_rgba)):
        strip = np.concatenate([a[..., :3], b[..., :3], 4.0 * np.abs(a[..., :3] - b[..., :3])], axis=1)
        path = folder / f"view{k}.png"
        if not cv2.imwrite(str(path), _srgb8(strip)[..., ::-1]):
            raise OSError(f"{path}: could not write the novel-view strip")
        out.append(path)
    return out


# ----------------------------------------------------------------- Blender

@contextlib.contextmanager
def _quiet_stdout():
    """Blender's renderer logs every sample to the process's stdout (C level); keep the
    caller's progress lines readable. Errors still raise."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _read_rgba(path: Path) -> np.ndarray:
    import OpenEXR

    with OpenEXR.File(str(path)) as f:
        ch = f.channels()
        if "RGBA" not in ch:
            raise ValueError(f"{path}: the render has no RGBA layer (channels {sorted(ch)})")
        return np.asarray(ch["RGBA"].pixels, np.float32)


def _world(env: np.ndarray):
    """A World whose Environment Texture (default vector: the ray direction) shows ``env``,
    an in-memory float image (no file, nothing left behind)."""
    import bpy

    h, w, _ = env.shape
    img = bpy.data.images.new("novel_environment", w, h, alpha=False, float_buffer=True)
    img.colorspace_settings.name = "Linear Rec.709"
    rgba = np.concatenate([env[::-1], np.ones((h, w, 1), np.float32)], -1)   # Blender's rows run bottom-up
    img.pixels.foreach_set(rgba.ravel())
    img.pack()
    world = bpy.data.worlds.new("novel_world")
    if world.node_tree is None:
        world.use_nodes = True
    tree = world.node_tree
    tree.nodes.clear()
    tex = tree.nodes.new("ShaderNodeTexEnvironment")
    tex.image, tex.interpolation = img, "Linear"
    bg = tree.nodes.new("ShaderNodeBackground")
    out = tree.nodes.new("ShaderNodeOutputWorld")
    tree.links.new(tex.outputs["Color"], bg.inputs["Color"])
    tree.links.new(bg.outputs["Background"], out.inputs["Surface"])
    return world


def _append_scan_meshes(blend: Path) -> list:
    """Append the scan's mesh objects (those tagged with a scan) from ``blend`` into the scene."""
    import bpy

    from .tags import SCAN_KEY

    if not blend.is_file():
        raise FileNotFoundError(f"{blend}: the asset has no scene.blend")
    with bpy.data.libraries.load(str(blend), link=False) as (src, dst):
        dst.objects = list(src.objects)
    meshes = [o for o in dst.objects if o is not None and o.type == "MESH" and o.get(SCAN_KEY)]
    for o in dst.objects:
        if o is not None and o not in meshes:
            bpy.data.objects.remove(o)
    if not meshes:
        raise ValueError(f"{blend}: no scanned mesh object (none carries the '{SCAN_KEY}' tag)")
    for o in meshes:
        bpy.context.scene.collection.objects.link(o)
    return meshes


def render_views(build, env: np.ndarray, center, radius: float, views, size, samples: int,
                  workdir: Path, label: str) -> list[np.ndarray]:
    """Read the empty home file, ``build()`` the objects, light them with ``env`` and render
    every view; returns the (H, W, 4) linear renders."""
    import bpy

    from .camera import aim, framing, look_at_camera
    from .scene import configure_cycles, render_still

    bpy.ops.wm.read_homefile(use_empty=True)
    build()
    scene = bpy.context.scene
    scene.world = _world(env)
    configure_cycles(size, samples=samples)
    scene.cycles.use_adaptive_sampling = False   # the same sample count in every pixel of both
    scene.cycles.seed = 0
    scene.render.film_transparent = True
    cam = look_at_camera("novel_camera", "novel_views", framing(center, radius), center)
    scene.camera = cam
    out = []
    for k, (az, el) in enumerate(views):
        aim(cam, framing(center, radius, azimuth_deg=az, elevation_deg=el), center)
        with _quiet_stdout():
            path = render_still(workdir / f"{label}{k}.exr", fmt="OPEN_EXR")
        out.append(_read_rgba(path))
    return out


def render_psnr(asset_dir: str | Path, groundtruth_dir: str | Path, views=VIEWS_DEG, size=SIZE_PX,
                samples: int = SAMPLES, env_seed: int = ENV_SEED, strips_dir: str | Path | None = None
                ) -> NovelViewScore:
    """Render the asset's scene.blend and the true object at ``views`` under the novel lighting
    and compare them over the object. ``strips_dir``: also write view PNGs there.

    Leaves Blender holding the empty home file with the true object: save nothing after it.
    """
    from .scene import build_groundtruth_object

    asset_dir, gt_dir = Path(asset_dir), Path(groundtruth_dir)
    npz = gt_dir / "object.npz"
    if not npz.is_file():
        raise FileNotFoundError(f"{npz}: the recording's ground truth has no object")
    with np.load(npz) as z:
        center, radius = bounding_sphere(z["vertices"])
    S, turns = board_quarter_turn(asset_dir, gt_dir)
    env = novel_environment(env_seed)

    def scanned():
        from mathutils import Matrix

        for o in _append_scan_meshes(asset_dir / "scene.blend"):
            o.matrix_world = Matrix(S.tolist()) @ o.matrix_world

    def truth():
        build_groundtruth_object("truth", gt_dir, scan="novel_views_truth")

    with tempfile.TemporaryDirectory(prefix="af-novel-") as tmp:
        work = Path(tmp)
        scan_imgs = render_views(scanned, env, center, radius, views, size, samples, work, "scan")
        truth_imgs = render_views(truth, env, center, radius, views, size, samples, work, "truth")
    scores, counts, peaks = compare_views(scan_imgs, truth_imgs)
    if strips_dir is not None:
        write_strips(Path(strips_dir), scan_imgs, truth_imgs)
    return NovelViewScore(scores, float(np.mean(scores)), counts, peaks, turns, [tuple(v) for v in views])
