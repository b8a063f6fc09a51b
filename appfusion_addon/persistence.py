"""A scan saved with the .blend: small state in the scene's properties, bulk in the session folder.

The scene keeps ``session_dir``, the source and its ``recording_path`` (for a device, the
capture it recorded), the stage rows and the cluster rows; the session folder keeps the
stage results and checkpoints (``core.session``). After a file loads, the live sessions of
the previous file are closed and each scene's stage rows are brought in line with its
session folder: finished stages read DONE, a stage with a checkpoint reads CANCELLED
(resumable). The session itself reopens on the next stage start (``runner.get_or_open``).
"""
from __future__ import annotations

import json
from pathlib import Path

import bpy
from bpy.app.handlers import persistent

from ..core.session import STAGES


def sync_scene(scene) -> None:
    """Stage rows of ``scene`` from its session folder (nothing when it has none)."""
    props = scene.appfusion
    if not props.session_dir:
        return
    workdir = Path(props.session_dir)
    doc_path = workdir / "session.json"
    if not doc_path.is_file():
        props.warning = f"the session folder {workdir} is missing: stages start afresh"
        return
    done = json.loads(doc_path.read_text()).get("done", [])
    for s in STAGES:
        row = props.stage(s)
        if s in done:
            has = (workdir / "state" / f"{s}.npz").is_file()
            row.state, row.fraction = ("DONE" if has else "SKIPPED"), 1.0
        elif (workdir / "state" / f"{s}.checkpoint.npz").is_file():
            row.state = "CANCELLED"
            row.message = "checkpoint saved: start the stage to resume"
        elif row.state == "RUNNING":
            row.state, row.fraction = "PENDING", 0.0
    props.active_stage = ""


@persistent
def on_load_post(*_args) -> None:
    from . import runner

    runner.close_all()
    for scene in bpy.data.scenes:
        if hasattr(scene, "appfusion"):
            sync_scene(scene)


def attach() -> None:
    if on_load_post not in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.append(on_load_post)


def detach() -> None:
    if on_load_post in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.remove(on_load_post)
