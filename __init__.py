"""DoRA Face Capture: the Blender extension entry (register/unregister, nothing else).

The repository root is also the Python package `dora_face`; importing it must
not need bpy, so the Blender side is imported only inside register().
"""


def register():
    from .dora_addon import registration

    registration.register()


def unregister():
    from .dora_addon import registration

    registration.unregister()
