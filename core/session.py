"""The staged session engine.

A scan runs through six stages in the paper's order::

    calibrate -> environment -> geometry -> reflectance -> albedo -> finalize

Each stage is a generator function ``run(ctx: StageContext) -> Generator[Progress, None, R]``
that consumes frames from ``ctx.source`` and yields ``Progress``; its return value ``R``
(a dataclass of arrays, or None when the stage has nothing to do) becomes
``session.results[stage]``. A modal operator calls :meth:`Session.step` with a time budget
per timer tick; the batch path exhausts :meth:`Session.run`. The same generator serves
both.

State that must survive a crash or a cancelled stage is saved under ``workdir``:
finished results as ``state/<stage>.npz`` + ``.json``, and a stage's own mid-stage
checkpoint (``ctx.save_checkpoint``) as ``state/<stage>.checkpoint.npz`` + ``.json``.
"""
from __future__ import annotations

import dataclasses
import importlib
import json
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Generator, Iterator

import numpy as np

from .frames import FrameSource

STAGES = ("calibrate", "environment", "geometry", "reflectance", "albedo", "finalize")

# What a stage needs finished before it may start.
REQUIRES: dict[str, tuple[str, ...]] = {
    "calibrate": (),
    "environment": (),
    "geometry": (),
    "reflectance": ("geometry",),
    "albedo": ("geometry", "reflectance"),
    "finalize": ("geometry",),
}

# Stage implementations, imported only when a stage starts (registration stays light).
IMPLEMENTATIONS: dict[str, str] = {
    "calibrate": "calib.stage:run_calibrate",
    "environment": "lighting.stage:run_environment",
    "geometry": "geometry.stage:run_geometry",
    "reflectance": "brdf.stage:run_reflectance",
    "albedo": "appearance.stage:run_albedo",
    "finalize": "bake.stage:run_finalize",
}

INTEGRATORS = ("exact", "haar", "fast")


class StageOrderError(RuntimeError):
    """A stage was started before the stages it needs, or while another runs."""


@dataclass
class Progress:
    """What a stage reports after each unit of work.

    preview: a small payload for the live view, e.g. ``{"labels": (N,) int32}`` or
    ``{"rho_d": (N, 3) float32}`` or counts; never whole frames.
    """

    stage: str
    fraction: float
    message: str
    preview: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


@dataclass
class Settings:
    """The user's session settings, validated at the boundary."""

    n_points: int = 100_000
    n_clusters: int = 3
    integrator: str = "fast"
    texture_size: int = 2048
    seed: int = 0
    # Stage-specific overrides, e.g. {"geometry": {"voxel_m": 0.002}}.
    options: dict = field(default_factory=dict)

    def validate(self) -> "Settings":
        """Check every field; errors name the parameter and its allowed values."""
        _check_int("n_points", self.n_points, 1_000, 2_000_000)
        _check_int("n_clusters", self.n_clusters, 1, 16)
        _check_int("seed", self.seed, 0, 2**31 - 1)
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"integrator={self.integrator!r}: must be one of {', '.join(INTEGRATORS)}")
        if not isinstance(self.texture_size, (int, np.integer)) or isinstance(self.texture_size, bool) \
                or int(self.texture_size) not in (256, 512, 1024, 2048, 4096):
            raise ValueError(f"texture_size={self.texture_size!r}: must be 256, 512, 1024, 2048 or 4096")
        if not isinstance(self.options, dict):
            raise ValueError(f"options={self.options!r}: must be a dict of per-stage dicts")
        return self

    def option(self, stage: str, key: str, default: Any) -> Any:
        return self.options.get(stage, {}).get(key, default)

    def flag(self, stage: str, key: str, default: bool) -> bool:
        """A true/false option; anything else (1, "yes") is an error naming it."""
        value = self.option(stage, key, default)
        if not isinstance(value, bool):
            raise ValueError(f"option {stage}.{key}={value!r}: must be true or false")
        return value


def _check_int(name: str, value: Any, lo: int, hi: int) -> None:
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool):
        raise ValueError(f"{name}={value!r}: must be a whole number between {lo} and {hi}")
    if not lo <= int(value) <= hi:
        raise ValueError(f"{name}={value}: must be between {lo} and {hi}")


