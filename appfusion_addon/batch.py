"""The batch path: run the stages on a recording and write the asset folder.

Used by ``./appfusion scan`` / ``demo``, by ``blender --background --python appfusion -- scan``
and by the batch operator. Progress lines go to stdout.

A run writes its files into ``OUTPUT/.incoming`` and moves them over the folder's only when
every one is written, so a run that fails (a stage, a full disk) leaves the previous asset
whole; its report then goes to ``report.failed.json``.
"""
from __future__ import annotations

import errno
import hashlib
import importlib
import json
import os
import shutil
import time
from pathlib import Path

from ..core import session as session_mod
from ..core.bake.export import MAP_FILES, write_json, write_text
from ..core.exr import DiskFullError, free_bytes
from ..core.session import STAGES, REQUIRES, Session, Settings
from ..core.sources import source_for_input

SCAN_MARK = "scan.json"
INCOMING = ".incoming"
FAILED_REPORT = "report.failed.json"
# The files of an asset, by the step that writes them: a run that made a group replaces the
# whole group (an old map the new run did not make is removed with it).
ASSET_GROUPS = (
    ("mesh.obj", "clusters.json", "environment.exr", *MAP_FILES.values()),   # the finalize stage
    ("scene.blend", "render.png"),                                            # Blender
    ("poses.jsonl",),
    ("report.json",),
)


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
    write_json(mark, {"input": input_spec, "fingerprint": fingerprint})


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
    write_text(path, "\n".join(lines) + ("\n" if lines else ""))


def commit_incoming(incoming: Path, output: Path) -> list[str]:
    """Move the run's files from ``incoming`` over ``output``'s, group by group
    (ASSET_GROUPS), then remove ``incoming``. Returns the names moved."""
    moved = []
    for group in ASSET_GROUPS:
        if not any((incoming / name).is_file() for name in group):
            continue
        for name in group:
            if (incoming / name).is_file():
                os.replace(incoming / name, output / name)   # a rename: needs no space
                moved.append(name)
            else:
                (output / name).unlink(missing_ok=True)
    (output / FAILED_REPORT).unlink(missing_ok=True)
    shutil.rmtree(incoming)
    return moved


