"""Holds the live Session of each scene and advances it: the per-tick logic.

Modal operators call :func:`tick` from their timer events; tests call it directly, since
timers never fire in background mode. Sessions are Python objects kept here by scene
name (never in ID properties); their durable state is saved in the session folder.

Interactively every stage runs in a :class:`StageWorker` thread, one unit at a time
(``Session.step(0)``): a unit is never cut, and one can take far longer than a tick (a
cluster refresh, a checkpoint, a jit kernel's first call, a mesh extraction). A tick then
only drains the worker's reports, merged into one, and copies the point colours the worker
(and the coverage tracker) already made into Blender with ``foreach_set``: about a
millisecond of main-thread work at 100k points, and few places to wait for the GIL. The batch path
(:func:`run_to_end`, ``threaded=False``) steps the stage in the calling thread instead,
while the frame feed has a frame buffered and the budget lasts, so it never waits for
the sensor. Only the main thread touches bpy either way.
"""
from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.session import STAGES, Progress, Session, Settings, StageOrderError
from ..core.sources import open_source, start_live_phase
from .colors import COVERAGE_ATTR, cluster_palette, point_buffers
from .playback import FeedSource, StreamCancelled
from .preview import PreviewState

WORKER_STAGES = frozenset(STAGES)   # every stage's units can overrun a tick (see the docstring)
COVERAGE_STAGES = frozenset({"reflectance", "albedo"})
PREVIEW_SHARE = 0.25     # of the tick budget kept back for the preview when one is due
MAX_WARNINGS = 8
CANCEL_JOIN_S = 10.0     # a cancel waits this long for the worker's current unit to end


class ScanFailed(RuntimeError):
    """A stage stopped on an error (the device unplugged, bad data); the message says which."""


@dataclass
class LiveScan:
    session: Session
    feed: FeedSource | None = None
    stage: str = ""                                   # the stage started last
    started_at: float = field(default_factory=time.perf_counter)
    tick_times_s: list[float] = field(default_factory=list)
    preview: PreviewState = field(default_factory=PreviewState)
    pending: dict = field(default_factory=dict)      # preview payload not shown yet (merged)
    buffers: dict = field(default_factory=dict)      # point colours not shown yet: attribute -> flat RGBA
    coverage: object | None = None                   # CoverageTracker while a stage has one
    coverage_shown: int = -1                         # its version last shown
    stage_coverage: bool = False                     # the stage sends its own "coverage" (the tracker yields)
    changed: bool = False                            # a tick changed what the panel or viewport shows
    worker: "StageWorker | None" = None
    error: str = ""
    paint: object | None = None                      # painting.PaintMap while painting


class StageWorker(threading.Thread):
    """Runs the active stage's generator to the end off the main thread, one unit at a time.

    Each Progress goes into ``reports`` as ``(progress, buffers)``: the point colours its
    payload implies for ``n_points`` points (colors.point_buffers; ``k`` clusters until a
    payload names its alphas). A cancel takes effect between units, or at once while the
    stage waits for a frame (the feed's StreamCancelled)."""

    def __init__(self, session: Session, n_points: int = 0, k: int = 0):
        super().__init__(daemon=True, name=f"appfusion-{session.active}")
        self.session = session
        self.n_points, self.k = n_points, k
        self.reports: queue.SimpleQueue = queue.SimpleQueue()
        self.cancel_evt = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            while self.session.active is not None:
                if self.cancel_evt.is_set():
                    self.session.cancel()
                    return
                p = self.session.step(0.0)
                if p is not None:
                    self.reports.put((p, self._buffers(p.preview or {})))
        except StreamCancelled:
            self.session.cancel()
        except BaseException as e:  # noqa: BLE001 - the main thread reports it
            self.error = e
            self.session.cancel()

    def _buffers(self, preview: dict) -> dict:
        if "alpha" in preview:
            self.k = len(preview["alpha"])
        return point_buffers(preview, self.n_points, self.k) if self.n_points else {}


_LIVE: dict[str, LiveScan] = {}


def settings_from_props(props) -> Settings:
    """Session Settings from the scene's AppFusionSettings, validated."""
    cal = props.ir_calibration_path
    options = {"calibrate": {"recording": str(Path(cal).expanduser())}} if cal else {}
    return Settings(n_points=props.n_points, n_clusters=props.n_clusters, integrator=props.integrator,
                    texture_size=int(props.texture_size), seed=props.seed, options=options).validate()


