"""A disk that fills up while the batch command writes the asset folder.

Checked every time: the error names the file and says the disk is full; nothing half-written
lies under a final name (or under a temporary one); the previous run's asset folder is
byte-for-byte what it was. ``test_real_full_disk_*`` runs the batch command on a real tmpfs
that is too small (a private mount namespace, ``unshare``), filled at several points of the
run, so the C writers (OpenEXR, Blender) meet a real ENOSPC; the others inject the failure.
"""
from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from appfusion.core import exr
from appfusion.core.exr import DiskFullError, atomic_write, write_exr

HERE = Path(__file__).resolve().parent
RUN_FILES = (".incoming", ".tmp")   # what a failed run must not leave in the folder


# ---------------------------------------------------------------- atomic_write

class Quota:
    """A file-like writer that raises ENOSPC once ``left`` bytes are used up."""

    def __init__(self, path: Path, left: int):
        self.f, self.left = open(path, "wb"), left

    def write(self, b: bytes) -> None:
        if len(b) > self.left:
            self.f.write(b[: self.left])
            self.f.close()
            raise OSError(errno.ENOSPC, "No space left on device")
        self.left -= len(b)
        self.f.write(b)

    def close(self) -> None:
        self.f.close()


def test_atomic_write_keeps_the_old_file_when_the_disk_fills(tmp_path):
    target = tmp_path / "mesh.obj"
    target.write_bytes(b"old mesh\n")
    with pytest.raises(DiskFullError) as e:
        with atomic_write(target) as tmp:
            q = Quota(tmp, 1000)
            for _ in range(100):
                q.write(b"v 0 0 0\n" * 10)
    msg = str(e.value)
    assert msg.startswith(f"{target}: the disk is full") and "mesh.obj" in msg and "Free some space" in msg
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(target)
    assert target.read_bytes() == b"old mesh\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mesh.obj"]


def test_a_writer_that_misreports_a_full_disk_is_still_named_disk_full(tmp_path, monkeypatch):
    # Blender reports a failed save on a full disk as "Error: No such file or directory".
    target = tmp_path / "scene.blend"

    def blender_like(tmp):
        tmp.write_bytes(b"BLENDER" * 100)
        tmp.unlink()
        raise RuntimeError("Error: No such file or directory\n")

    monkeypatch.setattr(exr, "free_bytes", lambda folder: 300 << 10)
    with pytest.raises(DiskFullError, match="scene.blend: the disk is full, 0.3 MiB free.*No such file"):
        with atomic_write(target, ".tmp.blend") as tmp:
            blender_like(tmp)
    # With room to spare the same error is not blamed on the disk.
    monkeypatch.setattr(exr, "free_bytes", lambda folder: 10 << 30)
    with pytest.raises(RuntimeError, match="No such file"):
        with atomic_write(target, ".tmp.blend") as tmp:
            blender_like(tmp)
    assert list(tmp_path.iterdir()) == []


def test_a_writer_that_leaves_no_file_is_an_error(tmp_path):
    with pytest.raises(OSError, match="left no file"):
        with atomic_write(tmp_path / "render.png", ".tmp.png"):
            pass
    assert list(tmp_path.iterdir()) == []


