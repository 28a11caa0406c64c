"""Reflectance maps: the in-memory layout, the prior's channel scaling, and the files.

Array conventions
- A map is a torch tensor `[C, N, N]` (float32) over the UV tile [0,1]x[0,1];
  row 0 is the top row of the image file, so texel (row i, col j) has its
  centre at u = (j + 0.5) / N, v = 1 - (i + 0.5) / N (v = 0 is the bottom row).
- `Maps.diffuse` [3, N, N] linear albedo c in [0, 1]; `Maps.specular` [1, N, N]
  specular albedo s in [0, 1] (F0 = 0.08 s); `Maps.normal` [3, N, N] unit
  tangent-space normals (MikkTSpace, OpenGL: +X along increasing u, +Y along
  increasing v, +Z out); `Maps.roughness` [1, N, N] in [0, 1].
- The prior works on 7 "model" channels in [-1, 1] (LAYOUT): diffuse sRGB
  encoded then scaled, specular linear then scaled, normal xyz as is.
  An imported prior may encode diffuse differently (LAYOUTS, e.g. WildCap's
  linear diffuse); it declares its layout and model_to_maps / maps_to_model
  take it, so the sampler, renderer and files treat every prior alike. A prior
  may also declare its own per-channel affine on top (`ModelSpace`, from its
  config's `channel_scale` / `channel_center`): the conversions apply it when given.

Files follow the table in docs/capture_format.md ("Reflectance maps").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from .errors import DoraError
from .fileio import (linear_to_srgb, read_image, srgb_to_linear, write_exr, write_png)
from .settings import DEFAULT_ROUGHNESS, MAP_FILES

# The prior's channel layout; checkpoints record it, and the sampler refuses a
# prior whose layout differs.
LAYOUT = {
    "id": "dora-7ch-v1",
    "channels": ["diffuse_r", "diffuse_g", "diffuse_b", "specular", "normal_x", "normal_y", "normal_z"],
    "scaling": {
        "diffuse": "srgb_encoded * 2 - 1",
        "specular": "linear * 2 - 1",
        "normal": "tangent-space unit xyz (MikkTSpace, OpenGL)",
    },
    "diffuse_encoding": "srgb",  # DIFFUSE_ENCODINGS: what the code reads ("scaling" is for people)
}
DIFFUSE_ENCODINGS = ("srgb", "linear")
N_CHANNELS = 7

# Every layout keeps the channel order above; they differ only in how diffuse is encoded. WildCap's prior
# (docs/prior.md, "Imported priors") was trained on linear diffuse albedo * 2 - 1; its wrapper reorders its
# channels (diffuse, normal, specular) into this order, which is exact for a diffusion model.
LAYOUTS = {
    LAYOUT["id"]: LAYOUT,
    "wildcap-7ch-v1": {
        "id": "wildcap-7ch-v1",
        "channels": LAYOUT["channels"],
        "scaling": {**LAYOUT["scaling"], "diffuse": "linear * 2 - 1"},
        "diffuse_encoding": "linear",
    },
}


def get_layout(layout: str | dict | None = None) -> dict:
    """The layout dict for an id (None: this version's LAYOUT); a dict passes through."""
    if layout is None:
        return LAYOUT
    if isinstance(layout, dict):
        return layout
    if layout not in LAYOUTS:
        raise DoraError(f"unknown channel layout {layout!r}; this version knows {', '.join(LAYOUTS)}. "
                        "Fix: use a prior written by this version of DoRA Face Capture.")
    return LAYOUTS[layout]


def diffuse_is_linear(layout: str | dict | None = None) -> bool:
    """Whether the layout's diffuse channels hold linear albedo (else sRGB-encoded), from its
    `diffuse_encoding` (one of DIFFUSE_ENCODINGS)."""
    enc = get_layout(layout).get("diffuse_encoding")
    if enc not in DIFFUSE_ENCODINGS:
        raise DoraError(f"channel layout {get_layout(layout).get('id')!r}: diffuse_encoding {enc!r} is not one of "
                        f"{', '.join(DIFFUSE_ENCODINGS)}. Fix: use a prior written by this version of DoRA Face "
                        "Capture.")
    return enc == "linear"



@dataclass
class Maps:
    diffuse: torch.Tensor
    specular: torch.Tensor
    normal: torch.Tensor
    roughness: torch.Tensor

    @property
    def resolution(self) -> int:
        return int(self.diffuse.shape[-1])

    def to(self, *args, **kwargs) -> "Maps":
        return Maps(*(t.to(*args, **kwargs) for t in (self.diffuse, self.specular, self.normal, self.roughness)))

    @staticmethod
    def constant(resolution: int, diffuse=(0.5, 0.5, 0.5), specular=0.5, roughness=DEFAULT_ROUGHNESS,
                 normal=(0.0, 0.0, 1.0), dtype=torch.float32) -> "Maps":
        n = resolution

        def full(vals):
            v = torch.as_tensor(vals, dtype=dtype).reshape(-1, 1, 1)
            return v.expand(v.shape[0], n, n).clone()

        nrm = torch.as_tensor(normal, dtype=dtype)
        return Maps(full(diffuse), full([specular]), full(nrm / nrm.norm()), full([roughness]))


# ----------------------------------------------------------------------------- model space


@dataclass(frozen=True)
class ModelSpace:
    """A prior's own channel scaling on top of LAYOUT: x_prior = (x_layout - center) * scale, per channel.

    In LAYOUT units the specular variation and the normal's fine detail are a
    few hundredths, so a denoiser trained with one loss over all channels
    spends its capacity on the diffuse map; a scale > 1 on those channels
    (with a center near their mean, so the values stay near [-1, 1]) weighs
    them up in the training loss, and makes the prior's noise schedule reach
    them at the same sigmas as the diffuse detail. Priors without
    `channel_scale` in their config have no ModelSpace (None): nothing changes.
    """

    scale: tuple[float, ...]
    center: tuple[float, ...]

    def __post_init__(self):
        if len(self.scale) != N_CHANNELS or len(self.center) != N_CHANNELS:
            raise ValueError(f"ModelSpace needs {N_CHANNELS} scales and centers (LAYOUT channels), "
                             f"got {len(self.scale)} and {len(self.center)}")
        if not all(math.isfinite(v) and v > 0 for v in self.scale):
            raise ValueError(f"ModelSpace scales must be finite and > 0, got {self.scale}")

    @staticmethod
    def of(prior_or_config) -> "ModelSpace | None":
        """The ModelSpace a prior (or its PriorConfig) declares, or None (the plain LAYOUT)."""
        cfg = getattr(prior_or_config, "config", prior_or_config)
        scale = getattr(cfg, "channel_scale", None)
        if scale is None:
            return None
        center = getattr(cfg, "channel_center", None)
        return ModelSpace(tuple(float(v) for v in scale),
                          tuple(float(v) for v in center) if center is not None else (0.0,) * len(scale))

    def _view(self, v, x: torch.Tensor) -> torch.Tensor:
        return torch.tensor(v, dtype=x.dtype, device=x.device).view(N_CHANNELS, 1, 1)  # broadcasts over [B, 7, H, W]

    def to_prior(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self._view(self.center, x)) * self._view(self.scale, x)

    def to_standard(self, x: torch.Tensor) -> torch.Tensor:
        return x / self._view(self.scale, x) + self._view(self.center, x)


def maps_to_model(maps: Maps, layout: str | dict | None = None, space: ModelSpace | None = None) -> torch.Tensor:
    """[7, N, N] in [-1, 1]: the prior's data channels (LAYOUT, or the given layout), then the prior's own
    `space` if given."""
    lin = diffuse_is_linear(layout)
    d = (maps.diffuse.clamp(0, 1) if lin else linear_to_srgb(maps.diffuse)) * 2 - 1
    s = maps.specular.clamp(0, 1) * 2 - 1
    x = torch.cat([d, s, maps.normal], dim=0)
    return x if space is None else space.to_prior(x)


def model_to_maps(x: torch.Tensor, roughness: torch.Tensor | float = DEFAULT_ROUGHNESS,
                  layout: str | dict | None = None, space: ModelSpace | None = None) -> Maps:
    """Inverse of maps_to_model, differentiable; works on `[7, H, W]` or `[B, 7, H, W]`.

    Values outside [-1, 1] (after undoing `space`) are clamped and normals
    renormalized, so any model output renders to a physically valid material.
    """
    if space is not None:
        x = space.to_standard(x)
    d = ((x[..., 0:3, :, :] + 1) * 0.5).clamp(0, 1)
    if not diffuse_is_linear(layout):
        d = srgb_to_linear(d)
    s = ((x[..., 3:4, :, :] + 1) * 0.5).clamp(0, 1)
    n = F.normalize(x[..., 4:7, :, :], dim=-3, eps=1e-6)
    if not torch.is_tensor(roughness):
        roughness = torch.full_like(s, float(roughness))
    return Maps(d, s, n, roughness)


# ----------------------------------------------------------------------------- UV grid


def uv_grid(resolution: int, row0: int = 0, col0: int = 0, size: int | tuple[int, int] | None = None,
            dtype=torch.float32) -> torch.Tensor:
    """[2, h, w] (u, v) texel centres of a window of an N x N map starting at (row0, col0)."""
    if size is None:
        size = resolution
    h, w = (size, size) if isinstance(size, int) else size
    j = torch.arange(col0, col0 + w, dtype=torch.float64)
    i = torch.arange(row0, row0 + h, dtype=torch.float64)
    u = ((j + 0.5) / resolution).expand(h, w)
    v = (1.0 - (i + 0.5) / resolution)[:, None].expand(h, w)
    return torch.stack([u, v]).to(dtype)


def resample(x: torch.Tensor, resolution: int) -> torch.Tensor:
    """Resize `[C, H, W]` to `[C, N, N]` (area-averaging down, bilinear up)."""
    if x.shape[-1] == resolution and x.shape[-2] == resolution:
        return x
    mode = "area" if x.shape[-1] > resolution else "bilinear"
    kw = {} if mode == "area" else {"align_corners": False}
    return F.interpolate(x[None], size=(resolution, resolution), mode=mode, **kw)[0]


# ----------------------------------------------------------------------------- files

# MAP_FILES (name -> (file stem, channels)) is core/settings.py's output file table.
_READ_ORDER = (".exr", ".png", ".tif", ".tiff", ".jpg", ".jpeg")


def find_map_file(folder: Path, stem: str) -> Path | None:
    for ext in _READ_ORDER:
        p = folder / f"{stem}{ext}"
        if p.is_file():
            return p
    return None


def _hwc_to_chw(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1))).float()


