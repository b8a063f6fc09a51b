"""The Blender glue: properties, preferences, the session runner and the writers.

Everything that touches ``bpy`` lives here (and in ``operators/`` and ``panels/``);
``core`` knows nothing of Blender.
"""