# Checkpoint writes are spaced so that their CPU time (74 MB at 100k points: 0.1-0.3 s, the
# zip's CRC, copies and the write) stays under this share of the time: big states are written
# every second or few, small ones (tests, a short stage) at every call.
CHECKPOINT_SHARE = 0.1


@dataclass
class StageContext:
    """Everything a stage may read, plus where it saves a checkpoint."""

    stage: str
    source: FrameSource
    settings: Settings
    results: dict[str, Any]
    workdir: Path | None = None
    checkpoint: dict | None = None
    warnings: list[str] = field(default_factory=list)
    _writer: threading.Thread | None = field(default=None, repr=False)
    _write_error: BaseException | None = field(default=None, repr=False)
    _unwritten: dict | None = field(default=None, repr=False)    # the latest state, not on disk yet
    _next_write_t: float = field(default=-np.inf, repr=False)   # monotonic time the next write may start

    def warn(self, message: str) -> None:
        self.warnings.append(message)

    def save_checkpoint(self, data: dict) -> None:
        """Persist mid-stage state (arrays and JSON-able scalars) so the stage can resume.

        The arrays must not change after the call (pass copies of running arrays): the state
        is written to ``state/<stage>.checkpoint.npz`` in a writer thread while the frame loop
        goes on. A call while a write runs, or sooner than the spacing that keeps writes to
        CHECKPOINT_SHARE of the time, only keeps the state: the next write takes the latest,
        and so does the stage's cancel (:meth:`flush_checkpoint`). Frames come from the
        recording, so a state not written yet costs time on resuming, never a captured frame.
        A failed write raises at the next call.
        """
        self.checkpoint = data
        if self.workdir is None:
            return
        members = _npz_members(data)           # bad input raises here, in the stage
        self._raise_write_error()
        self._unwritten = members
        if (self._writer is None or not self._writer.is_alive()) and time.monotonic() >= self._next_write_t:
            self._start_write()

    def flush_checkpoint(self, keep: bool = True) -> None:
        """Wait for the write in progress (raising its error); then write the latest state if it
        is not on disk yet (``keep``: a cancelled or failed stage) or drop it (a finished one)."""
        if self._writer is not None:
            self._writer.join()
            self._writer = None
        members, self._unwritten = self._unwritten, None
        self._raise_write_error()
        if keep and members is not None:
            _write_npz(self._checkpoint_stem(), members)

    def _checkpoint_stem(self) -> Path:
        return self.workdir / "state" / f"{self.stage}.checkpoint"

    def _start_write(self) -> None:
        members, self._unwritten = self._unwritten, None
        t0 = time.monotonic()

        def write() -> None:
            cpu0 = time.thread_time()
            try:
                _write_npz(self._checkpoint_stem(), members)
            except BaseException as e:  # noqa: BLE001 - raised in the stage's thread at its next call
                self._write_error = e
            self._next_write_t = t0 + (time.thread_time() - cpu0) / CHECKPOINT_SHARE

        # Not a daemon: a process that exits during a write lets it finish.
        self._writer = threading.Thread(target=write, name=f"appfusion-checkpoint-{self.stage}")
        self._writer.start()

    def _raise_write_error(self) -> None:
        e, self._write_error = self._write_error, None
        if e is not None:
            raise e


# ---------------------------------------------------------------- persistence

def save_arrays(stem: Path, data: dict) -> None:
    """Write a dict of arrays and JSON values as one file, ``stem.npz``, atomically.

    The JSON values travel inside the npz (as ``__json__``), so arrays and scalars such
    as ``next_frame`` are replaced together: a crash leaves the old state or the new one,
    never a mix.
    """
    _write_npz(stem, _npz_members(data))


def _npz_members(data: dict) -> dict[str, np.ndarray]:
    """The members of ``data``'s npz: its arrays, and its other values as JSON in ``__json__``."""
    arrays = {k: v for k, v in data.items() if isinstance(v, np.ndarray)}
    plain = {k: v for k, v in data.items() if not isinstance(v, np.ndarray)}
    if "__json__" in arrays:
        raise ValueError("'__json__' is reserved in session state")
    return {"__json__": np.array(json.dumps(plain, default=_json_default)), **arrays}


