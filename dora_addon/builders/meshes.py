"""Meshes: the core's face mesh as a bpy mesh, keeping the ICT vertex order and per-corner UVs."""

from __future__ import annotations

import bpy
import numpy as np

from ...core.errors import DoraError


def build_mesh(core_mesh, name: str) -> bpy.types.Mesh:
    """A bpy mesh with the core mesh's vertex order, polygons, per-corner UVs (and `vn` as custom normals)."""
    verts = np.asarray(core_mesh.vertices, dtype=np.float64)
    starts = np.asarray(core_mesh.poly_start)
    cv = np.asarray(core_mesh.corner_v)
    faces = [cv[starts[k]:starts[k + 1]].tolist() for k in range(len(starts) - 1)]
    me = bpy.data.meshes.new(name)
    me.from_pydata(verts.tolist(), [], faces)
    if len(me.loops) != len(cv):
        bpy.data.meshes.remove(me)
        raise DoraError(f"{core_mesh.source}: Blender merged or dropped polygons (degenerate faces?); "
                        "Fix: clean the mesh without changing its ICT topology.")
    if core_mesh.has_uvs:
        uv = me.uv_layers.new(name="UVMap")
        uv.data.foreach_set("uv", np.asarray(core_mesh.uvs[core_mesh.corner_uv], dtype=np.float32).ravel())
        me.uv_layers.active = uv
    me.shade_smooth()
    if core_mesh.normals is not None and core_mesh.corner_vn is not None:
        # The contract's shading normal: the file's vn where present.
        me.normals_split_custom_set(np.asarray(core_mesh.corner_normals, dtype=np.float32).tolist())
    me.validate(clean_customdata=False)
    me.update()
    return me
