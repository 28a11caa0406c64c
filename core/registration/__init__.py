"""From a phone sweep to a capture folder (issue 11).

- importers: cameras from COLMAP, Metashape XML, nerfstudio / instant-ngp into transforms.json
- video: sharp, distinct frames from a video
- landmarks: MediaPipe face landmarks per frame (the optional `capture` extra)
- correspondence: the table from MediaPipe's 478 landmarks to ICT surface points (data/)
- fit: the robust multi-view fit of the ICT identity model to those landmarks
- masks: skin masks from the registered mesh
- commands: `dora cameras ...` and `dora register`

Nothing here imports bpy; torch only where the renderer is needed (masks use the rasterizer, numpy).
"""
