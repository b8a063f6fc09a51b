"""End-to-end batch scan of a virtual Kinect recording: wall time as a ratio to the
recording's duration (< 1 is faster than real time) and the scan's peak RSS.

The recording is simulated once per (preset, frames, seed) and kept under out/bench-cache/;
the scan runs in a child process so that its peak RSS is its own (getrusage of the
children after it ends), not this process's.

    .venv/bin/python -m appfusion.benchmarks.bench_pipeline [--quick]
"""
from __future__ import annotations

import json
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CACHE = REPO / "out" / "bench-cache"
PRESET = "three-materials"
QUICK = {"frames": 120, "n_points": 20_000, "texture_size": 512, "render": False}
FULL = {"frames": None, "n_points": None, "texture_size": None, "render": True}  # None: the demo's defaults


def recording(preset: str, frames: int | None, seed: int = 0) -> Path:
    """The simulated recording's folder, written on first use and again when the simulator
    plans another session or its code changed."""
    from appfusion.core.simulate.fingerprint import cached_recording

    return cached_recording(CACHE / f"{preset}-{frames or 'default'}-s{seed}.afrec", preset, seed, frames)


def duration_s(rec: Path) -> float:
    """Last frame's t minus the first's, from frames.jsonl."""
    ts = [json.loads(line)["t"] for line in (rec / "frames.jsonl").read_text().splitlines() if line.strip()]
    if len(ts) < 2:
        raise ValueError(f"{rec / 'frames.jsonl'}: fewer than two frames, no duration")
    return max(ts) - min(ts)


def _scan_child(rec: str, out: str, n_points: int | None, texture_size: int | None, render: bool) -> None:
    """Runs in the child: the batch scan, then one JSON line with its wall time."""
    from appfusion.appfusion_addon.batch import scan
    from appfusion.core.session import Settings

    s = Settings()
    if n_points:
        s.n_points = n_points
    if texture_size:
        s.texture_size = texture_size
    t0 = time.perf_counter()
    report = scan(rec, out, settings=s, force=True, render=render, log=lambda m: None)
    wall = time.perf_counter() - t0
    print(json.dumps({"scan_s": wall, "stage_s": report.get("timings_s", {}), "blender_s": report.get("blender_s")},
                     default=float))


def measure(frames: int | None, n_points: int | None, texture_size: int | None, render: bool,
            preset: str = PRESET) -> dict:
    """Simulate (cached), then scan in a child; wall seconds, duration, peak RSS in MiB."""
    t0 = time.perf_counter()
    rec = recording(preset, frames)
    sim_s = time.perf_counter() - t0
    out = CACHE / f"{rec.stem}-asset"
    shutil.rmtree(out, ignore_errors=True)
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "appfusion.benchmarks.bench_pipeline", "--child", str(rec), str(out),
                        str(n_points or 0), str(texture_size or 0), str(int(render))],
                       capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode:
        raise RuntimeError(f"bench_pipeline: scan of {rec} failed (exit {p.returncode}):\n{p.stderr[-3000:]}")
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    child = json.loads(p.stdout.strip().splitlines()[-1])
    n_frames = sum(1 for line in (rec / "frames.jsonl").read_text().splitlines() if line.strip())
    return {"recording": str(rec), "frames": n_frames, "duration_s": duration_s(rec), "simulate_s": sim_s,
            "process_s": wall, "scan_s": child["scan_s"], "stage_s": child["stage_s"], "blender_s": child["blender_s"],
            # the largest child so far: this one unless an earlier child was bigger
            "peak_rss_mb": peak / 1024.0, "peak_rss_is_this_scan": peak > before}


def collect(quick: bool) -> list:
    from appfusion.benchmarks.common import Metric

    cfg = QUICK if quick else FULL
    r = measure(**cfg)
    note = (f"{PRESET}, {r['frames']} frames over {r['duration_s']:.1f} s; "
            + (f"quick: {cfg['n_points']} points, {cfg['texture_size']}^2 maps, no render" if quick
               else "demo recording and default settings, with render"))
    extra = {k: r[k] for k in ("frames", "duration_s", "scan_s", "process_s", "stage_s", "blender_s", "simulate_s")}
    rss_note = note if r["peak_rss_is_this_scan"] else note + "; an earlier child process was larger"
    return [Metric("pipeline: batch scan / recording duration", r["process_s"] / r["duration_s"], "x",
                   target="< 1", note=note + "; child process wall time incl. imports", extra=extra),
            Metric("pipeline: batch scan wall time", r["process_s"], "s", target="<= 600",
                   paper="~600 (about 10 min per object)", note=note, extra=extra),
            Metric("pipeline: peak RSS of the batch scan", r["peak_rss_mb"], "MB", note=rss_note)]


if __name__ == "__main__":
    if len(sys.argv) == 7 and sys.argv[1] == "--child":
        _rec, _out, _n, _tex, _render = sys.argv[2:]
        _scan_child(_rec, _out, int(_n) or None, int(_tex) or None, bool(int(_render)))
    else:
        from appfusion.benchmarks.common import main_for

        main_for(collect)
