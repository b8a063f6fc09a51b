"""The staged session engine with small stand-in stages (known answers)."""
import threading
from dataclasses import dataclass

import numpy as np
import pytest

from appfusion.core.frames import Frame, paired_with_depth
import appfusion.core.session as session_mod
from appfusion.core.session import (Progress, Session, Settings, StageContext, StageOrderError,
                                    load_arrays)


class ListSource:
    """A FrameSource over a list of frames."""

    def __init__(self, frames, meta=None):
        self._frames = frames
        self.meta = meta or {}

    def frames(self, phase=None, streams=None, start=0):
        for f in self._frames:
            if f.i >= start and (phase is None or f.phase == phase) and (streams is None or f.stream in streams):
                yield f


@dataclass
class SumResult:
    total: np.ndarray
    count: int


def sum_stage(ctx):
    """Sums depth frames; checkpoints after each so a cancelled run resumes."""
    ck = ctx.checkpoint or {"total": np.zeros((2, 2)), "next_frame": 0, "count": 0}
    total, count = ck["total"].copy(), int(ck["count"])
    frames = list(ctx.source.frames(phase="geometry", streams=("depth",), start=int(ck["next_frame"])))
    for k, f in enumerate(frames):
        total += f.data
        count += 1
        ctx.save_checkpoint({"total": total.copy(), "next_frame": f.i + 1, "count": count})
        yield Progress("geometry", (k + 1) / len(frames), f"frame {f.i}")
    return SumResult(total, count)


def after_stage(ctx):
    yield Progress("reflectance", 1.0, "used geometry")
    return SumResult(ctx.results["geometry"].total * 2, ctx.results["geometry"].count)


def _source(n=6):
    return ListSource([Frame(i, i / 30, "geometry", "depth", np.full((2, 2), i, np.uint16)) for i in range(n)])


IMPLS = {"geometry": sum_stage, "reflectance": after_stage}


def test_run_stage_to_end_gives_known_sum():
    s = Session(_source(), implementations=IMPLS)
    progress = list(s.run_stage("geometry"))
    assert len(progress) == 6 and progress[-1].fraction == 1.0
    assert s.results["geometry"].count == 6
    assert np.all(s.results["geometry"].total == sum(range(6)))
    assert s.done == ["geometry"]


def test_order_is_enforced():
    s = Session(_source(), implementations=IMPLS)
    with pytest.raises(StageOrderError, match="needs geometry"):
        s.start("reflectance")
    s.start("geometry")
    with pytest.raises(StageOrderError, match="still running"):
        s.start("reflectance")


def test_step_respects_budget_units(tmp_path):
    s = Session(_source(), implementations=IMPLS, workdir=tmp_path)
    s.start("geometry")
    p = s.step(0.0)  # a zero budget advances exactly one unit
    assert p.message == "frame 0" and s.active == "geometry"
    while s.active:
        s.step(0.0)
    assert s.results["geometry"].count == 6


def test_cancel_then_resume_continues_from_checkpoint(tmp_path):
    s = Session(_source(), implementations=IMPLS, workdir=tmp_path)
    s.start("geometry")
    for _ in range(3):
        s.step(0.0)
    s.cancel()
    assert "geometry" not in s.done
    s2 = Session(_source(), implementations=IMPLS, workdir=tmp_path)
    list(s2.run_stage("geometry"))
    assert s2.results["geometry"].count == 6
    assert np.all(s2.results["geometry"].total == sum(range(6)))


def test_saved_session_resumes_with_results(tmp_path):
    s = Session(_source(), Settings(n_clusters=4), implementations=IMPLS, workdir=tmp_path)
    list(s.run(["geometry"]))
    s2 = Session.resume(_source(), tmp_path, implementations=IMPLS)
    assert s2.done == ["geometry"] and s2.settings.n_clusters == 4
    assert np.all(s2.results["geometry"].total == s.results["geometry"].total)
    list(s2.run(["geometry", "reflectance"]))
    assert np.all(s2.results["reflectance"].total == 2 * s.results["geometry"].total)


