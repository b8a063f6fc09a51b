"""House rules that keep the layers apart: no bpy under core/, no scipy anywhere."""
import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SKIP_DIRS = {".venv", ".git", "build", "dist", "out", "__pycache__", ".pytest_cache", ".hypothesis"}


def _py_files(root: Path):
    for p in root.rglob("*.py"):
        if not SKIP_DIRS.intersection(p.relative_to(REPO).parts):
            yield p


def _imported_roots(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) in (
                "import_module", "__import__") and node.args and isinstance(node.args[0], ast.Constant):
            names.add(str(node.args[0].value).split(".")[0])
    return names


def test_core_never_imports_bpy():
    offenders = [str(p.relative_to(REPO)) for p in _py_files(REPO / "core")
                 if _imported_roots(p) & {"bpy", "bmesh", "mathutils", "addon_utils"}]
    assert not offenders, f"core/ must not import Blender modules: {offenders}"


def test_nothing_imports_scipy():
    files = list(_py_files(REPO)) + [REPO / "appfusion"]
    offenders = [str(p.relative_to(REPO)) for p in files if "scipy" in _imported_roots(p)]
    assert not offenders, f"scipy is not allowed anywhere: {offenders}"


def test_layout_matches_design_card():
    for name in ("appfusion_addon", "operators", "panels", "core", "tests", "blender_manifest.toml",
                 "README.md", "__init__.py", "appfusion", "requirements.lock", ".ci/run"):
        assert (REPO / name).exists(), f"missing {name}"


def test_core_imports_without_bpy():
    """core and its session engine import in a Python where bpy cannot be imported."""
    code = (
        "import sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in ('bpy', 'bmesh', 'mathutils'):\n"
        "            raise ImportError('bpy blocked for this test')\n"
        "sys.meta_path.insert(0, Block())\n"
        "import pkgutil, importlib, appfusion.core as c\n"
        "for m in pkgutil.walk_packages(c.__path__, 'appfusion.core.'):\n"
        "    importlib.import_module(m.name)\n"
        "print('ok')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd="/")
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-2000:]


def test_root_init_is_light():
    """register()/unregister() only, and no heavy module at import time."""
    tree = ast.parse((REPO / "__init__.py").read_text())
    funcs = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
    assert funcs == {"register", "unregister"}
    top_imports = [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))]
    assert not top_imports
