"""CPU cost of the Kinect stream path for depth + IR at 30 fps, as % of one core.

One second of traffic (30 depth frames of 242 packets, 30 IR frames of 205 packets) is laid
out as libusb would leave it: 16-slot transfers of 1920-byte slots, handed over as memoryview
slices. Timed: slicing the transfers, header parsing and frame assembly, and decoding each
frame (11-bit depth, 10-bit IR unpack). Prints medians of several repeats (process CPU time).

    .venv/bin/python benchmarks/bench_kinect.py [--repeats 7]
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from appfusion.core.kinect.assembler import FrameAssembler
from appfusion.core.kinect.decode import unpack_depth11, unpack_ir10
from appfusion.core.kinect.modes import DEPTH_11, IR_10
from appfusion.core.kinect.packets import EOF, MOF, SOF, make_packet

SLOT, PPT = 1920, 16


def one_second(mode, seed: int) -> list[tuple[bytearray, list[int]]]:
    """30 frames of ``mode`` as transfers: (buffer of PPT slots, actual length per slot)."""
    rng = np.random.default_rng(seed)
    n, P = mode.packets_per_frame, mode.payload_bytes
    pkts = []
    for k in range(30):
        data = rng.bytes(mode.frame_bytes)
        pkts += [make_packet(mode.flag, SOF if j == 0 else EOF if j == n - 1 else MOF, k * n + j, k, data[j * P:(j + 1) * P])
                 for j in range(n)]
    transfers = []
    for j in range(0, len(pkts), PPT):
        buf, lens = bytearray(SLOT * PPT), []
        for i, p in enumerate(pkts[j:j + PPT]):
            buf[i * SLOT:i * SLOT + len(p)] = p
            lens.append(len(p))
        transfers.append((buf, lens))
    return transfers


def run(traffic, decode: bool) -> float:
    sinks = []
    for mode, unpack, transfers in traffic:
        out = []
        asm = FrameAssembler(mode, (lambda f, u=unpack: u(f.data)) if decode else out.append)
        sinks.append((asm, transfers))
    t0 = time.process_time()
    for asm, transfers in sinks:
        for buf, lens in transfers:
            view = memoryview(buf)
            asm.feed_many([view[i * SLOT:i * SLOT + n] for i, n in enumerate(lens) if n])
    return time.process_time() - t0


def decode_only(traffic) -> float:
    frames = [(unpack, [np.random.default_rng(k).bytes(mode.frame_bytes) for k in range(30)])
              for mode, unpack, _ in traffic]
    t0 = time.process_time()
    for unpack, fs in frames:
        for f in fs:
            unpack(f)
    return time.process_time() - t0


def measure(repeats: int = 7) -> dict:
    """Fractions of one core for parse+assemble, decode, and both, over ``repeats`` runs."""
    traffic = [(DEPTH_11, unpack_depth11, one_second(DEPTH_11, 1)), (IR_10, unpack_ir10, one_second(IR_10, 2))]
    return {"packets": sum(len(t) * PPT for _, _, t in traffic),
            "full": [run(traffic, True) for _ in range(repeats)],
            "assemble": [run(traffic, False) for _ in range(repeats)],
            "decode": [decode_only(traffic) for _ in range(repeats)]}


def collect(quick: bool) -> list:
    from appfusion.benchmarks.common import Metric

    r = measure(3 if quick else 7)
    names = {"assemble": "kinect: parse + assemble depth+IR @30 fps", "decode": "kinect: decode depth+IR @30 fps",
             "full": "kinect: parse + assemble + decode depth+IR @30 fps"}
    return [Metric(names[k], 100 * statistics.median(v), "% core", target="<= 25" if k == "full" else None,
                   min=100 * min(v), max=100 * max(v), runs=len(v)) for k, v in r.items() if k != "packets"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    r = measure(args.repeats)
    med = statistics.median
    print(f"depth+IR 30 fps, 1 s of traffic ({r['packets']} packet slots, 60 frames), median of {args.repeats}:")
    print(f"  parse + assemble:           {100 * med(r['assemble']):5.1f} % of one core")
    print(f"  decode (unpack 11/10-bit):  {100 * med(r['decode']):5.1f} % of one core")
    print(f"  parse + assemble + decode:  {100 * med(r['full']):5.1f} % of one core   (target <= 25 %)")


if __name__ == "__main__":
    main()