def session_dir(props, data_folder: str | None) -> Path:
    """The session folder: the one this scene already uses, else under the output or data folder."""
    if props.session_dir:
        return Path(props.session_dir)
    base = Path(props.output_dir or data_folder or Path.cwd() / "appfusion-data").expanduser()
    return base.resolve() / f"{props.scan_name or 'scan'}.session"


def _next_capture(workdir: Path) -> Path:
    """A fresh recording folder for the live device (one per connection)."""
    rec = workdir / "recordings"
    n = 1 + max([int(p.stem.rsplit("-", 1)[-1]) for p in rec.glob("capture-*.afrec")
                 if p.stem.rsplit("-", 1)[-1].isdigit()] or [0])
    return rec / f"capture-{n:03d}.afrec"


def open_feed(props, workdir: Path, device_index: int = 0) -> FeedSource:
    """The scene's source behind a reader thread: the virtual Kinect live, a recording at its
    recorded rate (``playback_rate``), or the device (recording into the session folder)."""
    kind = props.source.lower()
    if kind == "device":
        path = _next_capture(workdir)
        path.parent.mkdir(parents=True, exist_ok=True)
        feed = FeedSource(open_source("device", path=path, device_index=device_index), rate=None)
        props.recording_path = str(path)
        dev = feed.inner.device
        props.device_model, props.device_serial = dev.model.name, dev.serial
        return feed
    src = open_source(kind, path=props.recording_path or None, preset=props.preset, seed=props.seed,
                      frames=props.frames or None)
    return FeedSource(src, rate=props.playback_rate or None)


def get_or_open(scene, data_folder: str | None = None, device_index: int = 0) -> LiveScan:
    """The scene's live scan, opened (or resumed from its session folder) on first use."""
    live = _LIVE.get(scene.name)
    if live is not None:
        if live.feed is not None and live.feed.is_device and getattr(live.feed.inner.device, "error", None):
            # unplugged earlier: reconnect into a new capture, keeping the session's results
            live.feed = live.session.source = open_feed(scene.appfusion, live.session.workdir, device_index)
        return live
    props = scene.appfusion
    workdir = session_dir(props, data_folder)
    feed = open_feed(props, workdir, device_index)
    if (workdir / "session.json").is_file():
        session = Session.resume(feed, workdir)
    else:
        session = Session(feed, settings_from_props(props), workdir)
        session.save()
    props.session_dir = str(workdir)
    _sync_rows(props, session)
    live = _LIVE[scene.name] = LiveScan(session, feed)
    return live


def attach(scene, session: Session) -> LiveScan:
    """Use an already-built Session for this scene (scripts and tests)."""
    close(scene)
    feed = session.source if isinstance(session.source, FeedSource) else None
    live = _LIVE[scene.name] = LiveScan(session, feed)
    if session.workdir is not None:
        scene.appfusion.session_dir = str(session.workdir)
    _sync_rows(scene.appfusion, session)
    return live


def live_scan(scene) -> LiveScan | None:
    return _LIVE.get(scene.name)


def _stop(live: LiveScan, join_s: float) -> bool:
    """Stop the running stage, keeping its checkpoint; False if its worker is still inside a
    unit after ``join_s`` (it closes the stage itself when that unit ends)."""
    w = live.worker
    if w is not None:
        w.cancel_evt.set()
        if live.feed is not None:
            live.feed.end_stream()          # a worker waiting for a frame stops at once
        w.join(join_s)
        if w.is_alive():
            return False
        live.worker = None
    live.session.cancel()
    if live.feed is not None:
        live.feed.end_stream()
    return True


def close(scene) -> None:
    live = _LIVE.pop(scene.name, None)
    if live is not None:
        _stop(live, 5.0)
        if live.feed is not None:
            live.feed.close()


def close_all() -> None:
    for name in list(_LIVE):
        live = _LIVE.pop(name)
        _stop(live, 5.0)
        if live.feed is not None:
            live.feed.close()


def _sync_rows(props, session: Session) -> None:
    for s in STAGES:
        row = props.stage(s)
        if s in session.done:
            row.state = "DONE" if session.results.get(s) is not None else "SKIPPED"
            row.fraction = 1.0
        elif row.state in {"DONE", "SKIPPED", "RUNNING"}:
            row.state, row.fraction = "PENDING", 0.0


def running_scene() -> str | None:
    """The scene whose scan runs now (one at a time: the sensor and the two cores are shared)."""
    return next((name for name, lv in _LIVE.items() if lv.session.active is not None), None)