def read_map(folder: str | Path, name: str, resolution: int | None = None, required: bool = True) -> torch.Tensor | None:
    """Read one map by its contract name ('diffuse', 'specular', 'normal', 'roughness') as `[C, N, N]`.

    Decoding: EXR diffuse is linear, PNG/TIFF/JPEG diffuse is sRGB; normals in
    EXR are unit vectors, in integer files (n + 1) / 2; specular and roughness
    are linear. Grey files for RGB maps and RGB files for grey maps are
    accepted where unambiguous (grey -> repeated; RGB specular -> mean).
    """
    folder = Path(folder)
    stem, channels = MAP_FILES[name]
    path = find_map_file(folder, stem)
    if path is None:
        if not required:
            return None
        raise DoraError(f"{folder}: no {stem}.png/.exr/.tif found. Fix: add the {name} map "
                        f"(file names as in docs/capture_format.md, 'Reflectance maps').")
    a = read_image(path)
    if a.shape[0] != a.shape[1]:
        raise DoraError(f"{path}: the map is {a.shape[1]}x{a.shape[0]}; maps must be square (the UV tile). "
                        "Fix: export the map at N x N.")
    c = a.shape[2]
    if c == 4:
        a = a[..., :3]
        c = 3
    if channels == 3 and c == 1:
        if name == "normal":
            raise DoraError(f"{path}: a normal map needs 3 channels, found 1. Fix: export the RGB tangent-space normal map.")
        a = np.repeat(a, 3, axis=2)
    elif channels == 1 and c == 3:
        a = a.mean(axis=2, keepdims=True)
    elif c not in (1, 3) or (channels == 3 and c != 3):
        raise DoraError(f"{path}: expected {channels} channel(s), found {c}. Fix: re-export the {name} map.")
    t = _hwc_to_chw(a)
    is_float = path.suffix.lower() == ".exr"
    if name == "diffuse" and not is_float:
        t = srgb_to_linear(t)
    if name == "normal":
        if not is_float:
            t = t * 2 - 1
        t = F.normalize(t, dim=0, eps=1e-6)
    if resolution is not None and t.shape[-1] != resolution:
        t = resample(t, resolution)
        if name == "normal":
            t = F.normalize(t, dim=0, eps=1e-6)
    return t


