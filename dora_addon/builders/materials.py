"""Materials: the face's Principled BSDF from a folder of maps, and the confidence view beside it.

Specular mapping (derived in docs/blender.md): Cycles' Principled BSDF takes
F0 = ((ior - 1) / (ior + 1))^2 * 2 * specular_ior_level, which is
0.04 * 2 * level at IOR 1.5. The contract wants F0 = 0.08 * s, so
level = s: the specular map goes straight into "Specular IOR Level" with the
IOR fixed at 1.5 (the Math node multiplies by 1.0 to keep the mapping visible).

The node graph (all image nodes read the mesh's UV map through one UV Map node):

    [UV Map] -> [diffuse_albedo.png  sRGB     ] -> Base Color ---------------\\
             -> [specular_albedo.png Non-Color] -> [Math x1.0] -> Specular IOR Level
             -> [roughness.png       Non-Color] -> Roughness                  |
             -> [normal.png          Non-Color] -> [Normal Map: Tangent, UVMap] -> Normal
                                     [Principled BSDF: IOR 1.5, GGX, Metallic 0, Diffuse Roughness 0]
                                                        -> [Material Output] (active)
             -> [confidence.png      Non-Color] -> [Emission] -> [DoRA confidence output] (inactive)

The confidence map (confidence.png, 16-bit grey, linear [0, 1]; only when the
result has one) feeds nothing the BSDF sees: its own Material Output, which
`show_confidence` makes the active one, so the face shows the map (white =
confident) in Material Preview and renders, and the look is untouched when off.
"""

from __future__ import annotations

from pathlib import Path

import bpy

from ...core.errors import DoraError
from ...core.settings import MAP_FILES

SPECULAR_IOR = 1.5
SPECULAR_LEVEL_PER_S = 1.0  # Specular IOR Level = 1.0 * s  <=>  F0 = 0.04 * 2 * s = 0.08 s

# role -> (file stem, colour space); PNGs first (EXR normals hold [-1, 1] vectors, which the
# Normal Map node does not take), a linear EXR diffuse as the fallback.
COLORSPACES = {"diffuse": "sRGB", "specular": "Non-Color", "roughness": "Non-Color", "normal": "Non-Color"}
MAP_ROLES = {role: (MAP_FILES[role][0], cs) for role, cs in COLORSPACES.items()}  # stems: core/settings.py
CONFIDENCE = ("confidence", "Non-Color")
LINEAR_COLORSPACE = "Linear Rec.709"
OUTPUT_NODE = "Material Output"  # the name tests and users look for
PRINCIPLED = "DoRA Principled"
SPEC_MAPPING = "DoRA specular mapping"
CONFIDENCE_OUTPUT_NODE = "DoRA confidence output"


def find_map_files(folder: str | Path) -> dict[str, tuple[Path, str]]:
    """role -> (file, colour space) for the maps present in an output folder (with "confidence" if there)."""
    from ...core.outdir import recover

    folder = Path(folder)
    recover(folder)  # a publish cut short by SIGKILL is undone first: never a mix of two runs
    out: dict[str, tuple[Path, str]] = {}
    for role, (stem, cs) in MAP_ROLES.items():
        png = folder / f"{stem}.png"
        if png.is_file():
            out[role] = (png, cs)
        elif role == "diffuse" and (folder / f"{stem}.exr").is_file():
            out[role] = (folder / f"{stem}.exr", LINEAR_COLORSPACE)
    missing = [MAP_ROLES[r][0] + ".png" for r in ("diffuse", "specular", "normal") if r not in out]
    if missing:
        raise DoraError(f"{folder}: no {', '.join(missing)} found. Fix: choose the folder a reconstruction wrote "
                        "(file names as in docs/capture_format.md, 'Reflectance maps').")
    conf = folder / f"{CONFIDENCE[0]}.png"
    if conf.is_file():
        out["confidence"] = (conf, CONFIDENCE[1])
    return out


def load_map_image(role: str, path: Path, colorspace: str, owner: str) -> bpy.types.Image:
    """Load (or reload in place) the image of one map role for one material."""
    img = next((i for i in bpy.data.images if i.get("dora_role") == role and i.get("dora_owner") == owner), None)
    path = Path(path).resolve()
    if img is None:
        img = bpy.data.images.load(str(path), check_existing=False)
        img.name = f"{owner} {role}"
        img["dora_role"] = role
        img["dora_owner"] = owner
    else:
        img.filepath = str(path)
        img.reload()
    img.colorspace_settings.name = colorspace
    img.alpha_mode = "NONE"
    return img


