"""Numeric robustness: randomised virtual sessions through every stage that exists.

Random preset, seed, frame count (very short scans included) and missing phases. Checks:
no NaN or inf in any result array or scalar; a stage that cannot work returns None or
warns, and a warning names what is missing; a stage that stops raises a message, never
a bare numeric error. CI runs a few sessions; ``benchmarks/fuzz_long.py --sessions 30``
runs the long version (same function, :func:`run_random_sessions`).
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import math
import shutil
import tempfile
import time
from pathlib import Path
from unittest import mock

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
    """A session: preset (shape), seed (trajectory, speckle, materials), total frame count
    (8-12 are very short scans: a few frames per phase), phases left out, clusters wanted
    and a noise factor for the depth, IR and RGB sensors."""
    from appfusion.core.simulate.session import PRESETS

    presets = [p for p in PRESETS if p != "white-sheet"]
    drop = [p for p in ("environment", "reflectance", "albedo") if rng.random() < 0.25]
    return {"preset": str(rng.choice(presets)), "seed": int(rng.integers(0, 2**31)),
            "frames": int(rng.choice([8, 12, 16] if short else [8, 12, 16, 24, 32])), "drop": drop,
            "clusters": int(rng.integers(1, 5)), "noise": round(float(np.exp(rng.uniform(np.log(0.5), np.log(3.0)))), 2)}


def random_materials(material, rng: np.random.Generator):
    """The preset's material with each cluster's Ward alpha, rho_s (one in five Lambertian) and
    the diffuse albedo's level drawn at random."""
    from appfusion.core.simulate.materials import Cluster, Material

    clusters = []
    for c in material.clusters:
        rs = 0.0 if rng.random() < 0.2 else float(rng.uniform(0.03, 0.35))
        tint = rng.uniform(0.7, 1.0, 3) * rs
        clusters.append(Cluster(c.name, round(float(np.exp(rng.uniform(np.log(0.03), np.log(0.6)))), 3),
                                tuple(float(x) for x in tint), rs))
    scale = float(rng.uniform(0.3, 1.3))
    return Material(np.clip(material.rho_d * scale, 0.0, 1.0), np.clip(material.rho_d_ir * scale, 0.0, 1.0),
                    material.cluster, clusters)


@contextlib.contextmanager
def randomised_simulator(plan: dict):
    """While open, the virtual Kinect builds ``plan``'s preset with random materials (written
    into plan["materials"] as (alpha, rho_s_ir) per cluster) and sensors whose noise is
    plan["noise"] times the default."""
    from appfusion.core.simulate import presets
    from appfusion.core.simulate import session as sim

    rng = np.random.default_rng([plan["seed"], 17])
    base_get, k = presets.get, float(plan["noise"])

    def get(name):
        pr = base_get(name)
        build = pr.build_object

        def build_random(mesh_dir):
            obj = build(mesh_dir)
            if obj is not None:
                obj.material = random_materials(obj.material, rng)
                plan["materials"] = [(c.alpha, round(c.rho_s_ir, 3)) for c in obj.material.clusters]
            return obj
        return dataclasses.replace(pr, build_object=build_random)

    d, i, r = sim.DepthModel(), sim.IRModel(), sim.RGBModel()
    with mock.patch.object(presets, "get", get), \
            mock.patch.object(sim, "DepthModel", functools.partial(sim.DepthModel, sigma_1m_m=d.sigma_1m_m * k)), \
            mock.patch.object(sim, "IRModel", functools.partial(sim.IRModel, read_sigma=i.read_sigma * k,
                                                                shot_factor=i.shot_factor * k)), \
            mock.patch.object(sim, "RGBModel", functools.partial(sim.RGBModel, read_sigma=r.read_sigma * k,
                                                                 shot_factor=r.shot_factor * k)):
        yield


