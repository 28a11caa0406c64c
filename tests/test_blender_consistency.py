"""The material is right: Cycles with the capture's flash (a point light at the camera, no world light)
renders the maps like the core renderer's flash-only image of the same view (CAPTURE_FORMAT.md).

1. Watts: a Cycles point light of P W has the radiant intensity P / (4 pi), so the contract's flash
   intensity L is a light of 4 pi L W (measured on a Lambertian plane).
2. Specular: "Specular IOR Level" = s at IOR 1.5 gives F0 = 0.08 s (measured at normal incidence, where
   the contract's GGX is F0 / (4 pi alpha^2)).
3. A synthetic face: PSNR >= 30 dB between the two renders; the residual is Burley vs Lambert diffuse
   and Cycles' layering (the diffuse under the specular coat is scaled by 1 - its albedo), see docs/blender.md.
4. A tilted normal map shades the same in both (and a flipped green channel does not).

Set DORA_WRITE_DOCS_IMAGES=1 to write the side-by-side images to docs/images/.
"""

from __future__ import annotations

import math
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import blender_support as bs  # noqa: E402
from test_blender_scene import make_capture  # noqa: E402

FRAME = 1
TILT = np.array([0.35, 0.2, 1.0]) / np.linalg.norm([0.35, 0.2, 1.0])  # toward +u and +v


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return make_capture(tmp_path_factory.mktemp("cap") / "capture", views=2, width=128, height=96, res=128, seed=1)


# ============================================================================ plane: watts and F0


def child_plane(out: str, cases: list) -> dict:
    """A plane at z = 0 seen and lit at normal incidence from (0, 0, d), one material per case."""
    import bpy
    from mathutils import Matrix

    from dora_face.core.fileio import read_exr
    from dora_face.dora_addon.builders import cameras, lights, materials, renders, worlds

    sc = bpy.context.scene
    for ob in list(bpy.data.objects):
        bpy.data.objects.remove(ob)
    bpy.ops.mesh.primitive_plane_add(size=400, location=(0, 0, 0))
    plane = bpy.context.object
    d = 40.0
    cd = bpy.data.cameras.new("c")
    cam = bpy.data.objects.new("c", cd)
    sc.collection.objects.link(cam)
    intr = [16, 16, 4000.0, 4000.0, 8.0, 8.0]  # a narrow view: every pixel is at normal incidence (< 0.1 deg)
    cameras.apply_camera_params(cd, cameras.camera_params(*intr))
    cam.matrix_world = Matrix.Translation((0, 0, d))
    cam["dora_intrinsics"] = intr
    worlds.black_world(sc)
    out_vals = []
    for k, (kind, color, level, rough, flash) in enumerate(cases):
        mat = bpy.data.materials.new(kind)
        mat.use_nodes = True
        nt = mat.node_tree
        nt.nodes.clear()
        o = nt.nodes.new("ShaderNodeOutputMaterial")
        if kind == "lambert":
            b = nt.nodes.new("ShaderNodeBsdfDiffuse")
            b.inputs["Roughness"].default_value = 0.0
            b.inputs["Color"].default_value = (*color, 1.0)
        else:  # the add-on's Principled settings
            b = nt.nodes.new("ShaderNodeBsdfPrincipled")
            b.distribution = "GGX"
            b.inputs["IOR"].default_value = materials.SPECULAR_IOR
            b.inputs["Base Color"].default_value = (*color, 1.0)
            b.inputs["Specular IOR Level"].default_value = level * materials.SPECULAR_LEVEL_PER_S
            b.inputs["Roughness"].default_value = rough
        nt.links.new(b.outputs[0], o.inputs[0])
        plane.data.materials.clear()
        plane.data.materials.append(mat)
        lights.setup_flash(sc, cam, flash)
        p = Path(out) / f"plane{k}.exr"
        renders.render_still(sc, cam, p, samples=16, exr=True, max_bounces=0)
        out_vals.append(read_exr(p)[4:12, 4:12, :3].reshape(-1, 3).mean(0).tolist())
    return {"values": out_vals, "d": d}


def test_point_light_watts_are_4_pi_times_the_contract_flash_intensity(tmp_path):
    flash = [2500.0, 2400.0, 2200.0]
    r = bs.run_child(__file__, "child_plane", tmp_path, out=str(tmp_path),
                     cases=[["lambert", [0.5, 0.5, 0.5], 0, 0, flash], ["principled", [0.5, 0.5, 0.5], 0.0, 0.5, flash]])
    d = r["d"]
    for got in r["values"]:
        want = np.asarray(flash) / d**2 * 0.5 / math.pi  # contract: L / d^2 * c / pi * cos 0
        assert np.allclose(got, want, rtol=2e-3), (got, want)


