"""Scan ownership of Blender datablocks: an ID property names the scan that made it."""
from __future__ import annotations

import bpy

SCAN_KEY = "appfusion_scan"

# The bpy.data collections a scan may own datablocks in, in an order that lets each go
# without dangling users (objects before their data).
_COLLECTIONS = ("objects", "meshes", "cameras", "materials", "images", "worlds", "actions",
                "node_groups", "collections")


def tag(id_block, scan: str):
    id_block[SCAN_KEY] = scan
    return id_block


def owned(scan: str) -> list:
    """Every datablock tagged for ``scan``."""
    return [b for name in _COLLECTIONS for b in getattr(bpy.data, name) if b.get(SCAN_KEY) == scan]


def remove_scan(scan: str) -> int:
    """Remove every datablock tagged for ``scan``; returns how many went. Others stay."""
    n = 0
    for name in _COLLECTIONS:
        data = getattr(bpy.data, name)
        for block in [b for b in data if b.get(SCAN_KEY) == scan]:
            data.remove(block)
            n += 1
    return n
