"""Numeric robustness: randomised virtual sessions through every stage that exists.

Random preset, seed, frame count (very short scans included) and missing phases. Checks:
no NaN or inf in any result array or scalar; a stage that cannot work returns None or
warns, and a warning names what is missing; a stage that stops raises a message, never
a bare numeric error. CI runs a few sessions; ``benchmarks/fuzz_long.py --sessions 30``
runs the long version (same function, :func:`run_random_sessions`).
"""
from __future__ import annotations

import dataclasses
import math
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

from appfusion.core.session import STAGES, Session, Settings

# What a warning must mention when a stage has nothing to work with.
MISSING_WORDS = ("no ", "missing", "never", "not ", "lost", "too few", "nothing", "needs", "without")


class WithoutPhases:
    """A FrameSource with some phases taken out (as if the user skipped them)."""

    def __init__(self, src, drop):
        self.src, self.drop = src, set(drop)
        self.meta = dict(src.meta, phases=[p for p in src.meta.get("phases", []) if p["name"] not in self.drop])

    @property
    def entries(self):
        return [e for e in self.src.entries if e["phase"] not in self.drop]

    def __len__(self) -> int:
        return len(self.entries)

    def frames(self, phase=None, streams=None, start=0):
        for f in self.src.frames(phase, streams, start):
            if f.phase not in self.drop:
                yield f

    def __getattr__(self, name):
        return getattr(self.src, name)


def non_finite(result) -> list[str]:
    """Names of the result fields holding NaN or inf."""
    bad = []
    for f in dataclasses.fields(result):
        v = getattr(result, f.name)
        if isinstance(v, np.ndarray) and v.dtype.kind in "fc" and not np.isfinite(v).all():
            bad.append(f"{f.name} ({int((~np.isfinite(v)).sum())} of {v.size})")
        elif isinstance(v, float) and not math.isfinite(v):
            bad.append(f"{f.name} = {v}")
    return bad


def random_plan(rng: np.random.Generator, short: bool) -> dict:
    from appfusion.core.simulate.session import PRESETS

    presets = [p for p in PRESETS if p != "white-sheet"]
    drop = [p for p in ("environment", "reflectance", "albedo") if rng.random() < 0.25]
    return {"preset": str(rng.choice(presets)), "seed": int(rng.integers(0, 2**31)),
            "frames": int(rng.choice([10, 14, 20] if short else [10, 16, 24, 40, 60])), "drop": drop,
            "clusters": int(rng.integers(1, 5))}


def run_session(plan: dict, work: Path) -> list[str]:
    """Simulate, run every available stage, return the problems found (empty = fine)."""
    from appfusion.appfusion_addon.batch import available_stages
    from appfusion.core.recording.reader import RecordingSource
    from appfusion.core.simulate.session import simulate_recording

    name = f"{plan['preset']} seed={plan['seed']} frames={plan['frames']} without={plan['drop']}"
    rec = simulate_recording(plan["preset"], work / "s.afrec", seed=plan["seed"], frames=plan["frames"],
                             overwrite=True)
    src = WithoutPhases(RecordingSource(rec), plan["drop"])
    settings = Settings(n_points=1000, n_clusters=plan["clusters"], texture_size=256, seed=plan["seed"] % 1000,
                        options={"finalize": {"output_dir": str(work / "asset")}})
    stages, _ = available_stages(list(STAGES))
    sess = Session(src, settings, workdir=work / "session")
    problems = []
    for stage in stages:
        ok, why = sess.can_start(stage)
        if not ok:
            continue
        try:
            for _ in sess.run_stage(stage):
                pass
        except (ValueError, RuntimeError) as e:
            sess.cancel()
            if not str(e) or type(e) in (FloatingPointError, ZeroDivisionError):
                problems.append(f"{name}: {stage} stopped without a clear message: {type(e).__name__}: {e}")
            continue
        except Exception as e:   # anything else is a crash, not a clear stop
            sess.cancel()
            problems.append(f"{name}: {stage} crashed: {type(e).__name__}: {e}")
            continue
        result, warns = sess.results.get(stage), sess.warnings.get(stage, [])
        if result is None:
            if not any(any(w in m.lower() for w in MISSING_WORDS) for m in warns):
                problems.append(f"{name}: {stage} returned nothing and its warnings {warns} name nothing missing")
            continue
        bad = non_finite(result)
        if bad:
            problems.append(f"{name}: {stage} result has NaN/inf in {', '.join(bad)}")
    return problems


def run_random_sessions(n: int, seed: int = 2024, short: bool = False, log=print) -> list[str]:
    rng = np.random.default_rng(seed)
    problems = []
    for k in range(n):
        plan = random_plan(rng, short)
        work = Path(tempfile.mkdtemp(prefix="appfusion-numeric-"))
        try:
            got = run_session(plan, work)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        log(f"session {k + 1}/{n}: {plan} -> {'ok' if not got else got}")
        problems += got
    return problems


def _needs_stages():
    from appfusion.appfusion_addon.batch import available_stages

    ok, missing = available_stages(list(STAGES))
    core = [s for s in ("geometry", "reflectance", "albedo") if s in missing]
    if core:
        pytest.skip(f"stages not there yet: {', '.join(f'{s} ({missing[s]})' for s in core)}")


@pytest.mark.slow
def test_random_short_sessions_are_finite_and_explained():
    _needs_stages()
    problems = run_random_sessions(1, seed=7, short=True)
    assert problems == []


def test_non_finite_detector_knows_its_answers():
    @dataclasses.dataclass
    class R:
        a: np.ndarray
        b: float
        c: np.ndarray

    assert non_finite(R(np.zeros(3), 1.0, np.arange(3))) == []
    assert non_finite(R(np.array([0.0, np.nan]), math.inf, np.arange(3))) == ["a (1 of 2)", "b = inf"]
