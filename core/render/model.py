"""The image formation model (paper Sec. 5.1, Eq. light_model; docs/capture_format.md, "The image formation
model"): the co-located flash with the Disney BRDF and the ambient SH in SoftPlus space, and the transfer
function to code values.

    l_o     = l_flash + l_amb
    l_flash = L / |x - o|^2 * f_pbr(l, v, n, c, s, r) * max(n . l, 0)     (co-located: l = v)
    l_amb   = c * softplus_beta(sum_k K_k Y_k(n))
    pixel   = transfer(clamp(l_o, 0, 1))

`shade` is the eager reference of the model: render/fused.py computes the same values and gradients in one
pass (its tests hold it to `shade`).

Arrays: a per-pixel material is `[K, 8]` (diffuse c 3 linear, specular s 1, tangent-space normal t 3, need not
be unit, roughness r 1); pixel values `[K, 3]` code values (after the transfer function).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..fileio import linear_to_srgb
from .pixels import PixelSet

MATERIAL_CHANNELS = 8  # diffuse 3, specular 1, normal 3, roughness 1

# Real SH basis up to degree 2, order k = l^2 + l + m (docs/capture_format.md).
SH_C0 = 0.282095
SH_C1 = 0.488603
SH_C2 = 1.092548
SH_C3 = 0.315392
SH_C4 = 0.546274


def sh_basis(n: torch.Tensor) -> torch.Tensor:
    """[K, 9] real spherical harmonics Y_0..Y_8 of unit world-space normals n [K, 3]."""
    x, y, z = n.unbind(-1)
    return torch.stack([
        torch.full_like(x, SH_C0),
        SH_C1 * y,
        SH_C1 * z,
        SH_C1 * x,
        SH_C2 * x * y,
        SH_C2 * y * z,
        SH_C3 * (3 * z * z - 1),
        SH_C2 * x * z,
        SH_C4 * (x * x - y * y),
    ], dim=-1)


def softplus_beta(t: torch.Tensor, beta: float) -> torch.Tensor:
    """log(1 + exp(beta t)) / beta."""
    return F.softplus(t, beta=beta, threshold=30.0)


def disney_brdf(n_dot_l, n_dot_v, n_dot_h, l_dot_h, c, s, r):
    """f_pbr: Burley diffuse + GGX specular (Smith G, Schlick F, F0 = 0.08 s, alpha = r^2).

    Cosines are [K, 1] (clamped here to avoid the 1/(n.l n.v) pole), c [K, 3], s and r [K, 1].
    Returns [K, 3] (1/sr).
    """
    eps = 1e-4
    ndl = n_dot_l.clamp(eps, 1.0)
    ndv = n_dot_v.clamp(eps, 1.0)
    ndh = n_dot_h.clamp(0.0, 1.0)
    ldh = torch.as_tensor(l_dot_h, dtype=c.dtype, device=c.device).clamp(0.0, 1.0)
    fd90 = 0.5 + 2.0 * r * ldh * ldh
    diffuse = c / math.pi * (1 + (fd90 - 1) * (1 - ndl) ** 5) * (1 + (fd90 - 1) * (1 - ndv) ** 5)
    alpha = r * r
    a2 = alpha * alpha
    d = a2 / (math.pi * (ndh * ndh * (a2 - 1) + 1) ** 2)

    def g1(ndw):
        return 2.0 / (1.0 + torch.sqrt(1.0 + a2 * (1.0 / (ndw * ndw) - 1.0)))

    f0 = 0.08 * s
    fres = f0 + (1 - f0) * (1 - ldh) ** 5
    spec = d * g1(ndl) * g1(ndv) * fres / (4 * ndl * ndv)
    return diffuse + spec


def encode(x: torch.Tensor, transfer: str | float) -> torch.Tensor:
    """transfer(clamp(x, 0, 1)): "srgb" (IEC 61966-2-1) or a display gamma g (x^(1/g))."""
    if transfer == "srgb":
        return linear_to_srgb(x)
    return x.clamp(1e-8, 1.0) ** (1.0 / float(transfer))


def decode(x: torch.Tensor, transfer: str | float) -> torch.Tensor:
    from ..fileio import srgb_to_linear

    if transfer == "srgb":
        return srgb_to_linear(x)
    return x.clamp(0.0, 1.0) ** float(transfer)



@dataclass
class Lights:
    """Lighting as tensors (differentiable for lighting estimation)."""

    flash: torch.Tensor  # [3]
    sh: torch.Tensor  # [9, 3]
    beta: float = 10.0
    transfer: str | float = "srgb"

    @staticmethod
    def from_lighting(lt, device="cpu", dtype=torch.float32) -> "Lights":
        """From a `core.capture.Lighting` (whose flash and sh must be set)."""
        if lt.flash_intensity is None or lt.sh is None:
            raise ValueError("lighting is incomplete: estimate flash_intensity and sh first")
        return Lights(torch.as_tensor(np.asarray(lt.flash_intensity), dtype=dtype, device=device),
                      torch.as_tensor(np.asarray(lt.sh), dtype=dtype, device=device),
                      float(lt.softplus_beta), lt.transfer)


# ============================================================================ pixels


def shade(material: torch.Tensor, px: PixelSet, lights: Lights, flash_only: bool = False) -> torch.Tensor:
    """Encoded pixel values [K, 3] for per-pixel material [K, 8] (c3, s1, t3, r1).

    The co-located flash makes l = v = h, so n.l = n.v = n.h and l.h = 1:
    F_D90 = 0.5 + 2 r, both Burley factors are equal, and Schlick's F = F0.
    `disney_brdf` is the general form; a test checks that both agree.
    """
    # split, not four slices: one cat in backward instead of a zero-filled [K, 8] gradient per slice
    c, s, t, r = material.split([3, 1, 3, 1], dim=1)
    T, B, N = px.frame()
    t0, t1, t2 = t.split(1, dim=1)
    n = t0 * T + t1 * B + t2 * N
    n = n * torch.rsqrt((n * n).sum(-1, keepdim=True).clamp_min(1e-24))
    n_dot_v = (n * px.to_cam).sum(-1, keepdim=True)
    ndv = n_dot_v.clamp(1e-4, 1.0)
    om = 1 - ndv
    om2 = om * om
    fd = 1 + (2 * r - 0.5) * (om2 * om2 * om)  # products, not pow: cheaper forward and backward
    diffuse = fd * fd * (1 / math.pi)  # times c
    r2 = r * r
    a2 = r2 * r2
    ndv2 = ndv * ndv
    q = ndv2 * (a2 - 1) + 1
    d = a2 / (math.pi * (q * q))
    g1 = 2.0 / (1.0 + torch.sqrt(1.0 + a2 * (1.0 / ndv2 - 1.0)))
    spec = d * g1 * g1 * (0.08 * s) / (4 * ndv2)
    k = lights.flash * (px.inv_d2[:, None] * n_dot_v.clamp_min(0.0))  # [K, 3]
    radiance = k * (c * diffuse + spec)
    if not flash_only:
        radiance = radiance + c * softplus_beta(sh_basis(n) @ lights.sh, lights.beta)
    return encode(radiance, lights.transfer)
