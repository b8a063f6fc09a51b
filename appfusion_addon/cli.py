"""The subcommands of ``./appfusion`` once the venv exists (or inside a real Blender).

Each prints progress lines on stdout and returns an exit code: 0 success, 1 a stage or
command failed, 2 bad arguments or input, 3 the Kinect could not be used.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEMO_DIR = REPO / "out" / "demo"


def _positive_int(name: str, lo: int, hi: int):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{name} must be between {lo} and {hi}, got {v}")
        return v
    return parse


def _add_settings_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--points", type=_positive_int("--points", 1_000, 2_000_000), default=100_000,
                   help="sample points on the object (default 100000)")
    p.add_argument("--clusters", type=_positive_int("--clusters", 1, 16), default=None,
                   help="specular clusters (default 3)")
    p.add_argument("--integrator", choices=("fast", "haar", "exact"), default="fast")
    p.add_argument("--texture-size", type=int, choices=(256, 512, 1024, 2048, 4096), default=2048)
    p.add_argument("--seed", type=_positive_int("--seed", 0, 2**31 - 1), default=0)
    p.add_argument("--ir-calibration", type=Path, default=None, metavar="AFREC",
                   help="a white-sheet recording of the same Kinect (IR response and the emitter's gain per "
                        "direction), for a recording without its own calibrate phase; the demo records its own")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="appfusion", description="AppFusion for Blender")
    sub = ap.add_subparsers(dest="cmd", required=True)

    t = sub.add_parser("test", help="run the test suite (pytest)")
    t.add_argument("pytest_args", nargs=argparse.REMAINDER)

    d = sub.add_parser("demo", help="full pipeline on the built-in virtual Kinect session")
    d.add_argument("--out", type=Path, default=DEMO_DIR)
    d.add_argument("--frames", type=_positive_int("--frames", 20, 20000), default=None)
    d.add_argument("--force", action="store_true", help="re-simulate and overwrite the output folder")
    d.add_argument("--preset", default="spot", help="virtual Kinect preset of the built-in session (default spot)")
    _add_settings_flags(d)

    b = sub.add_parser("build", help="build and validate the extension zips")
    b.add_argument("--out", type=Path, default=REPO / "dist")
    b.add_argument("--platforms", default="linux-x64",
                   help="comma-separated: linux-x64, windows-x64, macos-arm64, macos-x64 (or 'all')")
    b.add_argument("--no-wheels", action="store_true", help="do not bundle dependency wheels")

    s = sub.add_parser("simulate", help="write a virtual Kinect recording")
    s.add_argument("--preset", default="three-materials")
    s.add_argument("--out", type=Path, required=True)
    s.add_argument("--seed", type=_positive_int("--seed", 0, 2**31 - 1), default=0)
    s.add_argument("--frames", type=_positive_int("--frames", 10, 100000), default=None)
    s.add_argument("--workers", type=_positive_int("--workers", 1, 64), default=os.cpu_count() or 1,
                   help="processes rendering the shots (default: one per core)")

    i = sub.add_parser("import", help="convert fakenect or 7-Scenes data to a recording")
    i.add_argument("src", type=Path)
    i.add_argument("--out", type=Path, required=True)

    c = sub.add_parser("scan", help="run the stages on a recording (or device) and write the asset folder")
    c.add_argument("--input", required=True, help="a .afrec folder, virtual[:PRESET] or device[:INDEX]")
    c.add_argument("--output", type=Path, required=True)
    c.add_argument("--stages", default=None, help="comma-separated subset of the stages")
    c.add_argument("--force", action="store_true", help="overwrite an output folder holding another scan")
    c.add_argument("--no-render", action="store_true", help="skip the Cycles preview render")
    _add_settings_flags(c)

    bench = sub.add_parser("bench", help="speed and memory benchmarks")
    bench.add_argument("--quick", action="store_true")
    bench.add_argument("--json", type=Path, default=None)

    ev = sub.add_parser("evaluate", help="accuracy against ground truth on virtual sessions")
    ev.add_argument("--presets", default=None)
    ev.add_argument("--json", type=Path, default=None)
    ev.add_argument("--quick", action="store_true")
    ev.add_argument("--no-render", action="store_true", help="skip the render-PSNR comparison in Cycles")
    ev.add_argument("--seeds", default="0", help="comma-separated simulator seeds: each preset is recorded and "
                    "scanned once per seed, its rows named PRESET@sSEED beyond seed 0")
    return ap


def _settings(args):
    from ..core.session import Settings

    options = {"calibrate": {"recording": str(args.ir_calibration)}} if args.ir_calibration else {}
    return Settings(n_points=args.points, n_clusters=args.clusters or 3, integrator=args.integrator,
                    texture_size=args.texture_size, seed=args.seed, options=options).validate()


def _cmd_test(args) -> int:
    os.chdir(REPO)
    import subprocess

    return subprocess.call([sys.executable, "-m", "pytest", *args.pytest_args])


def _cmd_simulate(args) -> int:
    from ..core.simulate.session import PRESETS, simulate_recording
    from .batch import progress_printer

    if args.preset not in PRESETS:
        raise ValueError(f"--preset {args.preset!r} is not one of {', '.join(PRESETS)}")
    t0 = time.perf_counter()
    path = simulate_recording(args.preset, args.out, seed=args.seed, frames=args.frames,
                              progress=progress_printer("simulate"), workers=args.workers)
    print(f"[simulate] wrote {path} in {time.perf_counter() - t0:.1f} s", flush=True)
    return 0


def _cmd_import(args) -> int:
    from ..core.recording.importer import import_source

    path = import_source(args.src, args.out)
    print(f"[import] wrote {path}", flush=True)
    return 0


def _cmd_scan(args) -> int:
    from . import batch

    stages = [s.strip() for s in args.stages.split(",")] if args.stages else None
    report = batch.scan(args.input, args.output, stages=stages, settings=_settings(args),
                        force=args.force,
                        render=not args.no_render)
    return 0 if report.get("ok") else 1


def _cmd_demo(args) -> int:
    from . import batch

    t0 = time.perf_counter()
    report = batch.demo(args.out, frames=args.frames, settings=_settings(args), force=args.force,
                        preset=args.preset)
    print(f"[demo] finished in {time.perf_counter() - t0:.1f} s; asset folder: {report['output_dir']}",
          flush=True)
    return 0 if report.get("ok") else 1


def _cmd_build(args) -> int:
    from . import packaging

    plats = packaging.PLATFORMS if args.platforms == "all" else args.platforms.split(",")
    for z in packaging.build(args.out, plats, bundle_wheels=not args.no_wheels):
        print(f"[build] {z}", flush=True)
    return 0


def _cmd_bench(args) -> int:
    from ..benchmarks import run_all  # noqa: F401  (benchmarks are not part of the extension zip)

    return run_all.main(quick=args.quick, json_path=args.json)


def _cmd_evaluate(args) -> int:
    from ..benchmarks import evaluate

    presets = args.presets.split(",") if args.presets else None
    try:
        seeds = [int(x) for x in args.seeds.split(",")]
    except ValueError:
        raise SystemExit(f"evaluate: --seeds {args.seeds!r} must be comma-separated integers, e.g. 0,1,2")
    return evaluate.main(presets=presets, json_path=args.json, quick=args.quick, render=not args.no_render,
                         seeds=seeds)


COMMANDS = {"test": _cmd_test, "simulate": _cmd_simulate, "import": _cmd_import, "scan": _cmd_scan,
            "demo": _cmd_demo, "build": _cmd_build, "bench": _cmd_bench, "evaluate": _cmd_evaluate}


def main(argv: list[str]) -> int:
    if argv[:1] == ["test"]:  # everything after "test" belongs to pytest, flags included
        return _cmd_test(argparse.Namespace(pytest_args=argv[1:]))
    args = _parser().parse_args(argv)
    from ..core.kinect.errors import KinectError

    try:
        return COMMANDS[args.cmd](args)
    except (ValueError, FileNotFoundError, FileExistsError) as e:
        print(f"appfusion {args.cmd}: {e}", file=sys.stderr, flush=True)
        return 2
    except KinectError as e:
        print(f"appfusion {args.cmd}: Kinect: {e}", file=sys.stderr, flush=True)
        return 3
    except Exception as e:  # a stage failed: say which and why; the traceback goes to stderr too
        import traceback

        traceback.print_exc()
        print(f"appfusion {args.cmd}: failed: {type(e).__name__}: {e}", file=sys.stderr, flush=True)
        return 1
