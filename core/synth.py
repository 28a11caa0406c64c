"""Synthetic captures with known truth (`dora synth`).

A subject is the ICT template with a random identity and procedural
ground-truth reflectance maps (core/skin/), filmed by a handheld phone sweep (yaw about
+-70 deg, pitch +-25 deg, 35-45 cm from the face, slight roll, always facing
the face) with the co-located flash plus a dim, asymmetric SH ambient, then
sensor noise and 8-bit quantization. Rendering uses the project's renderer,
i.e. exactly the image formation model of docs/capture_format.md. Everything is
deterministic for a seed.

Written as a capture folder (transforms.json, image/, mask/, mesh.obj,
lighting.json) with gt/ maps and a contact sheet of all frames
(`contact_sheet.png`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from .capture import Camera, Lighting, write_capture
from .errors import SettingsError
from .fileio import write_image_8bit, write_json
from .maps import Maps, write_maps
from .mesh import Template, load_template
from .raster import rasterize_views
from .render import Lights, MapRenderer, PixelSet, decode, encode


@dataclass
class SynthConfig:
    seed: int = 0
    views: int = 30
    width: int = 960
    height: int = 720
    map_resolution: int = 1024
    focal: float | None = None  # pixels; None: 1.15 * width (a phone's main camera)
    identity_scale: float = 1.0
    noise: float = 0.01  # std of the sensor noise (see noise_model)
    # "shot": Gaussian in linear units, std noise * sqrt(signal + 0.02); "gaussian": Gaussian of std `noise` on the
    # code values. Either way the noise is added before 8-bit quantization, and transforms.json's
    # "dora_synthetic" block records it (core/evaluate.py's known_noise_sigma reads it).
    noise_model: str = "shot"
    write_lighting: bool = True  # False: lighting.json without flash/sh (to be estimated)
    # a textured room behind the face (core/backdrop.py), so SfM has features; the face's pixels, masks and
    # truth are those without it
    backdrop: bool = False
    torso: bool = False  # a textured torso under the neck (with or without the backdrop)


def face_centre(template: Template, mesh=None) -> np.ndarray:
    """The point the camera aims at: the mean of the 68 landmarks."""
    m = mesh or template.mesh
    return m.vertices[template.landmarks].mean(0)


def look_at(position: np.ndarray, target: np.ndarray, roll_deg: float = 0.0, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """Camera-to-world (Blender/NeRF convention: looks along -Z, +Y up) from position toward target."""
    z = position - target
    z = z / np.linalg.norm(z)
    x = np.cross(np.asarray(up, dtype=np.float64), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    a = math.radians(roll_deg)
    x, y = math.cos(a) * x + math.sin(a) * y, -math.sin(a) * x + math.cos(a) * y
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, y, z, position
    return c2w


def phone_sweep(n: int, target: np.ndarray, rng: np.random.Generator, width: int, height: int,
                focal: float | None = None) -> list[Camera]:
    """n cameras along a handheld sweep: yaw -70..70 deg, pitch +-25 deg (an S-curve), 35-45 cm, roll +-4 deg."""
    f = focal or 1.15 * width
    cams = []
    phase = rng.uniform(0, 2 * math.pi)
    for k in range(n):
        t = k / max(n - 1, 1)
        yaw = -70 + 140 * t + rng.normal(0, 2.0)
        pitch = 25 * math.sin(2 * math.pi * 1.5 * t + phase) * 0.9 + rng.normal(0, 1.5)
        pitch = float(np.clip(pitch, -25, 25))
        dist = 40 + 5 * math.sin(2 * math.pi * t + 2 * phase) + rng.normal(0, 0.3)
        dist = float(np.clip(dist, 35, 45))
        roll = 4 * math.sin(2 * math.pi * 2 * t + phase) + rng.normal(0, 0.5)
        yr, pr = math.radians(yaw), math.radians(pitch)
        d = np.array([math.sin(yr) * math.cos(pr), math.sin(pr), math.cos(yr) * math.cos(pr)])
        aim = target + rng.normal(0, 0.3, 3)
        c2w = look_at(aim + dist * d, aim, roll)
        cams.append(Camera(w=width, h=height, fl_x=f, fl_y=f, cx=width / 2, cy=height / 2, c2w=c2w))
    return cams


def random_lighting(rng: np.random.Generator) -> Lighting:
    """A phone flash (about 2500 cm^2-weighted units at 40 cm gives mid-grey skin) and a dim,
    asymmetric, slightly warm ambient (SH in softplus space, so it stays positive)."""
    flash = 2500.0 * rng.uniform(0.85, 1.15) * np.array([1.0, rng.uniform(0.97, 1.03), rng.uniform(0.92, 1.02)])
    sh = np.zeros((9, 3))
    base = rng.uniform(-0.45, -0.3)
    sh[0] = base * np.array([1.0, 0.97, 0.9])
    side = rng.choice([-1, 1])
    sh[3] = side * rng.uniform(0.08, 0.16) * np.array([1.0, 0.95, 0.85])  # x: one side brighter
    sh[1] = rng.uniform(0.02, 0.08)  # y: from above
    sh[2] = rng.uniform(-0.02, 0.04)
    sh[4:] = rng.normal(0, 0.01, (5, 3))
    return Lighting(flash_intensity=flash, sh=sh)


def skin_uv_mask(template: Template, resolution: int) -> np.ndarray:
    """bool [N, N]: UV texels of facial skin: the face layout minus eye openings and the inner mouth."""
    from .raster import rasterize_2d, uv_coverage

    mask = uv_coverage(template.mesh, resolution)
    uv = template.landmark_uvs
    holes = [list(range(36, 42)), list(range(42, 48)), list(range(60, 68))]
    for ids in holes:
        pts = uv[ids]
        c = pts.mean(0)
        pts = c + (pts - c) * 1.35  # dilate the contour a little
        xy = np.stack([pts[:, 0] * resolution, (1 - pts[:, 1]) * resolution], 1)
        xy = np.vstack([xy, [c[0] * resolution, (1 - c[1]) * resolution]])
        fan = np.array([[len(ids), i, (i + 1) % len(ids)] for i in range(len(ids))])
        pix, _, _ = rasterize_2d(xy, fan, resolution, resolution)
        mask.reshape(-1)[pix] = False
    return mask


def render_capture_images(mesh, cameras: list[Camera], maps: Maps, lighting: Lighting,
                          rng: np.random.Generator | None = None, noise: float = 0.0,
                          cache_dir: Path | None = None, noise_model: str = "shot") -> tuple[list[np.ndarray], list]:
    """Frames [H, W, 3] (code values, background black) of the maps under the lighting; optional sensor
    noise (SynthConfig.noise_model: "shot" or "gaussian")."""
    gbs = rasterize_views(mesh, cameras, cache_dir)
    px = PixelSet.from_gbuffers(gbs)
    mat = torch.cat([maps.diffuse, maps.specular, maps.normal, maps.roughness], 0)
    lights = Lights.from_lighting(lighting)
    with torch.no_grad():
        values = MapRenderer(px, maps.resolution).render(mat, lights)
        if rng is not None and noise > 0 and noise_model == "gaussian":
            z = torch.as_tensor(rng.standard_normal(tuple(values.shape)), dtype=values.dtype)
            values = (values + noise * z).clamp(0, 1)
        elif rng is not None and noise > 0:
            lin = decode(values, lighting.transfer)
            std = noise * torch.sqrt(lin.clamp_min(0) + 0.02)
            z = torch.as_tensor(rng.standard_normal(tuple(lin.shape)), dtype=lin.dtype)
            values = encode((lin + std * z).clamp(0, 1), lighting.transfer)
    return px.to_images(values), gbs


def make_synthetic_capture(out: str | Path, cfg: SynthConfig | None = None, template: Template | None = None,
                           force: bool = False, progress: Callable[[int, int, str], None] | None = None,
                           texture=None, extra: dict | None = None) -> Path:
    """Write a synthetic capture folder; returns its path.

    progress(step, total, message) at each stage (the Blender demo button shows it; raising from it stops
    the work there, before transforms.json, which is written last).
    texture(template, resolution, seed) -> Maps gives the true maps (default: ground_truth_maps, the prior's
    procedural skin); `extra` is merged into transforms.json's "dora_synthetic" block."""
    def stage(i: int, msg: str) -> None:
        if progress is not None:
            progress(i, 4, msg)

    cfg = cfg or SynthConfig()
    if cfg.noise_model not in ("shot", "gaussian"):
        raise SettingsError(f"synth: noise_model must be 'shot' or 'gaussian' (got {cfg.noise_model!r}).")
    out = Path(out)
    if cfg.views < 1 or cfg.width < 16 or cfg.height < 16 or cfg.map_resolution < 16:
        raise SettingsError("synth: views >= 1, width/height >= 16 and map resolution >= 16 are required.")
    if out.exists() and not out.is_dir():
        raise SettingsError(f"{out} is a file, not a folder. Fix: give the name of the capture folder to write "
                            "(it is created), not an existing file.")
    if out.exists() and any(out.iterdir()) and not force:
        raise SettingsError(f"{out} is not empty; pass --force to overwrite it, or choose another folder.")
    template = template or load_template()
    rng = np.random.default_rng(cfg.seed)
    mesh = template.random_identity(rng, cfg.identity_scale)
    stage(0, f"skin maps ({cfg.map_resolution}^2)")
    maps = (texture or ground_truth_maps)(template, cfg.map_resolution, cfg.seed)
    lighting = random_lighting(rng)
    cams = phone_sweep(cfg.views, face_centre(template, mesh), rng, cfg.width, cfg.height, cfg.focal)
    stage(1, f"rendering {cfg.views} frames {cfg.width}x{cfg.height}")
    images, gbs = render_capture_images(mesh, cams, maps, lighting, rng, cfg.noise, noise_model=cfg.noise_model)
    scene_info = {}
    if cfg.backdrop or cfg.torso:
        scene_info = {"backdrop": add_backdrop(images, gbs, cams, mesh, template, lighting, cfg)}
    stage(2, "masks")

    skin = skin_uv_mask(template, 512)
    masks = []
    for gb in gbs:
        m = np.zeros(gb.height * gb.width, dtype=bool)
        iu = np.clip((gb.uv[:, 0] * 512).astype(int), 0, 511)
        iv = np.clip(((1 - gb.uv[:, 1]) * 512).astype(int), 0, 511)
        grazing = (gb.normal * gb.view).sum(1) > 0.15
        m[gb.pix] = skin[iv, iu] & gb.front & grazing
        masks.append(m.reshape(gb.height, gb.width))

    stage(3, "writing")
    stored = lighting if cfg.write_lighting else Lighting(softplus_beta=lighting.softplus_beta,
                                                         transfer=lighting.transfer, roughness=lighting.roughness)
    write_maps(out / "gt", maps)
    write_json(out / "gt" / "lighting.json", lighting.to_json())
    write_capture(out, cams, images, mesh, masks, stored,
                  extra={"dora_synthetic": {"seed": cfg.seed, "map_resolution": cfg.map_resolution,
                                            "noise": cfg.noise, "noise_model": cfg.noise_model,
                                            "quantization_bits": 8} | scene_info | (extra or {})})
    contact_sheet(images, out / "contact_sheet.png")
    stage(4, f"wrote {out}")
    return out