def test_write_exr_on_a_failing_openexr_leaves_the_old_map(tmp_path, monkeypatch):
    import OpenEXR

    old = np.full((8, 8), 0.25, np.float32)
    write_exr(tmp_path / "roughness.exr", old)
    real = OpenEXR.File.write

    def half_then_fail(self, name):
        real(self, name)
        with open(name, "r+b") as f:
            f.truncate(os.path.getsize(name) // 2)
        raise RuntimeError(f'Failed to write pixel data to image file "{name}". No space left on device.')

    monkeypatch.setattr(OpenEXR.File, "write", half_then_fail)
    with pytest.raises(DiskFullError, match=r"roughness.exr: the disk is full.*No space left"):
        write_exr(tmp_path / "roughness.exr", np.zeros((8, 8), np.float32))
    monkeypatch.undo()
    np.testing.assert_array_equal(exr.read_exr(tmp_path / "roughness.exr"), old)
    assert [p.name for p in tmp_path.iterdir()] == ["roughness.exr"]


# ---------------------------------------------------------------- the batch command

class CannedSource:
    """A recording stand-in: only meta (for the folder's fingerprint); the geometry is canned."""

    meta = {"phases": [{"name": "geometry"}], "device": {"serial": "canned"}}
    entries: list = []


def canned_geometry(seed: int):
    """A geometry stage that returns a bumpy sphere drawn from ``seed`` (runs differ by seed)."""
    from appfusion.core.geometry.stage import GeometryResult
    from appfusion.core.session import Progress

    def run(ctx):
        rng = np.random.default_rng(seed)
        d = rng.normal(size=(2500, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        r = 0.05 * (1 + 0.05 * np.sin(7 * d[:, 0] + seed))
        yield Progress("geometry", 1.0, "canned")
        return GeometryResult(points_board=(r[:, None] * d).astype(np.float32), normals_board=d.astype(np.float32),
                              mesh_vertices_board=np.zeros((0, 3), np.float32), mesh_faces=np.zeros((0, 3), np.int32),
                              frame_ids=np.arange(3, dtype=np.int64), frame_times=np.arange(3, dtype=np.float64),
                              T_board_depth=np.tile(np.eye(4), (3, 1, 1)) + seed * 1e-3, board_found=True)
    return run


def canned_scan(out: Path, seed: int, render: bool = False, log=lambda m: None) -> dict:
    """``batch.scan`` of geometry + finalize over the canned geometry of ``seed``."""
    from appfusion.appfusion_addon import batch
    from appfusion.core import session as session_mod
    from appfusion.core.session import Settings

    real = session_mod._load_impl
    session_mod._load_impl = lambda stage: canned_geometry(seed) if stage == "geometry" else real(stage)
    try:
        return batch.scan("canned", out, stages=["geometry", "finalize"], render=render, log=log,
                          settings=Settings(n_points=2500, texture_size=256), source=CannedSource())
    finally:
        session_mod._load_impl = real


def asset_files(out: Path) -> dict[str, str]:
    """name -> sha256 of every file of the asset folder, less the session's own state."""
    return {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(out.rglob("*")) if p.is_file() and ".session" not in p.parts}


def check_failed_run(out: Path, before: dict[str, str], err: BaseException) -> str:
    """The checks after a run that failed on a full disk; returns the file the error named."""
    assert isinstance(err, DiskFullError), f"{type(err).__name__}: {err}"
    msg = str(err)
    assert "disk is full" in msg and "Free some space" in msg, msg
    named = Path(err.filename.split(" (")[0])
    assert named.parent == out or ".session" in named.parts, f"the error names {named}, not a file of {out}"
    after = asset_files(out)
    failed_report = after.pop("report.failed.json", None)
    assert after == before, "the previous asset changed: " + ", ".join(
        sorted(k for k in set(after) | set(before) if after.get(k) != before.get(k)))
    assert not [p for p in out.rglob("*") if any(t in p.name for t in RUN_FILES) and ".session" not in p.parts]
    if failed_report is not None:
        assert "disk is full" in json.loads((out / "report.failed.json").read_text())["failed"]
    return err.filename


@pytest.fixture(scope="module")
def previous_asset(tmp_path_factory):
    """An asset folder from an earlier, complete run (seed 1), and its files' hashes."""
    pytest.importorskip("bpy")
    base = tmp_path_factory.mktemp("asset")
    out = base / "scan"
    canned_scan(out, seed=1)
    files = asset_files(out)
    assert {"mesh.obj", "clusters.json", "roughness.exr", "scene.blend", "poses.jsonl", "report.json"} <= set(files)
    return base, files


def _fresh_copy(previous_asset, tmp_path) -> tuple[Path, dict]:
    base, files = previous_asset
    out = tmp_path / "scan"
    shutil.copytree(base / "scan", out, symlinks=True)
    return out, files


@pytest.mark.parametrize("nth_map", [1, 3])
def test_disk_full_during_the_maps_keeps_the_previous_asset(previous_asset, tmp_path, monkeypatch, nth_map):
    import OpenEXR

    out, before = _fresh_copy(previous_asset, tmp_path)
    real, calls = OpenEXR.File.write, {"n": 0}

    def fill_on_nth(self, name):
        calls["n"] += 1
        real(self, name)
        if calls["n"] == nth_map:
            with open(name, "r+b") as f:
                f.truncate(os.path.getsize(name) // 3)
            raise RuntimeError(f'Failed to write pixel data to image file "{name}". No space left on device.')

    monkeypatch.setattr(OpenEXR.File, "write", fill_on_nth)
    with pytest.raises(OSError) as e:
        canned_scan(out, seed=2)
    named = check_failed_run(out, before, e.value)
    assert named.endswith(".exr") and ".incoming" not in named


def test_disk_full_while_a_stage_saves_its_state(previous_asset, tmp_path, monkeypatch):
    from appfusion.core import session as session_mod

    out, before = _fresh_copy(previous_asset, tmp_path)

    def full(stem, data):
        raise OSError(errno.ENOSPC, "No space left on device")   # what np.savez raises: no file name

    monkeypatch.setattr(session_mod, "save_arrays", full)
    with pytest.raises(OSError) as e:
        canned_scan(out, seed=2)
    assert "(the saved state of geometry)" in check_failed_run(out, before, e.value)


def test_disk_full_while_saving_the_blend(previous_asset, tmp_path, monkeypatch):
    import bpy

    from appfusion.appfusion_addon.writers import scene as scene_writer

    out, before = _fresh_copy(previous_asset, tmp_path)

    def full(**kw):   # what Blender 5.0 does on a full disk: a partial file, then a wrong message
        Path(kw["filepath"]).write_bytes(b"BLENDER-v500" + b"\0" * 1000)
        raise RuntimeError("Error: No such file or directory\n")

    class Bpy:   # bpy with that save (bpy.ops' members cannot be patched in place)
        ops = type("ops", (), {"wm": type("wm", (), {"save_as_mainfile": staticmethod(full)})})

        def __getattr__(self, name):
            return getattr(bpy, name)

    monkeypatch.setattr(scene_writer, "bpy", Bpy())
    monkeypatch.setattr(exr, "free_bytes", lambda folder: 1 << 20)
    with pytest.raises(OSError) as e:
        canned_scan(out, seed=2)
    assert check_failed_run(out, before, e.value) == str(out / "scene.blend")


def test_a_complete_rerun_replaces_the_asset_and_drops_stale_files(previous_asset, tmp_path):
    out, before = _fresh_copy(previous_asset, tmp_path)
    (out / "albedo.exr").write_bytes(b"a map the new run does not make")
    (out / "report.failed.json").write_text("{}")
    (out / "notes.txt").write_text("the user's own file")
    canned_scan(out, seed=2)
    after = asset_files(out)
    assert "albedo.exr" not in after and "report.failed.json" not in after
    assert after["notes.txt"] == hashlib.sha256(b"the user's own file").hexdigest()
    assert after["mesh.obj"] != before["mesh.obj"] and after["roughness.exr"] != before["roughness.exr"]
    assert not (out / ".incoming").exists()
    report = json.loads((out / "report.json").read_text())
    assert report["ok"] and report["blend"] == str(out / "scene.blend")


# ---------------------------------------------------------------- a real full disk

REAL_CHILD = r"""
import json, os, subprocess, sys
sys.path.insert(0, sys.argv[1])
mnt = sys.argv[2]
subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64m", "tmpfs", mnt], check=True)
import test_reliability_diskfull as t
from pathlib import Path
out = Path(mnt) / "scan"
t.canned_scan(out, seed=1, render=True)
before = t.asset_files(out)
def used():
    st = os.statvfs(mnt)
    return (st.f_blocks - st.f_bfree) * st.f_frsize
base, asset = used(), sum((out / n).stat().st_size for n in before)
named = []
for frac in [float(f) for f in sys.argv[3].split(",")]:
    size_k = (base + int(frac * asset)) // 1024 + 4
    subprocess.run(["mount", "-o", f"remount,size={size_k}k", mnt], check=True)
    try:
        t.canned_scan(out, seed=2, render=True)
        named.append(None)
    except Exception as e:
        named.append(t.check_failed_run(out, before, e))
    t.shutil.rmtree(out / ".session", ignore_errors=True)   # each try starts from the same free space
subprocess.run(["mount", "-o", "remount,size=64m", mnt], check=True)
t.canned_scan(out, seed=2, render=True)
after = t.asset_files(out)
print("RESULT " + json.dumps({"named": named, "replaced": after["mesh.obj"] != before["mesh.obj"],
                              "left": sorted(p.name for p in out.iterdir() if ".tmp" in p.name or p.name == ".incoming")}))
"""


def _namespace_cmd() -> list[str] | None:
    """A command prefix that gives the child its own mount namespace, or None."""
    if shutil.which("unshare") is None or shutil.which("mount") is None:
        return None
    for cmd in (["unshare", "--mount"], ["unshare", "--user", "--map-root-user", "--mount"]):
        probe = subprocess.run(cmd + ["sh", "-c", "mount -t tmpfs -o size=1m tmpfs /mnt 2>/dev/null || "
                                      "mount -t tmpfs -o size=1m tmpfs /tmp"], capture_output=True)
        if probe.returncode == 0:
            return cmd
    return None


@pytest.mark.slow
def test_real_full_disk_at_several_points_keeps_the_previous_asset(tmp_path):
    pytest.importorskip("bpy")
    cmd = _namespace_cmd()
    if cmd is None:
        pytest.skip("no private mount namespace here (unshare/mount not permitted): the real tmpfs test cannot run")
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    # Room for this share of the new asset (plus the session's state, which comes first).
    fracs = "0.05,0.3,0.95,0.97"
    p = subprocess.run(cmd + [sys.executable, "-c", REAL_CHILD, str(HERE), str(mnt), fracs],
                       capture_output=True, text=True, timeout=600, env=dict(os.environ, OMP_NUM_THREADS="2"))
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
    assert p.returncode == 0 and lines, p.stdout[-3000:] + p.stderr[-3000:]
    res = json.loads(lines[-1][7:])
    assert all(res["named"]), f"a run on a disk too small did not fail: {res['named']}"
    assert res["replaced"] and res["left"] == []
    named = {Path(n.split(" (")[0]).name for n in res["named"]}
    assert len(named) >= 3, f"the disk filled at too few places to mean much: {res['named']}"
    print("the disk filled while writing:", ", ".join(Path(n).name for n in res["named"]))


def test_a_truncated_render_is_caught(tmp_path, monkeypatch):
    pytest.importorskip("bpy")
    import bpy

    from appfusion.appfusion_addon.writers import scene as scene_writer

    def render(write_still):   # Blender 5.0 on a full disk: a cut-off PNG, and 'FINISHED'
        Path(bpy.context.scene.render.filepath).write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 8000)
        return {"FINISHED"}

    class Bpy:
        ops = type("ops", (), {"render": type("render", (), {"render": staticmethod(render)})})

        def __getattr__(self, name):
            return getattr(bpy, name)

    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.object.camera_add()
    bpy.context.scene.camera = bpy.context.object
    (tmp_path / "render.png").write_bytes(b"the previous render")
    monkeypatch.setattr(scene_writer, "bpy", Bpy())
    monkeypatch.setattr(exr, "free_bytes", lambda folder: 100 << 10)
    with pytest.raises(DiskFullError, match="render.png: the disk is full.*incomplete"):
        scene_writer.render_still(tmp_path / "render.png")
    assert [p.name for p in tmp_path.iterdir()] == ["render.png"]
    assert (tmp_path / "render.png").read_bytes() == b"the previous render"
