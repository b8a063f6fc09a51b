"""The root package name, which AddonPreferences and preference look-ups must use.

Inside Blender it is ``bl_ext.<repo>.appfusion``; in tests and the CLI it is ``appfusion``.
Sub-packages must not use their own ``__package__`` for this.
"""

ROOT_PACKAGE = __package__.rsplit(".", 1)[0]
