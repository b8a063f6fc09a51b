"""Holds the live Session of each scene and advances it: the per-tick logic.

Modal operators call :func:`tick` from their timer events; tests call it directly, since
timers never fire in background mode. Sessions are Python objects kept here by scene
name (never in ID properties); their durable state is saved in the session folder.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from ..core.session import STAGES, Progress, Session, Settings, StageOrderError
from ..core.sources import open_source
from .preview import PreviewState, cluster_palette


@dataclass
class LiveScan:
    session: Session
    started_at: float = field(default_factory=time.perf_counter)
    frames_seen: int = 0
    tick_times_s: list[float] = field(default_factory=list)
    preview: PreviewState = field(default_factory=PreviewState)


_LIVE: dict[str, LiveScan] = {}


def settings_from_props(props) -> Settings:
    """Session Settings from the scene's AppFusionSettings, validated."""
    return Settings(n_points=props.n_points, n_clusters=props.n_clusters, integrator=props.integrator,
                    texture_size=int(props.texture_size), seed=props.seed).validate()


def session_dir(props, data_folder: str | None) -> Path:
    """The session folder: under the data folder (or the output folder), never elsewhere."""
    base = Path(props.output_dir or data_folder or Path.cwd() / "appfusion-data").expanduser()
    return base.resolve() / f"{props.scan_name or 'scan'}.session"


def get_or_open(scene, data_folder: str | None = None, device_index: int = 0) -> LiveScan:
    """The scene's live scan, opened (or resumed from its session folder) on first use."""
    live = _LIVE.get(scene.name)
    if live is not None:
        return live
    props = scene.appfusion
    kind = props.source.lower()
    src = open_source(kind, path=props.recording_path or None, preset=props.preset, seed=props.seed,
                      frames=props.frames or None, device_index=device_index)
    workdir = session_dir(props, data_folder)
    if (workdir / "session.json").is_file():
        session = Session.resume(src, workdir)
    else:
        session = Session(src, settings_from_props(props), workdir)
    props.session_dir = str(workdir)
    for s in session.done:
        props.stage(s).state = "DONE"
        props.stage(s).fraction = 1.0
    live = _LIVE[scene.name] = LiveScan(session)
    return live


def attach(scene, session: Session) -> LiveScan:
    """Use an already-built Session for this scene (scripts and tests)."""
    close(scene)
    live = _LIVE[scene.name] = LiveScan(session)
    return live


def close(scene) -> None:
    live = _LIVE.pop(scene.name, None)
    if live is not None:
        live.session.cancel()


def start_stage(scene, stage: str, **open_kw) -> LiveScan:
    """Start ``stage`` on the scene's session; raises StageOrderError with the reason if refused."""
    live = get_or_open(scene, **open_kw)
    live.session.start(stage)
    row = scene.appfusion.stage(stage)
    row.state, row.fraction, row.message = "RUNNING", 0.0, "starting"
    scene.appfusion.active_stage = stage
    return live


def apply_progress(props, p: Progress) -> None:
    """Progress figures into the scene's properties (what the panel draws)."""
    row = props.stage(p.stage)
    row.fraction = max(0.0, min(1.0, float(p.fraction)))
    row.message = p.message[:200]
    if p.warnings:
        props.warning = p.warnings[-1][:200]
    pv = p.preview or {}
    if "fps" in pv:
        props.fps = float(pv["fps"])
    if "samples" in pv:
        props.samples = int(pv["samples"])
    if "alpha" in pv:
        alpha = list(pv["alpha"])
        counts = list(pv.get("cluster_counts", [0] * len(alpha)))
        palette = cluster_palette(len(alpha))
        while len(props.clusters) > len(alpha):
            props.clusters.remove(len(props.clusters) - 1)
        while len(props.clusters) < len(alpha):
            props.clusters.add()
        for k, c in enumerate(props.clusters):
            c.alpha, c.count, c.color = float(alpha[k]), int(counts[k]), palette[k].tolist()
    if "rho_s" in pv:
        for c, rs in zip(props.clusters, pv["rho_s"]):
            c.rho_s = [float(x) for x in rs]


def _points(session: Session):
    geo = session.results.get("geometry")
    return getattr(geo, "points_board", None)


def tick(scene, budget_s: float = 0.02) -> bool:
    """Advance the running stage for about ``budget_s`` of main-thread time.

    Returns True while the stage still runs. Progress lands in ``scene.appfusion``.
    """
    live = _LIVE.get(scene.name)
    if live is None or live.session.active is None:
        return False
    props = scene.appfusion
    stage = live.session.active
    t0 = time.perf_counter()
    p = live.session.step(budget_s)
    live.tick_times_s.append(time.perf_counter() - t0)
    if p is not None:
        apply_progress(props, p)
        live.preview.update(scene, props.scan_name, _points(live.session), p.preview or {},
                            force=live.session.active is None)
    if live.session.active is None:
        row = props.stage(stage)
        row.state = "DONE" if live.session.results.get(stage) is not None else "SKIPPED"
        row.fraction = 1.0
        warns = live.session.warnings.get(stage) or []
        if warns:
            props.warning = warns[-1][:200]
        props.active_stage = ""
        return False
    return True


def cancel(scene) -> None:
    """Stop the running stage; what it recorded and checkpointed stays for resuming."""
    live = _LIVE.get(scene.name)
    if live is None or live.session.active is None:
        return
    stage = live.session.active
    live.session.cancel()
    scene.appfusion.stage(stage).state = "CANCELLED"
    scene.appfusion.active_stage = ""


def run_to_end(scene, stages: list[str] | None = None, **open_kw) -> Session:
    """The batch path: run the given stages (default all) to the end, synchronously."""
    live = get_or_open(scene, **open_kw)
    for stage in [s for s in STAGES if (not stages or s in stages) and s not in live.session.done]:
        try:
            start_stage(scene, stage, **open_kw)
        except StageOrderError:
            raise
        while tick(scene, budget_s=1.0):
            pass
    return live.session
