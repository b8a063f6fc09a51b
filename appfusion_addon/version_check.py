"""Refuse to register in a Blender outside the versions the bundled wheels support."""

MIN_VERSION = (5, 0, 0)
MAX_VERSION_EXCLUSIVE = (5, 1, 0)


def check_blender_version(version: tuple[int, int, int]) -> None:
    """Raise RuntimeError with a clear message if ``version`` is unsupported."""
    if not (MIN_VERSION <= tuple(version) < MAX_VERSION_EXCLUSIVE):
        have = ".".join(map(str, version))
        raise RuntimeError(
            f"AppFusion needs Blender 5.0.x (Python 3.11 wheels); this is Blender {have}. "
            "Install the AppFusion build made for your Blender version.")
