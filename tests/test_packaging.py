"""The extension zip: built and validated with Blender's CLI, installed into a fresh bpy."""
import json
import subprocess
import sys
import textwrap

import pytest

pytest.importorskip("bpy")

INSTALL_AND_SMOKE = textwrap.dedent('''
    import json, os, sys, sysconfig
    import bpy
    from bl_pkg import bl_extension_cli
    zip_path, repo_dir = sys.argv[1], sys.argv[2]
    bpy.context.preferences.extensions.repos.new(name="ci", module="ci", custom_directory=repo_dir, source="USER")
    rc = bl_extension_cli.cli_extension_handler(["install-file", "-r", "ci", "-e", zip_path])
    assert rc in (0, None), f"install-file returned {rc}"
    import addon_utils
    addon_utils.enable("bl_ext.ci.appfusion", default_set=True, handle_error=None)
    venv_site = sysconfig.get_paths()["purelib"]
    # From here on, only Blender's own paths and the extension's bundled wheels may serve imports.
    sys.path[:] = [p for p in sys.path if not p.startswith(venv_site) or "/bpy/" in p]
    import open3d, jax.numpy as jnp, cv2, OpenEXR, xatlas, usb
    files = {m.__name__: m.__file__ for m in (open3d, cv2, OpenEXR, xatlas, usb)}
    assert float(jnp.arange(4.0).sum()) == 6.0
    assert bpy.ops.appfusion.check_dependencies() == {"FINISHED"}
    print("RESULT" + json.dumps({"files": files, "scene_prop": hasattr(bpy.types.Scene, "appfusion")}))
''')


@pytest.mark.slow
def test_zip_builds_validates_installs_and_runs(tmp_path):
    from appfusion.appfusion_addon import packaging

    zips = packaging.build(tmp_path / "dist", ["linux-x64"], bundle_wheels=True, log=lambda m: None)
    assert [z.name for z in zips] == ["appfusion-0.1.0-linux_x64.zip"]
    import zipfile

    names = zipfile.ZipFile(zips[0]).namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names
    assert not any(n.startswith(("tests/", "benchmarks/", "docs/")) for n in names)
    wheels = [n for n in names if n.endswith(".whl")]
    assert any("open3d_cpu" in w for w in wheels) and not any(w.split("/")[-1].startswith("numpy") for w in wheels)

    env = {"BLENDER_USER_RESOURCES": str(tmp_path / "blender-user"), "PATH": "/usr/bin:/bin",
           "HOME": str(tmp_path)}
    r = subprocess.run([sys.executable, "-c", INSTALL_AND_SMOKE, str(zips[0]), str(tmp_path / "repo")],
                       capture_output=True, text=True, env=env, timeout=900)
    out = [l for l in r.stdout.splitlines() if l.startswith("RESULT")]
    assert r.returncode == 0 and out, r.stdout[-2000:] + r.stderr[-3000:]
    res = json.loads(out[0][len("RESULT"):])
    assert res["scene_prop"]
    for mod, path in res["files"].items():
        assert "/extensions/.local/" in path, f"{mod} was not loaded from the bundled wheels: {path}"
