"""The entry script: its commands, Blender-style arguments, exit codes and set-up messages."""
import importlib.machinery
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ENTRY = REPO / "appfusion"


def _entry_module():
    loader = importlib.machinery.SourceFileLoader("appfusion_entry", str(ENTRY))
    spec = importlib.util.spec_from_loader("appfusion_entry", loader)
    mod = importlib.util.module_from_spec(spec)
    loader.exec_module(mod)
    return mod


def _run(*args, timeout=120):
    return subprocess.run([sys.executable, str(ENTRY), *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


def test_help_needs_no_venv():
    r = subprocess.run(["python3", str(ENTRY), "help"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0 and "./appfusion demo" in r.stdout


def test_bad_flag_names_the_parameter_and_range():
    r = _run("simulate", "--out", "/tmp/x.afrec", "--frames", "3")
    assert r.returncode == 2 and "--frames must be between 10 and 100000, got 3" in r.stderr


def test_unknown_preset_is_refused_with_the_list(tmp_path):
    r = _run("simulate", "--preset", "teapot", "--out", str(tmp_path / "t.afrec"))
    assert r.returncode == 2 and "teapot" in r.stderr and "three-materials" in r.stderr


def test_blender_style_arguments_after_double_dash(tmp_path):
    """`blender --background --python appfusion -- scan ...` passes its own args after `--`."""
    r = _run("--background", "--python", "appfusion", "--", "scan", "--input", str(tmp_path / "none.afrec"),
             "--output", str(tmp_path / "out"))
    assert r.returncode == 2 and "no such recording folder" in r.stderr


def test_unknown_stage_is_refused(tmp_path):
    r = _run("scan", "--input", "virtual", "--output", str(tmp_path / "o"), "--stages", "geometry,polish")
    assert r.returncode == 2 and "unknown stage(s) polish" in r.stderr


def test_setup_reports_a_wheel_that_fails_to_import(monkeypatch):
    entry = _entry_module()
    monkeypatch.setattr(entry, "VENV", Path(sys.prefix))
    monkeypatch.setattr(entry, "IMPORT_CHECK", {"no_such_module_af": "no-such-wheel"})
    with pytest.raises(SystemExit) as e:
        entry._check_imports()
    msg = str(e.value)
    assert msg.startswith("appfusion setup: 'no_such_module_af' (wheel no-such-wheel) fails to import")
    assert "\n" not in msg and "fix:" in msg


def test_setup_names_missing_system_packages_without_root(monkeypatch):
    entry = _entry_module()
    monkeypatch.setattr(entry.os, "geteuid", lambda: 1000)
    with pytest.raises(SystemExit) as e:
        entry._apt_install(["libusb-1.0-0"])
    assert str(e.value) == ("appfusion setup: missing system packages libusb-1.0-0; "
                            "fix: sudo apt-get install -y libusb-1.0-0")


def test_missing_library_detection(monkeypatch):
    entry = _entry_module()
    monkeypatch.setattr(entry, "SYSTEM_LIBS", {"libdefinitely-not-here.so.9": "libnothere9", "libc.so.6": "libc6"})
    assert entry._missing_libs() == ["libnothere9"]


def test_setup_is_idempotent():
    r = subprocess.run([str(ENTRY), "setup"], capture_output=True, text=True, timeout=600, cwd=REPO)
    assert r.returncode == 0, r.stderr
    again = subprocess.run([str(ENTRY), "setup"], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert again.returncode == 0 and "installing" not in again.stdout
