"""``./appfusion bench``: every benchmark's figures in one table (and JSON)."""
from __future__ import annotations

import importlib
import platform
import subprocess
import time
import traceback
from pathlib import Path

from .common import Metric, format_table, write_json

MODULES = ("bench_kinect", "bench_simulate", "bench_geometry", "bench_brdf", "bench_shading",
           "bench_appearance", "bench_bake", "bench_pipeline", "bench_interactive")
# The interactive loop plays recordings at 30 fps through the bpy wheel (about a minute even in its
# own quick mode), which would take --quick past its 2 minutes: it runs in the full table only.
QUICK_MODULES = tuple(m for m in MODULES if m != "bench_interactive")
REPO = Path(__file__).resolve().parents[1]


def machine_meta() -> dict:
    try:
        commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
                                capture_output=True, text=True).stdout.strip()
    except OSError:
        commit = ""
    cpus = len(__import__("os").sched_getaffinity(0))
    return {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "commit": commit,
            "machine": f"{platform.machine()}, {cpus} cores, {platform.system()}",
            "python": platform.python_version()}


def main(quick: bool = False, json_path: Path | None = None, modules=None) -> int:
    modules = modules or (QUICK_MODULES if quick else MODULES)
    metrics: list[Metric] = []
    failed = []
    t0 = time.perf_counter()
    for name in modules:
        try:
            mod = importlib.import_module(f"{__package__}.{name}")
        except ModuleNotFoundError as e:
            print(f"[bench] {name}: not available ({e.name} missing)", flush=True)
            continue
        print(f"[bench] {name} ...", flush=True)
        try:
            got = mod.collect(quick)
        except Exception:  # one broken benchmark must not hide the others' figures
            failed.append(name)
            print(f"[bench] {name} FAILED:\n{traceback.format_exc()}", flush=True)
            continue
        for m in got:
            m.extra.setdefault("module", name)
        metrics += got
    print(format_table(metrics), flush=True)
    print(f"[bench] {len(metrics)} figures in {time.perf_counter() - t0:.0f} s", flush=True)
    if json_path:
        write_json(json_path, metrics, machine_meta())
    return 1 if failed else 0
