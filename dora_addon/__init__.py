"""The Blender layer that is neither operator nor panel (see STYLE.md).

Modules here may import bpy; the core (..core) never does. ROOT_PACKAGE is the
extension's own package name: `bl_ext.<repo>.dora_face` inside Blender,
`dora_face` when imported from a checkout (bpy module, tests).
"""

ROOT_PACKAGE = __name__.rpartition(".")[0]
