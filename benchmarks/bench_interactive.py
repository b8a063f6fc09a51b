"""The interactive loop: main-thread time per tick, preview refresh rate and end-to-end frames
per second while a recording plays back at 30 fps through the operators' tick loop.

Stages are driven by ``runner.tick`` (20 ms budget, a 20 ms timer like the modal operator's)
in the bpy wheel, in the mode a user gets from the panel's buttons (the stage in a worker
thread) unless a row says "main thread":

- ``synthetic``: a stand-in stage whose unit is 5 ms of busy work per depth+IR pair
  (the loop's own overhead);
- ``reflectance``: the real IR stage on the 40-frame virtual session's reflectance pairs,
  re-timed to 30 fps and looped, at the default 100,000 sample points (area-uniform on the
  simulator's ground-truth mesh, with its poses; the full run also at the mesh's vertices);
- ``albedo``: the real RGB stage the same way on the albedo pairs (ground-truth environment,
  three clusters of alphas 0.05 / 0.2 / 0.5); pass 1 (rho_d) takes the live stream, pass 2
  (rho_s) re-reads the frames after it, so it shows in "last pair to the stage's result".

Each stage first runs once unpaced so that its kernels are compiled. The full run repeats
every stage stepped on the main thread (how the batch path steps it, and how the operators
ran before the worker became the default).

Per row: main-thread time per tick (p50, p95; max in min..max) and its CPU time; the main
thread's wait to start a tick (the 20 ms sleep's overshoot: the GIL held by the worker, and
the scheduler on a shared machine); the preview refresh rate (point-colour writes per second;
the ``af_preview`` share in the note); the end-to-end rate (pairs handed to the stage per
second, first to last, while the recording plays at 30 fps); frames dropped; the process's
CPU per pair while the recording plays (all threads; 2 cores at 30 fps allow 67 ms, the
stage's own thread in the note); and the time from the last pair to the stage's result.

    .venv/bin/python benchmarks/bench_interactive.py [--quick]
"""
from __future__ import annotations

import resource
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from appfusion.benchmarks.common import Metric, main_for

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))   # the tests' stand-in stages

BUDGET_S = 0.02
TIMER_S = 0.02
FPS = 30.0
N_POINTS = 100_000      # Settings' default


def _blender():
    import os

    os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="appfusion-bench-"))
    import bpy
    import addon_utils  # noqa: I001 - on sys.path only once bpy is imported

    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon_utils.enable("appfusion", default_set=True, handle_error=None)
    return bpy


PHASE_STREAMS = {"reflectance": ("depth", "ir"), "albedo": ("depth", "rgb")}


class LoopedPairs:
    """A phase's depth+IR (reflectance) or depth+RGB (albedo) pairs of a recording, looped to
    ``n_pairs`` at ``fps``."""

    def __init__(self, src, phase: str, n_pairs: int, fps: float = FPS):
        self.meta, self.phase = src.meta, phase
        by_t: dict[float, dict] = {}
        for fr in src.frames(phase, PHASE_STREAMS[phase]):
            by_t.setdefault(fr.t, {})[fr.stream] = fr
        self.pairs = [tuple(d[s] for s in PHASE_STREAMS[phase]) for _, d in sorted(by_t.items()) if len(d) == 2]
        self.n_pairs, self.fps = n_pairs, fps

    def frames(self, phase=None, streams=None, start=0):
        from appfusion.core.frames import Frame

        for k in range(self.n_pairs):
            for j, fr in enumerate(self.pairs[k % len(self.pairs)]):
                i = 2 * k + j
                if i < start or (streams and fr.stream not in streams) or phase not in (None, self.phase):
                    continue
                yield Frame(i, k / self.fps, self.phase, fr.stream, fr.data, fr.extra)

    def pose_ids(self, gt_poses):
        """Depth frame ids of the loop and the true pose of each."""
        ids = np.arange(self.n_pairs) * 2
        return ids, np.stack([gt_poses[self.pairs[k % len(self.pairs)][0].i] for k in range(self.n_pairs)])


@dataclass
class _Clusters:
    """What the albedo stage reads of the IR stage's result: labels (N,) and alphas (K,)."""

    labels: np.ndarray
    alpha: np.ndarray


def _recording() -> Path:
    from appfusion.core.simulate.session import simulate_recording

    path = Path(tempfile.gettempdir()) / "appfusion-bench-interactive" / "three-materials-40.afrec"
    if not (path / "frames.jsonl").is_file():
        simulate_recording("three-materials", path, seed=0, frames=40, overwrite=True)
    return path