def add_backdrop(images: list[np.ndarray], gbs, cams: list[Camera], mesh, template: Template, lighting: Lighting,
                 cfg: SynthConfig) -> dict:
    """Paint the backdrop (and torso) into the pixels of `images` that the mesh does not cover (in place).

    Its noise comes from a random stream of its own (seeded by cfg.seed), so the face's pixels stay bit-identical
    to a capture without a backdrop. Returns what transforms.json's "dora_synthetic" block records."""
    from .backdrop import render_backdrop, scene_for

    scene = scene_for(mesh.vertices, face_centre(template, mesh), cfg.torso, cfg.seed, cams[0].fl_x)
    rng = np.random.default_rng([cfg.seed, 0xBAC4D])
    for i, (gb, cam) in enumerate(zip(gbs, cams)):
        covered = np.zeros(gb.height * gb.width, bool)
        covered[gb.pix] = True
        vals, idx = render_backdrop(scene, cam, lighting, covered, rng, cfg.noise, cfg.noise_model, wall=cfg.backdrop)
        flat = images[i].reshape(-1, 3).copy()
        flat[idx] = vals
        images[i] = flat.reshape(images[i].shape)
    return scene.describe() | {"wall": cfg.backdrop}


def ground_truth_maps(template: Template, resolution: int, seed: int) -> Maps:
    """The subject's true maps: the procedural Light-Stage-like skin of the prior's training data
    (core/skin/), at seeds the demo prior never saw (training uses seeds from 0 upward;
    synthetic subjects use 10^6 + seed)."""
    from .skin import generate_subject

    return generate_subject(1_000_000 + int(seed), resolution, template)


def contact_sheet(images: list[np.ndarray], path: Path, thumb_width: int = 240) -> None:
    """A grid of all frames, downsized (for people to look at)."""
    from PIL import Image

    h, w = images[0].shape[:2]
    tw = min(thumb_width, w)
    th = max(1, round(h * tw / w))
    cols = min(len(images), 6)
    rows = math.ceil(len(images) / cols)
    sheet = np.zeros((rows * th, cols * tw, 3), dtype=np.float32)
    for k, img in enumerate(images):
        im = Image.fromarray((np.clip(img, 0, 1) * 255).astype(np.uint8)).resize((tw, th), Image.BILINEAR)
        r, c = divmod(k, cols)
        sheet[r * th:(r + 1) * th, c * tw:(c + 1) * tw] = np.asarray(im, dtype=np.float32) / 255
    write_image_8bit(path, sheet)
