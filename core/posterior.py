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

What follows the samples (the data-consistency phase, the confidence, the fill of unseen texels, the
consensus of several samples) is core/consistency.py.

Arrays: maps are [C, N, N] with row 0 = top of the image (v near 1), see
core/maps.py; patches are [B, C, p+, p+].
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import torch

from . import guidance as G
from .errors import SettingsError, check_cancel
from .maps import ModelSpace, get_layout, maps_to_model, model_to_maps, uv_grid
from .render import Lights, Patch, PatchRenderer, PixelSet
from .sampling import ddim_step
# the tiling and the blend (core/tiling.py), re-exported: callers name them posterior.patch_grid, ...
from .tiling import Blender, blend_patches, feather_weights, patch_grid, split_patches  # noqa: F401
from .settings import DEFAULT_ROUGHNESS, DEFAULT_ZETA, GUIDANCES


# ============================================================================ the patch context


@dataclass
class PatchContext:
    """The patch setup of one capture at one map resolution: built once (`build_context`), then reused by every
    step, every sample and the refinement, as nvdiffrast's RasterizeContext is by every render. Nothing in it
    changes while sampling."""

    px: PixelSet
    lights: Lights
    resolution: int
    roughness: float
    patches: list[Patch]
    renderer: PatchRenderer  # each patch's pixels (the masked pixels whose footprint lies inside it)
    weights: list[torch.Tensor] | None  # [1, s, s] blend weight per patch; None: binary masks (the mean)
    uv_patches: torch.Tensor  # [B, 2, s, s] the prior's UV condition per patch
    pixel_coverage: float  # fraction of masked pixels that guide some patch (1.0 by construction)
    batch: int = 4  # patches per denoiser call
    bf16: bool = True  # bf16 autocast for the denoiser (CPU AMX / CUDA)
    device: torch.device = torch.device("cpu")
    # The prior's channel layout (core/maps.py LAYOUTS; None: LAYOUT) and its own channel scaling (ModelSpace;
    # None: none). The sampler works in the prior's model space; sample_dps returns the layout's units.
    layout: dict | str | None = None
    space: ModelSpace | None = None

    def patch_losses(self, x0p: torch.Tensor, ids: list[int]) -> torch.Tensor:
        """[B] L_pho of each patch's clean estimate (sum of squared errors over its masked pixels)."""
        mat = material_from_model(x0p.to(self.px.normal.dtype), self.roughness, self.layout, self.space)
        out = []
        # unbind, not mat[b]: one stack in backward instead of a zero-filled [B, 8, s, s] gradient per patch
        for m, k in zip(mat.unbind(0), ids):
            if len(self.renderer.pixels(k)) == 0:
                out.append(m.sum() * 0.0)
                continue
            out.append(self.renderer.sse(k, m, self.lights))
        return torch.stack(out)


def build_context(px: PixelSet, lights: Lights, resolution: int, p: int, p_pad: int, *,
                  roughness: float = DEFAULT_ROUGHNESS,
                  blend: str = "feather", no_overlap: bool = False, feather_margin: int | None = None,
                  batch: int = 4, bf16: bool = True, device="cpu", patches: list[Patch] | None = None,
                  layout: dict | str | None = None, space: ModelSpace | None = None) -> PatchContext:
    """The patch setup (PatchContext). layout / space: the prior's (`prior_space(prior)`), so that the guidance
    renders the prior's model space correctly."""
    if px.target is None:
        raise ValueError("the PixelSet needs targets (frames)")
    if blend not in ("feather", "mean"):
        raise SettingsError(f"blend must be 'feather' or 'mean' (got {blend!r}).")
    pad = 0 if no_overlap else p_pad
    if no_overlap and resolution % p:
        raise SettingsError(f"--no-overlap needs a patch size that divides the map resolution "
                            f"({p} does not divide {resolution}).")
    device = torch.device(device)
    patches = patches if patches is not None else patch_grid(resolution, p, pad)
    # With overlap, each patch renders only the pixels whose texture footprint lies inside it, so its render and
    # its guidance gradient are exactly the full map's (no clamped-edge pile-up at patch borders); every such
    # pixel is inside some patch because p_pad exceeds the footprint.
    renderer = PatchRenderer(px, resolution, patches, only_masked=True, interior_only=pad > 0)
    used = torch.zeros(len(px), dtype=torch.bool, device=px.mask.device)
    for k in range(len(patches)):
        used[renderer.pixels(k)] = True
    coverage = float(used.sum()) / max(int(px.mask.sum()), 1)
    weights = None if blend == "mean" else [
        feather_weights(q, resolution, pad, feather_margin).to(device) for q in patches]
    uv_patches = split_patches(uv_grid(resolution).to(device), patches)
    return PatchContext(px, lights, resolution, roughness, patches, renderer, weights, uv_patches, coverage,
                        batch, bf16, device, layout, space)


