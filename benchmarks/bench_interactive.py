"""The interactive loop: main-thread time per tick, preview refresh rate and end-to-end frames
per second while a recording plays back at 30 fps through the operators' tick loop.

Two stages are driven by ``runner.tick`` (20 ms budget, a 20 ms timer like the modal
operator's) in the bpy wheel:

- ``synthetic``: a stand-in stage whose unit is 5 ms of busy work per depth+IR pair
  (the loop's own overhead);
- ``reflectance``: the real IR stage on the 40-frame virtual session's reflectance pairs,
  re-timed to 30 fps and looped (poses and points from the simulator's ground truth), after
  one unpaced warm-up run so that its kernels are compiled; stepped on the main thread,
  then again in a worker thread (the scene's ``worker_thread`` setting).

    .venv/bin/python benchmarks/bench_interactive.py [--quick]
"""
from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from appfusion.benchmarks.common import Metric, main_for

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))   # the tests' stand-in stages

BUDGET_S = 0.02
TIMER_S = 0.02
FPS = 30.0


def _blender():
    import os

    os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="appfusion-bench-"))
    import bpy
    import addon_utils  # noqa: I001 - on sys.path only once bpy is imported

    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon_utils.enable("appfusion", default_set=True, handle_error=None)
    return bpy


class LoopedPairs:
    """The reflectance depth+IR pairs of a recording, looped to ``n_pairs`` at ``fps``."""

    def __init__(self, src, n_pairs: int, fps: float = FPS):
        self.meta = src.meta
        self.pairs = [(d, ir) for d, ir in _pairs(src)]
        self.n_pairs, self.fps = n_pairs, fps

    def frames(self, phase=None, streams=None, start=0):
        from appfusion.core.frames import Frame

        for k in range(self.n_pairs):
            for j, fr in enumerate(self.pairs[k % len(self.pairs)]):
                i = 2 * k + j
                if i < start or (streams and fr.stream not in streams) or phase not in (None, "reflectance"):
                    continue
                yield Frame(i, k / self.fps, "reflectance", fr.stream, fr.data, fr.extra)

    def pose_ids(self, gt_poses):
        """Depth frame ids of the loop and the true pose of each."""
        ids = np.arange(self.n_pairs) * 2
        return ids, np.stack([gt_poses[self.pairs[k % len(self.pairs)][0].i] for k in range(self.n_pairs)])


def _pairs(src):
    from appfusion.core.frames import paired_depth_ir

    return paired_depth_ir(src.frames("reflectance", ("depth", "ir")))


def _recording(quick: bool) -> Path:
    from appfusion.core.simulate.session import simulate_recording

    path = Path(tempfile.gettempdir()) / "appfusion-bench-interactive" / "three-materials-40.afrec"
    if not (path / "frames.jsonl").is_file():
        simulate_recording("three-materials", path, seed=0, frames=40, overwrite=True)
    return path


def _drive(bpy, sess, stage: str, rate: float | None, threaded: bool = False):
    """Run ``stage`` through the tick loop as the modal operator would; returns the figures."""
    from appfusion.appfusion_addon import runner

    scene = bpy.context.scene
    live = runner.attach(scene, sess)
    live.tick_times_s.clear()
    live.preview.refresh_times.clear()
    sess.source.rate = rate
    runner.start_stage(scene, stage, threaded=threaded)
    t0 = time.perf_counter()
    while True:
        t_tick = time.perf_counter()
        if not runner.tick(scene, BUDGET_S):
            break
        time.sleep(max(0.0, TIMER_S - (time.perf_counter() - t_tick)))   # the timer's period
    wall = time.perf_counter() - t0
    res = sess.results.get(stage)
    ticks = np.array(live.tick_times_s) * 1e3
    stats = sess.source.stats
    out = {"wall_s": wall, "ticks_ms": ticks, "pairs": stats.delivered // 2, "dropped": stats.dropped,
           "refresh_hz": len(live.preview.refresh_times) / wall, "result": res, "error": live.error}
    runner.close(scene)
    return out


def _metrics(tag: str, r: dict, n_pairs: int) -> list[Metric]:
    t = r["ticks_ms"]
    busy = t[t > 0.5]
    note = f"{n_pairs} pairs at {FPS:g} fps; {r['dropped']} frames dropped" + (f"; {r['error']}" if r["error"] else "")
    return [
        Metric(f"{tag}: main-thread time per tick p50", float(np.percentile(t, 50)), "ms", target="<= 20",
               min=float(t.min()), max=float(t.max()), runs=len(t), note=note),
        Metric(f"{tag}: main-thread time per tick p95", float(np.percentile(t, 95)), "ms", target="<= 20",
               runs=len(t), note=f"ticks with work: p95 {np.percentile(busy, 95) if len(busy) else 0:.1f} ms"),
        Metric(f"{tag}: preview refresh rate", r["refresh_hz"], "Hz", target=">= 5"),
        Metric(f"{tag}: end-to-end frames per second", r["pairs"] / r["wall_s"], "fps", target=f">= {FPS:g}",
               paper="7-16", note=note, extra={"dropped_frames": r["dropped"], "pairs_fused": r["pairs"]}),
        Metric(f"{tag}: frames dropped", r["dropped"], "frames", target="0", note=f"of {2 * n_pairs}"),
    ]


def collect(quick: bool) -> list[Metric]:
    from appfusion.appfusion_addon.playback import FeedSource
    from appfusion.core.recording.reader import RecordingSource
    from appfusion.core.session import Session, Settings
    from test_interactive_support import FakeGeometry, SyntheticSource, fusing_stage, geometry_stage

    bpy = _blender()
    n_pairs = 60 if quick else 300
    out: list[Metric] = []

    with tempfile.TemporaryDirectory() as tmp:
        sess = Session(FeedSource(SyntheticSource(n_pairs, fps=FPS), rate=1.0), workdir=Path(tmp) / "syn",
                       implementations={"geometry": geometry_stage, "reflectance": fusing_stage(every=5)})
        for _ in sess.run_stage("geometry"):
            pass
        out += _metrics("synthetic 5 ms/pair", _drive(bpy, sess, "reflectance", 1.0), n_pairs)

        src = RecordingSource(_recording(quick))
        loop = LoopedPairs(src, n_pairs)
        obj = src.groundtruth.object
        ids, poses = loop.pose_ids(src.groundtruth.poses)
        v = obj["vertices"].astype(np.float32)
        geo = FakeGeometry(v, obj["normals"].astype(np.float32), v, obj["faces"].astype(np.int32),
                           ids, ids / 2 / FPS, poses)
        settings = Settings(n_points=len(v))
        sess = Session(FeedSource(loop, rate=None), settings, workdir=Path(tmp) / "refl")
        sess.results["geometry"], sess.done = geo, ["geometry"]
        warm = _drive(bpy, sess, "reflectance", None)          # compiles the kernels
        sess.done.remove("reflectance")
        for p in (Path(tmp) / "refl" / "state").glob("reflectance*"):
            p.unlink()
        tag = f"reflectance N={len(v)}"
        out += _metrics(tag, _drive(bpy, sess, "reflectance", 1.0), n_pairs)
        sess.done.remove("reflectance")
        out += _metrics(f"{tag}, worker thread", _drive(bpy, sess, "reflectance", 1.0, threaded=True), n_pairs)
        out.append(Metric("reflectance: warm-up run (first kernels compiled)", warm["wall_s"], "s",
                          note=f"longest tick {warm['ticks_ms'].max() / 1e3:.1f} s: a unit that compiles"))
    return out


if __name__ == "__main__":
    main_for(collect)
