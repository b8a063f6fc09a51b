"""Which of the numeric libraries import here, with versions or the reason they fail."""
import importlib

MODULES = {
    "numpy": "numpy", "open3d": "open3d", "jax": "jax", "cv2": "opencv-contrib-python-headless",
    "OpenEXR": "OpenEXR", "xatlas": "xatlas", "usb": "pyusb",
}


def probe() -> tuple[dict[str, str], dict[str, str]]:
    """Returns ({module: version}, {module: error message})."""
    found, missing = {}, {}
    for mod, dist in MODULES.items():
        try:
            m = importlib.import_module(mod)
            found[mod] = str(getattr(m, "__version__", "") or getattr(m, "version", "") or "ok")
        except Exception as e:  # a broken wheel can raise anything at import
            missing[mod] = f"{type(e).__name__}: {e} (package {dist})"
    return found, missing
