"""Build the extension zips with Blender's own extension CLI, one per platform.

Each zip bundles the dependency wheels for its platform, resolved against the pins in
requirements.lock, minus what Blender already ships (numpy above all: a bundled copy
would shadow Blender's for every add-on) and what no import needs. The CLI ships inside the bpy wheel as a
standard-library script, so this runs with plain Python and no ``blender`` binary.
"""
from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LOCK = REPO / "requirements.lock"
EXTENSION_PATHS = ("__init__.py", "blender_manifest.toml", "appfusion_addon", "operators", "panels", "core")

# pip platform tags per Blender platform (pip matches tags exactly, so list each one).
PLATFORM_TAGS = {
    "linux-x64": [f"manylinux_2_{n}_x86_64" for n in (17, 24, 27, 28, 31, 34, 35)] + ["manylinux2014_x86_64"],
    "windows-x64": ["win_amd64"],
    "macos-arm64": [f"macosx_{v}_0_arm64" for v in (11, 12, 13, 14)],
    "macos-x64": [f"macosx_{v}_x86_64" for v in ("10_15", "11_0", "12_0", "13_0")],
}
PLATFORMS = tuple(PLATFORM_TAGS)
# open3d publishes its CPU-only build as a separate project on Linux only; elsewhere the
# main project has no CUDA anyway.
OPEN3D_PROJECT = {"linux-x64": "open3d-cpu"}
RUNTIME = ("open3d-cpu", "jax", "jaxlib", "opencv-contrib-python-headless", "OpenEXR", "xatlas", "pyusb")
# What ``import open3d, jax, cv2, OpenEXR, xatlas, usb`` actually loads (measured by
# tracing sys.modules; the install test re-checks it). open3d's declared dependencies
# also pull in the Jupyter and Flask stacks, which no import touches: leaving them out
# keeps the Linux zip under the extensions platform's upload limit. jax declares scipy but
# only its reference and sparse-experimental modules import it, which we never use.
BUNDLE = {
    "open3d-cpu", "open3d", "jax", "jaxlib", "ml-dtypes", "opt-einsum",
    "opencv-contrib-python-headless", "openexr", "xatlas", "pyusb",
    "plotly", "narwhals", "dash", "janus", "markupsafe", "pydantic", "pydantic-core",
    "annotated-types", "typing-inspection", "typing-extensions", "pygments", "werkzeug", "packaging",
}


def _pins() -> dict[str, str]:
    pins = {}
    for line in LOCK.read_text().splitlines():
        m = re.match(r"^([A-Za-z0-9_.\-]+)==([^\s#]+)", line.strip())
        if m:
            pins[m.group(1).lower().replace("_", "-")] = m.group(2)
    return pins


def _dist_name(wheel: Path) -> str:
    return wheel.name.split("-")[0].lower().replace("_", "-")


def blender_ext_script() -> Path:
    import importlib.util

    spec = importlib.util.find_spec("bpy")  # located, not imported: no Blender session needed
    if spec is None or spec.origin is None:
        raise FileNotFoundError("the bpy wheel is not installed; run ./appfusion setup")
    root = Path(spec.origin).parent
    hits = sorted(root.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not hits:
        raise FileNotFoundError(f"blender_ext.py not found under {root}; is the bpy wheel installed?")
    return hits[0]


def download_wheels(platform: str, dest: Path) -> list[Path]:
    """Runtime wheels (with their dependencies) for one platform, pinned by requirements.lock."""
    if platform not in PLATFORM_TAGS:
        raise ValueError(f"platform {platform!r} is not one of {', '.join(PLATFORMS)}")
    pins = _pins()
    dest.mkdir(parents=True, exist_ok=True)
    reqs = []
    for name in RUNTIME:
        project = OPEN3D_PROJECT.get(platform, "open3d") if name == "open3d-cpu" else name
        reqs.append(f"{project}=={pins[name.lower()]}")
    constraints = dest / "constraints.txt"
    constraints.write_text("\n".join(f"{k}=={v}" for k, v in pins.items()
                                     if k not in ("bpy", "pytest", "hypothesis")) + "\n")
    cmd = [sys.executable, "-m", "pip", "download", "-q", "--disable-pip-version-check",
           "--only-binary=:all:", "--python-version", "3.11", "--implementation", "cp",
           "-d", str(dest), "-c", str(constraints)]
    for tag in PLATFORM_TAGS[platform]:
        cmd += ["--platform", tag]
    r = subprocess.run(cmd + reqs, capture_output=True, text=True)
    if r.returncode != 0:
        last = [l for l in r.stderr.splitlines() if l.startswith("ERROR")][-1:] or r.stderr.splitlines()[-1:]
        raise RuntimeError(f"wheels for {platform}: pip download failed: {last[0] if last else 'unknown'}")
    wheels = []
    for w in sorted(dest.glob("*.whl")):
        if _dist_name(w) not in BUNDLE:  # numpy and Blender's own packages are never bundled
            w.unlink()
        else:
            wheels.append(w)
    return wheels


def _stage_source(stage: Path, wheels: dict[str, list[Path]]) -> None:
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir(parents=True)
    for name in EXTENSION_PATHS:
        src = REPO / name
        if src.is_dir():
            shutil.copytree(src, stage / name, ignore=shutil.ignore_patterns("__pycache__", "packaging.py"))
        else:
            shutil.copy2(src, stage / name)
    manifest = (stage / "blender_manifest.toml").read_text()
    plats = sorted(wheels)
    lines = [f'platforms = [{", ".join(chr(34) + p + chr(34) for p in plats)}]']
    listed = []
    for p in plats:
        (stage / "wheels").mkdir(exist_ok=True)
        for w in wheels[p]:
            target = stage / "wheels" / w.name
            if not target.exists():
                shutil.copy2(w, target)
            listed.append(f'  "./wheels/{w.name}",')
    if listed:
        lines += ["wheels = [", *sorted(set(listed)), "]"]
    # Top-level keys must precede the first table ([permissions]).
    head, sep, tail = manifest.partition("\n[")
    (stage / "blender_manifest.toml").write_text(head + "\n" + "\n".join(lines) + "\n" + sep + tail)


def build(out_dir: Path, platforms: list[str] | tuple[str, ...] = ("linux-x64",),
          bundle_wheels: bool = True, log=print) -> list[Path]:
    """Build, then validate, one zip per platform. Returns the zip paths."""
    out_dir = Path(out_dir).resolve()
    build_dir = REPO / "build"
    wheels = {}
    for p in platforms:
        wheels[p] = download_wheels(p, build_dir / "wheels" / p) if bundle_wheels else []
        log(f"[build] {p}: {len(wheels[p])} wheels")
    stage = build_dir / "extension-src"
    _stage_source(stage, wheels)
    out_dir.mkdir(parents=True, exist_ok=True)
    cli = blender_ext_script()
    cmd = [sys.executable, str(cli), "build", "--source-dir", str(stage), "--output-dir", str(out_dir)]
    if bundle_wheels:
        cmd.append("--split-platforms")
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"extension build failed: {(r.stdout + r.stderr).strip().splitlines()[-1]}")
    zips = sorted(out_dir.glob("appfusion-*.zip"))
    for z in zips:
        v = subprocess.run([sys.executable, str(cli), "validate", str(z)], capture_output=True, text=True)
        if v.returncode != 0 or "Success" not in v.stdout:
            raise RuntimeError(f"{z.name} does not validate: {(v.stdout + v.stderr).strip()[-300:]}")
    return zips
