"""Patch-level diffusion posterior sampling (paper Sec. 5.2, Eq. 14-17, with the Tiled Diffusion blend).

At every deterministic (DDIM, eta = 0) step the full map x_t [7, N, N] is
split into overlapping patches (a grid of p x p tiles, each enlarged by p_pad
on every side, p+ = p + 2 p_pad; at the map borders the window is shifted
inside the map so every patch has the same size); each patch takes a DPS step:

    x0_hat      = D(x_t, sigma_t, uv)                          (the prior, model space)
    L_pho       = sum over the patch's masked pixels of all training views of |R(x0_hat) - I|^2
    x'_{t-1}    = x0_hat + (sigma_{t-1} / sigma_t) (x_t - x0_hat)                  (DDIM)
    x_{t-1}     = x'_{t-1} - zeta_t * s_t * grad_{x_t} L_pho,   zeta_t = zeta' / sqrt(L_pho)

and the overlapping results are averaged back. The paper's Eq. 17 averages with
binary masks (each texel the plain mean of the patches covering it,
`blend="mean"`); we default to `blend="feather"`, the same mean weighted by a
ramp next to each inner window edge (zero over its outer p_pad / 4 texels,
then linear; weights that sum to one across an overlap, as in Mixture of
Diffusers, which the paper cites): a UNet sees less context near its window
edge, and with binary masks the window edges showed as seams (seam score 1.19
vs 0.95 feathered, the truth's own 0.94, on the demo subject at 1K, with the
same map quality otherwise; docs/reconstruction.md). The paper writes DPS for the variance-preserving
parameterization; in EDM's sigma parameterization (x = x0 + sigma eps) the
same update carries the factor s_t = sqrt((1 + sigma_t^2)(1 + sigma_{t-1}^2)),
which is what converting x^VP = x^VE / sqrt(1 + sigma^2) on both sides gives.
With `guidance="x0"` the gradient is taken with respect to x0_hat (no
back-propagation through the denoiser) and applied with s_t = 1.

Arrays: maps are [C, N, N] with row 0 = top of the image (v near 1), see
core/maps.py; patches are [B, C, p+, p+].
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import torch

from .errors import Cancelled, SettingsError
from .maps import ModelSpace, model_to_maps, uv_grid
from .render import Lights, Patch, PatchRenderer, PixelSet
from .sampling import ddim_step, initial_noise, karras_sigmas
from .settings import DEFAULT_ROUGHNESS, DEFAULT_ZETA


# ============================================================================ tiling


def patch_grid(resolution: int, p: int, p_pad: int) -> list[Patch]:
    """Overlapping square patches of size p + 2 p_pad covering an N x N map.

    Tile (i, j) covers rows [i p, (i + 1) p) (the last tile is shifted to end at N);
    its patch extends p_pad beyond on every side, shifted to stay inside the map.
    With p_pad = 0 and p dividing N the patches are the disjoint tiles.
    """
    if p < 1:
        raise SettingsError(f"patch size p must be >= 1 (got {p}).")
    if p_pad < 0:
        raise SettingsError(f"padding p_pad must be >= 0 (got {p_pad}).")
    if p_pad >= p and p < resolution:
        raise SettingsError(f"p_pad ({p_pad}) must be smaller than p ({p}): the padding only makes neighbouring "
                            "patches overlap. Use e.g. --pad {p // 4}.")
    size = min(p + 2 * p_pad, resolution)
    n_tiles = max(1, math.ceil(resolution / p))
    starts = []
    for i in range(n_tiles):
        t0 = min(i * p, max(resolution - p, 0))
        s = min(max(t0 - p_pad, 0), resolution - size)
        starts.append(s)
    starts = sorted(set(starts))
    return [Patch(r, c, size) for r in starts for c in starts]


def split_patches(x: torch.Tensor, patches: list[Patch]) -> torch.Tensor:
    """[C, N, N] -> [B, C, p+, p+]."""
    return torch.stack([x[:, q.row0:q.row0 + q.size, q.col0:q.col0 + q.size] for q in patches])


def blend_patches(xp: torch.Tensor, patches: list[Patch], resolution: int) -> torch.Tensor:
    """[B, C, p+, p+] -> [C, N, N]: each texel is the mean of the patches covering it (binary masks M^ij)."""
    b = Blender(xp.shape[1], resolution, xp.dtype, xp.device)
    b.add(xp, patches)
    if bool((b.cnt == 0).any()):
        raise ValueError("patches do not cover the map")
    return b.result()


def feather_weights(patch: Patch, resolution: int, p_pad: int, margin: int | None = None) -> torch.Tensor:
    """[1, s, s] blend weights of a patch window: 1 inside; next to every window edge that is not a map edge,
    0 over the outer `margin` texels (where the UNet saw the least context), then a linear ramp up to the
    2 p_pad - margin mark. Neighbouring windows overlap by at least 2 p_pad, and two ramps that meet there
    sum to one (a partition of unity, as in Mixture of Diffusers' weighted tiles, which the paper cites)."""
    s = patch.size
    if p_pad <= 0:
        return torch.ones(1, s, s)
    m = p_pad // 4 if margin is None else margin
    m = min(m, p_pad - 1)
    d = torch.arange(s, dtype=torch.float64)
    ramp = lambda dist: ((dist - m + 0.5) / (2 * (p_pad - m))).clamp(0.0, 1.0)

    def profile(start: int) -> torch.Tensor:
        w = torch.ones(s, dtype=torch.float64)
        if start > 0:
            w = torch.minimum(w, ramp(d))
        if start + s < resolution:
            w = torch.minimum(w, ramp(s - 1 - d))
        return w

    return (profile(patch.row0)[:, None] * profile(patch.col0)[None, :]).float()[None]


class Blender:
    """Running blend: add patch results one batch at a time, then `result()`: the (weighted) mean of the
    patches covering each texel. `weights` (one [1, s, s] tensor per patch) default to the binary masks
    M^ij of the paper's Eq. 17."""

    def __init__(self, channels: int, resolution: int, dtype=torch.float32, device="cpu"):
        self.acc = torch.zeros(channels, resolution, resolution, dtype=dtype, device=device)
        self.cnt = torch.zeros(1, resolution, resolution, dtype=dtype, device=device)

    def add(self, xp: torch.Tensor, patches: list[Patch], weights: list[torch.Tensor] | None = None) -> None:
        for j, (q, t) in enumerate(zip(patches, xp)):
            sl = (slice(None), slice(q.row0, q.row0 + q.size), slice(q.col0, q.col0 + q.size))
            if weights is None:
                self.acc[sl] += t
                self.cnt[sl] += 1
            else:
                w = weights[j].to(t.dtype)
                self.acc[sl] += t * w
                self.cnt[sl] += w

    def result(self) -> torch.Tensor:
        return self.acc / torch.where(self.cnt > 0, self.cnt, torch.ones_like(self.cnt))


# ============================================================================ DPS


@dataclass
class DPSSettings:
    steps: int = 50
    p: int = 256
    p_pad: int = 32
    zeta: float = DEFAULT_ZETA
    guidance: str = "dps"  # "dps" | "x0"
    no_overlap: bool = False
    blend: str = "feather"  # "feather" (weighted, no seams) | "mean" (the paper's binary masks)
    feather_margin: int | None = None  # texels of zero weight at inner window edges (None: p_pad // 4)
    batch: int = 4  # patches per denoiser call
    bf16: bool = True  # bf16 autocast for the denoiser (CPU AMX / CUDA)
    seed: int = 0
    sigma_min: float = 0.002
    sigma_max: float = 80.0
    rho: float = 7.0
    roughness: float = DEFAULT_ROUGHNESS


@dataclass
class StepInfo:
    i: int
    steps: int
    sigma: float
    loss: float  # sum of L_pho over patches at this step (before the update)
    x0: torch.Tensor | None  # blended clean estimate [7, N, N] (model space), when asked for
    timings: dict = field(default_factory=dict)


def guidance_scale(sigma: float, sigma_next: float, guidance: str) -> float:
    if guidance == "x0":
        return 1.0
    return math.sqrt((1 + sigma**2) * (1 + sigma_next**2))


def material_from_model(x0: torch.Tensor, roughness: float, layout: dict | None = None,
                        space: ModelSpace | None = None) -> torch.Tensor:
    """[B, 7, h, w] model space (the prior's layout, and its own channel scaling `space` if it declares one)
    -> [B, 8, h, w] renderer material (c, s, t, r)."""
    m = model_to_maps(x0, roughness, layout, space)
    return torch.cat([m.diffuse, m.specular, m.normal, m.roughness], dim=-3)


class PatchDPS:
    """The sampler state that does not change between steps: patches, their pixels, the condition."""

    def __init__(self, denoiser: Callable, px: PixelSet, lights: Lights, resolution: int, settings: DPSSettings,
                 device="cpu", patches: list[Patch] | None = None):
        if px.target is None:
            raise ValueError("the PixelSet needs targets (frames)")
        self.denoiser = denoiser
        self.space = ModelSpace.of(denoiser)  # None unless the prior declares its own channel scaling
        self.px = px
        self.lights = lights
        self.n = resolution
        self.s = settings
        self.device = torch.device(device)
        if settings.guidance not in ("dps", "x0"):
            raise SettingsError(f"guidance must be 'dps' or 'x0' (got {settings.guidance!r}).")
        if settings.blend not in ("feather", "mean"):
            raise SettingsError(f"blend must be 'feather' or 'mean' (got {settings.blend!r}).")
        pad = 0 if settings.no_overlap else settings.p_pad
        if settings.no_overlap and resolution % settings.p:
            raise SettingsError(f"--no-overlap needs a patch size that divides the map resolution "
                                f"({settings.p} does not divide {resolution}).")
        self.patches = patches if patches is not None else patch_grid(resolution, settings.p, pad)
        # With overlap, each patch renders only the pixels whose texture footprint lies inside it, so its
        # render and its guidance gradient are exactly the full map's (no clamped-edge pile-up at patch
        # borders); every such pixel is inside some patch because p_pad exceeds the footprint.
        self.renderer = PatchRenderer(px, resolution, self.patches, only_masked=True, interior_only=pad > 0)
        used = torch.zeros(len(px), dtype=torch.bool, device=px.mask.device)
        for k in range(len(self.patches)):
            used[self.renderer.pixels(k)] = True
        n_masked = int(px.mask.sum())
        self.pixel_coverage = float(used.sum()) / max(n_masked, 1)  # masked pixels that guide some patch
        self.weights = None if settings.blend == "mean" else [
            feather_weights(q, resolution, pad, settings.feather_margin).to(self.device) for q in self.patches]
        self.uv = uv_grid(resolution).to(self.device)
        self.uv_patches = split_patches(self.uv, self.patches)
        self.sigmas = karras_sigmas(settings.steps, settings.sigma_min, settings.sigma_max, settings.rho)

    def patch_losses(self, x0p: torch.Tensor, ids: list[int]) -> torch.Tensor:
        """[B] L_pho of each patch's clean estimate (sum of squared errors over its masked pixels)."""
        mat = material_from_model(x0p.to(self.px.normal.dtype), self.s.roughness,
                                  getattr(self.denoiser, "layout", None), self.space)
        out = []
        for b, k in enumerate(ids):
            idx = self.renderer.pixels(k)
            if len(idx) == 0:
                out.append(mat.sum() * 0.0)
                continue
            pred = self.renderer.render(k, mat[b], self.lights)
            out.append(((pred - self.px.target[idx]) ** 2).sum())
        return torch.stack(out)

    def step(self, x: torch.Tensor, i: int, want_x0: bool = False,
             cancel: threading.Event | None = None) -> tuple[torch.Tensor, StepInfo]:
        s = self.s
        sigma = float(self.sigmas[i])
        sigma_next = float(self.sigmas[i + 1])
        scale = guidance_scale(sigma, sigma_next, s.guidance)
        xp_all = split_patches(x, self.patches)
        out = Blender(x.shape[0], self.n, x.dtype, x.device)
        x0_blend = Blender(x.shape[0], self.n, x.dtype, x.device) if want_x0 else None
        total = 0.0
        tm = {"denoise": 0.0, "render": 0.0, "backward": 0.0, "blend": 0.0}
        for b0 in range(0, len(self.patches), s.batch):
            if cancel is not None and cancel.is_set():
                raise Cancelled()
            ids = list(range(b0, min(b0 + s.batch, len(self.patches))))
            xp = xp_all[ids].clone()
            up = self.uv_patches[ids]
            sig = torch.full((len(ids),), sigma, device=x.device)
            t0 = time.perf_counter()
            guided = s.zeta > 0
            if guided and s.guidance == "dps":
                xp.requires_grad_(True)
            with torch.set_grad_enabled(guided and s.guidance == "dps"):
                with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=s.bf16):
                    x0 = self.denoiser(xp, sig, up)
                x0 = x0.to(x.dtype)
            t1 = time.perf_counter()
            if guided and s.guidance == "x0":
                x0 = x0.detach().requires_grad_(True)
            with torch.set_grad_enabled(guided):
                losses = self.patch_losses(x0, ids)
            t2 = time.perf_counter()
            if guided and bool((losses > 0).any()):
                wrt = xp if s.guidance == "dps" else x0
                grad, = torch.autograd.grad(losses.sum(), wrt)
            else:
                grad = None
            t3 = time.perf_counter()
            with torch.no_grad():
                x0d = x0.detach()
                nxt = ddim_step(xp.detach(), x0d, sigma, sigma_next)
                if grad is not None:
                    zeta_t = torch.where(losses > 0, s.zeta / losses.detach().clamp_min(1e-12).sqrt(),
                                         torch.zeros_like(losses))
                    nxt = nxt - (zeta_t * scale).view(-1, 1, 1, 1) * grad
                w = None if self.weights is None else [self.weights[k] for k in ids]
                out.add(nxt, [self.patches[k] for k in ids], w)
                if x0_blend is not None:
                    x0_blend.add(x0d, [self.patches[k] for k in ids], w)
            total += float(losses.detach().sum())
            tm["denoise"] += t1 - t0
            tm["render"] += t2 - t1
            tm["backward"] += t3 - t2
            tm["blend"] += time.perf_counter() - t3
        t4 = time.perf_counter()
        x_next = out.result()
        tm["blend"] += time.perf_counter() - t4
        return x_next, StepInfo(i, len(self.sigmas) - 1, sigma, total, x0_blend.result() if want_x0 else None, tm)

    def initial(self, channels: int = 7) -> torch.Tensor:
        return initial_noise((channels, self.n, self.n), float(self.sigmas[0]), self.s.seed, self.device)

    def run(self, callback: Callable[[StepInfo, torch.Tensor], None] | None = None,
            cancel: threading.Event | None = None, x0_every: int = 0) -> torch.Tensor:
        """Sample the posterior; returns the final map [7, N, N] in model space (LAYOUT: a prior's own
        channel scaling is undone here and in the callback's x0)."""
        x = self.initial()
        steps = len(self.sigmas) - 1
        for i in range(steps):
            want = x0_every > 0 and (i % x0_every == 0 or i == steps - 1)
            x, info = self.step(x, i, want_x0=want, cancel=cancel)
            if callback is not None:
                if self.space is not None and info.x0 is not None:
                    info.x0 = self.space.to_standard(info.x0)
                callback(info, x)
        return x if self.space is None else self.space.to_standard(x)