def _drive(bpy, sess, stage: str, rate: float | None, threaded: bool | None = None) -> dict:
    """Run ``stage`` through the tick loop as the modal operator would; returns the figures.

    threaded: None for the interactive default, False to step the stage on the main thread."""
    from appfusion.appfusion_addon import runner

    scene = bpy.context.scene
    live = runner.attach(scene, sess)
    live.tick_times_s.clear()
    live.preview.refresh_times.clear()
    live.preview.appearance_times.clear()
    sess.source.rate = rate
    feed = sess.source
    cpu0 = _process_cpu_s()
    runner.start_stage(scene, stage, threaded=threaded)
    clock = time.pthread_getcpuclockid(live.worker.ident) if live.worker is not None else None
    waits, cpu = [], []
    stream_cpu_s = stream_wall_s = stream_process_s = None
    stage_cpu_s = 0.0
    t0 = time.perf_counter()
    while True:
        t_tick, c_tick = time.perf_counter(), time.thread_time()
        running = runner.tick(scene, BUDGET_S)
        cpu.append(time.thread_time() - c_tick)
        stage_cpu_s = _thread_cpu_s(clock, stage_cpu_s) if clock is not None else sum(cpu)
        if stream_cpu_s is None and not feed.streaming and feed.stats.delivered == feed.stats.released > 0:
            # every frame of the recording handed over: the stage's CPU while it played
            stream_cpu_s = stage_cpu_s
            stream_wall_s, stream_process_s = time.perf_counter() - t0, _process_cpu_s() - cpu0
        if not running:
            break
        nap = max(0.0, TIMER_S - (time.perf_counter() - t_tick))   # the timer's period
        t_nap = time.perf_counter()
        time.sleep(nap)
        waits.append(time.perf_counter() - t_nap - nap)
    wall = time.perf_counter() - t0
    t_done = time.monotonic()
    if stream_cpu_s is None:                    # the stage ended with the stream
        stream_cpu_s, stream_wall_s, stream_process_s = stage_cpu_s, wall, _process_cpu_s() - cpu0
    stats = sess.source.stats
    out = {"wall_s": wall, "ticks_ms": np.array(live.tick_times_s) * 1e3, "waits_ms": np.array(waits) * 1e3,
           "cpu_ms": np.array(cpu) * 1e3, "stage_cpu_s": stream_cpu_s, "stream_wall_s": stream_wall_s,
           "process_cpu_s": stream_process_s,
           "pairs": stats.delivered // 2, "dropped": stats.dropped, "stream_fps": stats.stream_fps(),
           "finish_s": t_done - stats.last_depth_t if stats.last_depth_t is not None else float("nan"),
           "refresh_hz": _rate(live.preview.refresh_times, t0 + stream_wall_s),
           "appearance_hz": _rate(live.preview.appearance_times, t0 + stream_wall_s),
           "result": sess.results.get(stage), "error": live.error}
    runner.close(scene)
    return out


def _thread_cpu_s(clock: int, last: float) -> float:
    """CPU seconds of the thread behind ``clock``; ``last`` once it has ended."""
    try:
        return time.clock_gettime(clock)
    except OSError:
        return last


