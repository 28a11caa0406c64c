"""What follows the posterior samples of core/posterior.py, on the full maps:

- the data-consistency phase (`Refine`, `refine_maps`): a proximal step anchored to the sampler's estimate,
  with free coarse fields, and `residual_stats`, the mean square residual it is judged by;
- the confidence (`confidence_map`): how strongly the frames constrain each texel;
- the fill of unseen texels (`smooth_unobserved`) and the normals' band limit (`band_limit_normals`,
  `pixel_footprint`), both low-passes (`gaussian_blur`);
- the consensus of several samples (`consensus_mean`): their mean, with the detail they disagree on shrunk.

Arrays: maps are [7, N, N] in model space (core/maps.py LAYOUT unless a `layout` is given), row 0 = top of the
map (v near 1); confidence [N, N] in [0, 1].
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Any, Callable

import torch
import torch.nn.functional as F

from .errors import check_cancel
from .posterior import material_from_model
from .render import Lights, MapRenderer, PixelSet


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
    0.02 for all three here; the pipeline's default, core/settings.py DEFAULT_REFINE_TAU, lets the specular
    texels move 0.06). The smooth term (squared gradient, weighted by 1 - confidence) acts on texels the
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
    units. The frames still move a cell as far as they can tell (tested). The default (core/settings.py
    DEFAULT_REFINE_TILT) is 0.002 (0.11 deg), chosen on the dev subjects of two skin families
    (docs/reconstruction.md, "The frames first: the normals' tilt")."""

    iters: int = 0  # 0: off
    # 0.01 overshot on the demo subject at 256^2 (chi^2 6.7 -> 2.27 at iteration 9, then back up to 2.9 while
    # Adam's momentum carried on): the maps need to move by only ~0.04 model units in all, about 4 steps of 0.01
    lr: float = 0.004
    tau: tuple[float, float, float] = (0.02, 0.02, 0.02)  # diffuse, specular, normal
    smooth: float = 1.0
    coarse: int = 64  # cells per side of the free diffuse + normal field (0: none); 16 texels at 1K
    coarse_specular: int = 8  # cells per side of the free specular field (0: none); 128 texels at 1K
    coarse_normal: int = -1  # cells per side of a free normal field of its own (0: none; -1: the diffuse's field)
    # Adam's step on the fields, in model units (0.015 specular albedo): a level moves ~0.1 in 30 iterations
    coarse_lr: float = 0.03
    coarse_smooth: float = 1e-3  # weight of the squared difference between neighbouring cells
    # a prior on the normals' low-frequency tilt: each diffuse/normal cell's mean tangent-space (x, y) is
    # Gaussian around flat (the mesh carries the shape) with this std, tangent units (0.005 ~ 0.3 deg); 0: none
    tilt: float = 0.002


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
    own_normal = settings.coarse_normal >= 0
    spec = [(settings.coarse, (DIFFUSE, NORMAL))] if not own_normal else \
        [(settings.coarse, (DIFFUSE,)), (settings.coarse_normal, (NORMAL,))]
    fields = [(min(c, n // 4), chans) for c, chans in spec + [(settings.coarse_specular, (SPECULAR,))]]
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

    # the normal field's cell
    tilt_cell = n // min((settings.coarse_normal if own_normal else settings.coarse) or 64, n // 4)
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
