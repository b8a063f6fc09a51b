"""``./appfusion import SRC --out NAME.afrec``: detect what SRC is and write a v1 recording."""
from __future__ import annotations

from pathlib import Path

from .import_7scenes import import_7scenes, is_7scenes
from .import_fakenect import import_fakenect, is_fakenect

IMPORTERS = {"fakenect": (is_fakenect, import_fakenect), "7scenes": (is_7scenes, import_7scenes)}


def detect_format(src: str | Path) -> str:
    """The name of SRC's format (a key of IMPORTERS)."""
    src = Path(src)
    if not src.is_dir():
        raise ValueError(f"{src}: not a folder (expected a fakenect recording or a 7-Scenes folder)")
    if (src / "recording.json").is_file():
        raise ValueError(f"{src}: already an AppFusion recording; nothing to import")
    for name, (test, _) in IMPORTERS.items():
        if test(src):
            return name
    raise ValueError(f"{src}: unknown source format: expected INDEX.txt (fakenect) or "
                     "camera-intrinsics.txt with frame-NNNNNN.depth.png files (7-Scenes)")


def import_source(src: str | Path, out: str | Path, overwrite: bool = False) -> Path:
    """Convert SRC to a recording at OUT; returns OUT."""
    return IMPORTERS[detect_format(src)][1](src, out, overwrite=overwrite)
