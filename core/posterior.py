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
from dataclasses import dataclass
from typing import Any, Callable

import torch
import torch.nn.functional as F

from .errors import SettingsError, check_cancel
from .maps import ModelSpace, get_layout, maps_to_model, model_to_maps, uv_grid
from .render import Lights, MapRenderer, Patch, PatchRenderer, PixelSet
from .sampling import ddim_step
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
    mode: str = "dps"  # "dps" (grad w.r.t. x_t, through the denoiser) | "x0" (grad w.r.t. x0_hat)
    taper_sigma: float = 0.0

    def __post_init__(self):
        if self.mode not in ("dps", "x0"):
            raise SettingsError(f"guidance must be 'dps' or 'x0' (got {self.mode!r}).")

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
        r = dps_step(denoiser, x, sigma, sigma_next, ctx, guide, want, cancel, extra_args)
        x = r["x"]
        if callback is not None:
            d = r["denoised"]
            callback({"i": i, "steps": steps, "x": x, "sigma": sigma, "sigma_next": sigma_next,
                      "denoised": None if d is None else std(d), "loss": r["loss"], "timings": r["timings"]})
    return std(x)


def warm_sigmas(steps: int, sigma_start: float, sigma_min: float, rho: float) -> torch.Tensor:
    """The Karras schedule of `steps` steps from sigma_start (a warm start's noise level) down to sigma_min."""
    from .sampling import karras_sigmas

    return karras_sigmas(steps, sigma_min, sigma_start, rho)


# ============================================================================ data consistency


def residual_stats(x: torch.Tensor, px: PixelSet, lights: Lights, roughness: float,
                   renderer: MapRenderer | None = None, layout: dict | str | None = None) -> dict[str, float]:
    """Mean square residual over the masked pixels' values (3 per pixel) of a model-space map [7, N, N] (in
    `layout`'s units, default LAYOUT)."""
    sub = px if renderer is not None else px.subset(torch.nonzero(px.mask).reshape(-1))
    mr = renderer or MapRenderer(sub, x.shape[-1])
    with torch.no_grad():
        sse = mr.sse(material_from_model(x, roughness, layout), lights)
    n_values = mr.px.target.numel()
    return {"residual_ms": float(sse) / max(n_values, 1), "n_values": n_values}


@dataclass
class Refine:
    """The final data-consistency phase: a proximal step in DiffPIR's sense, solved by Adam on the full maps,

        min_x  sum |R(x) - I|^2 / sigma_n^2  +  sum_c |x_c - x_dps,c|^2 / tau_c^2  +  smooth term,

    started from and anchored to the sampler's estimate x_dps (the prior's answer). The anchor lets the data
    move a texel only as far as they can tell (tau: per channel group, diffuse / specular / normal, model units;
    0.02 for all three). The smooth term (squared gradient, weighted by 1 - confidence) acts on texels the
    frames hardly see, so what the prior guessed there cannot turn into speckle.

    The anchor is right for detail, wrong for level: one texel's specular barely moves its pixels, but a
    specular level shared by thousands of texels moves all their highlights together, and the frames measure
    it well. On a face unlike the prior's training data the sampler's specular is off mostly in its level
    (ood-medium: mean 0.23 where the truth has 0.33, the same bias at well and poorly seen texels), and its
    normals carry a low-frequency tilt the truth does not have (the same at blur radii 8 and 32 texels: the
    prior's invention, not detail). So every channel also gets a free coarse field, bilinearly upsampled and
    added to the map, not anchored (only a weak smoothness between cells, so that cells no frame sees follow
    their neighbours): `coarse` x `coarse` cells over the UV tile for diffuse and normals (16 texels at 1K,
    a few pixel footprints: the frames tell a shading level and a tilt there), `coarse_specular` for the
    specular (128 texels at 1K: the highlight's angular profile needs many views of a region to be told from
    diffuse; finer specular cells drifted towards diffuse). The frames set everything coarser than a cell; the
    texel-level detail stays anchored to the prior (tau 0.02 also for diffuse: with 0.05 and no field the phase
    fitted the frames' noise into the demo's diffuse texels, 42.3 -> 40.6 dB; docs/reconstruction.md, "The
    coarse field").

    A free normal field also lets the frames buy highlights with tilts: where the specular level is off and the
    diffuse shading weak (dark skin), tilting the normals fits the frames better than the truth does. Skin's
    tangent-space normals carry little low-frequency tilt (the mesh has the shape), so `tilt` puts a Gaussian
    prior on each field cell's mean tangent (x, y), around flat: sum |cell mean|^2 / tilt^2, in the data term's
    units. The frames still move a cell as far as they can tell (tested); 0.005 (0.29 deg) was chosen on dev
    subjects (docs/reconstruction.md, "A prior on the normals' tilt")."""

    iters: int = 0  # 0: off
    # 0.01 overshot on the demo subject at 256^2 (chi^2 6.7 -> 2.27 at iteration 9, then back up to 2.9 while
    # Adam's momentum carried on): the maps need to move by only ~0.04 model units in all, about 4 steps of 0.01
    lr: float = 0.004
    tau: tuple[float, float, float] = (0.02, 0.02, 0.02)  # diffuse, specular, normal
    smooth: float = 1.0
    coarse: int = 64  # cells per side of the free diffuse + normal field (0: none); 16 texels at 1K
    coarse_specular: int = 8  # cells per side of the free specular field (0: none); 128 texels at 1K
    # Adam's step on the fields, in model units (0.015 specular albedo): a level moves ~0.1 in 30 iterations
    coarse_lr: float = 0.03
    coarse_smooth: float = 1e-3  # weight of the squared difference between neighbouring cells
    # a prior on the normals' low-frequency tilt: each diffuse/normal cell's mean tangent-space (x, y) is
    # Gaussian around flat (the mesh carries the shape) with this std, tangent units (0.005 ~ 0.3 deg); 0: none
    tilt: float = 0.005