def _process_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def _rate(times: list[float], until: float) -> float:
    """Events per second from the first to the last one up to ``until`` (while the recording plays)."""
    times = [t for t in times if t <= until]
    return (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 and times[-1] > times[0] else 0.0


def _metrics(tag: str, r: dict, n_pairs: int) -> list[Metric]:
    t, w, c = r["ticks_ms"], r["waits_ms"], r["cpu_ms"]
    busy = t[t > 0.5]
    note = f"{n_pairs} pairs at {FPS:g} fps; {r['dropped']} frames dropped" + (f"; {r['error']}" if r["error"] else "")
    return [
        Metric(f"interactive: {tag}: main-thread time per tick p50", float(np.percentile(t, 50)), "ms", target="<= 20",
               min=float(t.min()), max=float(t.max()), runs=len(t), note=note),
        Metric(f"interactive: {tag}: main-thread time per tick p95", float(np.percentile(t, 95)), "ms", target="<= 20",
               runs=len(t), note=f"ticks with work: p95 {np.percentile(busy, 95) if len(busy) else 0:.1f} ms"),
        Metric(f"interactive: {tag}: main-thread CPU per tick p95", float(np.percentile(c, 95)), "ms", target="<= 20",
               min=float(c.min()), max=float(c.max()), runs=len(c),
               note="thread CPU time: the work a tick puts on the main thread, without waits"),
        Metric(f"interactive: {tag}: main-thread wait to start a tick p95", float(np.percentile(w, 95)), "ms",
               min=float(w.min()), max=float(w.max()), runs=len(w),
               note="overshoot of the 20 ms sleep between ticks: the GIL held by other threads, the scheduler"),
        Metric(f"interactive: {tag}: preview refresh rate", r["refresh_hz"], "Hz", target=">= 5",
               note=f"point-colour writes while the recording plays; af_preview (labels / rho_d) "
                    f"{r['appearance_hz']:.1f} Hz of them, the rest coverage"),
        Metric(f"interactive: {tag}: end-to-end frames per second", r["stream_fps"], "fps", target=f">= {FPS:g}",
               paper="7-16", note=note + f"; {r['pairs'] / r['wall_s']:.1f} fps over the whole run",
               extra={"dropped_frames": r["dropped"], "pairs_fused": r["pairs"]}),
        Metric(f"interactive: {tag}: frames dropped", r["dropped"], "frames", target="0", note=f"of {2 * n_pairs}"),
        Metric(f"interactive: {tag}: process CPU per pair while the recording plays", 1e3 * r["process_cpu_s"] / max(r["pairs"], 1),
               "ms", target=f"<= {2e3 / FPS:.0f}",
               note=f"all threads (the stage's {1e3 * r['stage_cpu_s'] / max(r['pairs'], 1):.1f} ms, XLA's, the "
                    f"reader's, the ticks') until the last frame was handed over ({r['stream_wall_s']:.1f} s): "
                    f"{r['process_cpu_s'] / r['stream_wall_s']:.2f} of the 2 shared cores; 2 cores at 30 fps allow 67 ms"),
        Metric(f"interactive: {tag}: last pair to the stage's result", r["finish_s"], "s",
               note="the final cluster refresh and the result's views"),
    ]


def _dense_geometry(src, loop: LoopedPairs, n: int):
    """The ground-truth mesh with n area-uniform sample points (normals interpolated from the
    vertices; the stage's bilateral smoothing is left out, a minute at 100k) and the loop's poses."""
    from appfusion.core.geometry.points import sample_surface, vertex_normals
    from appfusion.core.geometry.stage import GeometryResult

    obj = src.groundtruth.object
    V, F = obj["vertices"].astype(np.float32), obj["faces"].astype(np.int32)
    P, face, bary = sample_surface(V, F, n, np.random.default_rng(0))
    N = (bary[:, :, None] * vertex_normals(V, F)[F[face]]).sum(1)
    N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
    ids, poses = loop.pose_ids(src.groundtruth.poses)
    return GeometryResult(P.astype(np.float32), N.astype(np.float32), V, F, ids, ids / 2 / FPS, poses, True)


def _stage_rows(bpy, src, stage: str, n: int, workdir: Path, n_pairs: int, both: bool) -> list[Metric]:
    """``stage`` (reflectance or albedo) at n points on its looped phase: an unpaced warm-up,
    then the worker thread (the default) and, if ``both``, the main thread."""
    from appfusion.appfusion_addon.playback import FeedSource
    from appfusion.core.session import Session, Settings
    from appfusion.core.sphere_map import equirect_to_squares
    from test_interactive_support import FakeEnvironment

    loop = LoopedPairs(src, stage, n_pairs)
    sess = Session(FeedSource(loop, rate=None), Settings(n_points=n), workdir=workdir)
    sess.results["geometry"] = _dense_geometry(src, loop, n)
    sess.done = ["geometry"]
    if stage == "albedo":
        equi = np.asarray(src.groundtruth.environment, np.float32)
        sess.results["environment"] = FakeEnvironment(equirect_to_squares(equi, 32), equi)
        sess.results["reflectance"] = _Clusters((np.arange(n) % 3).astype(np.int32), np.float32([0.05, 0.2, 0.5]))
        sess.done += ["environment", "reflectance"]

    def run(rate, threaded):
        if stage in sess.done:
            sess.done.remove(stage)
        for p in (workdir / "state").glob(f"{stage}*"):
            p.unlink()
        return _drive(bpy, sess, stage, rate, threaded)

    warm = run(None, False)          # compiles the kernels
    tag = f"{stage} N={n}"
    out = _metrics(f"{tag}, worker thread (default)", run(1.0, None), n_pairs)
    if both:
        out += _metrics(f"{tag}, main thread (batch stepping)", run(1.0, False), n_pairs)
    out.append(Metric(f"interactive: {tag}: warm-up run (first kernels compiled)", warm["wall_s"], "s",
                      note=f"longest tick {warm['ticks_ms'].max() / 1e3:.1f} s: a unit that compiles"))
    return out


def collect(quick: bool) -> list[Metric]:
    from appfusion.appfusion_addon.playback import FeedSource
    from appfusion.core.recording.reader import RecordingSource
    from appfusion.core.session import Session
    from test_interactive_support import SyntheticSource, fusing_stage, geometry_stage

    bpy = _blender()
    n_pairs = 60 if quick else 300
    out: list[Metric] = []

    with tempfile.TemporaryDirectory() as tmp:
        sess = Session(FeedSource(SyntheticSource(n_pairs, fps=FPS), rate=1.0), workdir=Path(tmp) / "syn",
                       implementations={"geometry": geometry_stage, "reflectance": fusing_stage(every=5)})
        for _ in sess.run_stage("geometry"):
            pass
        out += _metrics("synthetic 5 ms/pair", _drive(bpy, sess, "reflectance", 1.0), n_pairs)

        src = RecordingSource(_recording())
        n_mesh = len(src.groundtruth.object["vertices"])
        for n in (N_POINTS,) if quick else (n_mesh, N_POINTS):
            out += _stage_rows(bpy, src, "reflectance", n, Path(tmp) / f"refl-{n}", n_pairs, both=not quick)
        out += _stage_rows(bpy, src, "albedo", N_POINTS, Path(tmp) / "albedo", n_pairs, both=not quick)
    return out


if __name__ == "__main__":
    main_for(collect)
