"""The virtual Kinect's scene presets: object, materials, environment and shot counts."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from . import materials as M
from .meshes import load_obj, place_on_board, sphere, subdivide_midpoint
from .scene import ObjectModel
from .trajectory import Orbit

MESH_DIR = Path(__file__).resolve().parents[3] / "shared" / "data" / "meshes"


@dataclass
class PhasePlan:
    """One capture phase: its streams per shot, default shot count and orbit.

    budget_shots: what the phase counts for when a session is scaled to a frame budget,
    and how finely the sweep that a shorter phase is the first part of is sampled
    (default ``shots``). The mirror ball's and the albedo sweeps of the full session are
    sampled finer than they count, so reduced sessions keep their old make-up while the
    full one gets the samples that the environment map and the albedo's percentiles need.
    """

    name: str
    streams: tuple[str, ...]
    shots: int
    orbit: Orbit
    budget_shots: int | None = None

    @property
    def weight(self) -> int:
        return self.shots if self.budget_shots is None else self.budget_shots


@dataclass
class Preset:
    name: str
    description: str
    environment: str
    build_object: Callable[[Path], ObjectModel | None]
    phases: list[PhasePlan] = field(default_factory=list)
    white_sheet: bool = False


def _mesh(mesh_dir: Path, name: str) -> Path:
    p = Path(mesh_dir) / name
    if not p.is_file():
        raise FileNotFoundError(f"{p}: mesh not found (the spot and bunny presets need ../shared/data/meshes)")
    return p


def _sphere_object(radius: float) -> np.ndarray:
    return sphere(radius, (0.0, 0.0, radius), resolution=96)


def three_materials(mesh_dir: Path) -> ObjectModel:
    v, f = _sphere_object(0.07)
    cluster = M.sectors(v, 3, phase=0.3)
    rho_d = M.base_colours(cluster, [(0.55, 0.16, 0.10), (0.15, 0.42, 0.20), (0.18, 0.24, 0.58)])
    rho_d *= M.checker(v, 0.025, 0.45)[:, None]
    clusters = [M.Cluster("glossy", 0.05, (0.30, 0.30, 0.30), 0.30),
                M.Cluster("satin", 0.20, (0.20, 0.20, 0.20), 0.20),
                M.Cluster("rough", 0.50, (0.15, 0.15, 0.15), 0.15)]
    return ObjectModel(v, f, M.Material(rho_d, M.ir_albedo(rho_d), cluster, clusters))


def fig7_ball(mesh_dir: Path) -> ObjectModel:
    v, f = _sphere_object(0.06)
    cluster = M.bands_from_direction(v, (0.6, -0.3, 0.75), (35.0, 70.0, 110.0))
    rho_d = np.array([0.55, 0.55, 0.52]) * M.waves(v, 0.03, 0.15, seed=7)[:, None]
    clusters = [M.Cluster(f"spray-{k}", a, (0.28, 0.28, 0.28), 0.28) for k, a in enumerate((0.11, 0.12, 0.14, 0.22))]
    return ObjectModel(v, f, M.Material(rho_d, M.ir_albedo(rho_d), cluster, clusters))


def diffuse_only(mesh_dir: Path) -> ObjectModel:
    v, f, _ = load_obj(_mesh(mesh_dir, "suzanne.obj"))
    v = place_on_board(v, 0.18)
    cluster = M.height_bands(v, (0.5,))
    rho_d = M.base_colours(cluster, [(0.60, 0.45, 0.25), (0.25, 0.35, 0.55)]) * M.waves(v, 0.02, 0.4, 3)[:, None]
    clusters = [M.Cluster("matte-low", 0.3, (0.0, 0.0, 0.0), 0.0), M.Cluster("matte-high", 0.3, (0.0, 0.0, 0.0), 0.0)]
    return ObjectModel(v, f, M.Material(rho_d, M.ir_albedo(rho_d), cluster, clusters))


def spot(mesh_dir: Path) -> ObjectModel:
    import cv2

    v, f, uv = load_obj(_mesh(mesh_dir, "spot.obj"))
    v, f, a = subdivide_midpoint(v, f, {"uv": uv})
    v = place_on_board(v, 0.20)
    img = cv2.imread(str(_mesh(mesh_dir, "spot.png")), cv2.IMREAD_COLOR)[..., ::-1]
    rho_d = np.clip(M.texture(a["uv"], img) * 0.9, 0.0, 1.0)
    cluster = M.height_bands(v, (0.3, 0.75))
    clusters = [M.Cluster("hooves", 0.08, (0.20, 0.20, 0.20), 0.20),
                M.Cluster("body", 0.25, (0.12, 0.12, 0.12), 0.12),
                M.Cluster("head", 0.40, (0.08, 0.08, 0.08), 0.08)]
    return ObjectModel(v, f, M.Material(rho_d, M.ir_albedo(rho_d), cluster, clusters))


def bunny(mesh_dir: Path) -> ObjectModel:
    v, f, _ = load_obj(_mesh(mesh_dir, "stanford-bunny.obj"))
    v = place_on_board(v, 0.18)
    cluster = M.height_bands(v, (0.45,))
    rho_d = M.base_colours(cluster, [(0.55, 0.30, 0.20), (0.70, 0.65, 0.55)]) * M.waves(v, 0.015, 0.35, 5)[:, None]
    clusters = [M.Cluster("glazed", 0.10, (0.22, 0.22, 0.22), 0.22), M.Cluster("satin", 0.30, (0.12, 0.12, 0.12), 0.12)]
    return ObjectModel(v, f, M.Material(rho_d, M.ir_albedo(rho_d), cluster, clusters))


def _scan_phases(target_z: float) -> list[PhasePlan]:
    t = (0.0, 0.0, target_z)
    return [
        # 240 of the sweep's 360 sensor frames: the map's error goes as 1 / sqrt(ball pixels per
        # texel) (three-materials: 40 frames 19.5 %, 160 11.2 %, 240 9.6 %, target 10 %).
        PhasePlan("environment", ("depth", "rgb"), 240, Orbit((0.0, 0.0, 0.05), (0.40, 0.70), (20.0, 70.0), 1.0),
                  budget_shots=40),
        # Depth and IR stream together (paper §8), so the circles stay in view while fusing.
        PhasePlan("geometry", ("depth", "ir"), 80, Orbit(t, (0.50, 0.90), (20.0, 70.0), 1.2)),
        # 240 shots, every second sensor frame (the 18 s path in 16 s). At 60 shots, every ninth,
        # they were 9 degrees of orbit apart, wider than a lobe of alpha 0.05, whose peak the
        # HBSAB then held from one or two views: the glossy alpha read 14 % high on
        # three-materials seed 0 (2.9 % at 240).
        PhasePlan("reflectance", ("depth", "ir"), 240, Orbit(t, (0.40, 0.75), (15.0, 75.0), 1.5), budget_shots=60),
        # Every second of the sweep's 360 sensor frames (12 s): rho_d's percentile and rho_s's
        # least squares take every RGB frame they get.
        PhasePlan("albedo", ("depth", "rgb"), 180, Orbit(t, (0.50, 1.00), (20.0, 70.0), 1.0),
                  budget_shots=60),
    ]


_SCANS = {
    "three-materials": ("A 14 cm sphere in three specular materials (Ward alpha 0.05 / 0.2 / 0.5) "
                        "with checkered albedo, office light.", "office", three_materials, 0.07),
    "fig7-ball": ("The paper's Fig. 7 ball: 12 cm, four clusters (alpha 0.11 / 0.12 / 0.14 / 0.22) "
                  "in bands away from the spray direction, office light.", "office", fig7_ball, 0.06),
    "diffuse-only": ("Suzanne, 18 cm, two Lambertian materials, office light.", "office", diffuse_only, 0.08),
    "spot": ("Spot the cow, 20 cm, its texture as albedo, three specular materials by height, office light.",
             "office", spot, 0.08),
    "bunny": ("The Stanford bunny, 18 cm, two specular materials, outdoor sky with sun.",
              "outdoor-sky", bunny, 0.08),
}

NAMES = tuple(_SCANS) + ("white-sheet",)
DEFAULT = "three-materials"

# the white-sheet calibration session (paper §6): distances and emitter-off frames
SHEET_DISTANCES_M = (0.5, 0.7, 0.9, 1.1, 1.3)
SHEET_SHOTS_PER_DISTANCE = 12
SHEET_EMITTER_OFF_SHOTS = 20


def get(name: str) -> Preset:
    if name == "white-sheet":
        return Preset("white-sheet", "IR calibration (paper §6): a white Lambertian sheet facing the sensor at "
                      f"{', '.join(str(d) for d in SHEET_DISTANCES_M)} m, then frames with the emitter off.",
                      "uniform", lambda mesh_dir: None, [], white_sheet=True)
    if name not in _SCANS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(NAMES)}")
    desc, env, build, target_z = _SCANS[name]
    return Preset(name, desc, env, build, _scan_phases(target_z))
