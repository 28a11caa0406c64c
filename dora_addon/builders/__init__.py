"""Scene builders: one module per kind of datablock, as Blender's glTF importer has (blender/imp/*).

    cameras    the capture's pinhole cameras (intrinsics -> lens, shift, pixel aspect)
    meshes     the face mesh (vertex order, polygons, per-corner UVs, custom normals)
    importer   a capture into the scene: its collection, the face object, one camera per frame
    materials  the Principled BSDF from a folder of maps (and the confidence view)
    worlds     the HDRI world, the black world
    lights     the phone flash as a point light
    renders    Cycles settings and the preview / turntable renders

Everything here runs on the main thread and is idempotent: running it again
updates the datablocks it made before (found by their "dora_*" custom
properties) instead of adding ".001" copies, and never edits datablocks the
user made. Frames and units: the capture's world frame is kept as it is
(the ICT template is in centimetres, +Y up); Blender's camera looks along its
-Z with +Y up, as transforms.json does, so no axis flip.
"""


def tagged(collection, key: str, value):
    """The datablocks of `collection` whose custom property `key` equals `value`."""
    return [d for d in collection if d.get(key) == value]
