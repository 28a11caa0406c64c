"""The EDM-preconditioned denoiser (Karras et al. 2022, Table 1), in k-diffusion's `Denoiser` shape.

    D(x; sigma, uv) = c_skip(sigma) x + c_out(sigma) F_theta(c_in(sigma) x ++ cond(uv), c_noise(sigma))

    c_skip = sigma_data^2 / (sigma^2 + sigma_data^2)
    c_out  = sigma sigma_data / sqrt(sigma^2 + sigma_data^2)
    c_in   = 1 / sqrt(sigma^2 + sigma_data^2)
    c_noise = ln(sigma) / 4

Training: ln(sigma) ~ N(P_mean, P_std^2), loss lambda(sigma) |D(x0 + sigma n) - x0|^2
with lambda = (sigma^2 + sigma_data^2) / (sigma sigma_data)^2 = 1 / c_out^2, computed
(as k-diffusion does) as |F - (x0 - c_skip x) / c_out|^2, which is the same number.

Tensors: x `[B, 7, h, w]` in model space [-1, 1] (core.maps.LAYOUT), sigma `[B]`
(or a scalar), uv `[B, 2, h, w]` raw texel-centre UVs (core.maps.uv_grid). The
preconditioning runs in float32; only F_theta runs under an active autocast.
"""

from __future__ import annotations

import torch
from torch import nn

from .condition import cond_channels, encode_uv
from .config import PriorConfig
from .unet import UNet


def append_dims(t: torch.Tensor, ndim: int) -> torch.Tensor:
    return t.reshape(*t.shape, *([1] * (ndim - t.ndim)))


class Prior(nn.Module):
    """The UV-conditioned patch prior: `prior(x, sigma, uv) -> x0_hat` (float32)."""

    def __init__(self, config: PriorConfig):
        super().__init__()
        self.config = config
        self.cond_channels = cond_channels(config.cond, config.pe_octaves)
        self.inner = UNet(config, config.channels + self.cond_channels, config.channels)
        # channels_last: oneDNN's bf16 convolutions run about 2x faster on it (CPU); also what CUDA prefers.
        # fp32 on a CPU without bf16 may prefer the other: `set_memory_format` (the pipeline's choice, measured
        # by `dora bench denoiser`)
        self.memory_format = torch.channels_last
        self.inner.to(memory_format=self.memory_format)

    def set_memory_format(self, memory_format: torch.memory_format) -> "Prior":
        """The U-Net's weights and inputs in `memory_format` (torch.channels_last or torch.contiguous_format);
        the outputs are the same numbers up to float rounding."""
        self.memory_format = memory_format
        self.inner.to(memory_format=memory_format)
        return self

    @property
    def sigma_data(self) -> float:
        return float(self.config.sigma_data)

    def get_scalings(self, sigma: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(c_skip, c_out, c_in) for sigma (any shape), float32 or the dtype of a float64 sigma."""
        sigma = torch.as_tensor(sigma)
        if sigma.dtype != torch.float64:
            sigma = sigma.float()
        sd = self.sigma_data
        c_skip = sd**2 / (sigma**2 + sd**2)
        c_out = sigma * sd / (sigma**2 + sd**2) ** 0.5
        c_in = 1 / (sigma**2 + sd**2) ** 0.5
        return c_skip, c_out, c_in

    def _sigma(self, sigma, x: torch.Tensor) -> torch.Tensor:
        sigma = torch.as_tensor(sigma, device=x.device, dtype=torch.float32)
        if sigma.ndim == 0:
            sigma = sigma.expand(x.shape[0])
        return sigma.reshape(x.shape[0])

    def check_input(self, x: torch.Tensor, uv: torch.Tensor) -> None:
        k = self.config.downsampling
        if x.ndim != 4 or x.shape[1] != self.config.channels:
            raise ValueError(f"x must be [B, {self.config.channels}, h, w], got {tuple(x.shape)}")
        if uv.shape[0] != x.shape[0] or uv.shape[1] != 2 or uv.shape[2:] != x.shape[2:]:
            raise ValueError(f"uv must be [B, 2, h, w] matching x {tuple(x.shape)}, got {tuple(uv.shape)}")
        if x.shape[2] % k or x.shape[3] % k:
            raise ValueError(f"patch sides must be multiples of {k} (the UNet's downsampling), got "
                             f"{x.shape[2]}x{x.shape[3]}")

    def forward(self, x: torch.Tensor, sigma, uv: torch.Tensor) -> torch.Tensor:
        self.check_input(x, uv)
        x = x.float()
        sigma = self._sigma(sigma, x)
        c_skip, c_out, c_in = (append_dims(c, x.ndim) for c in self.get_scalings(sigma))
        f = self._inner(x * c_in, sigma, uv)
        return (c_skip * x + c_out * f).contiguous()

    def _inner(self, x_in: torch.Tensor, sigma: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
        """F_theta(c_in x ++ cond(uv), ln(sigma) / 4) as float32."""
        cond = encode_uv(uv, self.config.cond, self.config.pe_octaves)
        if self.config.cond_scale != 1.0:
            cond = cond * self.config.cond_scale
        net_in = torch.cat([x_in, cond], dim=1)
        net_in = net_in.contiguous(memory_format=self.memory_format)
        return self.inner(net_in, sigma.log() / 4).float()

    def loss(self, x0: torch.Tensor, uv: torch.Tensor, sigma: torch.Tensor | None = None,
             noise: torch.Tensor | None = None, generator: torch.Generator | None = None) -> torch.Tensor:
        """The EDM training loss (scalar). sigma [B] and noise like x0 are drawn when not given."""
        self.check_input(x0, uv)
        x0 = x0.float()
        dev = generator.device if generator is not None else x0.device
        if sigma is None:
            rnd = torch.randn(x0.shape[0], generator=generator, device=dev)
            sigma = (rnd * self.config.p_std + self.config.p_mean).exp()
        if noise is None:
            noise = torch.randn(x0.shape, generator=generator, device=dev)
        sigma, noise = self._sigma(sigma, x0), noise.to(x0.device, torch.float32)
        c_skip, c_out, c_in = (append_dims(c, x0.ndim) for c in self.get_scalings(sigma))
        x_t = x0 + noise * append_dims(sigma, x0.ndim)
        f = self._inner(x_t * c_in, sigma, uv)
        target = (x0 - c_skip * x_t) / c_out
        return (f - target).pow(2).mean()

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())