def start_stage(scene, stage: str, threaded: bool | None = None, **open_kw) -> LiveScan:
    """Start ``stage`` on the scene's session; raises StageOrderError with the reason if refused.

    threaded: run it in a StageWorker (the default for interactive use, ``WORKER_STAGES``)
    or step it in the ticks' own thread (False: the batch path)."""
    other = running_scene()
    if other is not None and other != scene.name:
        raise StageOrderError(f"a scan is already running in scene {other!r}; finish or cancel it first")
    live = get_or_open(scene, **open_kw)
    if live.worker is not None and live.session.active is None:
        live.worker.join(CANCEL_JOIN_S)   # its stage has ended: the thread goes before the next starts
    live.session.start(stage)
    props = scene.appfusion
    live.stage = stage
    live.error = ""
    live.pending, live.buffers = {}, {}
    live.coverage, live.coverage_shown, live.stage_coverage = None, -1, False
    if live.feed is not None:
        start_live_phase(live.feed.inner, stage)
        live.feed.start_phase(stage)
        live.feed.observer = live.coverage = _coverage_for(live, stage)
    row = props.stage(stage)
    row.state, row.fraction, row.message = "RUNNING", 0.0, "starting"
    props.active_stage = stage
    props.frames_dropped = 0
    for i in reversed(range(len(props.warnings))):
        if props.warnings[i].stage == stage:
            props.warnings.remove(i)
    threaded = stage in WORKER_STAGES if threaded is None else threaded
    if threaded:
        pts = _points(live.session)
        live.worker = StageWorker(live.session, len(pts) if pts is not None else 0, len(props.clusters))
        live.worker.start()
    return live


def _coverage_for(live: LiveScan, stage: str):
    geo = live.session.results.get("geometry")
    if stage not in COVERAGE_STAGES or geo is None or not len(getattr(geo, "frame_ids", ())):
        return None
    from .coverage import CoverageTracker

    try:
        return CoverageTracker(geo.points_board, geo.normals_board, geo.frame_ids, geo.T_board_depth,
                               live.session.source.meta)
    except KeyError:
        return None       # a source without depth intrinsics: the stage's own coverage only


def add_warning(props, stage: str, text: str) -> None:
    text = text[:200]
    if any(w.text == text for w in props.warnings):
        return
    while len(props.warnings) >= MAX_WARNINGS:
        props.warnings.remove(0)
    w = props.warnings.add()
    w.stage, w.text = stage, text
    props.warning = text


def set_clusters(props, alpha, counts, rho_s=None, rho_s_sigma=None) -> None:
    """Cluster rows of the panel: swatch, alpha, rho_s and its standard error (K, 3) when
    known, point count."""
    alpha = [float(a) for a in alpha]
    counts = list(counts) + [0] * (len(alpha) - len(counts))
    palette = cluster_palette(len(alpha))
    while len(props.clusters) > len(alpha):
        props.clusters.remove(len(props.clusters) - 1)
    while len(props.clusters) < len(alpha):
        props.clusters.add()
    for k, c in enumerate(props.clusters):
        c.alpha = alpha[k] if np.isfinite(alpha[k]) else 0.0
        c.count, c.color = int(counts[k]), palette[k].tolist()
        if rho_s is not None and k < len(rho_s):
            c.rho_s = [float(x) for x in rho_s[k]]
    if rho_s is not None and rho_s_sigma is not None and len(rho_s_sigma) == len(rho_s) == len(props.clusters):
        set_rho_s_sigma(props, rho_s, rho_s_sigma)


def set_rho_s_sigma(props, rho_s, rho_s_sigma) -> None:
    """Each cluster row's rho_s standard error (K, 3) and whether core calls it uncertain."""
    from ..core.appearance.stage import uncertain_clusters

    flagged = uncertain_clusters(rho_s, rho_s_sigma)
    for c, sig, bad in zip(props.clusters, np.asarray(rho_s_sigma), flagged):
        c.rho_s_sigma, c.rho_s_uncertain = float(sig.max()), bool(bad)


def apply_progress(props, p: Progress) -> None:
    """Progress figures into the scene's properties (what the panel draws)."""
    row = props.stage(p.stage)
    row.fraction = max(0.0, min(1.0, float(p.fraction)))
    row.message = p.message[:200]
    for w in p.warnings:
        add_warning(props, p.stage, w)
    pv = p.preview or {}
    if "fps" in pv:
        props.fps = float(pv["fps"])
    if "samples" in pv:
        props.samples = int(pv["samples"])
    if "alpha" in pv:
        counts = pv.get("cluster_counts")
        if counts is None and "labels" in pv:
            counts = np.bincount(np.asarray(pv["labels"], np.int64), minlength=len(pv["alpha"]))
        set_clusters(props, pv["alpha"], counts if counts is not None else [], pv.get("rho_s"))
    elif "rho_s" in pv:
        for c, rs in zip(props.clusters, pv["rho_s"]):
            c.rho_s = [float(x) for x in rs]


