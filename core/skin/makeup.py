"""Makeup (broad variant): foundation evens the colour out and mattes the skin, blush tints the cheeks, lipstick
covers the lips; lip gloss is applied with the specular map in generator.compose."""

from __future__ import annotations

import torch

from .primitives import TDT, gauss_blur


def foundation(diffuse: torch.Tensor, amount: float, face: torch.Tensor) -> torch.Tensor:
    """Blend the albedo towards its blurred self (texture kept at a third) over the face mask [N, N]."""
    n = diffuse.shape[-1]
    smooth = torch.stack([gauss_blur(c, 0.004 * n) for c in diffuse])
    even = smooth + (diffuse - smooth) * 0.35
    a = amount * face
    return diffuse * (1 - a) + even * a


def blush(diffuse: torch.Tensor, amount: float, flush: torch.Tensor) -> torch.Tensor:
    tint = torch.tensor([1.0, 0.72, 0.78], dtype=TDT).view(3, 1, 1)
    a = (0.5 * amount * flush).clamp(0, 1)
    return diffuse * (1 - a) + diffuse * tint * a


def lipstick(diffuse: torch.Tensor, colour: list, amount: float, lips: torch.Tensor) -> torch.Tensor:
    col = torch.tensor(colour, dtype=TDT).view(3, 1, 1)
    a = amount * lips
    return diffuse * (1 - a) + col * a
