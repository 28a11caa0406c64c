"""Export for Engines in real bpy 4.5: the .glb re-imported with Blender's own glTF importer gives back our
specular map (F0 per texel), where Blender's plain glTF export of the same material gives a constant."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import blender_support as bs  # noqa: E402


def write_maps(folder: Path, n: int = 32) -> np.ndarray:
    """Tiny maps with a specular ramp (0.05 .. 0.95 across u, varying along v); returns the specular map."""
    from dora_face.core.fileio import write_png

    folder.mkdir(parents=True, exist_ok=True)
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    spec = 0.05 + 0.9 * u * (0.6 + 0.4 * v)
    write_png(folder / "specular_albedo.png", np.repeat(spec[..., None], 3, -1), bits=8)
    write_png(folder / "diffuse_albedo.png", np.stack([0.6 * np.ones_like(u), 0.4 * v, 0.3 * u], -1), bits=8)
    write_png(folder / "normal.png", np.stack([0.5 * np.ones_like(u), 0.5 * np.ones_like(u), np.ones_like(u)], -1),
              bits=8)
    return spec


def effective_specular(mat) -> np.ndarray | float:
    """Our s from a Principled material: F0 / (0.04 * 2) = Specular IOR Level * Specular Tint, per texel of the
    image that drives Specular IOR Level (row 0 = top), or a constant when nothing does."""
    b = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    tint = float(b.inputs["Specular Tint"].default_value[0])
    sock = b.inputs["Specular IOR Level"]
    if not sock.is_linked:
        return float(sock.default_value) * tint
    factor, channel = 1.0, None
    node, out = sock.links[0].from_node, sock.links[0].from_socket
    while node.bl_idname != "ShaderNodeTexImage":
        if node.bl_idname == "ShaderNodeMath":
            assert node.operation == "MULTIPLY"
            linked = [i for i in node.inputs[:2] if i.is_linked][0]
            factor *= float([i for i in node.inputs[:2] if not i.is_linked][0].default_value)
            node, out = linked.links[0].from_node, linked.links[0].from_socket
        elif node.bl_idname == "ShaderNodeSeparateColor":
            channel = {"Red": 0, "Green": 1, "Blue": 2}[out.name]
            node, out = node.inputs[0].links[0].from_node, node.inputs[0].links[0].from_socket
        else:
            raise AssertionError(f"unexpected node {node.bl_idname}")
    img = node.image
    px = np.array(img.pixels[:], dtype=np.float64).reshape(img.size[1], img.size[0], img.channels)[::-1]
    if out.name == "Alpha":
        channel = 3
    return px[..., 0 if channel is None else channel] * factor * tint


def child_export(maps: str, out_dir: str) -> dict:
    import bpy

    import dora_face

    dora_face.register()
    try:
        bpy.ops.mesh.primitive_plane_add()
        ob = bpy.context.active_object
        ob.name = "Face"
        bpy.context.scene.dora.target = ob
        bpy.ops.dora.build_material(directory=maps)
        mat = ob.material_slots[0].material
        ours = effective_specular(mat)
        nodes_before = sorted(n.name for n in mat.node_tree.nodes)
        n_mats = len(bpy.data.materials)
        r = {"ours": np.asarray(ours).tolist()}
        plain = str(Path(out_dir) / "plain.glb")
        bpy.ops.export_scene.gltf(filepath=plain, export_format="GLB", use_selection=True)
        fixed = str(Path(out_dir) / "face.glb")
        r["op"] = sorted(bpy.ops.dora.export_engines(filepath=fixed))
        r["unchanged"] = [sorted(n.name for n in mat.node_tree.nodes) == nodes_before,
                          ob.material_slots[0].material == mat, mat.name, len(bpy.data.materials) == n_mats]
        for key, path in (("plain", plain), ("fixed", fixed)):
            before = set(bpy.data.materials)
            bpy.ops.import_scene.gltf(filepath=path)
            new = [m for m in bpy.data.materials if m not in before]
            r[key + "_name"] = new[0].name
            r[key] = np.asarray(effective_specular(new[0])).tolist()
        ob2 = bpy.data.objects["Face"]
        ob2.material_slots[0].material = None
        r["no_material"] = bs.op_error(bpy.ops.dora.export_engines, filepath=str(Path(out_dir) / "x.glb"))
        return r
    finally:
        dora_face.unregister()


def test_export_for_engines_keeps_the_specular_map_through_gltf(tmp_path):
    from dora_face.core.fileio import read_image

    spec = write_maps(tmp_path / "maps")
    stored = read_image(tmp_path / "maps" / "specular_albedo.png")[..., 0]  # what Blender reads (8-bit)
    r = bs.run_child(__file__, "child_export", tmp_path, maps=str(tmp_path / "maps"), out_dir=str(tmp_path))
    ours = np.asarray(r["ours"])
    np.testing.assert_allclose(ours, stored, atol=1e-6)  # our material: Specular IOR Level = s, tint 1
    assert np.abs(stored - spec).max() < 1 / 255
    # Blender's plain export: the texture's alpha of an opaque PNG, so the re-import sees a constant.
    plain = np.asarray(r["plain"])
    assert plain.std() < 1e-6 and np.abs(plain - stored).max() > 0.2
    # Ours: the re-imported specular is our map, texel by texel (8-bit rounding).
    fixed = np.asarray(r["fixed"])
    assert fixed.shape == stored.shape
    assert np.abs(fixed - stored).max() <= 1.5 / 255, np.abs(fixed - stored).max()
    assert r["op"] == ["FINISHED"] and r["fixed_name"].startswith("DoRA")
    assert r["unchanged"][:2] == [True, True] and r["unchanged"][3] is True  # the user's material is untouched
    assert "has no DoRA material" in r["no_material"]


def test_glb_patch_sets_exactly_the_specular_factors(tmp_path):
    import json
    import struct

    from dora_face.operators._glb import patch_glb_specular

    doc = {"asset": {"version": "2.0"}, "materials": [
        {"name": "M", "extensions": {"KHR_materials_specular": {"specularTexture": {"index": 0}}}}]}
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    binary = b"\x01\x02\x03\x04"
    data = (struct.pack("<III", 0x46546C67, 2, 12 + 8 + len(js) + 8 + len(binary)) + struct.pack("<II", len(js),
            0x4E4F534A) + js + struct.pack("<II", len(binary), 0x004E4942) + binary)
    p = tmp_path / "m.glb"
    p.write_bytes(data)
    ext = patch_glb_specular(p, "M", 2.0)
    out = p.read_bytes()
    magic, version, length = struct.unpack_from("<III", out, 0)
    clen, _ = struct.unpack_from("<II", out, 12)
    assert magic == 0x46546C67 and version == 2 and length == len(out) and clen % 4 == 0
    doc2 = json.loads(out[20:20 + clen])
    assert doc2["materials"][0]["extensions"]["KHR_materials_specular"] == {"specularTexture": {"index": 0},
                                                                             "specularColorFactor": [2.0] * 3} == ext
    assert "KHR_materials_specular" in doc2["extensionsUsed"]
    assert out.endswith(struct.pack("<II", len(binary), 0x004E4942) + binary)
