"""Deterministic samplers in EDM's sigma parameterization (Karras et al. 2022).

The denoiser contract, shared by training, sampling and guidance, is
`model(x, sigma, **extra) -> x0_hat` with x `[B, C, H, W]` and sigma `[B]`.
A sampler is a plain function `(model, x, sigmas, extra_args, callback)`; the
callback receives a dict {"i", "x", "sigma", "sigma_next", "denoised"} after
every step (the place for progress, cancel and previews).

DDIM with eta = 0 in this parameterization (x_t = x_0 + sigma_t * eps) is
x_{t-1} = x0_hat + (sigma_{t-1} / sigma_t) * (x_t - x0_hat), which is also the
Euler step of EDM's probability-flow ODE.
"""

from __future__ import annotations

from typing import Any, Callable

import torch

SIGMA_MIN = 0.002
SIGMA_MAX = 80.0
RHO = 7.0


def karras_sigmas(steps: int, sigma_min: float = SIGMA_MIN, sigma_max: float = SIGMA_MAX, rho: float = RHO,
                  device: str | torch.device = "cpu") -> torch.Tensor:
    """[steps + 1] noise levels, EDM Eq. 5, from sigma_max down to sigma_min, then a final 0."""
    if steps < 1:
        raise ValueError("steps must be >= 1")
    ramp = torch.linspace(0, 1, steps, dtype=torch.float64)
    if steps == 1:
        ramp = torch.zeros(1, dtype=torch.float64)
    inv = sigma_max ** (1 / rho) + ramp * (sigma_min ** (1 / rho) - sigma_max ** (1 / rho))
    sig = inv**rho
    return torch.cat([sig, sig.new_zeros(1)]).float().to(device)


def ddim_step(x: torch.Tensor, denoised: torch.Tensor, sigma: float | torch.Tensor,
              sigma_next: float | torch.Tensor) -> torch.Tensor:
    """One deterministic DDIM (eta = 0) step from sigma to sigma_next."""
    ratio = sigma_next / sigma
    return denoised + ratio * (x - denoised)


@torch.no_grad()
def sample_ddim(model: Callable[..., torch.Tensor], x: torch.Tensor, sigmas: torch.Tensor,
                extra_args: dict[str, Any] | None = None,
                callback: Callable[[dict[str, Any]], None] | None = None) -> torch.Tensor:
    """Deterministic DDIM sampling; `x` is the initial noise already scaled by sigmas[0]."""
    extra_args = extra_args or {}
    s_in = x.new_ones(x.shape[0])
    for i in range(len(sigmas) - 1):
        sigma, sigma_next = sigmas[i], sigmas[i + 1]
        denoised = model(x, sigma * s_in, **extra_args)
        x = ddim_step(x, denoised, sigma, sigma_next)
        if callback is not None:
            callback({"i": i, "x": x, "sigma": float(sigma), "sigma_next": float(sigma_next), "denoised": denoised})
    return x


def initial_noise(shape: tuple[int, ...], sigma_max: float, seed: int, device: str | torch.device = "cpu",
                  dtype=torch.float32) -> torch.Tensor:
    """sigma_max * N(0, I) from a seeded CPU generator (identical on every device)."""
    g = torch.Generator(device="cpu").manual_seed(int(seed))
    return (torch.randn(shape, generator=g, dtype=torch.float32) * float(sigma_max)).to(device=device, dtype=dtype)

