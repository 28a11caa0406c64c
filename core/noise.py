"""The frames' noise on the code values: known from the capture, or estimated robustly from the frames.

Used by the reconstruction (chi^2 in report.json) and by `dora evaluate` / `dora bench fidelity`
(core/evaluate.py re-exports these)."""

from __future__ import annotations

import math

import numpy as np
import torch

from .capture import Capture
from .errors import DoraError

# Immerkaer's 3x3 high-pass: annihilates any locally linear image; on white noise of std sigma its
# output has std 6 sigma (the kernel's squared sum is 36).
_HIGHPASS = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float64)
_QUANT_VAR = (1 / 255) ** 2 / 12  # 8-bit rounding, uniform over one code step


def estimate_noise_sigma(frames: list[np.ndarray], masks: list[np.ndarray | None] | None = None) -> float:
    """Robust std of the per-pixel noise on the code values, from the frames alone: the median absolute
    deviation of a 3x3 high-pass residual over pixels whose whole 3x3 neighbourhood is inside the mask,
    all channels pooled (MAD * 1.4826 / 6). Texture finer than 3 pixels biases it up a little; the median
    keeps edges and highlights from doing more."""
    res = []
    for k, img in enumerate(frames):
        a = np.asarray(img, np.float64)
        if a.ndim == 2:
            a = a[..., None]
        h, w = a.shape[:2]
        m = masks[k] if masks is not None and masks[k] is not None else np.ones((h, w), bool)
        m = np.asarray(m, bool)
        ok = np.ones((h - 2, w - 2), bool)
        r = np.zeros((h - 2, w - 2, a.shape[2]))
        for dy in range(3):
            for dx in range(3):
                ok &= m[dy:dy + h - 2, dx:dx + w - 2]
                r += _HIGHPASS[dy, dx] * a[dy:dy + h - 2, dx:dx + w - 2]
        res.append(r[ok].reshape(-1))
    r = np.concatenate(res) if res else np.zeros(0)
    if r.size < 100:
        raise DoraError(f"estimate_noise_sigma: only {r.size} high-pass values inside the masks; the masks are too "
                        "small to estimate the noise (give the noise instead).")
    return float(1.4826 * np.median(np.abs(r - np.median(r))) / 6.0)


def known_noise_sigma(capture: Capture, frames: list[int] | None = None) -> float | None:
    """The rms per-pixel noise std on the code values that the capture says it has, or None.

    A capture records known noise in transforms.json's "dora_synthetic" block (core/synth.py writes it):
    {"noise": s, "noise_model": "gaussian" | "shot", "quantization_bits": 8}. "gaussian": std s on the
    code values; "shot" (also when noise_model is absent: older synthetic captures): std s * sqrt(lin + 0.02)
    in linear units, carried to code values by the transfer curve's slope at each masked pixel of `frames`.
    The 8-bit rounding adds (1/255)^2 / 12 to the variance."""
    meta = capture.meta.get("dora_synthetic") if isinstance(capture.meta, dict) else None
    if not isinstance(meta, dict) or meta.get("noise") is None:
        return None
    s = float(meta["noise"])
    qv = _QUANT_VAR if int(meta.get("quantization_bits", 8)) == 8 else 0.0
    model = meta.get("noise_model", "shot")
    if model == "gaussian":
        return math.sqrt(s * s + qv)
    if model != "shot":
        return None
    from .render import decode, encode

    frames = list(range(len(capture))) if frames is None else frames
    tot, cnt = 0.0, 0
    tr = capture.lighting.transfer
    for i in frames:
        img = torch.as_tensor(capture.load_image(i), dtype=torch.float64)
        m = capture.load_mask(i)
        v = img[torch.as_tensor(m)] if m is not None else img.reshape(-1, 3)
        lin = decode(v, tr).requires_grad_(True)
        slope, = torch.autograd.grad(encode(lin, tr).sum(), lin)  # d code / d linear, per value
        std = s * torch.sqrt(lin.detach().clamp_min(0) + 0.02) * slope
        tot += float((std**2).sum())
        cnt += std.numel()
    return math.sqrt(tot / max(cnt, 1) + qv)