def _write_npz(stem: Path, members: dict[str, np.ndarray]) -> None:
    stem.parent.mkdir(parents=True, exist_ok=True)
    tmp = stem.with_name(stem.name + ".tmp.npz")
    with open(tmp, "wb") as f:
        np.savez(f, **members)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, stem.with_name(stem.name + ".npz"))


def load_arrays(stem: Path) -> dict | None:
    npz = stem.with_name(stem.name + ".npz")
    if not npz.is_file():
        return None
    try:
        with np.load(npz, allow_pickle=False) as z:
            data = json.loads(str(z["__json__"]))
            data.update({k: z[k] for k in z.files if k != "__json__"})
    except (OSError, ValueError, KeyError) as e:
        raise ValueError(f"{npz}: session state is unreadable ({e}); delete it to start the stage afresh") from e
    return data


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"cannot store {type(o).__name__} in session state")


def result_to_dict(result: Any) -> dict:
    """A stage result dataclass -> flat dict, with its class recorded for reloading."""
    if not dataclasses.is_dataclass(result):
        raise TypeError(f"stage results must be dataclasses, got {type(result).__name__}")
    data = {f.name: getattr(result, f.name) for f in dataclasses.fields(result)}
    data["__class__"] = f"{type(result).__module__}:{type(result).__qualname__}"
    return data


def result_from_dict(data: dict) -> Any:
    mod_name, _, qual = data.pop("__class__").partition(":")
    # A result class of this package is looked up under whatever name the package was
    # imported as now (appfusion.core in the CLI, bl_ext.<repo>.appfusion.core in Blender).
    pkg = __name__.rsplit(".", 1)[0]
    parts = mod_name.split(".")
    if "core" in parts:
        mod_name = ".".join([pkg, *parts[parts.index("core") + 1:]])
    cls = getattr(importlib.import_module(mod_name), qual)
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in data.items() if k in names})


def _load_impl(stage: str) -> Callable[[StageContext], Generator[Progress, None, Any]]:
    mod, _, fn = IMPLEMENTATIONS[stage].partition(":")
    pkg = __name__.rsplit(".", 1)[0]
    return getattr(importlib.import_module(f"{pkg}.{mod}"), fn)


# ---------------------------------------------------------------- the session