def run_session(plan: dict, work: Path) -> list[str]:
    """Simulate, run every available stage, return the problems found (empty = fine)."""
    from appfusion.appfusion_addon.batch import available_stages
    from appfusion.core.recording.reader import RecordingSource
    from appfusion.core.simulate.session import simulate_recording

    name = f"{plan['preset']} seed={plan['seed']} frames={plan['frames']} without={plan['drop']}"
    with randomised_simulator(plan):
        rec = simulate_recording(plan["preset"], work / "s.afrec", seed=plan["seed"], frames=plan["frames"],
                                 overwrite=True)
    name += f" noise={plan['noise']} materials={plan.get('materials')}"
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
            plan.setdefault("stopped", []).append(f"{stage}: {e}"[:120])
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
        if stage == "reflectance":   # how often the degenerate "no fit" path ran
            plan["unfitted"] = int((~np.asarray(result.fit_ok, bool)).sum())
        if stage == "finalize":
            problems += [f"{name}: {p}" for p in non_finite_files(Path(result.output_dir))]
    plan["warnings"] = sum(len(w) for w in sess.warnings.values())
    return problems


def non_finite_files(asset: Path) -> list[str]:
    """NaN/inf in the asset's JSON (strict parse) and EXR maps."""
    from appfusion.core.exr import read_exr

    def refuse(const):
        raise ValueError(f"{const} in the file")

    bad = []
    for f in sorted(asset.glob("*.json")):
        try:
            json.loads(f.read_text(), parse_constant=refuse)
        except ValueError as e:
            bad.append(f"{f.name}: {e}")
    bad += [f"{f.name}: NaN/inf in the map" for f in sorted(asset.glob("*.exr")) if not np.isfinite(read_exr(f)).all()]
    return bad


def run_random_sessions(n: int, seed: int = 2024, short: bool = False, log=print,
                        stop_at: float | None = None) -> list[str]:
    """Run ``n`` random sessions (or those that start before the epoch time ``stop_at``);
    returns their problems."""
    rng = np.random.default_rng(seed)
    problems = []
    for k in range(n):
        plan = random_plan(rng, short)
        if stop_at is not None and time.time() >= stop_at:
            log(f"stopped before session {k + 1}/{n}: past the deadline")
            break
        work = Path(tempfile.mkdtemp(prefix="appfusion-numeric-"))
        t0 = time.perf_counter()
        try:
            got = run_session(plan, work)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        log(f"session {k + 1}/{n} ({time.perf_counter() - t0:.0f} s): {plan} -> {'ok' if not got else got}")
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


def test_non_finite_files_reads_the_asset_strictly(tmp_path):
    from appfusion.core.exr import write_exr

    (tmp_path / "clusters.json").write_text(json.dumps({"clusters": [{"fit_residual": None, "ward_alpha": 0.2}]}))
    write_exr(tmp_path / "alpha.exr", np.full((4, 4), 0.2, np.float32))
    assert non_finite_files(tmp_path) == []
    (tmp_path / "report.json").write_text(json.dumps({"alpha_sigma": float("nan")}))
    assert non_finite_files(tmp_path) == ["report.json: NaN in the file"]


def test_randomised_simulator_changes_materials_and_noise():
    from appfusion.core.simulate.session import VirtualKinect

    plan = {"preset": "three-materials", "seed": 5, "noise": 2.5}
    default = VirtualKinect("three-materials", 5, 8)
    with randomised_simulator(plan):
        vk = VirtualKinect("three-materials", 5, 8)
    assert VirtualKinect("three-materials", 5, 8).depth_model == default.depth_model   # patched only while open
    assert vk.depth_model.sigma_1m_m == pytest.approx(2.5 * default.depth_model.sigma_1m_m)
    assert vk.ir_model.read_sigma == pytest.approx(2.5 * default.ir_model.read_sigma)
    assert vk.rgb_model.read_sigma == pytest.approx(2.5 * default.rgb_model.read_sigma)
    alphas = [c.alpha for c in vk.object.material.clusters]
    assert plan["materials"] == [(c.alpha, round(c.rho_s_ir, 3)) for c in vk.object.material.clusters]
    assert alphas != [c.alpha for c in default.object.material.clusters]
    assert all(0.03 <= a <= 0.6 for a in alphas)
    assert vk.groundtruth()["materials"][0].get("alpha", 0.0) in alphas + [0.0]