def prior_space(prior) -> tuple[dict | str | None, ModelSpace | None]:
    """(layout, space) a prior samples in: its channel layout (None: LAYOUT) and its own channel scaling (None)."""
    return getattr(prior, "layout", None), ModelSpace.of(prior)


def to_prior_space(x: torch.Tensor, roughness: float, layout=None, space: ModelSpace | None = None) -> torch.Tensor:
    """A map [7, N, N] in LAYOUT units (the prior-free fits' output, e.g. a warm start) -> the prior's model space."""
    if get_layout(layout) is get_layout(None) and space is None:
        return x
    return maps_to_model(model_to_maps(x, roughness), layout, space)


# ============================================================================ DPS


@dataclass
class Guide:
    """How the frames steer the sampler. zeta_t = zeta' / sqrt(L_pho) per patch (the paper's normalized step),
    times the taper below `taper_sigma`: the normalized step has a fixed length, so near the end, where the
    denoiser no longer pulls back, it overshoots the minimum and L_pho oscillates; a linear taper
    (zeta_t * sigma / taper_sigma) lets the steps shrink with the noise level. 0: no taper (the paper)."""

    zeta: float = DEFAULT_ZETA
    # "dps" (grad w.r.t. x_t, through the denoiser) | "x0" (grad w.r.t. x0_hat) | "prox" (core/guidance.py: a
    # proximal data step on x0_hat, the denoiser forward only)
    mode: str = "dps"
    taper_sigma: float = 0.0
    prox: Any = None  # core.guidance.Prox for mode "prox" (None: its defaults)

    def __post_init__(self):
        if self.mode not in GUIDANCES:
            raise SettingsError(f"guidance must be one of {', '.join(GUIDANCES)} (got {self.mode!r}).")
        if self.mode == "prox" and self.prox is None:
            self.prox = G.Prox()

    def zeta_at(self, sigma: float) -> float:
        if self.taper_sigma > 0 and sigma < self.taper_sigma:
            return self.zeta * sigma / self.taper_sigma
        return self.zeta


def guidance_scale(sigma: float, sigma_next: float, guidance: str) -> float:
    if guidance == "x0":
        return 1.0
    return math.sqrt((1 + sigma**2) * (1 + sigma_next**2))


def material_from_model(x0: torch.Tensor, roughness: float, layout: dict | str | None = None,
                        space: ModelSpace | None = None) -> torch.Tensor:
    """[B, 7, h, w] model space (the prior's layout, and its own channel scaling `space` if it declares one)
    -> [B, 8, h, w] renderer material (c, s, t, r)."""
    m = model_to_maps(x0, roughness, layout, space)
    return torch.cat([m.diffuse, m.specular, m.normal, m.roughness], dim=-3)