DIFFUSE, SPECULAR, NORMAL = slice(0, 3), slice(3, 4), slice(4, 7)  # the model channels of each map


def coarse_field(g: torch.Tensor, resolution: int) -> torch.Tensor:
    """[C, gc, gc] cell values -> [C, N, N], bilinear (texel centres, replicated at the border)."""
    return F.interpolate(g[None], size=(resolution, resolution), mode="bilinear", align_corners=False)[0]


def refine_maps(x_dps: torch.Tensor, px: PixelSet, lights: Lights, roughness: float, settings: Refine,
                noise_var: float, confidence: torch.Tensor | None = None, cancel: threading.Event | None = None,
                callback: Callable[[dict[str, Any]], None] | None = None,
                renderer: MapRenderer | None = None, layout: dict | str | None = None) -> torch.Tensor:
    """Run `settings.iters` Adam iterations (cosine learning rate) of the proximal problem above; returns the
    iterate with the lowest chi^2 (usually the last), [7, N, N]. The callback gets {"i", "steps", "x", "chi2"}
    (chi2 before the update). `renderer`: a MapRenderer over px's masked pixels (built here if None). `layout`:
    the units of x_dps (the prior's channel layout; None: LAYOUT)."""
    n = x_dps.shape[-1]
    mr = renderer or MapRenderer(px.subset(torch.nonzero(px.mask).reshape(-1)), n)
    sub = mr.px
    n_val = max(sub.target.numel(), 1)
    dev = x_dps.device
    tau = torch.tensor([settings.tau[0]] * 3 + [settings.tau[1]] + [settings.tau[2]] * 3, device=dev).view(7, 1, 1)
    inv_tau2 = 1.0 / tau**2
    anchor = x_dps.detach().clone()
    x = anchor.clone().requires_grad_(True)
    groups = [{"params": [x], "lr": settings.lr}]
    # the free fields: (cells, the model channels they add to), a cell never finer than 4 texels
    fields = [(min(c, n // 4), chans) for c, chans in ((settings.coarse, (DIFFUSE, NORMAL)),
                                                       (settings.coarse_specular, (SPECULAR,)))]
    fields = [(torch.zeros(sum(ch.stop - ch.start for ch in chans), c, c, device=dev, dtype=x.dtype,
                           requires_grad=True), chans) for c, chans in fields if c > 0]
    for g, _ in fields:
        groups.append({"params": [g], "lr": settings.coarse_lr})
    opt = torch.optim.Adam(groups)
    # every group's rate falls by the same cosine to 5 % of its start
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda k: 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(k, settings.iters) / max(settings.iters, 1))))
    w_smooth = None
    if confidence is not None and settings.smooth > 0:
        w_smooth = (settings.smooth * (1 - confidence.to(dev).clamp(0, 1)))[None] * inv_tau2

    def full() -> torch.Tensor:  # the maps: the anchored fine part plus the free coarse fields
        if not fields:
            return x
        add = x.new_zeros(7, n, n)
        for g, chans in fields:
            up, k = coarse_field(g, n), 0
            for ch in chans:
                add[ch] = up[k:k + ch.stop - ch.start]
                k += ch.stop - ch.start
        return x + add

    tilt_cell = n // min(settings.coarse or 64, n // 4)  # the diffuse + normal field's cell
    best, best_chi2 = anchor, float("inf")
    for it in range(settings.iters):
        check_cancel(cancel)
        xf = full()
        data = mr.sse(material_from_model(xf, roughness, layout), lights) / noise_var
        chi2_now = float(data.detach())
        if chi2_now < best_chi2:  # the iterate that explains the frames best (early stopping)
            best, best_chi2 = xf.detach().clone(), chi2_now
        prox = ((x - anchor) ** 2 * inv_tau2).sum()
        loss = data + prox
        if w_smooth is not None:
            gx = (x[:, :, 1:] - x[:, :, :-1]) ** 2
            gy = (x[:, 1:, :] - x[:, :-1, :]) ** 2
            loss = loss + (gx * w_smooth[:, :, 1:]).sum() + (gy * w_smooth[:, 1:, :]).sum()
        if settings.tilt > 0:  # the tilt prior: each cell's mean tangent (x, y) ~ N(0, tilt^2)
            t = F.normalize(xf[NORMAL], dim=0, eps=1e-6)[:2]
            loss = loss + (F.avg_pool2d(t[None], tilt_cell)[0] ** 2).sum() / settings.tilt**2
        loss = loss / n_val
        for g, _ in fields:
            loss = loss + settings.coarse_smooth * (((g[:, 1:] - g[:, :-1]) ** 2).sum()
                                                    + ((g[:, :, 1:] - g[:, :, :-1]) ** 2).sum())
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if callback is not None:
            callback({"i": it, "steps": settings.iters, "x": xf.detach(), "chi2": chi2_now / n_val})
    with torch.no_grad():
        xf = full()
        last = float(mr.sse(material_from_model(xf, roughness, layout), lights)) / noise_var
    return xf.detach() if last <= best_chi2 else best


