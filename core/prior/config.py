"""One config dataclass for the prior: data layout, condition, network size, training recipe.

A checkpoint stores the whole `PriorConfig` as JSON in its safetensors
metadata, so a file describes itself (map resolution, patch size, channel
layout, condition, sigma_data, template). Presets:

- `tiny`: tests, milliseconds per step on CPU (128^2 maps, 16^2 patches).
- `demo`: the shipped CPU prior (1K maps, 64^2 patches, about 1 GFLOP per 64^2 forward).
- `paper`: the paper's setting (4K maps, 256^2 patches, k-diffusion image_v1 size), for GPUs.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any

from ..errors import SettingsError
from ..maps import LAYOUT, N_CHANNELS
from ..mesh import ICT_TEMPLATE_ID

CONDITIONS = ("posenc", "raw_uv", "none")


@dataclass
class PriorConfig:
    preset: str = "demo"
    # ---- data
    map_resolution: int = 1024  # N: the maps the prior was trained on (and is meant for)
    patch_size: int = 64  # p: the training crop
    layout: str = LAYOUT["id"]  # core.maps.LAYOUT: channels and their scaling to [-1, 1]
    channels: int = N_CHANNELS
    template_id: str = ICT_TEMPLATE_ID  # the UV layout the condition refers to
    # ---- condition (paper Sec. 4.2: NeRF positional encoding of the UV patch)
    cond: str = "posenc"  # "posenc" | "raw_uv" (w/o pos. enc.) | "none" (w/o UV cond.)
    pe_octaves: int = 6  # L: sin/cos(2^k pi uv), k < L
    cond_scale: float = 1.0  # the encoded condition is multiplied by this before the UNet
    # ---- EDM (Karras et al. 2022)
    sigma_data: float = 0.5
    p_mean: float = -1.2
    p_std: float = 1.2
    # ---- UNet (k-diffusion image_v1 style)
    widths: tuple[int, ...] = (32, 64, 128, 128)  # channels per level; level i is at 1/2^i resolution
    depths: tuple[int, ...] = (1, 1, 2, 1)  # residual blocks per level, in the down and in the up path
    attn: tuple[bool, ...] = (False, False, False, True)  # self-attention after each block of a level
    feats: int = 128  # noise embedding width (Fourier features + mapping MLP)
    mapping_layers: int = 2
    group_size: int = 16  # GroupNorm groups = channels // group_size
    head_size: int = 64
    dropout: float = 0.0
    # ---- training recipe (defaults of `dora train-prior`)
    batch: int = 32  # global batch (split over processes)
    lr: float = 2e-4
    warmup_steps: int = 200
    weight_decay: float = 1e-3
    betas: tuple[float, float] = (0.95, 0.999)
    grad_clip: float = 1.0
    ema_power: float = 2 / 3  # k-diffusion EMAWarmup: decay = 1 - (1 + step)^-power, capped
    ema_max: float = 0.999
    min_coverage: float = 0.75  # reject crops whose face (UV mask) coverage is lower (eye, mouth slits, borders)
    mirror: float = 0.5  # probability of the u -> 1 - u mirror augmentation (the ICT layout is symmetric)
    data_storage: str = "float16"  # "float16" | "uint8": how the dataset keeps maps in memory
    # ---- the prior's own channel scaling on top of LAYOUT (core.maps.ModelSpace): x = (x_layout - center) * scale.
    # None (the default, and every checkpoint written before it existed): plain LAYOUT.
    channel_scale: tuple[float, ...] | None = None
    channel_center: tuple[float, ...] | None = None
    # ---- description of the data the weights were trained on (filled in by train-prior)
    data_description: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.widths = tuple(int(w) for w in self.widths)
        self.depths = tuple(int(d) for d in self.depths)
        self.attn = tuple(bool(a) for a in self.attn)
        self.betas = tuple(float(b) for b in self.betas)
        if self.channel_scale is not None:
            self.channel_scale = tuple(float(v) for v in self.channel_scale)
        if self.channel_center is not None:
            self.channel_center = tuple(float(v) for v in self.channel_center)
        self.validate()

    # ------------------------------------------------------------------ checks
    def validate(self) -> None:
        if self.cond not in CONDITIONS:
            raise SettingsError(f"PriorConfig.cond = {self.cond!r}; choose one of {', '.join(CONDITIONS)}.")
        if not (len(self.widths) == len(self.depths) == len(self.attn)) or not self.widths:
            raise SettingsError("PriorConfig.widths, depths and attn need one entry per UNet level "
                                f"(got {len(self.widths)}, {len(self.depths)}, {len(self.attn)}).")
        if any(w % self.group_size for w in self.widths):
            raise SettingsError(f"PriorConfig.widths {self.widths} must be multiples of group_size {self.group_size}.")
        if self.patch_size % self.downsampling or self.map_resolution < self.patch_size:
            raise SettingsError(f"PriorConfig.patch_size {self.patch_size} must be a multiple of the UNet's total "
                                f"downsampling {self.downsampling} and at most map_resolution {self.map_resolution}.")
        if self.pe_octaves < 0:
            raise SettingsError("PriorConfig.pe_octaves must be >= 0.")
        if self.data_storage not in ("float16", "uint8"):
            raise SettingsError("PriorConfig.data_storage must be 'float16' or 'uint8'.")
        if self.channel_center is not None and self.channel_scale is None:
            raise SettingsError("PriorConfig.channel_center needs channel_scale too (or neither).")
        for name in ("channel_scale", "channel_center"):
            v = getattr(self, name)
            if v is not None and len(v) != self.channels:
                raise SettingsError(f"PriorConfig.{name} has {len(v)} values; it needs one per channel "
                                    f"({self.channels}, LAYOUT order).")
        if self.channel_scale is not None and not all(math.isfinite(v) and v > 0 for v in self.channel_scale):
            raise SettingsError(f"PriorConfig.channel_scale {list(self.channel_scale)}: every scale must be a "
                                "finite number > 0.")

    @property
    def downsampling(self) -> int:
        """Patch sides must be multiples of this (2^(levels - 1))."""
        return 2 ** (len(self.widths) - 1)

    # ------------------------------------------------------------------ (de)serialization
    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        for k in ("channel_scale", "channel_center"):  # off: written as before they existed (older versions read it)
            if d[k] is None:
                del d[k]
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PriorConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise SettingsError(f"unknown PriorConfig field(s) {unknown}; the checkpoint was written by a newer "
                                "version. Fix: update DoRA Face Capture.")
        return cls(**d)

    def replace(self, **changes: Any) -> "PriorConfig":
        return dataclasses.replace(self, **changes)


PRESETS: dict[str, dict[str, Any]] = {
    "tiny": dict(map_resolution=128, patch_size=16, widths=(16, 32), depths=(1, 1), attn=(False, True),
                 feats=32, group_size=8, head_size=16, pe_octaves=4, batch=16, lr=1e-3, warmup_steps=20,
                 ema_max=0.99),
    "demo": dict(),
    # k-diffusion's image_v1 256^2 configs: 6 levels, attention at 16^2 and 8^2.
    "paper": dict(map_resolution=4096, patch_size=256, widths=(128, 256, 256, 512, 512, 512),
                  depths=(2, 2, 2, 2, 4, 4), attn=(False, False, False, False, True, True), feats=256,
                  group_size=32, pe_octaves=8, batch=96, lr=1e-4, warmup_steps=2000, ema_max=0.9999,
                  data_storage="uint8"),
}


def get_config(preset: str = "demo", **overrides: Any) -> PriorConfig:
    if preset not in PRESETS:
        raise SettingsError(f"unknown prior preset {preset!r}; choose one of {', '.join(PRESETS)}.")
    return PriorConfig(preset=preset, **{**PRESETS[preset], **overrides})
