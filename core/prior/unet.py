"""The denoiser network F_theta: a UNet after k-diffusion's image_v1 (Crowson), fully convolutional.

`UNet(x, c_noise) -> F` with x `[B, C_in, h, w]` (the preconditioned data
c_in * x_t concatenated with the UV condition) and c_noise `[B]`
(EDM: ln(sigma) / 4); h and w any multiple of 2^(levels - 1).

What it keeps from image_v1: residual conv blocks whose GroupNorms are
modulated by the noise embedding (AdaGN: Fourier features of c_noise ->
mapping MLP -> per-block scale and shift), self-attention only at the levels
flagged in the config (the demo prior: the bottleneck only, since a 320^2
patch has 25x the tokens of a 64^2 one), skip connections by concatenation,
linear-kernel (anti-aliased) down- and upsampling with reflect padding, and a
zero-initialised output projection (F = 0 at init, so D = c_skip x).
Differences: SiLU instead of GELU; no dropout by default; no cross-attention.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .config import PriorConfig


class FourierFeatures(nn.Module):
    """Random Fourier features of a scalar, computed in float32 even under autocast."""

    def __init__(self, out_features: int, std: float = 1.0):
        super().__init__()
        self.register_buffer("weight", torch.randn(out_features // 2, 1) * std)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        with torch.autocast(t.device.type, enabled=False):
            f = 2 * math.pi * t.float()[:, None] @ self.weight.float().T
            return torch.cat([f.cos(), f.sin()], dim=-1)


class MappingNet(nn.Sequential):
    def __init__(self, feats: int, n_layers: int = 2):
        layers = []
        for _ in range(n_layers):
            lin = nn.Linear(feats, feats)
            nn.init.orthogonal_(lin.weight)
            layers += [lin, nn.SiLU()]
        super().__init__(*layers)


class AdaGN(nn.Module):
    """GroupNorm whose scale and shift come from the noise embedding."""

    def __init__(self, feats: int, channels: int, groups: int, eps: float = 1e-5):
        super().__init__()
        self.groups, self.eps = groups, eps
        self.mapper = nn.Linear(feats, channels * 2)
        nn.init.zeros_(self.mapper.weight)
        nn.init.zeros_(self.mapper.bias)

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        scale, shift = self.mapper(emb).chunk(2, dim=-1)
        x = F.group_norm(x, self.groups, eps=self.eps)
        return torch.addcmul(shift[..., None, None].to(x.dtype), x, (scale[..., None, None] + 1).to(x.dtype))


class ResConvBlock(nn.Module):
    def __init__(self, feats: int, c_in: int, c_out: int, group_size: int, dropout: float = 0.0):
        super().__init__()
        self.norm1 = AdaGN(feats, c_in, max(1, c_in // group_size))
        self.conv1 = nn.Conv2d(c_in, c_out, 3, padding=1)
        self.norm2 = AdaGN(feats, c_out, max(1, c_out // group_size))
        self.drop = nn.Dropout2d(dropout) if dropout > 0 else nn.Identity()
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1)
        self.skip = nn.Conv2d(c_in, c_out, 1, bias=False) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.silu(self.norm1(x, emb)))
        h = self.conv2(self.drop(F.silu(self.norm2(h, emb))))
        return self.skip(x) + h


class SelfAttention2d(nn.Module):
    def __init__(self, feats: int, c: int, n_heads: int, group_size: int):
        super().__init__()
        self.n_heads = n_heads
        self.norm = AdaGN(feats, c, max(1, c // group_size))
        self.qkv = nn.Conv2d(c, c * 3, 1)
        self.out = nn.Conv2d(c, c, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        qkv = self.qkv(self.norm(x, emb)).view(b, 3, self.n_heads, c // self.n_heads, h * w)
        # contiguous [B, heads, hw, d]: the CPU flash kernel (bf16 too) needs it, else SDPA falls back to math
        q, k, v = qkv.transpose(-1, -2).contiguous().unbind(1)
        y = F.scaled_dot_product_attention(q, k, v)
        y = y.transpose(-1, -2).reshape(b, c, h, w)
        return x + self.out(y)


_LINEAR_KERNEL = (1 / 8, 3 / 8, 3 / 8, 1 / 8)


class Downsample2d(nn.Module):
    """k-diffusion's 'linear' anti-aliased stride-2 downsampling (depthwise, reflect padding)."""

    def __init__(self):
        super().__init__()
        k = torch.tensor([_LINEAR_KERNEL])
        self.register_buffer("kernel", (k.T @ k)[None, None], persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        c = x.shape[1]
        x = F.pad(x, (1, 1, 1, 1), mode="reflect")
        return F.conv2d(x, self.kernel.to(x.dtype).expand(c, 1, 4, 4), stride=2, groups=c)


class Upsample2d(nn.Module):
    """x2 bilinear upsampling: the transposed 'linear' kernel [1/4, 3/4, 3/4, 1/4] with edge clamping."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)


class Level(nn.Module):
    """The blocks of one resolution level, in the down or the up path."""

    def __init__(self, n: int, feats: int, c_in: int, c_out: int, attn: bool, cfg: PriorConfig,
                 down: bool = False, up: bool = False):
        super().__init__()
        self.down = Downsample2d() if down else None
        self.blocks = nn.ModuleList()
        for i in range(n):
            ci = c_in if i == 0 else c_out
            self.blocks.append(ResConvBlock(feats, ci, c_out, cfg.group_size, cfg.dropout))
            if attn:
                self.blocks.append(SelfAttention2d(feats, c_out, max(1, c_out // cfg.head_size), cfg.group_size))
        self.up = Upsample2d() if up else None

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        if self.down is not None:
            x = self.down(x)
        for b in self.blocks:
            x = b(x, emb)
        if self.up is not None:
            x = self.up(x)
        return x


class UNet(nn.Module):
    def __init__(self, cfg: PriorConfig, c_in: int, c_out: int):
        super().__init__()
        w, d, a = cfg.widths, cfg.depths, cfg.attn
        n = len(w)
        self.timestep_embed = FourierFeatures(cfg.feats)
        self.mapping = MappingNet(cfg.feats, cfg.mapping_layers)
        self.proj_in = nn.Conv2d(c_in, w[0], 1)
        self.down = nn.ModuleList(
            Level(d[i], cfg.feats, w[max(0, i - 1)], w[i], a[i], cfg, down=i > 0) for i in range(n))
        # up[i] takes the level's skip (concatenated, except at the bottom) and ends at level i - 1.
        self.up = nn.ModuleList(
            Level(d[i], cfg.feats, w[i] * 2 if i < n - 1 else w[i], w[max(0, i - 1)], a[i], cfg, up=i > 0)
            for i in range(n))
        self.proj_out = nn.Conv2d(w[0], c_out, 1)
        nn.init.zeros_(self.proj_out.weight)
        nn.init.zeros_(self.proj_out.bias)

    def forward(self, x: torch.Tensor, c_noise: torch.Tensor) -> torch.Tensor:
        emb = self.mapping(self.timestep_embed(c_noise))
        x = self.proj_in(x)
        skips = []
        for level in self.down:
            x = level(x, emb)
            skips.append(x)
        n = len(self.up)
        for i in reversed(range(n)):
            if i < n - 1:
                x = torch.cat([x, skips[i]], dim=1)
            x = self.up[i](x, emb)
        return self.proj_out(x)