@pytest.mark.parametrize("field,value,match", [
    ("n_points", 10, "n_points"), ("n_clusters", 0, "n_clusters"),
    ("integrator", "magic", "integrator"), ("texture_size", 300, "texture_size")])
def test_settings_reject_bad_values_naming_the_parameter(field, value, match):
    with pytest.raises(ValueError, match=match):
        Settings(**{field: value}).validate()


def test_unknown_stage_named():
    s = Session(_source(), implementations=IMPLS)
    with pytest.raises(ValueError, match="unknown stage"):
        list(s.run(["geometry", "polish"]))


def test_paired_depth_ir_pairs_by_time():
    fr = [Frame(0, 0.0, "reflectance", "depth", None), Frame(1, 0.0, "reflectance", "ir", None),
          Frame(2, 0.1, "reflectance", "depth", None), Frame(3, 0.2, "reflectance", "depth", None),
          Frame(4, 0.2, "reflectance", "ir", None)]
    pairs = [(a.i, b.i) for a, b in paired_with_depth(iter(fr))]
    assert pairs == [(0, 1), (3, 4)]


class _BlockedWrites:
    """Checkpoint writes that wait for ``release`` (a slow disk), counting what they wrote."""

    def __init__(self, monkeypatch):
        self.release, self.started, self.written = threading.Event(), threading.Event(), []
        real = session_mod._write_npz

        def write(stem, members):
            self.started.set()
            assert self.release.wait(10)
            real(stem, members)
            self.written.append(load_arrays(stem).get("next_frame"))
        monkeypatch.setattr(session_mod, "_write_npz", write)


def test_checkpoints_are_written_behind_the_stage_latest_first(tmp_path, monkeypatch):
    slow = _BlockedWrites(monkeypatch)
    ctx = StageContext("geometry", _source(), Settings(), {}, workdir=tmp_path)
    stem = tmp_path / "state" / "geometry.checkpoint"
    ctx.save_checkpoint({"total": np.zeros(2), "next_frame": 1})
    assert slow.started.wait(10)
    for k in (2, 3, 4):                      # the first write still runs: these only keep the state
        ctx.save_checkpoint({"total": np.full(2, k), "next_frame": k})
    assert ctx.checkpoint["next_frame"] == 4 and load_arrays(stem) is None
    slow.release.set()
    ctx.flush_checkpoint()                   # a cancel: the write in flight, then the latest state
    assert slow.written == [1, 4] and load_arrays(stem)["total"].tolist() == [4, 4]


def test_a_cancel_writes_the_latest_state_and_a_finished_stage_leaves_none(tmp_path, monkeypatch):
    slow = _BlockedWrites(monkeypatch)
    slow.release.set()
    s = Session(_source(), implementations=IMPLS, workdir=tmp_path)
    s.start("geometry")
    for _ in range(3):
        s.step(0.0)
    s.cancel()
    ck = load_arrays(tmp_path / "state" / "geometry.checkpoint")
    assert (ck["next_frame"], ck["count"]) == (3, 3)
    slow.release.clear()                     # the last write is still running when the stage ends
    s.start("geometry")
    threading.Timer(0.2, slow.release.set).start()
    while s.active:
        s.step(0.0)
    assert s.results["geometry"].count == 6 and np.all(s.results["geometry"].total == sum(range(6)))
    assert not (tmp_path / "state" / "geometry.checkpoint.npz").exists()


def test_a_failed_checkpoint_write_raises_in_the_stage(tmp_path, monkeypatch):
    def full(stem, members):
        raise OSError(28, "No space left on device", str(stem))
    monkeypatch.setattr(session_mod, "_write_npz", full)
    ctx = StageContext("geometry", _source(), Settings(), {}, workdir=tmp_path)
    ctx.save_checkpoint({"next_frame": 1})
    with pytest.raises(OSError, match="No space left"):
        ctx.flush_checkpoint()
    with pytest.raises(ValueError, match="reserved"):   # bad input raises at once, in the stage
        ctx.save_checkpoint({"__json__": np.zeros(1)})