def build_material(obj: bpy.types.Object, maps_dir: str | Path, roughness: float = 0.4) -> bpy.types.Material:
    """The face material from a folder of maps; replaces our earlier material and images in place."""
    if obj is None or obj.type != "MESH":
        raise DoraError("The target must be a mesh object (the imported face).")
    me = obj.data
    if not me.uv_layers:
        raise DoraError(f"{obj.name}: the mesh has no UV map; the maps need the ICT UVs. "
                        "Fix: import the capture with Import Capture.")
    files = find_map_files(maps_dir)
    uv_name = me.uv_layers.active.name

    mat = bpy.data.materials.get(obj.get("dora_material", ""))  # ours from an earlier run (survives renames)
    if mat is None or mat.get("dora_owner") is None:
        mat = next((m for m in bpy.data.materials if m.get("dora_owner") == obj.name), None)
    if mat is None:
        mat = bpy.data.materials.new(f"DoRA {obj.name}")
        mat["dora_owner"] = obj.name
    mat.use_nodes = True
    owner = mat.name
    images = {role: load_map_image(role, p, cs, owner) for role, (p, cs) in files.items()}
    stale = next((i for i in bpy.data.images if i.get("dora_role") == "confidence" and i.get("dora_owner") == owner
                  and "confidence" not in images), None)
    if stale is not None:  # this result has no confidence map: do not show an earlier run's
        bpy.data.images.remove(stale)

    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    out.name = OUTPUT_NODE
    out.location = (600, 0)
    bsdf = nt.nodes.new("ShaderNodeBsdfPrincipled")
    bsdf.name = bsdf.label = PRINCIPLED
    bsdf.location = (250, 0)
    bsdf.distribution = "GGX"  # single-scattering GGX, as the contract's f_pbr
    bsdf.inputs["IOR"].default_value = SPECULAR_IOR
    bsdf.inputs["Metallic"].default_value = 0.0
    if "Diffuse Roughness" in bsdf.inputs:  # 4.3+: 0 keeps the diffuse Lambertian
        bsdf.inputs["Diffuse Roughness"].default_value = 0.0
    nt.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    uvn = nt.nodes.new("ShaderNodeUVMap")
    uvn.uv_map = uv_name
    uvn.location = (-750, 0)

    def image_node(role: str, y: float) -> bpy.types.Node:
        n = nt.nodes.new("ShaderNodeTexImage")
        n.name = n.label = f"DoRA {role}"
        n.image = images[role]
        n.interpolation = "Linear"
        n.extension = "EXTEND"
        n.location = (-450, y)
        nt.links.new(uvn.outputs["UV"], n.inputs["Vector"])
        return n

    nt.links.new(image_node("diffuse", 300).outputs["Color"], bsdf.inputs["Base Color"])
    spec = image_node("specular", 0)
    scale = nt.nodes.new("ShaderNodeMath")
    scale.name = SPEC_MAPPING
    scale.label = "F0 = 0.08 s (IOR 1.5)"
    scale.operation = "MULTIPLY"
    scale.use_clamp = True
    scale.inputs[1].default_value = SPECULAR_LEVEL_PER_S
    scale.location = (-150, 0)
    nt.links.new(spec.outputs["Color"], scale.inputs[0])
    nt.links.new(scale.outputs["Value"], bsdf.inputs["Specular IOR Level"])
    if "roughness" in images:
        nt.links.new(image_node("roughness", -300).outputs["Color"], bsdf.inputs["Roughness"])
    else:
        bsdf.inputs["Roughness"].default_value = float(roughness)
    nrm = image_node("normal", -600)
    nmap = nt.nodes.new("ShaderNodeNormalMap")
    nmap.name = "DoRA normal map"
    nmap.space = "TANGENT"
    nmap.uv_map = uv_name
    nmap.location = (-150, -600)
    nt.links.new(nrm.outputs["Color"], nmap.inputs["Color"])
    nt.links.new(nmap.outputs["Normal"], bsdf.inputs["Normal"])
    if "confidence" in images:
        conf = image_node("confidence", -900)
        conf.label = "Confidence (Show Confidence)"
        emit = nt.nodes.new("ShaderNodeEmission")
        emit.name = "DoRA confidence view"
        emit.location = (250, -900)
        nt.links.new(conf.outputs["Color"], emit.inputs["Color"])
        cout = nt.nodes.new("ShaderNodeOutputMaterial")
        cout.name = cout.label = CONFIDENCE_OUTPUT_NODE
        cout.location = (600, -900)
        nt.links.new(emit.outputs["Emission"], cout.inputs["Surface"])
    out.is_active_output = True

    # Assign: keep a user's material alive (fake user) if ours replaces it in slot 0.
    if not me.materials:
        me.materials.append(mat)
    elif me.materials[0] is not mat:
        prev = me.materials[0]
        if prev is not None and prev.get("dora_owner") is None:
            prev.use_fake_user = True
        me.materials[0] = mat
    mat["dora_maps"] = str(Path(maps_dir).resolve())
    obj["dora_material"] = mat.name
    return mat