def _disk_full_message(e: BaseException, output: Path, stage: str | None) -> DiskFullError | None:
    """A full-disk failure as a DiskFullError naming the asset file (not its place in
    INCOMING), or the session's state when the error names no file; None for other errors."""
    if not (isinstance(e, DiskFullError) or getattr(e, "errno", None) in (errno.ENOSPC, errno.EDQUOT)):
        return None
    name = getattr(e, "filename", None)
    if name and Path(name).parent == output / INCOMING:
        name = str(output / Path(name).name)
    where = name or f"{output / '.session'} (the saved state of {stage or 'the session'})"
    return DiskFullError(where, getattr(e, "free_bytes", None) or free_bytes(output),
                         getattr(e, "cause", None) or f"{type(e).__name__}: {e}",
                         kept="the folder's previous asset is unchanged")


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
    incoming = output / INCOMING
    shutil.rmtree(incoming, ignore_errors=True)   # what a killed run left
    incoming.mkdir()
    settings = settings or Settings()
    settings.options.setdefault("finalize", {})["output_dir"] = str(incoming)
    runnable, missing = available_stages(wanted)
    for stage, why in missing.items():
        log(f"[scan] {stage}: skipped, {why}")
    sess = Session(src, settings, workdir=output / ".session")
    t0 = time.perf_counter()
    last_print = 0.0
    step = None   # the stage (or step) under way, for the failure message
    try:
        for p in sess.run(runnable):
            step = p.stage
            now = time.perf_counter()
            if now - last_print > 0.5 or p.fraction >= 1.0:
                log(f"[{p.stage}] {100 * p.fraction:5.1f}% {p.message}")
                last_print = now
        step = "writing the asset"
        if sess.results.get("geometry") is not None:
            write_poses(incoming / "poses.jsonl", sess.results["geometry"])
        report = build_report(sess, src, missing, None, time.perf_counter() - t0)
        blender = _write_blender(sess, incoming, report, render, log, scan_name=scan_name_for(output))
        report.update({k: str(output / Path(v).name) if k in ("blend", "render") and v else v
                       for k, v in blender.items()})   # where they will be once moved
        write_json(incoming / "report.json", report, default=float)
        commit_incoming(incoming, output)
    except Exception as e:  # report what failed, keep the previous asset, re-raise for the exit code
        stage = sess.active or step
        clear = _disk_full_message(e, output, stage)
        failed = f"{stage or '?'}: {type(e).__name__}: {clear or e}"
        log(f"[scan] FAILED in {failed}")
        shutil.rmtree(incoming, ignore_errors=True)   # frees the space; the folder keeps its asset
        try:
            write_json(output / FAILED_REPORT, build_report(sess, src, missing, failed, time.perf_counter() - t0),
                       default=float)
        except OSError as e2:
            log(f"[scan] could not write {output / FAILED_REPORT} either: {e2}")
        if clear is not None:
            raise clear from e
        raise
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
                   fresh_file: bool = True, scan_name: str | None = None) -> dict:
    """Build scene.blend (and render.png) in ``output``, the finalize stage's folder, when bpy
    is here. The scan's Blender data is named ``scan_name`` (default: for ``output``)."""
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
    scan_name = scan_name or scan_name_for(output)
    scene_writer.write_scan(scan_name, output, set_world=sess.results.get("environment") is not None)
    blend = scene_writer.save_blend(output / "scene.blend")
    out = {"blend": str(blend), "scan_name": scan_name}
    if render:
        scene_writer.configure_cycles((512, 512), samples=32)
        out["render"] = str(scene_writer.render_still(output / "render.png"))
    out["blender_s"] = time.perf_counter() - t0
    log(f"[scan] wrote {blend.name}" + (" and render.png" if render else ""))
    return out


def virtual_white_sheet(folder: Path, seed: int, force: bool = False, log=_log) -> Path:
    """The virtual Kinect's white-sheet session at ``seed`` (the same virtual device, so the
    same emitter pattern, as every preset's session at that seed), cached in ``folder``."""
    from ..core.simulate.fingerprint import cached_recording

    return cached_recording(Path(folder) / f"white-sheet-s{seed}.afrec", "white-sheet", seed, None,
                            workers=os.cpu_count() or 1, force=force,
                            log=lambda why: log(f"[calibrate] simulating the virtual white sheet ({why})"))


def demo(out: str | Path, frames: int | None = None, settings: Settings | None = None,
         force: bool = False, preset: str = "spot", log=_log) -> dict:
    """Simulate the built-in session (the white sheet, the mirror ball, then the object) and
    scan it, calibrated on the sheet unless ``settings`` name another calibration."""
    from ..core.simulate.fingerprint import cached_recording

    out = Path(out).resolve()
    seed = settings.seed if settings else 0
    settings = settings or Settings()
    t0 = time.perf_counter()
    calib = settings.options.setdefault("calibrate", {})
    if not calib.get("recording"):
        calib["recording"] = str(virtual_white_sheet(out, seed, force=force, log=log))
    # Named for the session it holds, as evaluate's cache is: another seed or length is another recording.
    rec = cached_recording(out / f"{preset}-s{seed}-{frames or 'full'}.afrec", preset, seed, frames,
                           workers=os.cpu_count() or 1, progress=progress_printer("simulate", log), force=force,
                           log=lambda why: log(f"[demo] simulating the virtual Kinect session '{preset}' ({why})"))
    log(f"[demo] simulation ready in {time.perf_counter() - t0:.1f} s")
    report = scan(str(rec), out / "asset", settings=settings, force=True, log=log)
    report["output_dir"] = str(out / "asset")
    from ..core import report as report_mod

    log(report_mod.accuracy_table(report))
    return report
