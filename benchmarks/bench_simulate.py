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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="three-materials")
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    from appfusion.core.simulate.session import VirtualKinect

    t0 = time.perf_counter()
    vk = VirtualKinect(args.preset, seed=0, frames=args.frames)
    print(f"set-up ({args.preset}): {time.perf_counter() - t0:.2f} s, {len(vk)} frames per session")
    fps, cpu_fps, per = [], [], {}
    for rep in range(args.repeats):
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
        print(f"  run {rep + 1}: {fps[-1]:.2f} fps wall clock, {cpu_fps[-1]:.2f} frames per CPU-second")
    for (phase, streams), ts in per.items():
        print(f"  {phase:12s} {streams:10s} median {1000 * statistics.median(ts):7.1f} ms per frame")
    print(f"median session fps at 640x480: {statistics.median(fps):.2f} wall clock, "
          f"{statistics.median(cpu_fps):.2f} per CPU-second (load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")


if __name__ == "__main__":
    main()