def read_maps(folder: str | Path, resolution: int | None = None,
              default_roughness: float = DEFAULT_ROUGHNESS) -> Maps:
    """Read diffuse, specular, normal (required) and roughness (optional) from a folder."""
    d = read_map(folder, "diffuse", resolution)
    n = resolution or d.shape[-1]
    s = read_map(folder, "specular", resolution)
    nm = read_map(folder, "normal", resolution)
    sizes = {k: v.shape[-1] for k, v in (("diffuse", d), ("specular", s), ("normal", nm))}
    if resolution is None and len(set(sizes.values())) > 1:
        raise DoraError(f"{folder}: the maps have different sizes {sizes}. Fix: export them at one resolution "
                        "(or pass a resolution to resample them).")
    r = read_map(folder, "roughness", n, required=False)
    if r is None:
        r = torch.full_like(s, default_roughness)
    return Maps(d, s, nm, r)


def write_maps(folder: str | Path, maps: Maps, exr: bool = True) -> list[Path]:
    """Write the contract's map files (each atomically); returns the paths written.

    exr=False skips the two float EXRs (training datasets only need the PNGs).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)

    def hwc(t: torch.Tensor) -> np.ndarray:
        return t.detach().float().cpu().numpy().transpose(1, 2, 0)

    d = maps.diffuse.clamp(0, 1)
    nrm = F.normalize(maps.normal, dim=0, eps=1e-6)
    f = lambda name, ext: folder / f"{MAP_FILES[name][0]}{ext}"
    out = [
        (f("diffuse", ".png"), lambda p: write_png(p, hwc(linear_to_srgb(d)))),
        (f("diffuse", ".exr"), lambda p: write_exr(p, hwc(d))),
        (f("specular", ".png"), lambda p: write_png(p, hwc(maps.specular.clamp(0, 1)))),
        (f("normal", ".png"), lambda p: write_png(p, hwc((nrm + 1) * 0.5))),
        (f("normal", ".exr"), lambda p: write_exr(p, hwc(nrm))),
        (f("roughness", ".png"), lambda p: write_png(p, hwc(maps.roughness.clamp(0, 1)))),
    ]
    if not exr:
        out = [o for o in out if o[0].suffix != ".exr"]
    for path, fn in out:
        fn(path)
    return [p for p, _ in out]
