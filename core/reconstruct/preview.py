"""Preview pictures: the live diffuse preview of the sampler's estimate, re-renders of frames, preview.png."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..capture import Capture, Lighting
from ..fileio import linear_to_srgb, write_image_8bit
from ..maps import Maps, diffuse_is_linear
from ..raster import default_cache_dir, rasterize_views
from ..render import Lights, MapRenderer, PixelSet


def _diffuse_preview(x0: torch.Tensor, layout: dict | None = None, size: int = 256) -> np.ndarray:
    """uint8 [h, w, 3] sRGB preview of the diffuse channels of a model-space map (in `layout`, default ours)."""
    d = ((x0[0:3].float().cpu() + 1) * 0.5).clamp(0, 1)
    if layout is not None and diffuse_is_linear(layout):
        d = linear_to_srgb(d)
    if d.shape[-1] > size:
        d = torch.nn.functional.interpolate(d[None], size=(size, size), mode="area")[0]
    return (d.permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)



def render_views(maps: Maps, capture: Capture, indices: list[int], lighting: Lighting,
                 cache_dir: Path | None = None) -> list[np.ndarray]:
    """Re-render frames `indices` of a capture from maps (used for previews and evaluation; cache_dir: the
    G-buffer folder, default the user cache's)."""
    gbs = rasterize_views(capture.mesh, [capture.frames[i].camera for i in indices],
                          cache_dir or default_cache_dir())
    px = PixelSet.from_gbuffers(gbs)
    mat = torch.cat([maps.diffuse, maps.specular, maps.normal, maps.roughness], 0)
    with torch.no_grad():
        v = MapRenderer(px, maps.resolution).render(mat, Lights.from_lighting(lighting))
    return px.to_images(v)


def write_preview(path: Path, maps: Maps, capture: Capture, train_idx: list[int], held_idx: list[int],
                  lighting: Lighting, tile: int = 320, confidence: torch.Tensor | None = None,
                  cache_dir: Path | None = None) -> None:
    """One picture: diffuse, specular, normal (and the confidence map); then a frame next to its re-render
    (held-out if any) and the error x 4 (cache_dir: the G-buffer folder)."""
    from PIL import Image

    def fit(a: np.ndarray) -> np.ndarray:
        a = np.clip(a, 0, 1)
        im = Image.fromarray((a * 255 + 0.5).astype(np.uint8))
        w, h = im.size
        s = tile / max(w, h)
        im = im.resize((max(1, round(w * s)), max(1, round(h * s))), Image.BILINEAR)
        canvas = np.zeros((tile, tile, 3), np.float32)
        arr = np.asarray(im, np.float32) / 255
        if arr.ndim == 2:
            arr = arr[..., None]
        arr = np.broadcast_to(arr, arr.shape[:2] + (3,))
        y0, x0 = (tile - arr.shape[0]) // 2, (tile - arr.shape[1]) // 2
        canvas[y0:y0 + arr.shape[0], x0:x0 + arr.shape[1]] = arr
        return canvas

    hwc = lambda t: t.detach().cpu().numpy().transpose(1, 2, 0)
    row1 = [fit(hwc(linear_to_srgb(maps.diffuse))), fit(np.repeat(hwc(maps.specular), 3, 2)),
            fit(hwc((maps.normal + 1) / 2))]
    if confidence is not None:
        row1.append(fit(np.repeat(confidence.detach().cpu().numpy()[..., None], 3, 2)))
    view = held_idx[0] if held_idx else train_idx[len(train_idx) // 2]
    frame = capture.load_image(view)
    rendered = render_views(maps, capture, [view], lighting, cache_dir)[0]
    row2 = [fit(frame), fit(rendered), fit(np.abs(frame - rendered) * 4)]
    row2 += [np.zeros_like(row2[0])] * (len(row1) - len(row2))
    write_image_8bit(path, np.concatenate([np.concatenate(row1, 1), np.concatenate(row2, 1)], 0))
