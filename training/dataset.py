"""The patch reflectance dataset (paper Sec. 4.1): random p x p crops of scans with their UV patch.

A dataset folder holds one folder per subject, each with the contract's maps
(docs/capture_format.md, "Reflectance maps": `diffuse_albedo`, `specular_albedo`,
`normal` as PNG/EXR/TIFF, 8/16-bit or float; read by `core.maps.read_map`) in
the ICT UV layout, at any resolution. Every subject is resampled to the
prior's map resolution N and kept in memory in model space (`[7, N, N]`,
core.maps.LAYOUT, [-1, 1]) as float16 (or uint8).

A crop is (x `[7, p, p]` float32, uv `[2, p, p]`): the texels rows
row0..row0+p-1, cols col0..col0+p-1 of a map, and `core.maps.uv_grid(N, row0,
col0, p)` (texel centres, v = 0 at the bottom row). Crops whose coverage by
the template's UV mask is below `min_coverage` are never drawn.

Mirror augmentation (u -> 1 - u): the face is mirrored, not the patch alone.
A mirrored crop at (row0, col0) is the horizontally flipped crop from the
mirrored location (row0, N - p - col0) with the normal's x negated; its
condition is the uv at (row0, col0), so data and condition stay consistent.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..core.errors import DoraError
from ..core.maps import MAP_FILES, Maps, ModelSpace, find_map_file, maps_to_model, read_map, resample, uv_grid
from ..core.prior.config import PriorConfig

REQUIRED = ("diffuse", "specular", "normal")


def subject_folders(root: str | Path) -> list[Path]:
    """The subject folders of a dataset folder (sorted), or a DoraError saying what is wrong."""
    root = Path(root)
    if not root.is_dir():
        raise DoraError(f"{root}: dataset folder not found. Fix: pass a folder of subject folders "
                        "(e.g. one written by `dora make-dataset --procedural N OUT`).")
    folders = sorted(d for d in root.iterdir() if d.is_dir() and not d.name.startswith("."))
    if not folders:
        if find_map_file(root, MAP_FILES["diffuse"][0]) is not None:
            raise DoraError(f"{root}: this is one subject's folder; the dataset needs a folder of subject "
                            "folders. Fix: pass its parent folder.")
        raise DoraError(f"{root}: no subject folders in the dataset folder. Fix: put each subject's "
                        "diffuse_albedo / specular_albedo / normal maps in a folder of its own inside it.")
    return folders


def load_subject(folder: str | Path, resolution: int) -> torch.Tensor:
    """One subject's maps as `[7, N, N]` float32 in model space, resampled to N = resolution."""
    folder = Path(folder)
    missing = [MAP_FILES[n][0] for n in REQUIRED if find_map_file(folder, MAP_FILES[n][0]) is None]
    if missing:
        raise DoraError(f"{folder}: missing map(s) {', '.join(missing)} (.png/.exr/.tif). Fix: every subject "
                        "needs diffuse_albedo, specular_albedo and normal (docs/capture_format.md, 'Reflectance maps').")
    raw = {n: read_map(folder, n) for n in REQUIRED}
    sizes = {MAP_FILES[n][0]: tuple(t.shape[1:]) for n, t in raw.items()}
    if len(set(sizes.values())) > 1:
        desc = ", ".join(f"{k} {v[1]}x{v[0]}" for k, v in sizes.items())
        raise DoraError(f"{folder}: the maps have different sizes ({desc}). Fix: export all maps of a subject "
                        "at one resolution.")
    for n, t in raw.items():
        if not torch.isfinite(t).all():
            raise DoraError(f"{find_map_file(folder, MAP_FILES[n][0])}: the map contains NaN or infinite "
                            "values. Fix: re-export it.")
    d, s, nm = (resample(raw[n], resolution) for n in REQUIRED)
    nm = torch.nn.functional.normalize(nm, dim=0, eps=1e-6)
    return maps_to_model(Maps(d, s, nm, torch.zeros_like(s)))


def face_mask(resolution: int, template=None) -> torch.Tensor:
    """bool [N, N]: texels inside the template's UV layout (core.raster.uv_coverage)."""
    from ..core.mesh import load_template
    from ..core.raster import uv_coverage

    template = template or load_template()
    return torch.from_numpy(uv_coverage(template.mesh, resolution))


