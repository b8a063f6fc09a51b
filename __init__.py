"""AppFusion for Blender: interactive appearance capture with a Kinect v1.

Only register() and unregister() live here, and neither imports anything heavy: the
numeric stack (open3d, jax, cv2) loads when a stage first runs.
"""

ADDON_ID = __package__ or __name__


def register():
    from .appfusion_addon import registration

    registration.register()


def unregister():
    from .appfusion_addon import registration

    registration.unregister()
