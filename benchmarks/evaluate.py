"""``./appfusion evaluate``: accuracy against ground truth on virtual Kinect sessions.

Each figure carries its target (the issues' acceptance bars). CI fails only on crashes
and on *wrong* results, not on missed targets: a figure that is NaN or infinite, a
roughness or albedo outside its physical range, or labels no better than chance. The
table shows every miss, so a regression is visible without timing noise failing a build.
"""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

from ..core.report import TARGETS as REPORT_TARGETS

REPO = Path(__file__).resolve().parents[1]
SIM51 = "sim51"   # the paper's §5.1 simulation table (no virtual Kinect session: synthetic HBSABs)
DEFAULT_PRESETS = (SIM51, "three-materials", "fig7-ball", "diffuse-only", "spot")
QUICK_PRESETS = ("three-materials",)

# metric -> (comparison, target): the scan report's own, and the evaluation's
TARGETS = {
    **REPORT_TARGETS,
    "render_psnr_db": (">=", 30.0),
    "sevenscenes_ate_m": ("<=", 0.03),
    "sim51_alpha_err_max_paper": ("<=", 0.0026),
    "sim51_alpha_err_max_bistatic": ("<=", 0.001),
}
# Figures shown without a target: what the capture let the IR samples tell apart, and how
# well the white sheet measured the emitter's pattern.
DIAGNOSTICS = ("near_highlight_share", "label_accuracy_near_highlight", "label_accuracy_spread",
               "emitter_gain_rel_err")
PRESET_TARGETS = {
    "fig7-ball": {"label_accuracy": (">=", 0.80), "alpha_rel_err_max": ("<=", 0.15)},
}


def _target(preset: str, key: str):
    """The target of a figure for a row named PRESET or PRESET@sSEED."""
    return PRESET_TARGETS.get(preset.split("@")[0], {}).get(key, TARGETS.get(key))


def _flatten(acc: dict) -> dict:
    out = {}
    for k, v in acc.items():
        if isinstance(v, list):
            finite = [x for x in v if x is not None]
            if finite and k.endswith("rmse"):
                out[f"{k}_max"] = max(finite)
            out[k] = v
        else:
            out[k] = v
    return out


def evaluate_preset(preset: str, root: Path, frames: int | None, seed: int = 0, log=print,
                    render: bool = True) -> dict:
    from ..appfusion_addon import batch
    from ..core.recording.reader import RecordingSource
    from ..core.session import Settings
    from ..core.simulate.fingerprint import cached_recording

    # Quick and full sessions of a preset are different recordings: cache each under its own name.
    rec = cached_recording(root / f"{preset}-s{seed}-{frames or 'full'}.afrec", preset, seed, frames,
                           workers=os.cpu_count() or 1,
                           log=lambda why: log(f"[evaluate] simulating {preset} (seed {seed}): {why}"))
    src = RecordingSource(rec)
    # Evaluation uses the true cluster count, as a user would choose it for the object, and
    # the IR calibration of the same virtual Kinect, as a user would record it once.
    materials = src.groundtruth.materials if src.groundtruth is not None else None
    k = len(materials) if materials else 3
    sheet = batch.virtual_white_sheet(root, seed, log=log)
    settings = Settings(n_clusters=max(1, k), texture_size=512, seed=seed,
                        options={"calibrate": {"recording": str(sheet)}}).validate()
    t0 = time.perf_counter()
    report = batch.scan(str(rec), root / f"{preset}-s{seed}-{frames or 'full'}-asset", settings=settings, force=True,
                        render=False, log=lambda m: None, source=src)
    figures = _flatten(report.get("accuracy", {}))
    figures["scan_s"] = time.perf_counter() - t0
    figures["missing_stages"] = report.get("missing_stages", {})
    if render and src.groundtruth is not None and src.groundtruth.object is not None and report.get("blend"):
        figures.update(render_figures(Path(report["blend"]).parent, src.groundtruth.folder))
    return figures


def render_figures(asset_dir: Path, groundtruth_dir: Path) -> dict:
    """Render PSNR of the asset's scene.blend against the true object at 3 novel views and
    lighting (``appfusion_addon/writers/novel_views.py``); view strips in ``novel_views/``."""
    from ..appfusion_addon.writers import novel_views

    t0 = time.perf_counter()
    score = novel_views.render_psnr(asset_dir, groundtruth_dir, strips_dir=asset_dir / "novel_views")
    return {**score.figures(), "render_s": time.perf_counter() - t0}