class Session:
    """Runs stages over one frame source, step by step or to the end."""

    def __init__(self, source: FrameSource, settings: Settings | None = None,
                 workdir: str | Path | None = None,
                 implementations: dict[str, Callable] | None = None):
        self.source = source
        self.settings = (settings or Settings()).validate()
        self.workdir = Path(workdir) if workdir is not None else None
        self.results: dict[str, Any] = {}
        self.done: list[str] = []
        self.timings_s: dict[str, float] = {}
        self.warnings: dict[str, list[str]] = {}
        self.last_progress: dict[str, Progress] = {}
        self._impls = implementations or {}
        self.active: str | None = None
        self._gen: Generator | None = None
        self._ctx: StageContext | None = None
        self._t_active = 0.0

    # -- order

    def can_start(self, stage: str) -> tuple[bool, str]:
        if stage not in STAGES:
            return False, f"unknown stage {stage!r}; stages are {', '.join(STAGES)}"
        if self.active is not None:
            return False, f"stage {self.active!r} is still running; finish or cancel it first"
        missing = [s for s in REQUIRES[stage] if s not in self.done]
        if missing:
            return False, f"stage {stage!r} needs {', '.join(missing)} to finish first"
        return True, ""

    def start(self, stage: str) -> None:
        ok, why = self.can_start(stage)
        if not ok:
            raise StageOrderError(why)
        impl = self._impls.get(stage) or _load_impl(stage)
        if self._ctx is not None:     # a stage that raised may still be writing its checkpoint
            try:
                self._ctx.flush_checkpoint(keep=False)
            except Exception:  # noqa: BLE001 - that stage's failure was reported; this one starts afresh
                pass
        checkpoint = load_arrays(self.workdir / "state" / f"{stage}.checkpoint") if self.workdir else None
        self._ctx = StageContext(stage, self.source, self.settings, self.results, self.workdir, checkpoint)
        self._gen = impl(self._ctx)
        self.active = stage
        self._t_active = 0.0

    # -- stepping

    def step(self, budget_s: float) -> Progress | None:
        """Advance the active stage for about ``budget_s`` seconds.

        Returns the latest Progress (None if the stage yielded nothing). When the
        stage finishes, its result is stored and saved and ``active`` becomes None.
        A single unit of work is never interrupted, so a step can overrun the budget
        by one unit; stages keep their units short for that reason.
        """
        if self._gen is None:
            raise StageOrderError("no stage is running; call start() first")
        t0 = time.perf_counter()
        last = None
        try:
            while True:
                last = next(self._gen)
                self.last_progress[self.active] = last
                if time.perf_counter() - t0 >= budget_s:
                    break
        except StopIteration as stop:
            self._finish(stop.value)
        finally:
            self._t_active += time.perf_counter() - t0
        return last

    def _finish(self, result: Any) -> None:
        stage = self.active
        assert stage is not None and self._ctx is not None
        self._ctx.flush_checkpoint(keep=False)     # before the file goes: no write may follow
        self.results[stage] = result
        if stage not in self.done:
            self.done.append(stage)
        self.timings_s[stage] = self._t_active
        self.warnings[stage] = list(self._ctx.warnings)
        self.active, self._gen = None, None
        if self.workdir is not None:
            if result is not None:
                save_arrays(self.workdir / "state" / stage, result_to_dict(result))
            ckpt = self.workdir / "state" / f"{stage}.checkpoint"
            ckpt.with_name(ckpt.name + ".npz").unlink(missing_ok=True)
            self.save()

    def cancel(self) -> None:
        """Stop the active stage; its latest checkpoint (if it saved one) is written and stays for
        resuming."""
        gen, self.active, self._gen = self._gen, None, None
        if gen is not None:
            try:
                gen.close()
            finally:
                self._ctx.flush_checkpoint()

    def run_stage(self, stage: str) -> Iterator[Progress]:
        """Run one stage to the end, yielding its progress."""
        self.start(stage)
        while self.active is not None:
            p = self.step(0.0)
            if p is not None:
                yield p

    def run(self, stages: tuple[str, ...] | list[str] | None = None) -> Iterator[Progress]:
        """Run the given stages (default: all) in the paper's order, skipping finished ones."""
        wanted = list(stages) if stages else list(STAGES)
        bad = [s for s in wanted if s not in STAGES]
        if bad:
            raise ValueError(f"--stages: unknown stage(s) {', '.join(bad)}; stages are {', '.join(STAGES)}")
        for stage in STAGES:
            if stage in wanted and stage not in self.done:
                yield from self.run_stage(stage)

    # -- persistence

    def save(self) -> None:
        if self.workdir is None:
            return
        self.workdir.mkdir(parents=True, exist_ok=True)
        doc = {"done": self.done, "timings_s": self.timings_s, "warnings": self.warnings,
               "settings": dataclasses.asdict(self.settings)}
        tmp = self.workdir / "session.json.tmp"
        tmp.write_text(json.dumps(doc, indent=1, default=_json_default))
        os.replace(tmp, self.workdir / "session.json")

    @classmethod
    def resume(cls, source: FrameSource, workdir: str | Path,
               implementations: dict[str, Callable] | None = None) -> "Session":
        """Reopen a saved session: finished stages' results are loaded, the rest can run."""
        workdir = Path(workdir)
        doc_path = workdir / "session.json"
        if not doc_path.is_file():
            raise FileNotFoundError(f"{doc_path}: no saved session here")
        doc = json.loads(doc_path.read_text())
        s = cls(source, Settings(**doc["settings"]), workdir, implementations)
        s.timings_s = doc.get("timings_s", {})
        s.warnings = doc.get("warnings", {})
        for stage in doc["done"]:
            data = load_arrays(workdir / "state" / stage)
            s.results[stage] = result_from_dict(data) if data is not None else None
            s.done.append(stage)
        return s
