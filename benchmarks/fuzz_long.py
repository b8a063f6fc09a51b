"""The long fuzz run: the CI fuzz targets of ``tests/test_fuzz_*.py`` with many more examples,
and the randomised virtual sessions at full count.

    .venv/bin/python benchmarks/fuzz_long.py --scale 40          # fuzz targets, 40x the CI examples
    .venv/bin/python benchmarks/fuzz_long.py --scale 40 --sessions 30
    nice -n 10 .venv/bin/python benchmarks/fuzz_long.py --no-fuzz --sessions 30 --until 04:30

Prints, per target, the inputs tried and whether it crashed (with hypothesis' falsifying
example), then the totals. Exit code 1 when any target crashed.

The tests import :func:`fuzz_settings` and :func:`tried` from here, so the CI run and the
long run share one definition of every target; ``APPFUSION_FUZZ_SCALE`` multiplies the
example counts (set by ``--scale`` before the test modules are imported).
"""
from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time
import traceback
from collections import Counter
from pathlib import Path

from hypothesis import HealthCheck, settings

REPO = Path(__file__).resolve().parents[1]
TRIED: Counter = Counter()


def scale() -> int:
    return max(1, int(os.environ.get("APPFUSION_FUZZ_SCALE", "1")))


def fuzz_settings(n: int, **kw) -> settings:
    """Hypothesis settings for a fuzz target: ``n`` examples in CI, ``n * scale()`` in the long run.
    No deadline (the box is shared) and no example database (runs stay independent)."""
    return settings(max_examples=n * scale(), deadline=None, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much], **kw)


def tried(target: str) -> None:
    """Count one input tried by ``target``."""
    TRIED[target] += 1


def _load(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def run_fuzz(only: str | None) -> tuple[int, list[str]]:
    # The tests count into the package's copy of this module, not into __main__'s.
    from appfusion.benchmarks.fuzz_long import TRIED as counts
    crashed = []
    for path in sorted((REPO / "tests").glob("test_fuzz_*.py")):
        mod = _load(path)
        for name in sorted(n for n in dir(mod) if n.startswith("test_fuzz_")):
            if only and only not in name:
                continue
            fn = getattr(mod, name)
            before = sum(counts.values())
            t0 = time.perf_counter()
            try:
                fn()
                status = "ok"
            except Exception:
                status = "CRASH"
                crashed.append(f"{path.name}::{name}")
                traceback.print_exc()
            n = sum(counts.values()) - before
            print(f"{path.name}::{name}: {n} inputs, {status}, {time.perf_counter() - t0:.1f} s", flush=True)
    return sum(counts.values()), crashed


def run_sessions(n: int, stop_at: float | None, seed: int = 2024) -> tuple[int, list[str]]:
    """Sessions run and their problems."""
    mod = _load(REPO / "tests" / "test_reliability_numeric.py")
    done = Counter()

    def log(m: str) -> None:
        done["run"] += m.startswith("session ")
        print(m, flush=True)
    problems = mod.run_random_sessions(n, seed=seed, log=log, stop_at=stop_at)
    return done["run"], problems


def _deadline(hhmm: str | None) -> float | None:
    """The next HH:MM (UTC) as an epoch time."""
    if hhmm is None:
        return None
    h, _, m = hhmm.partition(":")
    if not (h.isdigit() and m.isdigit() and int(h) < 24 and int(m) < 60):
        raise ValueError(f"--until {hhmm!r}: expected HH:MM (UTC)")
    now = time.time()
    day = now - now % 86400
    t = day + int(h) * 3600 + int(m) * 60
    return t if t > now else t + 86400


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scale", type=int, default=40, help="multiply every target's CI example count (default 40)")
    ap.add_argument("--only", default=None, help="run only the targets whose name contains this")
    ap.add_argument("--sessions", type=int, default=0, help="also run this many randomised virtual sessions")
    ap.add_argument("--no-fuzz", action="store_true", help="skip the fuzz targets")
    ap.add_argument("--seed", type=int, default=2024, help="seed of the sessions' random plans (default 2024)")
    ap.add_argument("--until", default=None, metavar="HH:MM",
                    help="start no session after this UTC time (the run reports how many it ran)")
    args = ap.parse_args(argv)
    try:
        stop_at = _deadline(args.until)
    except ValueError as e:
        ap.error(str(e))
    if args.scale < 1:
        ap.error(f"--scale must be at least 1, got {args.scale}")
    os.environ["APPFUSION_FUZZ_SCALE"] = str(args.scale)
    os.environ.setdefault("OMP_NUM_THREADS", "2")
    sys.path.insert(0, str(REPO / "tests"))
    failed: list[str] = []
    if not args.no_fuzz:
        t0 = time.perf_counter()
        total, failed = run_fuzz(args.only)
        print(f"fuzz: {total} inputs tried in {time.perf_counter() - t0:.0f} s, "
              f"{len(failed)} crashed{': ' + ', '.join(failed) if failed else ''}", flush=True)
    if args.sessions:
        t0 = time.perf_counter()
        n_run, problems = run_sessions(args.sessions, stop_at, args.seed)
        print(f"sessions: {n_run} of {args.sessions} run in {time.perf_counter() - t0:.0f} s, "
              f"{len(problems)} problems ({sum('NaN/inf' in p for p in problems)} non-finite outputs)", flush=True)
        for p in problems:
            print("  " + p)
        failed += problems
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