def _points(session: Session):
    geo = session.results.get("geometry")
    return getattr(geo, "points_board", None)


def _show(scene, live: LiveScan, force: bool = False) -> bool:
    """Refresh the viewport from the merged payload and colours (throttled), and the panel's
    live figures; True if the viewport refreshed. The tracker's coverage is taken only when a
    refresh is due and it has changed."""
    props = scene.appfusion
    due = force or live.preview.due()
    tr = live.coverage
    if due and tr is not None and not live.stage_coverage and tr.version != live.coverage_shown:
        live.coverage_shown = tr.version
        if tr.buffer is not None:
            live.buffers[COVERAGE_ATTR] = tr.buffer
        if "samples" not in live.pending:
            props.samples = tr.total
    shown = due and live.preview.update(scene, props.scan_name, _points(live.session), live.pending,
                                        live.buffers, force=force)
    if shown:
        live.buffers = {}
        for key in ("labels", "rho_d", "colors", "colour", "coverage", "highlight", "surface_vertices"):
            live.pending.pop(key, None)
    if live.feed is not None:
        props.frames_dropped = live.feed.stats.dropped
        if not live.pending.get("fps"):
            props.fps = live.feed.stats.fps()
    props.preview_hz = live.preview.rate_hz()
    return shown


def tick(scene, budget_s: float = 0.02) -> bool:
    """Advance the running stage for about ``budget_s`` of main-thread time.

    Returns True while the stage still runs. Progress lands in ``scene.appfusion``; an
    error ends the stage (state FAILED, the message in ``live.error`` and the warnings),
    keeping its checkpoint for a resume.
    """
    live = _LIVE.get(scene.name)
    if live is None or live.session.active is None and live.worker is None:
        return False
    t0 = time.perf_counter()
    stage = live.stage
    last = None
    try:
        if live.worker is not None:
            last = _drain_worker(scene, live)
        else:
            deadline = t0 + budget_s * (1.0 - PREVIEW_SHARE if live.preview.due() else 1.0)
            while live.session.active is not None:
                if live.feed is not None and not live.feed.ready():
                    break
                p = live.session.step(0.0)
                if p is not None:
                    last = p
                    _merge(scene, live, p)
                if time.perf_counter() >= deadline:
                    break
    except Exception as e:  # noqa: BLE001 - any stage error ends the stage, with its reason
        live.session.cancel()
        _failed(scene, live, stage, e)
        live.changed = True
        live.tick_times_s.append(time.perf_counter() - t0)
        return False
    running = live.session.active is not None or live.worker is not None
    shown = (last is not None or live.coverage is not None) and _show(scene, live, force=not running)
    live.changed = live.changed or last is not None or shown or not running
    if not running:
        _finished(scene, live, stage)
    live.tick_times_s.append(time.perf_counter() - t0)
    return running


def _merge(scene, live: LiveScan, p: Progress, buffers: dict | None = None) -> None:
    """Apply ``p`` to the panel and queue its payload for the next refresh. ``buffers``: its point
    colours as the worker made them; None (the stage stepped here) makes them here."""
    props = scene.appfusion
    apply_progress(props, p)
    if not p.preview:
        return
    live.pending.update(p.preview)
    live.stage_coverage = live.stage_coverage or "coverage" in p.preview
    if live.stage_coverage and live.coverage is not None:
        live.coverage.stopped = True     # its registrations (8 ms each at 100k points) would go unseen
    if buffers is None:
        pts = _points(live.session)
        buffers = point_buffers(p.preview, len(pts), len(props.clusters)) if pts is not None else {}
    live.buffers.update(buffers)


def _drain_worker(scene, live: LiveScan):
    """Apply what the worker reported since the last tick, merged into one Progress (the last
    fraction and message, every warning, the payloads and colours merged in order); re-raise
    its error."""
    w = live.worker
    alive = w.is_alive()        # before draining: a report put just before it ended is not lost
    reports = []
    while True:
        try:
            reports.append(w.reports.get_nowait())
        except queue.Empty:
            break
    last = None
    if reports:
        last, buffers = _coalesce(reports)
        _merge(scene, live, last, buffers)
    if not alive:
        live.worker = None
        if w.error is not None:
            raise w.error
    return last


