"""Writers that turn the finalize stage's asset folder into Blender data.

Every datablock a writer makes is named for the scan and tagged with the ID property
``appfusion_scan`` (see ``tags.py``), so re-running replaces the scan's own data and
never touches the user's other objects. ``scene.write_scan`` is the entry point.
"""