@pytest.mark.parametrize("s,rough", [(0.25, 0.3), (0.5, 0.5), (1.0, 0.6)])
def test_specular_level_s_gives_the_contracts_f0_of_0_08_s(tmp_path, s, rough):
    flash = [2500.0, 2500.0, 2500.0]
    r = bs.run_child(__file__, "child_plane", tmp_path, out=str(tmp_path),
                     cases=[["principled", [0.0, 0.0, 0.0], s, rough, flash]])
    d = r["d"]
    alpha = rough**2
    # GGX at n.l = n.v = n.h = l.h = 1: D = 1 / (pi alpha^2), G = 1, F = F0, f = F0 / (4 pi alpha^2).
    want = flash[0] / d**2 * 0.08 * s / (4 * math.pi * alpha**2)
    assert np.allclose(r["values"][0], want, rtol=1e-2), (r["values"][0], want)


# ============================================================================ the face


def child_face_flash(capture: str, maps: list, out: str, frame: int) -> dict:
    import bpy

    from dora_face.core.capture import load_capture
    from dora_face.dora_addon.builders import importer, lights, materials, renders, worlds

    sc = bpy.context.scene
    for ob in list(bpy.data.objects):
        bpy.data.objects.remove(ob)
    cap = load_capture(capture)
    res = importer.import_capture(bpy.context, cap)
    cam = res.cameras[frame]
    lights.setup_flash(sc, cam, cap.lighting.flash_intensity)
    worlds.black_world(sc)
    for k, m in enumerate(maps):
        materials.build_material(res.face, m)
        # filter width ~0: Cycles samples at the pixel centre, as the core's rasterizer does
        with renders.render_settings(sc, cycles__filter_width=0.01):
            renders.render_still(sc, cam, Path(out) / f"blender{k}.exr", samples=64, exr=True, max_bounces=0)
    return {"n": len(maps)}


def core_flash(capture: Path, maps_dir: Path, frame: int):
    """The core renderer's flash-only image (encoded) and the covered pixels."""
    import torch

    from dora_face.core.capture import load_capture
    from dora_face.core.maps import read_maps
    from dora_face.core.raster import rasterize_views
    from dora_face.core.render import Lights, MapRenderer, PixelSet

    cap = load_capture(capture)
    maps = read_maps(maps_dir)
    gbs = rasterize_views(cap.mesh, [cap.frames[frame].camera])
    px = PixelSet.from_gbuffers(gbs)
    mat = torch.cat([maps.diffuse, maps.specular, maps.normal, maps.roughness], 0)
    with torch.no_grad():
        v = MapRenderer(px, maps.resolution).render(mat, Lights.from_lighting(cap.lighting), flash_only=True)
    img = px.to_images(v)[0]
    mask = np.zeros(img.shape[0] * img.shape[1], bool)
    mask[gbs[0].pix] = True
    mu = np.zeros(mask.shape)
    mu[gbs[0].pix] = (gbs[0].normal * gbs[0].view).sum(1)  # n.v of the interpolated (unmapped) normal
    return img, mask.reshape(img.shape[:2]), mu.reshape(img.shape[:2])


def core_flash_cycles_like(capture: Path, maps_dir: Path, frame: int):
    """The residual's explanation as a formula: the core's flash term with Cycles' two differences put in,
    Lambert instead of Burley diffuse, and the diffuse scaled by 1 - F0 (Cycles' coat layering, F0 = 0.08 s)."""
    import torch
    import torch.nn.functional as F

    from dora_face.core.capture import load_capture
    from dora_face.core.fileio import linear_to_srgb
    from dora_face.core.maps import read_maps
    from dora_face.core.raster import rasterize_views
    from dora_face.core.render import Lights, MapRenderer, PixelSet

    cap = load_capture(capture)
    maps = read_maps(maps_dir)
    px = PixelSet.from_gbuffers(rasterize_views(cap.mesh, [cap.frames[frame].camera]))
    mat = torch.cat([maps.diffuse, maps.specular, maps.normal, maps.roughness], 0)
    lights = Lights.from_lighting(cap.lighting)
    with torch.no_grad():
        m = MapRenderer(px, maps.resolution).material(mat)
        c, sp, t, r = m[:, :3], m[:, 3:4], m[:, 4:7], m[:, 7:8]
        B = px.sign[:, None] * torch.cross(px.normal, px.tangent, dim=-1)
        n = F.normalize(t[:, :1] * px.tangent + t[:, 1:2] * B + t[:, 2:3] * px.normal, dim=-1)
        ndv = (n * px.to_cam).sum(-1, keepdim=True).clamp(1e-4, 1.0)
        a2 = (r * r) ** 2
        d = a2 / (math.pi * (ndv**2 * (a2 - 1) + 1) ** 2)
        g1 = 2.0 / (1.0 + torch.sqrt(1.0 + a2 * (1.0 / ndv**2 - 1.0)))
        spec = d * g1 * g1 * 0.08 * sp / (4 * ndv**2)
        radiance = lights.flash * (px.inv_d2[:, None] * ndv) * (c / math.pi * (1 - 0.08 * sp) + spec)
        v = linear_to_srgb(radiance)
    return px.to_images(v)[0]


