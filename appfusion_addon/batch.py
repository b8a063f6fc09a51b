"""The batch path: run the stages on a recording and write the asset folder.

Used by ``./appfusion scan`` / ``demo``, by ``blender --background --python appfusion -- scan``
and by the batch operator. Progress lines go to stdout.
"""
from __future__ import annotations

import hashlib
import importlib
import json
import os
import time
from pathlib import Path

from ..core import session as session_mod
from ..core.session import STAGES, REQUIRES, Session, Settings
from ..core.sources import source_for_input

SCAN_MARK = "scan.json"


def _log(msg: str) -> None:
    print(msg, flush=True)


def progress_printer(prefix: str, log=_log, step: float = 0.1):
    """A progress(done, total) callback that logs every ``step`` of the way."""
    state = {"next": 0.0}

    def report(done: int, total: int) -> None:
        frac = done / max(total, 1)
        if frac >= state["next"] or done == total:
            log(f"[{prefix}] {done}/{total} frames")
            state["next"] = frac + step
    return report


def _fingerprint(meta: dict) -> str:
    return hashlib.sha256(json.dumps(meta, sort_keys=True).encode()).hexdigest()[:16]


def _guard_output(output: Path, input_spec: str, fingerprint: str, force: bool) -> None:
    """Refuse an output folder that holds a different scan, unless forced."""
    mark = output / SCAN_MARK
    if mark.is_file() and not force:
        other = json.loads(mark.read_text())
        if other.get("fingerprint") != fingerprint:
            raise FileExistsError(f"{output} already holds the scan of {other.get('input')!r}; "
                                  "choose another --output or pass --force")
    output.mkdir(parents=True, exist_ok=True)
    tmp = mark.with_suffix(".tmp")
    tmp.write_text(json.dumps({"input": input_spec, "fingerprint": fingerprint}))
    os.replace(tmp, mark)


def available_stages(wanted: list[str]) -> tuple[list[str], dict[str, str]]:
    """Split the wanted stages into those whose code exists and those still missing (with why)."""
    ok, missing = [], {}
    pkg = session_mod.__name__.rsplit(".", 1)[0]
    for stage in wanted:
        mod = session_mod.IMPLEMENTATIONS[stage].partition(":")[0]
        try:
            importlib.import_module(f"{pkg}.{mod}")
        except ModuleNotFoundError as e:
            missing[stage] = f"not implemented yet ({e.name} is missing)"
            continue
        blocked = [r for r in REQUIRES[stage] if r in missing or (r not in ok and r in wanted)]
        if any(r in missing for r in blocked):
            missing[stage] = f"needs {', '.join(r for r in blocked if r in missing)}"
        else:
            ok.append(stage)
    return ok, missing


def write_poses(path: Path, geometry) -> None:
    lines = [json.dumps({"i": int(i), "T_board_depth": T.tolist()})
             for i, T in zip(geometry.frame_ids, geometry.T_board_depth)]
    tmp = path.with_suffix(".tmp")
    tmp.write_text("\n".join(lines) + ("\n" if lines else ""))
    os.replace(tmp, path)


