"""Rewrite a glTF binary's material extension in place (no bpy: testable without Blender).

Used by Export for Engines (operators/export_engines.py) to set
KHR_materials_specular's factors exactly after Blender's exporter wrote the file.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

from ..core.errors import DoraError

GLB_MAGIC = 0x46546C67  # b"glTF"
CHUNK_JSON = 0x4E4F534A


def patch_glb_specular(path: Path, material_name: str, color_factor: float) -> dict:
    """Set KHR_materials_specular of the material to {specularTexture, specularColorFactor: [f, f, f]} in a .glb
    (no specularFactor: 1); returns the new extension dict."""
    data = path.read_bytes()
    magic, version, _length = struct.unpack_from("<III", data, 0)
    clen, ctype = struct.unpack_from("<II", data, 12)
    if magic != GLB_MAGIC or version != 2 or ctype != CHUNK_JSON:
        raise DoraError(f"{path}: not a glTF 2 binary the exporter wrote. Fix: export again.")
    doc = json.loads(data[20:20 + clen])
    rest = data[20 + clen:]
    mats = [m for m in doc.get("materials", []) if m.get("name") == material_name]
    if not mats:
        raise DoraError(f"{path}: the material '{material_name}' was not exported. Fix: export again.")
    ext = mats[0].setdefault("extensions", {}).setdefault("KHR_materials_specular", {})
    if "specularTexture" not in ext:
        raise DoraError(f"{path}: the exporter wrote no specular texture. Fix: Build Material again, then export.")
    ext.pop("specularFactor", None)
    ext["specularColorFactor"] = [color_factor] * 3
    used = doc.setdefault("extensionsUsed", [])
    if "KHR_materials_specular" not in used:
        used.append("KHR_materials_specular")
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)  # chunks are 4-byte aligned; JSON pads with spaces
    out = struct.pack("<III", GLB_MAGIC, 2, 12 + 8 + len(js) + len(rest)) + struct.pack("<II", len(js), CHUNK_JSON)
    tmp = path.with_name("." + path.name + ".tmp")
    tmp.write_bytes(out + js + rest)
    tmp.replace(path)
    return ext
