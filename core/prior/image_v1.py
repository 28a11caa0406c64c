"""k-diffusion's `image_v1` denoiser network (Crowson; k-diffusion 0.1.1, MIT), our implementation.

Written so that a k-diffusion `state_dict()` loads into it strictly: the
module tree and the parameter and buffer names are theirs
(`timestep_embed.weight`, `mapping.0.weight`, `u_net.d_blocks.1.0.kernel`,
`u_net.u_blocks.0.1.main.2.weight`, ...; `inner_model.` in front of all of
them when the config asks for the Karras augmentation wrapper). The maths is
theirs too, checked to 1e-5 in float32 against their own `models/image_v1.py`
in tests/test_import_prior.py:

    F(x, sigma) with x [B, (C + C_cond), h, w] already scaled by c_in
    c_noise = ln(sigma) / 4 -> Fourier features -> 2 x (Linear, GELU) mapping (+ a bias-free
    Linear of the mapping condition, which is zero at inference: the 9 augmentation inputs)
    -> proj_in 1x1 -> UNet of levels (DBlock down, UBlock up with concatenated skips) -> proj_out 1x1.
    Residual blocks: (AdaGN, GELU, 3x3 conv, dropout) x 2 + 1x1 skip; self-attention where the config
    says; 'linear'-kernel anti-aliased down/upsampling with reflect padding (depthwise here, the same
    numbers as their dense diagonal convolution without its [C, C, 4, 4] weight).

Array shapes: x `[B, C_in, h, w]` with h, w multiples of `downsampling`;
sigma `[B]` float. Differences from theirs that change no number: no cross
attention (configs that need it are refused by the importer), depthwise
resampling, optional activation checkpointing of each block (for the DPS
input gradient at 1K, where the stored activations, not the weights, set the
memory).
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

# The 'linear' (bilinear) resampling kernel of k-diffusion's layers.py
_LINEAR = (1 / 8, 3 / 8, 3 / 8, 1 / 8)


def _append_dims(t: torch.Tensor, ndim: int) -> torch.Tensor:
    return t.reshape(*t.shape, *([1] * (ndim - t.ndim)))


class AdaGN(nn.Module):
    """GroupNorm, then scale (1 + w) and shift b from a Linear of the noise embedding."""

    def __init__(self, feats: int, channels: int, groups: int, eps: float = 1e-5):
        super().__init__()
        self.groups, self.eps = groups, eps
        self.mapper = nn.Linear(feats, channels * 2)

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        dtype = x.dtype  # under bf16 autocast group_norm returns float32: back to bf16 halves what is stored
        w, b = self.mapper(emb).chunk(2, dim=-1)
        x = F.group_norm(x, self.groups, eps=self.eps)
        return torch.addcmul(_append_dims(b, x.ndim), x, _append_dims(w, x.ndim) + 1).to(dtype)


class _CondSequential(nn.Sequential):
    """A Sequential whose AdaGN-bearing members also receive the noise embedding."""

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        for m in self:
            x = m(x, emb) if isinstance(m, _NEEDS_EMB) else m(x)
        return x


class ResConvBlock(nn.Module):
    """main = (AdaGN, GELU, conv3, Dropout2d, AdaGN, GELU, conv3, Dropout2d) at indices 0..7; skip = 1x1."""

    def __init__(self, feats: int, c_in: int, c_mid: int, c_out: int, group_size: int = 32, dropout: float = 0.0):
        super().__init__()
        self.main = _CondSequential(
            AdaGN(feats, c_in, max(1, c_in // group_size)), nn.GELU(), nn.Conv2d(c_in, c_mid, 3, padding=1),
            nn.Dropout2d(dropout),
            AdaGN(feats, c_mid, max(1, c_mid // group_size)), nn.GELU(), nn.Conv2d(c_mid, c_out, 3, padding=1),
            nn.Dropout2d(dropout))
        self.skip = nn.Conv2d(c_in, c_out, 1, bias=False) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        return self.main(x, emb) + self.skip(x)


class SelfAttention2d(nn.Module):
    """Global multi-head self-attention over the h*w positions (heads of c / n_head channels)."""

    def __init__(self, feats: int, c: int, n_head: int, groups: int, dropout: float = 0.0):
        super().__init__()
        if c % n_head:
            raise ValueError(f"{c} channels do not split into {n_head} heads")
        self.n_head = n_head
        self.norm_in = AdaGN(feats, c, groups)
        self.qkv_proj = nn.Conv2d(c, c * 3, 1)
        self.out_proj = nn.Conv2d(c, c, 1)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        n, c, h, w = x.shape
        qkv = self.qkv_proj(self.norm_in(x, emb))
        # channel layout of qkv: [q heads | k heads | v heads], each head c / n_head consecutive channels
        q, k, v = qkv.reshape(n, 3, self.n_head, c // self.n_head, h * w).transpose(-1, -2).unbind(1)
        y = F.scaled_dot_product_attention(q.contiguous(), k.contiguous(), v.contiguous(),
                                           dropout_p=self.dropout.p if self.training else 0.0)
        return x + self.out_proj(y.transpose(-1, -2).reshape(n, c, h, w))


class Downsample2d(nn.Module):
    def __init__(self):
        super().__init__()
        k = torch.tensor([_LINEAR])
        self.register_buffer("kernel", k.T @ k)  # persistent: it is in their state dict

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        c = x.shape[1]
        x = F.pad(x, (1, 1, 1, 1), mode="reflect")
        return F.conv2d(x, self.kernel.to(x.dtype).expand(c, 1, 4, 4), stride=2, groups=c)


class Upsample2d(nn.Module):
    def __init__(self):
        super().__init__()
        k = torch.tensor([_LINEAR]) * 2
        self.register_buffer("kernel", k.T @ k)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        c = x.shape[1]
        x = F.pad(x, (1, 1, 1, 1), mode="reflect")
        return F.conv_transpose2d(x, self.kernel.to(x.dtype).expand(c, 1, 4, 4), stride=2, padding=3, groups=c)


_NEEDS_EMB = (AdaGN, ResConvBlock, SelfAttention2d)


class DBlock(_CondSequential):
    """[0]: Downsample2d or Identity, then per layer a ResConvBlock (and a SelfAttention2d)."""

    def __init__(self, n_layers: int, feats: int, c_in: int, c_mid: int, c_out: int, downsample: bool,
                 self_attn: bool, dropout: float, group_size: int = 32, head_size: int = 64):
        mods: list[nn.Module] = [Downsample2d() if downsample else nn.Identity()]
        mods += _layers(n_layers, feats, c_in, c_mid, c_out, self_attn, dropout, group_size, head_size)
        super().__init__(*mods)


class UBlock(_CondSequential):
    """Per layer a ResConvBlock (and a SelfAttention2d), then [-1]: Upsample2d or Identity."""

    def __init__(self, n_layers: int, feats: int, c_in: int, c_mid: int, c_out: int, upsample: bool,
                 self_attn: bool, dropout: float, group_size: int = 32, head_size: int = 64):
        mods = _layers(n_layers, feats, c_in, c_mid, c_out, self_attn, dropout, group_size, head_size)
        mods.append(Upsample2d() if upsample else nn.Identity())
        super().__init__(*mods)


def _layers(n_layers, feats, c_in, c_mid, c_out, self_attn, dropout, group_size, head_size) -> list[nn.Module]:
    mods: list[nn.Module] = []
    for i in range(n_layers):
        ci = c_in if i == 0 else c_mid
        co = c_mid if i < n_layers - 1 else c_out
        mods.append(ResConvBlock(feats, ci, c_mid, co, group_size, dropout))
        if self_attn:
            mods.append(SelfAttention2d(feats, co, max(1, co // head_size), max(1, co // group_size), dropout))
    return mods


class _UNet(nn.Module):
    def __init__(self, d_blocks: list[nn.Module], u_blocks: list[nn.Module], skip_stages: int = 0):
        super().__init__()
        self.d_blocks = nn.ModuleList(d_blocks)
        self.u_blocks = nn.ModuleList(u_blocks)  # deepest level first
        self.skip_stages = skip_stages


class ImageV1(nn.Module):
    """`ImageDenoiserModelV1(c_in, feats_in, depths, channels, self_attn_depths, ...)`: F_theta."""

    def __init__(self, c_in: int, feats_in: int, depths: list[int], channels: list[int],
                 self_attn_depths: list[bool], mapping_cond_dim: int = 0, unet_cond_dim: int = 0,
                 dropout_rate: float = 0.0, patch_size: int = 1, skip_stages: int = 0, has_variance: bool = False):
        super().__init__()
        if not (len(depths) == len(channels) == len(self_attn_depths)):
            raise ValueError("depths, channels and self_attn_depths need one entry per level")
        self.c_in, self.patch_size, self.has_variance = c_in, patch_size, has_variance
        self.levels, self.skip_stages = len(depths), skip_stages
        self.checkpointing = False  # per-block activation checkpointing when gradients flow
        self.timestep_embed = _Fourier(feats_in)
        if mapping_cond_dim > 0:
            self.mapping_cond = nn.Linear(mapping_cond_dim, feats_in, bias=False)
        self.mapping = nn.Sequential(nn.Linear(feats_in, feats_in), nn.GELU(), nn.Linear(feats_in, feats_in),
                                     nn.GELU())
        top = channels[max(0, skip_stages - 1)]
        self.proj_in = nn.Conv2d((c_in + unet_cond_dim) * patch_size**2, top, 1)
        self.proj_out = nn.Conv2d(top, c_in * patch_size**2 + (1 if has_variance else 0), 1)
        d, u = [], []
        for i in range(len(depths)):
            d.append(DBlock(depths[i], feats_in, channels[max(0, i - 1)], channels[i], channels[i],
                            downsample=i > skip_stages, self_attn=self_attn_depths[i], dropout=dropout_rate))
        for i in range(len(depths)):
            u.append(UBlock(depths[i], feats_in, channels[i] * 2 if i < len(depths) - 1 else channels[i],
                            channels[i], channels[max(0, i - 1)], upsample=i > skip_stages,
                            self_attn=self_attn_depths[i], dropout=dropout_rate))
        self.u_net = _UNet(d, list(reversed(u)), skip_stages)

    @property
    def downsampling(self) -> int:
        """Input sides must be multiples of this."""
        return self.patch_size * 2 ** max(0, self.levels - 1 - self.skip_stages)

    def _block(self, block: nn.Module, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        if not (self.checkpointing and torch.is_grad_enabled() and x.requires_grad):
            return block(x, emb)
        # one residual / attention layer at a time: backward then holds one layer's activations, not a level's
        for m in block:
            x = checkpoint(m, x, emb, use_reentrant=False) if isinstance(m, _NEEDS_EMB) else m(x)
        return x

    def forward(self, x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        c_noise = sigma.log() / 4
        emb = self.timestep_embed(_append_dims(c_noise, 2))
        # The mapping condition (the augmentation wrapper's 9 inputs, all zero at inference) enters through a
        # bias-free Linear, so it adds exactly zero: skipped.
        emb = self.mapping(emb)
        if self.patch_size > 1:
            x = F.pixel_unshuffle(x, self.patch_size)
        x = self.proj_in(x)
        skips = []
        for block in self.u_net.d_blocks[self.skip_stages:]:
            x = self._block(block, x, emb)
            skips.append(x)
        for i, (block, skip) in enumerate(zip(self.u_net.u_blocks, reversed(skips))):
            if i > 0:
                x = torch.cat([x, skip], dim=1)
            x = self._block(block, x, emb)
        x = self.proj_out(x)
        if self.has_variance:
            x = x[:, :-1]
        if self.patch_size > 1:
            x = F.pixel_shuffle(x, self.patch_size)
        return x


class _Fourier(nn.Module):
    """Random Fourier features 2 pi t W^T -> (cos, sin); W [feats / 2, 1] is a persistent buffer. Always float32:
    under bf16 autocast its angles (up to ~20 rad) would be off by ~0.1 rad."""

    def __init__(self, feats: int):
        super().__init__()
        if feats % 2:
            raise ValueError("mapping_out must be even")
        self.register_buffer("weight", torch.randn(feats // 2, 1))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        with torch.autocast(t.device.type, enabled=False):
            f = 2 * math.pi * t.float() @ self.weight.float().T
            return torch.cat([f.cos(), f.sin()], dim=-1)


class AugmentWrapper(nn.Module):
    """k-diffusion's KarrasAugmentWrapper: only adds the `inner_model.` level (its inputs are zero here)."""

    def __init__(self, model: ImageV1):
        super().__init__()
        self.inner_model = model

    def forward(self, x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        return self.inner_model(x, sigma)


def build_network(model_cfg: dict[str, Any], cond_channels: int) -> nn.Module:
    """The network a (defaults-merged) k-diffusion image_v1 `model` config describes, as WildCap builds it:
    `unet_cond_dim` = the condition's channels, 9 more mapping inputs with the augmentation wrapper."""
    net = ImageV1(
        int(model_cfg["input_channels"]), int(model_cfg["mapping_out"]), [int(d) for d in model_cfg["depths"]],
        [int(c) for c in model_cfg["channels"]], [bool(a) for a in model_cfg["self_attn_depths"]],
        mapping_cond_dim=int(model_cfg["mapping_cond_dim"]) + (9 if model_cfg["augment_wrapper"] else 0),
        unet_cond_dim=cond_channels, dropout_rate=float(model_cfg["dropout_rate"]),
        patch_size=int(model_cfg["patch_size"]), skip_stages=int(model_cfg["skip_stages"]),
        has_variance=bool(model_cfg["has_variance"]))
    return AugmentWrapper(net) if model_cfg["augment_wrapper"] else net


def core_network(model: nn.Module) -> ImageV1:
    return model.inner_model if isinstance(model, AugmentWrapper) else model