def dps_step(denoiser: Callable, x: torch.Tensor, sigma: float, sigma_next: float, ctx: PatchContext,
             guide: Guide, want_x0: bool = False, cancel: threading.Event | None = None,
             extra_args: dict[str, Any] | None = None) -> dict[str, Any]:
    """One guided DDIM step of the full map [C, N, N], patch batch by patch batch. Returns {"x": x_{t-1},
    "loss": sum of L_pho over patches, "denoised": blended x0_hat or None, "timings": seconds per part}."""
    extra_args = extra_args or {}
    zeta = guide.zeta_at(sigma)
    scale = guidance_scale(sigma, sigma_next, guide.mode)
    guided = zeta > 0
    through = guided and guide.mode == "dps"
    xp_all = split_patches(x, ctx.patches)
    out = Blender(x.shape[0], ctx.resolution, x.dtype, x.device)
    x0_blend = Blender(x.shape[0], ctx.resolution, x.dtype, x.device) if want_x0 else None
    total = 0.0
    tm = {"denoise": 0.0, "render": 0.0, "backward": 0.0, "blend": 0.0}
    for b0 in range(0, len(ctx.patches), ctx.batch):
        check_cancel(cancel)  # per batch of patches, so that a 4K step stops within seconds
        ids = list(range(b0, min(b0 + ctx.batch, len(ctx.patches))))
        xp = xp_all[ids].clone()
        sig = torch.full((len(ids),), sigma, device=x.device)
        t0 = time.perf_counter()
        if through:
            xp.requires_grad_(True)
        with torch.set_grad_enabled(through):
            with torch.autocast(ctx.device.type, dtype=torch.bfloat16, enabled=ctx.bf16):
                x0 = denoiser(xp, sig, ctx.uv_patches[ids], **extra_args)
            x0 = x0.to(x.dtype)
        t1 = time.perf_counter()
        if guided and guide.mode == "x0":
            x0 = x0.detach().requires_grad_(True)
        with torch.set_grad_enabled(guided):
            losses = ctx.patch_losses(x0, ids)
        t2 = time.perf_counter()
        grad = None
        if guided and bool((losses > 0).any()):
            grad, = torch.autograd.grad(losses.sum(), xp if through else x0)
        t3 = time.perf_counter()
        with torch.no_grad():
            x0d = x0.detach()
            nxt = ddim_step(xp.detach(), x0d, sigma, sigma_next)
            if grad is not None:
                zeta_t = torch.where(losses > 0, zeta / losses.detach().clamp_min(1e-12).sqrt(),
                                     torch.zeros_like(losses))
                nxt = nxt - (zeta_t * scale).view(-1, 1, 1, 1) * grad
            w = None if ctx.weights is None else [ctx.weights[k] for k in ids]
            out.add(nxt, [ctx.patches[k] for k in ids], w)
            if x0_blend is not None:
                x0_blend.add(x0d, [ctx.patches[k] for k in ids], w)
        total += float(losses.detach().sum())
        tm["denoise"] += t1 - t0
        tm["render"] += t2 - t1
        tm["backward"] += t3 - t2
        tm["blend"] += time.perf_counter() - t3
    t4 = time.perf_counter()
    x_next = out.result()
    tm["blend"] += time.perf_counter() - t4
    return {"x": x_next, "loss": total, "denoised": x0_blend.result() if want_x0 else None, "timings": tm}


def sample_dps(denoiser: Callable, x: torch.Tensor, sigmas: torch.Tensor, extra_args: dict[str, Any] | None = None,
               callback: Callable[[dict[str, Any]], None] | None = None, *, ctx: PatchContext,
               guide: Guide | None = None, x0_every: int = 0, cancel: threading.Event | None = None) -> torch.Tensor:
    """Patch-level DPS in core/sampling.py's shape: `x` [C, N, N] is the start already at sigmas[0] (noise, or a
    warm start plus noise), in the prior's model space (ctx.space); returns the map at sigmas[-1] (0: the clean
    estimate) in the layout's units (ctx.space undone, as is the callback's "denoised"; "x" stays the sampler's
    state). The callback gets sample_ddim's dict plus "loss", "steps" and "timings"; "denoised" is the blended
    x0_hat every `x0_every` steps and at the last (else None)."""
    guide = guide or Guide()
    std = (lambda t: t) if ctx.space is None else ctx.space.to_standard
    steps = len(sigmas) - 1
    for i in range(steps):
        sigma, sigma_next = float(sigmas[i]), float(sigmas[i + 1])
        want = x0_every > 0 and (i % x0_every == 0 or i == steps - 1)
        if guide.mode == "prox":
            r = G.prox_step(denoiser, x, sigma, sigma_next, ctx, guide.zeta_at(sigma), guide.prox, want, cancel,
                          extra_args)
        else:
            r = dps_step(denoiser, x, sigma, sigma_next, ctx, guide, want, cancel, extra_args)
        x = r["x"]
        if callback is not None:
            d = r["denoised"]
            callback({"i": i, "steps": steps, "x": x, "sigma": sigma, "sigma_next": sigma_next,
                      "denoised": None if d is None else std(d), "loss": r["loss"], "timings": r["timings"]})
    return std(x)
