"""Which simulator made a cached recording: a digest of the sources the virtual Kinect runs.

``evaluate``, the pipeline benchmark and the demo keep their simulated recordings between
runs, and reused one whenever its frame count was the one the simulator plans (the demo:
whenever there was one), whatever made it.
Session 14's full-session figures came from such cached recordings, which a fresh simulation
of the same code does not reproduce (three-materials seed 1: labels 0.9496 there, 0.9365
fresh). The digest is kept beside the recording (``NAME.afrec.simulator``) and compared
before the recording is reused. The meshes a preset reads from ../shared are not in it:
they are data that does not change with the code.
"""
from __future__ import annotations

import functools
import hashlib
import os
import subprocess
import sys
from pathlib import Path

CORE = Path(__file__).resolve().parents[1]
_PACKAGE = __name__.rsplit(".", 3)[0]    # the repository's package: <package>.core.simulate.fingerprint


def digest(root: Path, paths: list[Path]) -> str:
    """sha256 (hex) of the files' names relative to ``root`` and their bytes, in sorted order."""
    h = hashlib.sha256()
    for p in sorted(Path(p).resolve() for p in paths):
        h.update(str(p.relative_to(root)).encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


def simulator_sources() -> list[Path]:
    """The repository's modules (sorted paths) that importing the simulator loads, listed by a
    fresh interpreter: what the spawned render workers run, and nothing the caller has loaded."""
    code = ("import importlib, sys; importlib.import_module(sys.argv[1] + '.core.simulate.session'); "
            "print('\\n'.join(m.__file__ for m in list(sys.modules.values()) if getattr(m, '__file__', None)))")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
    out = subprocess.run([sys.executable, "-c", code, _PACKAGE], capture_output=True, text=True, env=env)
    if out.returncode != 0:
        raise RuntimeError(f"listing the simulator's modules failed: {out.stderr.strip()[-500:]}")
    files = {Path(f).resolve() for f in out.stdout.split("\n") if f.strip()}
    return sorted(f for f in files if f.is_relative_to(CORE) and f.suffix == ".py")


@functools.lru_cache(maxsize=1)
def simulator_digest() -> str:
    """:func:`digest` of :func:`simulator_sources`, once per process."""
    return digest(CORE.parent, simulator_sources())


def _mark(rec: Path) -> Path:
    return rec.parent / f"{rec.name}.simulator"


def stale_reason(rec: Path, n_recorded: int | None, n_planned: int) -> str | None:
    """Why the cached recording ``rec`` must be simulated again, or None to reuse it.
    n_recorded: its frame count (None: no recording there); n_planned: the simulator's."""
    if n_recorded is None:
        return f"{rec.name} is not recorded yet"
    if n_recorded != n_planned:
        return f"{rec.name} has {n_recorded} frames and the simulator now plans {n_planned}"
    mark = _mark(rec)
    if not mark.is_file() or mark.read_text().strip() != simulator_digest():
        return f"{rec.name} was made by another version of the simulator"
    return None


def cached_recording(rec: Path, preset: str, seed: int, frames: int | None, workers: int = 1,
                     log=None, progress=None, force: bool = False) -> Path:
    """The virtual session (preset, seed, frames) recorded at ``rec``: the cached recording
    when :func:`stale_reason` finds none and ``force`` is off, else simulated now
    (``log(reason)`` first; ``progress(done, total)`` as :func:`.session.simulate_recording`)."""
    from ..recording.reader import RecordingSource
    from .session import VirtualKinect, simulate_recording

    rec = Path(rec)
    why = f"{rec.name}: simulated again, as asked" if force else \
        stale_reason(rec, len(RecordingSource(rec)) if (rec / "frames.jsonl").is_file() else None,
                     len(VirtualKinect(preset, seed, frames)))
    if why:
        if log is not None:
            log(why)
        # A simulation cut off half way must not pass for a finished one of this simulator.
        _mark(rec).unlink(missing_ok=True)
        simulate_recording(preset, rec, seed=seed, frames=frames, progress=progress, overwrite=True,
                           workers=workers)
        _mark(rec).write_text(simulator_digest() + "\n")
    return rec
