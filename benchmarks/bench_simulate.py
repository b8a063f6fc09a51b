"""Virtual Kinect rendering speed: frames per second at 640x480 (target >= 5 fps on 2 cores).

Usage: .venv/bin/python benchmarks/bench_simulate.py [--preset three-materials] [--frames 48] [--repeats 3]
Renders a whole session (every phase, default frame mix) in memory, without writing
PNGs, and prints the median over repeats of session fps and the median time per frame
of each phase and stream.
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "2")


def measure(preset: str = "three-materials", frames: int = 48, repeats: int = 3, log=print) -> dict:
    """Render a whole session ``repeats`` times; fps (wall, CPU) and per-phase ms per frame."""
    from appfusion.core.simulate.session import VirtualKinect

    t0 = time.perf_counter()
    vk = VirtualKinect(preset, seed=0, frames=frames)
    log(f"set-up ({preset}): {time.perf_counter() - t0:.2f} s, {len(vk)} frames per session")
    fps, cpu_fps, per = [], [], {}
    for rep in range(repeats):
        start, cpu0 = time.perf_counter(), time.process_time()
        for shot in vk.shots:  # a shot renders all the frames taken together
            vk._cache = None
            t = time.perf_counter()
            vk.render_shot(shot)
            key = (shot.phase, "+".join(shot.streams))
            per.setdefault(key, []).append((time.perf_counter() - t) / len(shot.streams))
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu0
        fps.append(len(vk) / wall)
        cpu_fps.append(len(vk) / cpu)
        log(f"  run {rep + 1}: {fps[-1]:.2f} fps wall clock, {cpu_fps[-1]:.2f} frames per CPU-second")
    return {"fps": fps, "cpu_fps": cpu_fps, "per": per}


def collect(quick: bool) -> list:
    from appfusion.benchmarks.common import Metric

    r = measure(frames=24 if quick else 48, repeats=2 if quick else 3, log=lambda m: None)
    med = statistics.median
    out = [Metric("simulate: session fps at 640x480 (wall)", med(r["fps"]), "fps", target=">= 5",
                  min=min(r["fps"]), max=max(r["fps"]), runs=len(r["fps"])),
           Metric("simulate: frames per CPU-second", med(r["cpu_fps"]), "fps",
                  min=min(r["cpu_fps"]), max=max(r["cpu_fps"]), runs=len(r["cpu_fps"]))]
    for (phase, streams), ts in r["per"].items():
        ms = [1000 * t for t in ts]
        out.append(Metric(f"simulate: {phase} {streams} per frame", med(ms), "ms", min=min(ms), max=max(ms),
                          runs=len(ms)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="three-materials")
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    r = measure(args.preset, args.frames, args.repeats)
    for (phase, streams), ts in r["per"].items():
        print(f"  {phase:12s} {streams:10s} median {1000 * statistics.median(ts):7.1f} ms per frame")
    print(f"median session fps at 640x480: {statistics.median(r['fps']):.2f} wall clock, "
          f"{statistics.median(r['cpu_fps']):.2f} per CPU-second (load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")


if __name__ == "__main__":
    main()