def _coalesce(reports: list[tuple[Progress, dict]]) -> tuple[Progress, dict]:
    """One (Progress, buffers) standing for the worker's ``reports`` (in order, at least one)."""
    if len(reports) == 1:
        return reports[0]
    preview: dict = {}
    buffers: dict = {}
    warnings: list[str] = []
    for p, b in reports:
        preview.update(p.preview or {})
        buffers.update(b)
        warnings += [w for w in p.warnings if w not in warnings]
    last = reports[-1][0]
    return Progress(last.stage, last.fraction, last.message, preview, warnings), buffers


def _failed(scene, live: LiveScan, stage: str, e: Exception) -> None:
    props = scene.appfusion
    if live.feed is not None:
        live.feed.end_stream()
    live.worker = None
    live.error = f"{stage}: {type(e).__name__}: {e}"
    row = props.stage(stage)
    row.state, row.message = "FAILED", str(e)[:200]
    add_warning(props, stage, live.error + " (what was recorded and checkpointed is kept; start the stage again to resume)")
    props.active_stage = ""


def _finished(scene, live: LiveScan, stage: str) -> None:
    props = scene.appfusion
    session = live.session
    if stage not in session.done:       # cancelled from the worker
        props.stage(stage).state = "CANCELLED"
        props.active_stage = ""
        return
    row = props.stage(stage)
    result = session.results.get(stage)
    row.state = "DONE" if result is not None else "SKIPPED"
    row.fraction = 1.0
    for w in session.warnings.get(stage) or []:
        add_warning(props, stage, w)
    if live.feed is not None:
        dropped = live.feed.stats.dropped
        props.frames_dropped = dropped
        if dropped:
            add_warning(props, stage, f"{dropped} frames were dropped: the stage could not keep up with the "
                                      "sensor (fewer samples; slow the playback or move the sensor slower)")
        live.feed.end_stream()
    if result is not None:
        from . import results as results_mod

        results_mod.apply(scene, live, stage, result)
    props.active_stage = ""


def cancel(scene) -> None:
    """Stop the running stage; what it recorded and checkpointed stays for resuming."""
    live = _LIVE.get(scene.name)
    if live is None or (live.session.active is None and live.worker is None):
        return
    stage = live.stage
    _stop(live, CANCEL_JOIN_S)
    row = scene.appfusion.stage(stage)
    row.state = "CANCELLED"
    row.message = (row.message + " (cancelled; resumable)")[:200]
    scene.appfusion.active_stage = ""


def finish_capture(scene) -> None:
    """End the live stream of the running stage: it fuses what arrived, then finishes normally."""
    live = _LIVE.get(scene.name)
    if live is not None and live.feed is not None:
        live.feed.finish()


def take_redraw(scene) -> bool:
    """True once after ticks changed what the panel or the viewport shows: the operator redraws
    then, not on every timer event."""
    live = _LIVE.get(scene.name)
    if live is None or not live.changed:
        return False
    live.changed = False
    return True


def last_error(scene) -> str:
    live = _LIVE.get(scene.name)
    return live.error if live is not None else ""


def run_to_end(scene, stages: list[str] | None = None, **open_kw) -> Session:
    """The batch path: run the given stages (default all) to the end, synchronously and unpaced.

    Raises StageOrderError for a stage out of order and ScanFailed when a stage errs."""
    live = get_or_open(scene, **open_kw)
    rate = live.feed.rate if live.feed is not None else None
    if live.feed is not None:
        live.feed.rate = None
    try:
        for stage in [s for s in STAGES if (not stages or s in stages) and s not in live.session.done]:
            start_stage(scene, stage, threaded=False, **open_kw)
            while tick(scene, budget_s=1.0):
                pass
            if live.error:
                raise ScanFailed(live.error)
    finally:
        if live.feed is not None:
            live.feed.rate = rate
    return live.session


# ---------------------------------------------------------------- panel controls

def show_view(scene) -> None:
    """Switch the preview between appearance and coverage (the panel's View)."""
    import bpy

    live = _LIVE.get(scene.name)
    view = scene.appfusion.preview_view
    if live is not None:
        live.preview.view = view
    obj = bpy.data.objects.get(f"{scene.appfusion.scan_name}_preview")
    if obj is not None:
        from .preview import show_attribute

        show_attribute(obj, view)


def _motor(scene):
    live = _LIVE.get(scene.name)
    if live is None or live.feed is None or not live.feed.is_device:
        return None
    return live.feed.inner.device.motor


def apply_tilt(scene) -> None:
    motor = _motor(scene)
    if motor is not None:
        motor.set_tilt(float(scene.appfusion.tilt_deg))


def apply_led(scene) -> None:
    motor = _motor(scene)
    if motor is not None:
        from ..core.kinect.motor import Led

        motor.set_led(Led[scene.appfusion.led])
