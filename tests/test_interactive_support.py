"""Stand-ins shared by the interactive tests and benchmarks/bench_interactive.py (no tests here).

A synthetic frame source at a chosen rate, a fusing stage that consumes it like the IR
and RGB stages do (one unit per frame pair, checkpoints, a preview every few frames), and
ground-truth geometry and environment stages for a virtual Kinect recording (the real
ones are still being written).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from appfusion.core.frames import Frame, paired_with_depth
from appfusion.core.geometry.stage import GeometryResult
from appfusion.core.session import Progress

N = 500


@dataclass
class FakeFused:
    labels: np.ndarray
    alpha: np.ndarray
    n_frames: int
    first_frame: int


@dataclass
class FakeEnvironment:
    env_squares: np.ndarray
    env_equirect: np.ndarray


@dataclass
class FakeAsset:
    output_dir: str
    n_points: int


class SyntheticSource:
    """``n_shots`` depth+ir pairs (tiny images), ``1/fps`` apart, all in phase ``phase``."""

    def __init__(self, n_shots: int = 40, fps: float = 30.0, phase: str = "reflectance", shape=(8, 8)):
        self.meta = {"phases": [{"name": phase}]}
        self.n_shots, self.fps, self.phase, self.shape = n_shots, fps, phase, shape

    def frames(self, phase=None, streams=None, start=0):
        for k in range(self.n_shots):
            for j, s in enumerate(("depth", "ir")):
                i = 2 * k + j
                if i < start or (streams and s not in streams) or phase not in (None, self.phase):
                    continue
                yield Frame(i, k / self.fps, self.phase, s, np.full(self.shape, k, np.uint16))


def blob_geometry(n: int = N, seed: int = 0) -> GeometryResult:
    """n points on a small sphere, with a triangle mesh over a subset of them."""
    rng = np.random.default_rng(seed)
    nrm = rng.normal(size=(n, 3)).astype(np.float32)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    pts = (0.05 * nrm).astype(np.float32)
    faces = np.array([[i, i + 1, i + 2] for i in range(0, n - 2, 3)], np.int32)
    return GeometryResult(pts, nrm, pts.copy(), faces, np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 4, 4)), True)


def geometry_stage(ctx):
    yield Progress("geometry", 0.5, "fusing", {"T_board_depth": np.eye(4)})
    yield Progress("geometry", 1.0, "points ready", {"T_board_depth": np.eye(4)})
    return blob_geometry()


def fusing_stage(stage: str = "reflectance", unit_s: float = 0.005, k: int = 3, every: int = 4,
                 streams=("depth", "ir")):
    """A stage that fuses each depth+video pair for ``unit_s`` (a busy wait, like real work),
    reports labels every ``every`` pairs and checkpoints there (``next_frame``)."""

    def run(ctx):
        n = len(ctx.results["geometry"].points_board)
        ck = ctx.checkpoint or {}
        start = int(ck.get("next_frame", 0))
        done = int(ck.get("n_frames", 0))
        labels = np.asarray(ck.get("labels", np.zeros(n, np.int32)), np.int32)
        for a, b in paired_with_depth(ctx.source.frames(stage, streams, start)):
            t_end = time.perf_counter() + unit_s
            while time.perf_counter() < t_end:
                pass
            done += 1
            labels[np.arange(n) % max(done, 1) == 0] = done % k
            preview = {}
            if done % every == 0:
                preview = {"labels": labels.copy(), "alpha": [0.05, 0.2, 0.5][:k], "coverage": np.full(n, done)}
                ctx.save_checkpoint({"next_frame": b.i + 1, "n_frames": done, "labels": labels.copy()})
            yield Progress(stage, min(0.99, done / 40), f"pair {done}", preview)
        yield Progress(stage, 1.0, f"{done} pairs", {"labels": labels, "alpha": [0.05, 0.2, 0.5][:k]})
        return FakeFused(labels, np.float32([0.05, 0.2, 0.5][:k]), done, start)
    return run


def finalize_stage(ctx):
    for j in range(5):
        time.sleep(0.02)     # heavy work off the main thread (a worker runs it)
        yield Progress("finalize", (j + 1) / 5, f"baking {j}")
    return FakeAsset(str(ctx.workdir / "asset"), len(ctx.results["geometry"].points_board))


# ---------------------------------------------------------------- ground truth of a virtual recording

def groundtruth_stages(src) -> dict:
    """environment and geometry stand-ins that return a virtual recording's ground truth."""
    from appfusion.core.sphere_map import equirect_to_squares

    gt = src.groundtruth
    obj = gt.object
    times = {e["i"]: e["t"] for e in src.entries}

    def geometry(ctx):
        ids = np.array(sorted(gt.poses), np.int64)
        yield Progress("geometry", 1.0, "ground-truth geometry", {"T_board_depth": gt.poses[int(ids[-1])]})
        v = obj["vertices"].astype(np.float32)
        return GeometryResult(v, obj["normals"].astype(np.float32), v.copy(), obj["faces"].astype(np.int32),
                              ids, np.array([times[int(i)] for i in ids]), np.stack([gt.poses[int(i)] for i in ids]),
                              True)

    def environment(ctx):
        yield Progress("environment", 1.0, "ground-truth environment")
        equi = np.asarray(gt.environment, np.float32)
        return FakeEnvironment(equirect_to_squares(equi, 32), equi)

    return {"geometry": geometry, "environment": environment}