def psnr(a, b, sel) -> float:
    return 10 * math.log10(1.0 / float(((a - b)[sel] ** 2).mean()))


def tilted_maps(src: Path, dst: Path, t: np.ndarray) -> Path:
    from dora_face.core.fileio import write_png

    dst.mkdir(parents=True, exist_ok=True)
    for f in ("diffuse_albedo.png", "specular_albedo.png", "roughness.png"):
        shutil.copy(src / f, dst / f)
    n = 128
    write_png(dst / "normal.png", np.broadcast_to((t + 1) / 2, (n, n, 3)).copy())
    return dst


def side_by_side(path: Path, core, blender, mask, gap: int = 4, scale: int = 2) -> None:
    """[core | Cycles | 4 x |difference|], enlarged `scale` times (nearest) for the docs."""
    from dora_face.core.fileio import write_image_8bit

    diff = np.clip(np.abs(core - blender) * 4, 0, 1) * mask[..., None]
    sep = np.ones((core.shape[0], gap, 3))
    sheet = np.concatenate([core, sep, blender, sep, diff], axis=1)
    write_image_8bit(path, sheet.repeat(scale, axis=0).repeat(scale, axis=1))


def test_cycles_flash_render_matches_the_core_render_and_a_tilted_normal_map_too(capture, tmp_path):
    from dora_face.core.fileio import linear_to_srgb, read_exr

    gt = capture / "gt"
    tilt = tilted_maps(gt, tmp_path / "tilt", TILT)
    flipped = tilted_maps(gt, tmp_path / "flipped", TILT * np.array([1.0, -1.0, 1.0]))  # a DirectX-style map
    bs.run_child(__file__, "child_face_flash", tmp_path, capture=str(capture),
                 maps=[str(gt), str(tilt), str(flipped)], out=str(tmp_path), frame=FRAME)
    blender = [linear_to_srgb(read_exr(tmp_path / f"blender{k}.exr")[..., :3]) for k in range(3)]
    core, mask, mu = core_flash(capture, gt, FRAME)
    core_tilt, _, _ = core_flash(capture, tilt, FRAME)

    front = mask & (mu > 0)  # the surface faces the camera (the masks of a capture never hold anything else)
    p_face = psnr(core, blender[0], mask)
    p_front = psnr(core, blender[0], front)
    p_explained = psnr(core_flash_cycles_like(capture, gt, FRAME), blender[0], front)
    p_tilt = psnr(core_tilt, blender[1], mask)
    p_flip = psnr(core_tilt, blender[2], mask)
    back = mask & (mu <= 0)
    print(f"PSNR face {p_face:.2f} dB, front-facing {p_front:.2f} dB, front-facing vs the core formula with "
          f"Lambert diffuse and coat layering {p_explained:.2f} dB; tilted normal map {p_tilt:.2f} dB, flipped "
          f"green {p_flip:.2f} dB; back-face pixels {int(back.sum())}; mean core {core[mask].mean():.4f} "
          f"blender {blender[0][mask].mean():.4f}")
    assert p_face >= 30.0
    assert p_front >= 35.0
    # The residual is explained: Burley vs Lambert diffuse and Cycles' coat layering on the front ...
    assert p_explained > p_front + 4.0
    assert blender[0][front].mean() < core[front].mean()
    # ... and back faces seen through the eye openings: black in the core (n.v clamped), two-sided in Cycles.
    if back.any():
        assert core[back].max() == 0.0 and blender[0][back].mean() > 0.05
    assert p_tilt >= 30.0
    assert p_flip < p_tilt - 6.0  # a normal-map convention error shows at once
    if os.environ.get("DORA_WRITE_DOCS_IMAGES"):
        docs = bs.REPO / "docs" / "images"
        side_by_side(docs / "blender_consistency_face.png", core, blender[0], mask)
        side_by_side(docs / "blender_consistency_tilted.png", core_tilt, blender[1], mask)
        side_by_side(docs / "blender_consistency_flipped.png", core_tilt, blender[2], mask)