def crop_coverage(mask: torch.Tensor, p: int) -> torch.Tensor:
    """float [N - p + 1, N - p + 1]: the mask's mean over the p x p crop at each (row0, col0)."""
    m = mask.double()
    sat = torch.zeros(m.shape[0] + 1, m.shape[1] + 1, dtype=torch.float64)
    sat[1:, 1:] = m.cumsum(0).cumsum(1)
    s = sat[p:, p:] - sat[:-p, p:] - sat[p:, :-p] + sat[:-p, :-p]
    return (s / (p * p)).float()


def mirror_crop(x: torch.Tensor) -> torch.Tensor:
    """Flip `[..., 7, h, w]` model-space data left-right and negate the normal's x (u -> 1 - u)."""
    x = x.flip(-1).clone()
    x[..., 4, :, :] = -x[..., 4, :, :]
    return x


class ScanDataset:
    """Subjects in memory and the random crops drawn from them."""

    def __init__(self, root: str | Path, config: PriorConfig, mask: torch.Tensor | None = None,
                 progress: bool = False):
        self.root = Path(root)
        self.config = config
        # kept in LAYOUT units (the uint8 packing and the mirror's sign flip assume them); crops are mapped to
        # the prior's own channel scaling, if its config declares one, as they leave
        self.space = ModelSpace.of(config)
        self.n, self.p = config.map_resolution, config.patch_size
        self.folders = subject_folders(self.root)
        it = self.folders
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc=f"loading {self.root.name}", unit="subject", leave=False)
        self._data = [self._pack(load_subject(f, self.n)) for f in it]
        if mask is None:
            mask = face_mask(self.n) if config.min_coverage > 0 else torch.ones(self.n, self.n, dtype=torch.bool)
        if tuple(mask.shape) != (self.n, self.n):
            raise ValueError(f"mask must be [{self.n}, {self.n}], got {tuple(mask.shape)}")
        self.mask = mask.bool()
        valid = crop_coverage(self.mask, self.p) >= config.min_coverage
        if config.mirror > 0:
            valid &= valid.flip(1)  # the mirrored location must be a valid crop too
        self.positions = valid.nonzero().to(torch.int32)  # [K, 2] (row0, col0)
        if len(self.positions) == 0:
            raise DoraError(f"no {self.p}x{self.p} crop of the {self.n}x{self.n} UV layout reaches the face "
                            f"coverage {config.min_coverage}. Fix: lower min_coverage or the patch size.")

    # ------------------------------------------------------------------ storage
    def _pack(self, x: torch.Tensor) -> torch.Tensor:
        if self.config.data_storage == "uint8":
            return ((x.clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8)
        return x.to(torch.float16)

    def _unpack(self, x: torch.Tensor) -> torch.Tensor:
        if x.dtype == torch.uint8:
            return x.float() / 127.5 - 1
        return x.float()

    def __len__(self) -> int:
        return len(self._data)

    @property
    def description(self) -> dict:
        return {"folder": str(self.root), "subjects": len(self), "map_resolution": self.n,
                "patch_size": self.p, "min_coverage": self.config.min_coverage, "mirror": self.config.mirror,
                "valid_positions": len(self.positions)}

    def subject(self, i: int) -> torch.Tensor:
        """[7, N, N] float32 model-space maps of subject i (LAYOUT units, without a channel scaling)."""
        return self._unpack(self._data[i])

    # ------------------------------------------------------------------ crops
    def crop(self, i: int, row0: int, col0: int, mirror: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """(x [7, p, p] float32, uv [2, p, p]) of subject i at (row0, col0); mirrored as described above; in the
        prior's model space (LAYOUT, then the config's channel scaling if any)."""
        p, n = self.p, self.n
        if not (0 <= row0 <= n - p and 0 <= col0 <= n - p):
            raise ValueError(f"crop at ({row0}, {col0}) leaves the {n}x{n} map")
        src = n - p - col0 if mirror else col0
        x = self._unpack(self._data[i][:, row0:row0 + p, src:src + p])
        if mirror:
            x = mirror_crop(x)
        if self.space is not None:
            x = self.space.to_prior(x)
        return x, uv_grid(n, row0, col0, p)

    def use_config(self, config: PriorConfig) -> None:
        """Switch to a config that differs only in its channel scaling (train-prior's `--channel-scale auto`
        measures the data first)."""
        self.config, self.space = config, ModelSpace.of(config)

    def sample(self, batch: int, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """A random batch (x [B, 7, p, p], uv [B, 2, p, p]) of valid crops."""
        subj = torch.randint(len(self._data), (batch,), generator=generator)
        pos = self.positions[torch.randint(len(self.positions), (batch,), generator=generator)]
        flip = torch.rand(batch, generator=generator) < self.config.mirror
        xs, uvs = zip(*(self.crop(int(s), int(r), int(c), bool(f)) for s, (r, c), f in zip(subj, pos, flip)))
        return torch.stack(xs), torch.stack(uvs)


def propose_channel_space(data: ScanDataset, crops: int = 512, max_scale: float = 8.0,
                          seed: int = 0) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(channel_scale, channel_center) for PriorConfig, measured on the data: every channel's patch detail
    (std of a crop about its own mean, averaged over random crops) is brought up to the diffuse channels'
    mean detail, by a scale from 1 (never shrink) to `max_scale`; the center is the channel's mean over
    the crops, so the scaled values stay near [-1, 1]. Diffuse keeps scale 1 and center 0: its detail is
    the reference, and the sampler's previews show it unchanged. normal_z takes the mean of normal_x's and
    normal_y's scales.
    """
    g = torch.Generator().manual_seed(seed)
    subj = torch.randint(len(data), (crops,), generator=g)
    pos = data.positions[torch.randint(len(data.positions), (crops,), generator=g)]
    xs = torch.stack([data._unpack(data._data[int(s)][:, int(r):int(r) + data.p, int(c):int(c) + data.p])
                      for s, (r, c) in zip(subj, pos)]).double()            # [K, 7, p, p], LAYOUT units
    detail = (xs - xs.mean(dim=(2, 3), keepdim=True)).pow(2).mean(dim=(2, 3)).sqrt().mean(0)   # [7]
    ref = float(detail[0:3].mean())
    scale = (ref / detail.clamp_min(1e-8)).clamp(1.0, max_scale)
    center = xs.mean(dim=(0, 2, 3))
    scale[0:3], center[0:3] = 1.0, 0.0
    # normal_z's detail is second order in the tilt (1 - cos): equalising it would only hit the cap; it takes
    # the tangent channels' scale, so the normal is scaled alike in x, y and z
    scale[6] = 0.5 * (scale[4] + scale[5])
    return tuple(round(float(v), 4) for v in scale), tuple(round(float(v), 4) for v in center)


# ----------------------------------------------------------------------------- reference positions

REGIONS = ("eyebrow", "nose", "lip", "forehead", "cheek")


def reference_uvs(template=None) -> dict[str, tuple[float, float]]:
    """(u, v) centres of the five reference patches, from the template's Multi-PIE 68 landmarks.

    eyebrow: centre of one brow (18-20); nose: the tip (30); lip: the lower lip's
    middle (between 57 and 66); forehead: above the brows by the brow-eye
    distance; cheek: below the eye (36-41), halfway to the mouth corner (48).
    """
    from ..core.mesh import load_template

    lm = np.asarray((template or load_template()).landmark_uvs, dtype=np.float64)
    brows = lm[17:27].mean(0)
    eye = lm[36:42].mean(0)
    out = {
        "eyebrow": lm[18:21].mean(0),
        "nose": lm[30],
        "lip": (lm[57] + lm[66]) / 2,
        "forehead": np.array([brows[0], brows[1] + (brows[1] - eye[1])]),
        "cheek": np.array([eye[0], (eye[1] + lm[48][1]) / 2]),
    }
    return {k: (float(v[0]), float(v[1])) for k, v in out.items()}


def patch_origin(uv: tuple[float, float], resolution: int, patch: int) -> tuple[int, int]:
    """(row0, col0) of the p x p crop centred on (u, v), clamped into the map."""
    u, v = uv
    row0 = int(round((1 - v) * resolution - patch / 2))
    col0 = int(round(u * resolution - patch / 2))
    lim = resolution - patch
    return min(max(row0, 0), lim), min(max(col0, 0), lim)