def face_material(obj) -> bpy.types.Material | None:
    """The material in the face's first slot (where build_material puts ours), if any."""
    if obj is None or obj.type != "MESH" or not obj.data.materials:
        return None
    return obj.data.materials[0]


def has_confidence(mat: bpy.types.Material | None) -> bool:
    return mat is not None and mat.node_tree is not None and CONFIDENCE_OUTPUT_NODE in mat.node_tree.nodes


def show_confidence(mat: bpy.types.Material, show: bool) -> bool:
    """Make the confidence output (show) or the BSDF's output (not show) the active one; False if no map."""
    if not has_confidence(mat):
        return False
    nodes = mat.node_tree.nodes
    nodes[CONFIDENCE_OUTPUT_NODE if show else OUTPUT_NODE].is_active_output = True
    return True


def confidence_shown(mat: bpy.types.Material | None) -> bool:
    return has_confidence(mat) and mat.node_tree.nodes[CONFIDENCE_OUTPUT_NODE].is_active_output


# ----------------------------------------------------------------------------- the copy Export for Engines writes


def dora_material(obj) -> bpy.types.Material | None:
    """The first of obj's materials that build_material made (it has our Principled node), if any."""
    for slot in obj.material_slots:
        m = slot.material
        if m is not None and m.use_nodes and PRINCIPLED in m.node_tree.nodes:
            return m
    return None


# [DoRA specular Image] -> [Separate Color] -Red-> [DoRA Principled] Specular IOR Level
def engine_copy(mat) -> tuple[bpy.types.Material, float]:
    """A copy of `mat` that Blender's glTF exporter maps correctly (operators/export_engines.py says why: the
    exporter writes the linked channel into the specular texture's alpha); returns it and k (Specular IOR Level
    per unit of s)."""
    m = mat.copy()
    nt = m.node_tree
    bsdf = nt.nodes[PRINCIPLED]
    sock = bsdf.inputs["Specular IOR Level"]
    if not sock.is_linked:
        raise DoraError(f"{mat.name}: Specular IOR Level has no map. Fix: Build Material from a folder of maps.")
    src = sock.links[0].from_node
    k = 1.0
    if src.bl_idname == "ShaderNodeMath":  # our "DoRA specular mapping": L = k * s
        if src.operation != "MULTIPLY" or not src.inputs[0].is_linked:
            raise DoraError(f"{mat.name}: the specular mapping node was edited (not a multiply of the map). "
                            "Fix: Build Material again.")
        k = float(src.inputs[1].default_value)
        src = src.inputs[0].links[0].from_node
    if src.bl_idname != "ShaderNodeTexImage" or src.image is None:
        raise DoraError(f"{mat.name}: Specular IOR Level is not fed by the specular map image. "
                        "Fix: Build Material again.")
    sep = nt.nodes.new("ShaderNodeSeparateColor")
    sep.name = "DoRA glTF specular channel"
    nt.links.new(src.outputs["Color"], sep.inputs["Color"])
    nt.links.new(sep.outputs["Red"], sock)  # the exporter writes the linked channel into the texture's alpha
    bsdf.inputs["Specular Tint"].default_value = (1.0, 1.0, 1.0, 1.0)
    return m, k
