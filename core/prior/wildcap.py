"""An imported WildCap prior: k-diffusion image_v1 + WildCap's UV condition and denoiser wrapper.

WildCap (Han et al., CVPR 2026, github.com/yxuhan/WildCap, GPLv3) publishes
the DoRA authors' UV-space reflectance prior trained on GauFace. This module
reproduces exactly how their `run_wildcap.py` builds and calls it (every
convention, with the line of their code it comes from, is in docs/prior.md,
"Imported priors"), behind our prior contract:

    x0_hat = prior(x, sigma, uv)
      x     [B, 7, h, w] in the channel order of core.maps.LAYOUT (diffuse, specular, normal),
            valued as layout "wildcap-7ch-v1": diffuse LINEAR * 2 - 1, specular * 2 - 1, normal xyz
      sigma [B] or a scalar
      uv    [B, 2, h, w] raw texel-centre UVs (core.maps.uv_grid) of a window of an N x N map

Inside: their channel order (diffuse, normal, specular; a permutation, which
commutes with Gaussian noise, so it is exact), their coordinate image for the
window's texels, their denoiser wrapper (the condition channels pass through
c_in with the data; c_skip only touches the data channels), and the network
(core.prior.image_v1). The preconditioning and the condition run in float32;
only the network runs under an active autocast (its noise embedding in
float32 too).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from ..errors import DoraError, SettingsError
from ..maps import LAYOUTS
from ..mesh import ICT_TEMPLATE_ID
from .image_v1 import build_network, core_network

MODEL_TYPE = "kdiffusion-image_v1"
WILDCAP_LAYOUT = "wildcap-7ch-v1"
SUPPORTED_TYPES = ("image_v1",)
CONDITIONS = ("posenc", "coord")

# their channel k is our channel THEIRS[k]: theirs = (diffuse rgb, normal xyz, specular), run_wildcap.py sampling()
THEIRS = (0, 1, 2, 4, 5, 6, 3)
OURS = tuple(THEIRS.index(k) for k in range(7))  # our channel k is their channel OURS[k]

# k-diffusion's load_config defaults for image_v1 (config.py, defaults_image_v1 and the model defaults)
KDIFFUSION_IMAGE_V1_DEFAULTS = {
    "patch_size": 1, "augment_wrapper": True, "mapping_cond_dim": 0, "unet_cond_dim": 0, "cross_cond_dim": 0,
    "cross_attn_depths": None, "skip_stages": 0, "has_variance": False, "sigma_data": 1.0, "dropout_rate": 0.0,
}

LICENCE_NOTE = ("WildCap/DoRA prior trained on GauFace (Light-Stage scans). WildCap's code is GPLv3; the DoRA "
                "authors state their release is for personal/research/non-commercial use only. Check the authors' "
                "and GauFace's terms before any other use.")


def cond_channels(cond: str, octaves: int) -> int:
    """utils/embedder.py get_embedder(multires=L, input_dims=2): 2 + 2 * 2 * L; 'coord': 2."""
    return 2 + 4 * octaves if cond == "posenc" else 2


@dataclass
class ImportedPriorConfig:
    kdiffusion: dict[str, Any]  # their config.json, k-diffusion's image_v1 defaults merged into "model"
    cond: str = "posenc"  # their config["cond"]["type"]
    pe_octaves: int = 0  # their config["cond"]["pos_enc_freq"]
    map_resolution: int = 1024  # 4096 // uv_ds, uv_ds = 4 in their run.sh
    window: int = 768  # their native crop, rows 64:832 x cols 128:896 of the 1K map
    normal_flip_y: bool = False  # their tangent normal's y against ours (+v); see docs/prior.md
    layout: str = WILDCAP_LAYOUT
    template_id: str = ICT_TEMPLATE_ID
    model_type: str = MODEL_TYPE
    source: dict[str, Any] = field(default_factory=dict)
    licence: str = LICENCE_NOTE
    preset: str = "imported"

    @property
    def model(self) -> dict[str, Any]:
        return self.kdiffusion["model"]

    @property
    def channels(self) -> int:
        return int(self.model["input_channels"])

    @property
    def sigma_data(self) -> float:
        return float(self.model["sigma_data"])

    @property
    def sigma_min(self) -> float | None:
        v = self.model.get("sigma_min")
        return None if v is None else float(v)

    @property
    def sigma_max(self) -> float | None:
        v = self.model.get("sigma_max")
        return None if v is None else float(v)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ImportedPriorConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise SettingsError(f"unknown imported-prior field(s) {unknown}; the checkpoint was written by a newer "
                                "version. Fix: update DoRA Face Capture.")
        return cls(**d)


def config_from_kdiffusion(raw: dict[str, Any], where: str = "config.json", **kw: Any) -> ImportedPriorConfig:
    """Check a k-diffusion JSON config (WildCap's, with its "cond" section) and merge k-diffusion's defaults;
    raises SettingsError naming the file, the field and the fix."""
    if not isinstance(raw, dict) or not isinstance(raw.get("model"), dict):
        raise SettingsError(f"{where}: no \"model\" section; this is not a k-diffusion config. Fix: pass the "
                            "folder downloaded from WildCap's ENV.md link (config.json + ckpt.pth).")
    mtype = raw["model"].get("type")
    if mtype not in SUPPORTED_TYPES:
        raise SettingsError(f"{where}: model type {mtype!r} is not supported; `dora import-prior` implements "
                            f"{', '.join(SUPPORTED_TYPES)} (k-diffusion's UNet) only, not image_transformer_v1/v2 "
                            "or others. Fix: convert an image_v1 prior such as WildCap's.")
    model = {**KDIFFUSION_IMAGE_V1_DEFAULTS, **raw["model"]}
    for key in ("input_channels", "mapping_out", "depths", "channels", "self_attn_depths"):
        if key not in model:
            raise SettingsError(f"{where}: model.{key} is missing. Fix: use the config.json that came with ckpt.pth.")
    n = len(model["depths"])
    if not (len(model["channels"]) == len(model["self_attn_depths"]) == n) or n == 0:
        raise SettingsError(f"{where}: model.depths, channels and self_attn_depths need one entry per level (got "
                            f"{n}, {len(model['channels'])}, {len(model['self_attn_depths'])}).")
    if int(model["input_channels"]) != 7:
        raise SettingsError(f"{where}: model.input_channels is {model['input_channels']}; a reflectance prior has 7 "
                            "(diffuse 3, normal 3, specular 1). Fix: convert WildCap's prior.")
    if int(model["cross_cond_dim"]) or model.get("cross_attn_depths"):
        raise SettingsError(f"{where}: model.cross_cond_dim / cross_attn_depths (cross-attention) are not "
                            "supported. Fix: convert a prior without cross-attention.")
    cond = raw.get("cond")
    if not isinstance(cond, dict) or "type" not in cond:
        raise SettingsError(f"{where}: no \"cond\" section with a \"type\"; WildCap's prior is conditioned on a "
                            "UV coordinate image. Fix: use WildCap's config.json.")
    if cond["type"] not in CONDITIONS:
        why = " ('noise' is redrawn at every run by WildCap, nothing to reproduce)" if cond["type"] == "noise" else ""
        raise SettingsError(f"{where}: cond.type {cond['type']!r} is not supported{why}; choose "
                            f"{' or '.join(CONDITIONS)}.")
    octaves = 0
    if cond["type"] == "posenc":
        octaves = cond.get("pos_enc_freq")
        if not isinstance(octaves, int) or octaves < 1:
            raise SettingsError(f"{where}: cond.pos_enc_freq must be a positive integer (got {octaves!r}).")
    return ImportedPriorConfig(kdiffusion={**raw, "model": model}, cond=cond["type"], pe_octaves=octaves, **kw)


# ----------------------------------------------------------------------------- the condition


def coordinate_image(uv: torch.Tensor, cond: str, octaves: int, resolution: int) -> torch.Tensor:
    """[B, 2, h, w] texel-centre uv of an N x N map -> [B, C, h, w] float32: WildCap's CoordImage at those texels.

    Theirs (run_wildcap.py, CoordImage): xs = column / N, ys = row / N (row 0 = top, so ys grows as v falls;
    texel corners, not centres), 2 c - 1, then for 'posenc' NeRF's embedder on (x, y) - [x, y, sin(x), sin(y),
    cos(x), cos(y), sin(2x), ..., cos(2^(L-1) y)], no pi - mapped to [0, 1] and back by 2 c - 1. The same
    float32 arithmetic in the same order, so the channels match theirs to the last bit or so."""
    n = int(resolution)
    uv = uv.double()
    col = torch.round(uv[:, 0] * n - 0.5)
    row = torch.round((1.0 - uv[:, 1]) * n - 0.5)
    xs = col.float() / n
    ys = row.float() / n
    if cond == "coord":
        return torch.stack([xs, ys], dim=1) * 2 - 1
    c = torch.stack([xs, ys], dim=-1) * 2 - 1  # [B, h, w, 2]
    feats = [c]
    for k in range(octaves):
        f = float(2.0**k)
        feats += [torch.sin(c * f), torch.cos(c * f)]
    e = (torch.cat(feats, dim=-1) + 1) / 2
    return (e.permute(0, 3, 1, 2) * 2 - 1).contiguous()


def grid_resolution(uv: torch.Tensor, default: int) -> int:
    """N of the map a uv window comes from, from its texel spacing 1/N (a 1-texel window: `default`)."""
    if uv.shape[-1] > 1:
        du = float(uv[0, 0, 0, 1] - uv[0, 0, 0, 0])
    elif uv.shape[-2] > 1:
        du = float(uv[0, 1, 0, 0] - uv[0, 1, 1, 0])
    else:
        return int(default)
    return int(round(1.0 / du))


# ----------------------------------------------------------------------------- the denoiser


class ImportedPrior(nn.Module):
    """WildCap's denoiser behind our contract `prior(x, sigma, uv) -> x0_hat` (float32, our channel order)."""

    def __init__(self, config: ImportedPriorConfig):
        super().__init__()
        self.config = config
        self.layout = LAYOUTS[config.layout]
        self.cond_channels = cond_channels(config.cond, config.pe_octaves)
        self.model = build_network(config.model, self.cond_channels)  # state dict keys = theirs
        self.model.to(memory_format=torch.channels_last)  # oneDNN bf16 convolutions want it (CPU)
        self.net = core_network(self.model)
        self.net.checkpointing = True
        self.register_buffer("_theirs", torch.tensor(THEIRS), persistent=False)
        self.register_buffer("_ours", torch.tensor(OURS), persistent=False)
        self.training_info: dict[str, Any] = {}
        self.source = ""

    @property
    def sigma_data(self) -> float:
        return self.config.sigma_data

    def set_checkpointing(self, on: bool) -> None:
        """Recompute each UNet block's activations in backward (the DPS input gradient) instead of storing them."""
        self.net.checkpointing = bool(on)

    def set_weight_dtype(self, dtype: torch.dtype) -> None:
        """Keep the network's parameters in `dtype` (bf16 for bf16 autocast: no per-call weight casts, half the
        memory); buffers (Fourier frequencies, resampling kernels) stay float32."""
        for p in self.model.parameters():
            p.data = p.data.to(dtype)

    def get_scalings(self, sigma: torch.Tensor):
        """k-diffusion's layers.Denoiser.get_scalings (Karras et al. 2022, Table 1)."""
        sd = self.sigma_data
        c_skip = sd**2 / (sigma**2 + sd**2)
        c_out = sigma * sd / (sigma**2 + sd**2) ** 0.5
        c_in = 1 / (sigma**2 + sd**2) ** 0.5
        return c_skip, c_out, c_in

    def check_input(self, x: torch.Tensor, uv: torch.Tensor) -> None:
        k = self.net.downsampling
        if x.ndim != 4 or x.shape[1] != 7:
            raise ValueError(f"x must be [B, 7, h, w], got {tuple(x.shape)}")
        if uv.shape[0] != x.shape[0] or uv.shape[1] != 2 or uv.shape[2:] != x.shape[2:]:
            raise ValueError(f"uv must be [B, 2, h, w] matching x {tuple(x.shape)}, got {tuple(uv.shape)}")
        if x.shape[2] % k or x.shape[3] % k:
            raise ValueError(f"window sides must be multiples of {k} (the network's downsampling), got "
                             f"{x.shape[2]}x{x.shape[3]}")

    def forward(self, x: torch.Tensor, sigma, uv: torch.Tensor) -> torch.Tensor:
        self.check_input(x, uv)
        sigma = torch.as_tensor(sigma, device=x.device, dtype=torch.float32)
        if sigma.ndim == 0:
            sigma = sigma.expand(x.shape[0])
        sigma = sigma.reshape(x.shape[0])
        xt = x.float()[:, self._theirs]
        if self.config.normal_flip_y:  # a sign flip, like the permutation, commutes with the noise
            xt = xt * self._flip(xt)
        n = grid_resolution(uv, self.config.map_resolution)
        cond = coordinate_image(uv, self.config.cond, self.config.pe_octaves, n).to(x.device)
        c_skip, c_out, c_in = (c.reshape(-1, 1, 1, 1) for c in self.get_scalings(sigma))
        # run_wildcap.py: model(cat([xt, coord]), sigma); their Denoiser.forward scales all channels by c_in
        # and adds c_skip * input[:, :data_channel]
        inp = (torch.cat([xt, cond], dim=1) * c_in).contiguous(memory_format=torch.channels_last)
        f = self.model(inp, sigma).float()
        d = f * c_out + xt * c_skip
        if self.config.normal_flip_y:
            d = d * self._flip(d)
        return d[:, self._ours].contiguous()

    @staticmethod
    def _flip(t: torch.Tensor) -> torch.Tensor:
        s = torch.ones(1, 7, 1, 1, dtype=t.dtype, device=t.device)
        s[:, 4] = -1  # their normal y
        return s

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())


def load_strict(prior: "ImportedPrior", sd: dict[str, torch.Tensor], where) -> None:
    """Load their state dict into prior.model with no missing or unexpected keys and no shape mismatch."""
    mine = prior.model.state_dict()
    missing = sorted(set(mine) - set(sd))
    unexpected = sorted(set(sd) - set(mine))
    shapes = sorted(k for k in set(mine) & set(sd) if tuple(mine[k].shape) != tuple(sd[k].shape))
    if missing or unexpected or shapes:
        def few(ks):
            return ", ".join(ks[:3]) + (f" (+{len(ks) - 3} more)" if len(ks) > 3 else "")
        parts = [f"{len(missing)} missing ({few(missing)})" if missing else "",
                 f"{len(unexpected)} unexpected ({few(unexpected)})" if unexpected else "",
                 f"{len(shapes)} of another shape ({few(shapes)})" if shapes else ""]
        raise DoraError(f"{where}: the weights do not match the network config.json describes: "
                        f"{'; '.join(p for p in parts if p)}. Fix: keep config.json and ckpt.pth from the same "
                        "download.")
    prior.model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in sd.items()}, strict=True)