# ============================================================================ confidence


def confidence_map(px: PixelSet, resolution: int, cell: int = 4, scale: float = 1.0) -> torch.Tensor:
    """[N, N] in [0, 1]: how strongly the training frames constrain each texel.

    Per texel the number of masked pixel observations, each weighted by its foreshortening (n . v: a grazing
    pixel says little about the normal and mixes several texels), averaged over cells of `cell` x `cell` texels
    (a pixel's footprint spans a few texels, and a per-texel count would show the sampling grid) and turned into
    1 - exp(-density / scale): 0 where no frame sees the skin, 0.63 at one full-on observation per texel, near
    1 at several. Deterministic and free, unlike the spread of several posterior samples, which costs a whole
    sampling run per sample."""
    n = resolution
    m = px.mask
    cos = (px.normal[m] * px.to_cam[m]).sum(-1).clamp(0, 1).float().cpu()
    nc = max(1, n // cell)
    X = (px.X[m] * nc).long().clamp(0, nc - 1).cpu()
    Y = (px.Y[m] * nc).long().clamp(0, nc - 1).cpu()
    acc = torch.zeros(nc * nc).index_add_(0, Y * nc + X, cos)
    density = acc.reshape(1, 1, nc, nc) / float((n / nc) ** 2)
    up = F.interpolate(density, size=(n, n), mode="bilinear", align_corners=False)[0, 0]
    return (1 - torch.exp(-up / scale)).clamp(0, 1)


def smooth_unobserved(x: torch.Tensor, confidence: torch.Tensor, c0: float = 0.2, blur_sigma: float | None = None
                      ) -> torch.Tensor:
    """Where the frames hardly see the skin (confidence below c0), replace the sample by a low-pass of it: the
    prior's layout (colour, the lips' and nostrils' shapes) stays, its invented speckle and small saturated
    blobs go. Observed texels are untouched."""
    n = x.shape[-1]
    lp = gaussian_blur(x, blur_sigma if blur_sigma is not None else max(1.0, n / 128))
    w = (confidence.to(x.device) / c0).clamp(0, 1)[None]
    return w * x + (1 - w) * lp


def gaussian_blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """[C, N, N] -> the same, a separable Gaussian low-pass of std `sigma` texels (borders replicated)."""
    if sigma <= 0:
        return x
    r = max(1, math.ceil(3 * sigma))
    g = torch.exp(-torch.arange(-r, r + 1, dtype=x.dtype) ** 2 / (2 * sigma * sigma))
    g = (g / g.sum()).to(x.device)
    c = x.shape[0]
    lp = F.conv2d(F.pad(x[None], (r, r, 0, 0), mode="replicate"), g.view(1, 1, 1, -1).expand(c, 1, 1, -1), groups=c)
    return F.conv2d(F.pad(lp, (0, 0, r, r), mode="replicate"), g.view(1, 1, -1, 1).expand(c, 1, -1, 1), groups=c)[0]


def pixel_footprint(px: PixelSet, resolution: int) -> float:
    """The frames' resolution on the map: per observed texel the smallest footprint (texels per pixel side) of
    the masked pixels that see it, and the median of that over the texels."""
    n = resolution
    m = px.mask
    fp = (px.rho[m] * n).float().cpu()
    X = (px.X[m] * n).long().clamp(0, n - 1).cpu()
    Y = (px.Y[m] * n).long().clamp(0, n - 1).cpu()
    best = torch.full((n * n,), float("inf")).scatter_reduce(0, Y * n + X, fp, "amin")
    best = best[torch.isfinite(best)]
    return float(best.median()) if len(best) else 1.0


def band_limit_normals(x: torch.Tensor, footprint: float, factor: float) -> torch.Tensor:
    """The normal map's detail finer than the frames resolve, replaced by its posterior mean (no detail): a
    Gaussian low-pass of std `factor` x `footprint` texels on the normal channels (model 4-6) only.

    A pixel whose footprint spans F texels cannot tell normal detail finer than about 2F texels; there the
    sampler's detail is the prior's invention, and an invented pore costs more normal error than none (it
    is uncorrelated with the true one). On the 1K defaults a 0.5 x footprint low-pass brought every subject's
    normals closer to the truth: ood-light 1.66 -> 1.51 deg, ood-medium 2.95 -> 2.96, demo 1.22 -> 1.10 (docs/
    reconstruction.md, "The normal band limit")."""
    if factor <= 0:
        return x
    return torch.cat([x[:4], gaussian_blur(x[4:7], factor * footprint)])


# ============================================================================ the posterior mean


def _pyramid_down(x: torch.Tensor) -> torch.Tensor:
    return F.avg_pool2d(gaussian_blur(x, 1.0)[None], 2, ceil_mode=True)[0]


def _pyramid_up(x: torch.Tensor, shape: tuple[int, int]) -> torch.Tensor:
    return F.interpolate(x[None], size=shape, mode="bilinear", align_corners=False)[0]


def consensus_mean(xs: torch.Tensor, groups: tuple[slice, ...] = (DIFFUSE, SPECULAR, NORMAL),
                   levels: int = 5, window: float = 4.0) -> torch.Tensor:
    """[K, C, N, N] posterior samples (K >= 2) -> [C, N, N]: their mean, with the detail the samples disagree on
    shrunk towards zero, band by band (a Wiener gain whose noise is measured by the samples' own spread).

    The mean of K samples is the posterior mean plus the samples' invention averaged down by K only: m = mu + e
    with var(e) = var(sample) / K. Both are split into the bands of a Laplacian pyramid (`levels` octaves, 1 to
    2^(levels - 1) texels; what is coarser stays as it is). Per band, the local power of m and of e (e's from
    the samples' residuals x_k - m, through the same pyramid, scaled to be unbiased; means over a Gaussian
    window of `window` of the band's own texels, summed over each group's channels) give the gain
    max(0, 1 - P_e / P_m): 1 where the samples agree (the frames or the prior's layout decided), 0 where they
    are noise around each other (invention). Noise shared by the samples (the frames' own, fitted by both) is
    not seen here. Linear time: 1.7 s at 1K, 36 s at 4K (2 threads)."""
    k = xs.shape[0]
    if k < 2:
        return xs[0]
    out = xs.mean(0)
    for g in groups:  # one channel group at a time (memory at 4K)
        m = out[g]
        c = m.shape[0]
        # the residuals ride along as extra channels: the pyramid is linear, so their bands are e's bands
        r = ((xs[:, g] - m) * math.sqrt(k / (k - 1))).flatten(0, 1)
        g_l = torch.cat([m, r])
        bands = []
        for _ in range(levels):
            g_next = _pyramid_down(g_l)
            b = g_l - _pyramid_up(g_next, g_l.shape[-2:])
            pm = gaussian_blur(b[:c].square().sum(0, keepdim=True), window)
            pr = gaussian_blur(b[c:].square().sum(0, keepdim=True), window) / (k * k)
            bands.append((1 - pr / pm.clamp_min(1e-20)).clamp(0, 1) * b[:c])
            g_l = g_next
        y = g_l[:c]
        for b in reversed(bands):
            y = _pyramid_up(y, b.shape[-2:]) + b
        out[g] = y
    return out
