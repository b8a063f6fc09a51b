"""The virtual Kinect: a whole scanning session of a preset, as a FrameSource, as the
device's raw byte streams, or written to disk as a recording with ground truth.

Every shot is rendered from its own random stream (seeded by the seed and the shot's
index), so any frame can be produced alone and a run is deterministic per seed.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from ..frames import STREAMS, Frame
from ..kinect.decode import pack_bits
from ..recording.writer import RecordingWriter, default_meta
from . import environment as envmod
from . import presets as P
from .envlight import EnvLighting, for_environment
from .render import Renderer
from .scene import Ball, Board, Scene
from .sensor_depth import DepthModel
from .sensor_ir import IRModel
from .sensor_rgb import RGBModel
from .trajectory import look_at, timestamps

PRESETS = P.NAMES
DEFAULT_PRESET = P.DEFAULT
PHASE_GAP_S = 3.0   # switching phases (and streams) takes the user a moment


@dataclass
class Shot:
    """One instant of the scan: the streams captured together at time t."""

    index: int
    t: float
    phase: str
    streams: tuple[str, ...]
    T_board_depth: np.ndarray
    emitter_on: bool = True


def _scaled(n: int, factor: float) -> int:
    return max(2, int(round(n * factor)))


class VirtualKinect:
    """A simulated Kinect v1 session of a preset (a FrameSource).

    frames: about how many frames in all (every phase scaled alike by its
    ``PhasePlan.weight``); None for the preset's full session (1,480 frames for the scan
    presets: the mirror ball's, the reflectance and the albedo sweeps sampled finer than they
    count, 480, 480 and 360 frames). Fewer frames make a shorter scan, each phase the first part of its sweep
    sampled at its ``weight``, not a sparser one: every frame budget gives the same motion
    between frames (the full session's finer sweeps move less).
    """

    def __init__(self, preset: str = DEFAULT_PRESET, seed: int = 0, frames: int | None = None,
                 mesh_dir: str | Path | None = None):
        self.preset = P.get(preset)
        self.seed = int(seed)
        self.depth_model, self.ir_model = DepthModel(), IRModel()
        self.emitter_pattern = self.ir_model.make_pattern(np.random.default_rng([self.seed, 2]))
        if self.preset.white_sheet:
            self._init_white_sheet(frames)
        else:
            self._init_scan(frames, Path(mesh_dir) if mesh_dir else P.MESH_DIR)
        self.entries = [(i, k, s) for i, (k, s) in enumerate((k, s) for k, shot in enumerate(self.shots)
                                                             for s in shot.streams)]
        self._cache: tuple[int, dict] | None = None

    # -- set-up ---------------------------------------------------------------------------
    def _ball_exposure(self) -> float:
        """The mirror-ball capture's exposure relative to the scan's, as the user guide asks:
        lowered until the brightest lamp no longer clips (with the exposure's drift), but
        not below an eighth, where the white circles would sink into the sensor's noise
        (a sun stays clipped)."""
        m = self.rgb_model
        peak = float(np.max(self.environment)) * m.exposure * (1 + m.exposure_drift) * (1 + m.wb_drift)
        return float(np.clip(0.9 / max(peak, 1e-9), 0.125, 1.0))

    def _models(self, lighting: EnvLighting | None, board: Board) -> None:
        rgb = RGBModel(phases=tuple(np.random.default_rng([self.seed, 4]).uniform(0, 2 * np.pi, 3)))
        if lighting is not None:
            white = np.mean(np.asarray(board.white_rgb) * lighting.diffuse(np.array([0.0, 0.0, 1.0])))
            rgb.exposure = rgb.white_level / white
        self.rgb_model = rgb

    def _init_scan(self, frames: int | None, mesh_dir: Path) -> None:
        pr = self.preset
        phases = [{"name": "environment", "target": "mirror-ball", "ball_radius_m": 0.05},
                  {"name": "geometry"}, {"name": "reflectance"}, {"name": "albedo"}]
        self.meta = default_meta(device=self._device(), phases=phases)
        mk = self.meta["markers"]
        self.board = Board(np.asarray(mk["centers_m"]), mk["radius_m"])
        self.object = pr.build_object(mesh_dir)
        self.ball = Ball(np.array([0.0, 0.0, 0.05]), 0.05)
        self.environment = envmod.make(pr.environment)
        self.lighting = for_environment(pr.environment)
        self._models(self.lighting, self.board)
        self._renderers = {}
        object_scene = Scene(self.board, obj=self.object)
        ball_scene = Scene(self.board, ball=self.ball)
        budget_total = sum(p.weight * len(p.streams) for p in pr.phases)
        factor = None if frames is None else frames / budget_total
        self.shots, t0 = [], 0.0
        start = None
        for k, plan in enumerate(pr.phases):
            n = plan.shots if factor is None else _scaled(plan.weight, factor)
            # The object phases are one continuous hand-held sweep; the mirror ball is its own.
            follow = start if plan.name != "environment" else None
            # A shorter phase is the first part of the full sweep; a longer one samples it finer.
            m = max(n, plan.shots if factor is None else plan.weight)
            poses = plan.orbit.poses(m, np.random.default_rng([self.seed, 3, k]), follow)[:n]
            if plan.name != "environment":
                start = plan.orbit.end_state(poses)
            ts = timestamps(m, plan.orbit.duration_s(), t0)[:n]
            for T, t in zip(poses, ts):
                self.shots.append(Shot(len(self.shots), float(t), plan.name, plan.streams, T))
            t0 = float(ts[-1]) + PHASE_GAP_S
            scene = ball_scene if plan.name == "environment" else object_scene
            self._renderers[plan.name] = Renderer(scene, self.meta, self.lighting, self.emitter_pattern,
                                                  self.depth_model, self.ir_model, self.rgb_model,
                                                  self._ball_exposure() if plan.name == "environment" else 1.0)

    def _init_white_sheet(self, frames: int | None) -> None:
        phases = [{"name": "calibrate", "target": "white-sheet"}]
        self.meta = default_meta(device=self._device(), phases=phases)
        del self.meta["markers"]
        self.board = Board(np.zeros((4, 2)), size_m=3.0, white_rgb=(0.85, 0.85, 0.85), white_ir=1.0, markers=False)
        self.object = self.ball = self.environment = self.lighting = None
        self._models(None, self.board)
        default_total = len(P.SHEET_DISTANCES_M) * P.SHEET_SHOTS_PER_DISTANCE * 2 + P.SHEET_EMITTER_OFF_SHOTS
        factor = 1.0 if frames is None else frames / default_total
        per, off = _scaled(P.SHEET_SHOTS_PER_DISTANCE, factor), _scaled(P.SHEET_EMITTER_OFF_SHOTS, factor)
        rng = np.random.default_rng([self.seed, 3])
        self.shots, t = [], 0.0
        for d in P.SHEET_DISTANCES_M:
            for _ in range(per):
                # a tripod-like hold facing the sheet, a few mm and a degree of wobble
                eye = np.array([0.0, 0.0, d]) + rng.normal(0, 0.003, 3)
                aim = rng.normal(0, 0.01, 3) * [1, 1, 0]
                T = look_at(eye, aim, roll_rad=rng.normal(0, 0.01), up=(0.0, 1.0, 0.0))
                self.shots.append(Shot(len(self.shots), t, "calibrate", ("depth", "ir"), T))
                t += 2.0 / 30.0
            t += PHASE_GAP_S
        T = look_at(np.array([0.0, 0.0, 0.9]), np.zeros(3), up=(0.0, 1.0, 0.0))
        for _ in range(off):
            self.shots.append(Shot(len(self.shots), t, "calibrate", ("ir",), T, emitter_on=False))
            t += 1.0 / 30.0
        self._renderers = {"calibrate": Renderer(Scene(self.board), self.meta, None, self.emitter_pattern,
                                                 self.depth_model, self.ir_model, self.rgb_model)}

    def _device(self) -> dict:
        return {"kind": "kinect-v1", "model": "virtual", "serial": f"VIRTUAL-{self.seed}",
                "source": "virtual-kinect", "preset": self.preset.name}

    # -- rendering ------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.entries)

    def renderer(self, phase: str) -> Renderer:
        return self._renderers[phase]

    def render_shot(self, shot: Shot) -> dict[str, np.ndarray]:
        """All images of one shot: {stream: array}, plus "rgb_gain" (3,) for RGB shots."""
        if self._cache is not None and self._cache[0] == shot.index:
            return self._cache[1]
        rng = np.random.default_rng([self.seed, 1, shot.index])
        r = self._renderers[shot.phase]
        out: dict[str, np.ndarray] = {}
        if "depth" in shot.streams or "ir" in shot.streams:
            depth, ir = r.depth_ir(shot.T_board_depth, rng, ir="ir" in shot.streams, emitter_on=shot.emitter_on)
            if "depth" in shot.streams:
                out["depth"] = depth
            if ir is not None:
                out["ir"] = ir
        if "rgb" in shot.streams:
            s = r.rgb(shot.T_board_depth, shot.t, rng)
            out["rgb"], out["rgb_gain"] = s.mosaic, s.gain
        self._cache = (shot.index, out)
        return out

    def _selected(self, phase, streams, start):
        if streams is not None and set(streams) - set(STREAMS):
            raise ValueError(f"frames: unknown stream(s) {sorted(set(streams) - set(STREAMS))}")
        for i, k, s in self.entries:
            shot = self.shots[k]
            if i >= start and (phase is None or shot.phase == phase) and (streams is None or s in streams):
                yield i, shot, s

    def _extra(self, shot: Shot, stream: str) -> dict:
        return {"emitter": "on" if shot.emitter_on else "off"} if shot.phase == "calibrate" and stream == "ir" else {}

    def frames(self, phase: str | None = None, streams: tuple[str, ...] | None = None,
               start: int = 0) -> Iterator[Frame]:
        """Frames in order, rendered on the fly (same content as the written recording)."""
        for i, shot, s in self._selected(phase, streams, start):
            yield Frame(i, shot.t, shot.phase, s, self.render_shot(shot)[s], self._extra(shot, s))

    def raw_frames(self, phase: str | None = None, start: int = 0) -> Iterator[tuple[str, float, bytes]]:
        """What the device sends: (stream, t, bytes) with packed 11-bit depth, packed 10-bit
        IR (640x488) and the 8-bit GRBG mosaic."""
        for i, shot, s in self._selected(phase, None, start):
            img = self.render_shot(shot)[s]
            data = pack_bits(img, 11) if s == "depth" else pack_bits(img, 10) if s == "ir" else img.tobytes()
            yield s, shot.t, data

    def pose(self, i: int) -> np.ndarray:
        """True T_board_depth (4, 4) of frame i."""
        return self.shots[self.entries[i][1]].T_board_depth

    # -- ground truth ---------------------------------------------------------------------
    def groundtruth(self) -> dict:
        """Keyword arguments for ``RecordingWriter.write_groundtruth``."""
        board = self.board
        board_json = {"size_m": board.size_m, "markers": board.markers, "white_rho_d": list(board.white_rgb),
                      "black_rho_d": list(board.black_rgb), "white_rho_ir": board.white_ir,
                      "black_rho_ir": board.black_ir, "marker_radius_m": board.radius_m}
        sensor = {"depth": self.depth_model.to_json(), "ir": self.ir_model.to_json(), "rgb": self.rgb_model.to_json()}
        emitter = {"gain": self.emitter_pattern, "K": self.ir_model.pattern_K,
                   "position_in_depth_m": np.asarray(self.meta["emitter"]["position_in_depth_m"])}
        gt = {"extra": {"board.json": board_json, "sensor.json": sensor, "emitter.npz": emitter}}
        if self.object is not None:
            mat = self.object.material
            va = mat.vertex_arrays()
            gt["object"] = {"vertices": self.object.vertices, "faces": self.object.faces, "rho_d": mat.rho_d,
                            "rho_s": va["rho_s"], "alpha": va["alpha"], "cluster": mat.cluster,
                            "normals": self.object.normals, "rho_d_ir": mat.rho_d_ir, "rho_s_ir": va["rho_s_ir"]}
            gt["materials"] = [c.to_json() for c in mat.clusters]
        else:  # the white sheet is the object
            v, f = board.mesh()
            gt["object"] = {"vertices": v, "faces": f, "rho_d": np.tile(board.white_rgb, (4, 1)),
                            "rho_s": np.zeros((4, 3)), "alpha": np.zeros(4), "cluster": np.zeros(4, np.int32),
                            "rho_d_ir": np.full(4, board.white_ir), "rho_s_ir": np.zeros(4)}
            gt["materials"] = [{"model": "lambertian", "name": "white-sheet", "rho_s": [0.0, 0.0, 0.0]}]
        if self.environment is not None:
            gt["environment"] = self.environment
        if self.ball is not None:
            gt["ball"] = {"center_board_m": self.ball.center_m.tolist(), "radius_m": self.ball.radius_m}
        return gt


def simulate_recording(preset: str, out: str | Path, seed: int = 0, frames: int | None = None,
                       progress: Callable[[int, int], None] | None = None, overwrite: bool = False,
                       workers: int = 1) -> Path:
    """Write the session of ``preset`` as a recording (format v1, with groundtruth/) at ``out``.

    progress(done, total) is called after each frame. ``workers`` > 1 renders the shots in
    that many worker processes (the same bytes: every shot has its own random stream); the
    writing stays in this process, in order. Returns the recording's path.
    """
    vk = VirtualKinect(preset, seed, frames)
    out = Path(out)
    # Frames are numbered shot by shot, each shot's streams in order (VirtualKinect.entries).
    images_per_shot = (_rendered_in_workers((preset, seed, frames), len(vk.shots), workers) if workers > 1
                       else map(vk.render_shot, vk.shots))
    with RecordingWriter(out, vk.meta, overwrite=overwrite) as w:
        w.write_groundtruth(**vk.groundtruth())
        for shot, images in zip(vk.shots, images_per_shot):
            for stream in shot.streams:
                j = w.write_frame(stream, shot.phase, shot.t, images[stream], **vk._extra(shot, stream))
                w.write_pose(j, shot.T_board_depth, **({"rgb_gain": images["rgb_gain"]} if stream == "rgb" else {}))
                if progress is not None:
                    progress(j + 1, len(vk))
    return out


_WORKER_VK: VirtualKinect | None = None


def _worker_init(preset: str, seed: int, frames: int | None) -> None:
    global _WORKER_VK
    _WORKER_VK = VirtualKinect(preset, seed, frames)


def _worker_render(k: int) -> dict[str, np.ndarray]:
    return _WORKER_VK.render_shot(_WORKER_VK.shots[k])


def _rendered_in_workers(args: tuple, n_shots: int, workers: int) -> Iterator[dict[str, np.ndarray]]:
    """render_shot's images for shots 0..n_shots-1 in order, rendered by ``workers`` spawned
    processes, at most 3 per worker ahead of the consumer (bounded memory)."""
    from collections import deque
    from concurrent.futures import ProcessPoolExecutor
    from itertools import islice
    from multiprocessing import get_context

    # spawn, not fork: the parent may hold jax's and open3d's threads.
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_worker_init,
                             initargs=args) as pool:
        todo = iter(range(n_shots))
        pending = deque(pool.submit(_worker_render, k) for k in islice(todo, 3 * workers))
        while pending:
            done = pending.popleft().result()
            nxt = next(todo, None)
            if nxt is not None:
                pending.append(pool.submit(_worker_render, nxt))
            yield done
