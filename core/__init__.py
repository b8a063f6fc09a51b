"""AppFusion engine: plain numpy/jax/open3d/cv2 code with no Blender dependency.

Nothing under ``core`` may import ``bpy``; ``tests/test_layout.py`` enforces it.
Modules import each other relatively so the package works both as ``appfusion.core``
(tests, CLI) and as ``bl_ext.<repo>.appfusion.core`` (inside Blender).
"""