def scan(input_spec: str, output: str | Path, stages: list[str] | None = None,
         settings: Settings | None = None, force: bool = False, render: bool = True,
         log=_log, source=None) -> dict:
    """Run the stages and write the asset folder; returns the report dict (also report.json)."""
    output = Path(output).resolve()
    wanted = list(stages) if stages else list(STAGES)
    bad = [s for s in wanted if s not in STAGES]
    if bad:
        raise ValueError(f"--stages: unknown stage(s) {', '.join(bad)}; stages are {', '.join(STAGES)}")
    src = source or source_for_input(input_spec)
    _guard_output(output, input_spec, _fingerprint(src.meta), force)
    settings = settings or Settings()
    settings.options.setdefault("finalize", {})["output_dir"] = str(output)
    runnable, missing = available_stages(wanted)
    for stage, why in missing.items():
        log(f"[scan] {stage}: skipped, {why}")
    sess = Session(src, settings, workdir=output / ".session")
    t0 = time.perf_counter()
    last_print = 0.0
    failed = None
    try:
        for p in sess.run(runnable):
            now = time.perf_counter()
            if now - last_print > 0.5 or p.fraction >= 1.0:
                log(f"[{p.stage}] {100 * p.fraction:5.1f}% {p.message}")
                last_print = now
    except Exception as e:  # report which stage failed, then re-raise for the exit code
        failed = f"{sess.active or '?'}: {type(e).__name__}: {e}"
        log(f"[scan] FAILED in {failed}")
        raise
    finally:
        report = build_report(sess, src, missing, failed, time.perf_counter() - t0)
        if sess.results.get("geometry") is not None:
            write_poses(output / "poses.jsonl", sess.results["geometry"])
        blender = _write_blender(sess, output, report, render, log) if failed is None else {}
        report.update(blender)
        (output / "report.json").write_text(json.dumps(report, indent=1, default=float))
    for stage, warns in sess.warnings.items():
        for w in warns:
            log(f"[{stage}] warning: {w}")
    log(f"[scan] done in {report['total_s']:.1f} s; report: {output / 'report.json'}")
    return report


def build_report(sess: Session, src, missing: dict, failed: str | None, total_s: float) -> dict:
    from ..core import report as report_mod

    return report_mod.build(sess, src, missing=missing, failed=failed, total_s=total_s)


def scan_name_for(output: Path) -> str:
    """The name the scan's Blender data carries: the output folder's, made identifier-safe."""
    name = "".join(c if c.isalnum() or c in "_-" else "_" for c in output.name).strip("_")
    return name or "AppFusionScan"


def _write_blender(sess: Session, output: Path, report: dict, render: bool, log,
                   fresh_file: bool = True) -> dict:
    """Build scene.blend (and render.png) from the finalize stage's folder, when bpy is here."""
    if sess.results.get("finalize") is None:
        return {}
    try:
        import bpy
    except ImportError:
        log("[scan] bpy is not available: scene.blend and render.png are not written")
        return {"blend": None}
    from .writers import scene as scene_writer

    t0 = time.perf_counter()
    if fresh_file:
        bpy.ops.wm.read_homefile(use_empty=True)
    if sess.results.get("environment") is None:
        log("[scan] no environment phase: the World is left as it is")
    scan_name = scan_name_for(output)
    scene_writer.write_scan(scan_name, output, set_world=sess.results.get("environment") is not None)
    blend = scene_writer.save_blend(output / "scene.blend")
    out = {"blend": str(blend), "scan_name": scan_name}
    if render:
        scene_writer.configure_cycles((512, 512), samples=32)
        out["render"] = str(scene_writer.render_still(output / "render.png"))
    out["blender_s"] = time.perf_counter() - t0
    log(f"[scan] wrote {blend}" + (" and render.png" if render else ""))
    return out


def demo(out: str | Path, frames: int | None = None, settings: Settings | None = None,
         force: bool = False, preset: str = "spot", log=_log) -> dict:
    """Simulate the built-in session (mirror ball, then the object) and scan it."""
    from ..core.simulate.session import simulate_recording

    out = Path(out).resolve()
    rec = out / f"{preset}.afrec"
    t0 = time.perf_counter()
    if force or not (rec / "frames.jsonl").is_file():
        log(f"[demo] simulating the virtual Kinect session '{preset}' -> {rec}")
        simulate_recording(preset, rec, seed=(settings.seed if settings else 0), frames=frames,
                           progress=progress_printer("simulate", log), overwrite=True)
    log(f"[demo] simulation ready in {time.perf_counter() - t0:.1f} s")
    report = scan(str(rec), out / "asset", settings=settings, force=True, log=log)
    report["output_dir"] = str(out / "asset")
    from ..core import report as report_mod

    log(report_mod.accuracy_table(report))
    return report