def evaluate_sim51(quick: bool) -> dict:
    """§5.1: Ward alpha 0.05-0.75 through the HBSAB from random bistatic pairs at 40 cm, fitted
    with the paper's wi = wo assumption and with the bistatic option; the largest relative
    errors and the table (``sim51_rows``). Quick: 400k pairs per alpha instead of 2M."""
    from ..core.brdf import sim51

    rows = sim51.run(cfg=sim51.Sim51Config(n_samples=400_000 if quick else 2_000_000))
    return {"sim51_alpha_err_max_paper": max(r["err_paper"] for r in rows),
            "sim51_alpha_err_max_bistatic": max(r["err_bistatic"] for r in rows), "sim51_rows": rows}


def evaluate_sevenscenes(root: Path, log=print) -> dict:
    from ..appfusion_addon import batch
    from ..core.recording.importer import import_source
    from ..core.session import Settings

    src = REPO.parent / "shared" / "data" / "real" / "7scenes-a"
    if not src.is_dir():
        return {"skipped": f"{src} is absent"}
    rec = root / "7scenes-a.afrec"
    if not (rec / "frames.jsonl").is_file():
        import_source(src, rec)
    # A room, not a tabletop: 1 cm voxels, a 4 m range and looser gates (as tests/test_geometry_fusion.py).
    room = {"voxel_m": 0.01, "depth_max_m": 4.0, "depth_min_m": 0.3, "block_count": 40000,
            "outlier_m": 0.1, "huber_m": 0.02, "max_rmse_m": 0.05}
    report = batch.scan(str(rec), root / "7scenes-a-asset", stages=["geometry"], force=True,
                        settings=Settings(options={"geometry": room}).validate(), render=False, log=lambda m: None)
    return {"sevenscenes_ate_m": report.get("accuracy", {}).get("ate_m")}


def check(preset: str, figures: dict) -> list[str]:
    """Wrong results (the CI failures): non-finite figures, unphysical values, chance labels."""
    bad = []
    for key, val in figures.items():
        vals = val if isinstance(val, list) else [val]
        if any(isinstance(v, float) and not math.isfinite(v) for v in vals):
            bad.append(f"{preset}: {key} is not finite ({val})")
    for a in figures.get("alpha", []):
        if not 0.0 < a <= 1.0:
            bad.append(f"{preset}: fitted Ward alpha {a:.4g} is outside (0, 1]")
    k = max(1, len(figures.get("alpha", [])))
    acc = figures.get("label_accuracy")
    if isinstance(acc, float) and k > 1 and acc < 1.0 / k:
        bad.append(f"{preset}: label accuracy {acc:.3f} is below chance (1/{k})")
    return bad


def format_rows(results: dict) -> str:
    lines = [f"{'preset':18s} {'figure':30s} {'value':>10s}  target"]
    for preset, figs in results.items():
        for key, val in figs.items():
            t = _target(preset, key)
            if isinstance(val, (int, float)) and t is not None:
                op, tgt = t
                ok = (val <= tgt) if op == "<=" else (val >= tgt)
                lines.append(f"{preset:18s} {key:30s} {val:10.4g}  {op} {tgt} {'ok' if ok else 'MISSED'}")
            elif key in DIAGNOSTICS and isinstance(val, (int, float)):
                lines.append(f"{preset:18s} {key:30s} {val:10.4g}  (diagnostic)")
            elif key == "missing_stages" and val:
                lines.append(f"{preset:18s} {'missing stages':30s} {', '.join(val)}")
    return "\n".join(lines)


def main(presets: list[str] | None = None, json_path: Path | None = None, quick: bool = False,
         root: Path | None = None, log=print, render: bool = True, seeds: list[int] | tuple[int, ...] = (0,)) -> int:
    """Evaluate the presets, each at every simulator seed in ``seeds`` (one recording and
    scan per seed: a figure met at one session only is the noise's draw); rows of seeds
    other than 0 are named PRESET@sSEED."""
    root = Path(root or REPO / "out" / "evaluate")
    root.mkdir(parents=True, exist_ok=True)
    presets = list(presets or (QUICK_PRESETS if quick else DEFAULT_PRESETS))
    frames = 120 if quick else None
    results, failures = {}, []
    for p in presets:
        for seed in ([0] if p == SIM51 else seeds):
            name = p if seed == 0 else f"{p}@s{seed}"
            try:
                results[name] = (evaluate_sim51(quick) if p == SIM51 else
                                 evaluate_preset(p, root, frames, seed=seed, log=log, render=render))
            except Exception as e:  # a crash is a failure, but the other presets still run
                results[name] = {"error": f"{type(e).__name__}: {e}"}
                failures.append(f"{name}: crashed: {type(e).__name__}: {e}")
                continue
            failures += check(name, results[name])
    if not quick:
        results["7scenes-a"] = evaluate_sevenscenes(root, log=log)
        failures += check("7scenes-a", results["7scenes-a"])
    log(format_rows(results))
    for f in failures:
        log(f"[evaluate] GATE: {f}")
    if json_path:
        Path(json_path).write_text(json.dumps({"results": results, "failures": failures}, indent=1, default=str))
    return 1 if failures else 0
