"""The OOD benchmark's round-2 figures (issue 30): what a reconstruction is measured by beyond core.evaluate.

- held-out PSNR against the NOISE-FREE held-out frames (gt/clean, benchmarks/families.py), beside the noisy
  frames' PSNR; its reference is the true maps at half resolution against the same noise-free frames;
- chi^2 on the held-out views beside the training views' (core.evaluate.chi2_of_maps, the known noise);
- the specular's mean and 5th-95th percentiles over the observed texels, beside the truth's;
- a relit view: the maps rendered from a held-out camera under a point light away from the camera
  (RELIGHT_OFFSET_CM: 25 cm right and 15 cm up in the camera's frame, no ambient, no shadows), with the
  general BRDF (core.render.disney_brdf: l != v), PSNR against the true maps under the same light;
- references that need no fit: the true maps at half resolution (every map, the held-out and the relit
  views), a constant specular at the true mean, the truth's 16 x 16-block-mean specular, and relit
  references with the truth's specular made a constant at its mean, or its normals flat.

Pixel values are code values in [0, 1] (sRGB encoded), images [H, W, 3], masks [H, W] bool. Maps follow
core/maps.py (row 0 is v near 1).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

RELIGHT_OFFSET_CM = (25.0, 15.0)  # (right, up) of the camera, in the capture's units (cm)
BLOCK = 16  # texels: the block-mean specular reference


def _psnr(a, b, mask) -> float:
    from ..core.evaluate import psnr

    return psnr(a, b, mask)


def relight(maps, capture, index: int, intensity, offset_cm=RELIGHT_OFFSET_CM, cache_dir=None) -> np.ndarray:
    """[H, W, 3] code values: frame `index`'s camera sees the maps lit only by a point light of `intensity`
    ([3], the flash's units) at the camera + offset_cm[0] along its right axis + offset_cm[1] along its up
    axis. No ambient and no cast shadows (the same for every set of maps compared, so the comparison is of the
    maps). With offset (0, 0) this is the contract's flash term alone."""
    from ..core.raster import default_cache_dir, rasterize_views
    from ..core.render import MapRenderer, PixelSet, disney_brdf, encode

    cam = capture.frames[index].camera
    gbs = rasterize_views(capture.mesh, [cam], cache_dir or default_cache_dir())
    px = PixelSet.from_gbuffers(gbs)
    mat = torch.cat([maps.diffuse, maps.specular, maps.normal, maps.roughness], 0)
    with torch.no_grad():
        m = MapRenderer(px, maps.resolution).material(mat).double()
        c, s, t, r = m[:, 0:3], m[:, 3:4], m[:, 4:7], m[:, 7:8]
        T, B, N = (a.double() for a in px.frame())
        n = F.normalize(t[:, 0:1] * T + t[:, 1:2] * B + t[:, 2:3] * N, dim=-1)
        v = px.to_cam.double()
        dist = px.inv_d2.double().rsqrt()
        origin = torch.as_tensor(cam.c2w[:3, 3], dtype=torch.float64)
        light = origin + offset_cm[0] * torch.as_tensor(cam.c2w[:3, 0]) + offset_cm[1] * torch.as_tensor(cam.c2w[:3, 1])
        x = origin - dist[:, None] * v
        to_l = light - x
        d2 = (to_l * to_l).sum(-1, keepdim=True)
        l = to_l * d2.rsqrt()
        h = F.normalize(l + v, dim=-1)
        dot = lambda a, b: (a * b).sum(-1, keepdim=True)
        ndl, ndv, ndh, ldh = dot(n, l), dot(n, v), dot(n, h), dot(l, h)
        f = disney_brdf(ndl, ndv, ndh, ldh, c, s, r)
        lit = (ndl > 0) & (dot(N, l) > 0)  # the shading normal and the surface both face the light
        rad = torch.as_tensor(np.asarray(intensity), dtype=torch.float64) / d2 * f * ndl.clamp_min(0) * lit
        vals = encode(rad.clamp(0, 1), "srgb")
    return px.to_images(vals.float())[0]


def truth_variants(gt, obs: np.ndarray) -> dict:
    """Maps built from the truth alone (references): its specular a constant at its observed mean; its normals
    flat."""
    from ..core.maps import Maps

    n = gt.resolution
    mean = float(gt.specular[0].numpy()[obs].mean())
    flat = torch.zeros_like(gt.normal)
    flat[2] = 1
    return {"truth_constant_specular": Maps(gt.diffuse, torch.full_like(gt.specular, mean), gt.normal, gt.roughness),
            "truth_flat_normals": Maps(gt.diffuse, gt.specular, flat, gt.roughness)}


def block_mean(x: torch.Tensor, block: int = BLOCK) -> torch.Tensor:
    """[C, N, N] -> the same with every block x block tile replaced by its mean (N a multiple of block)."""
    c, n, _ = x.shape
    b = max(1, min(block, n))
    m = x.reshape(c, n // b, b, n // b, b).mean((2, 4), keepdim=True)
    return m.expand(c, n // b, b, n // b, b).reshape(c, n, n)


def map_figures(maps, gt, obs: np.ndarray) -> dict:
    """diffuse sRGB / linear and specular PSNR, normal mean angle (observed texels) of maps against gt."""
    from ..core.evaluate import normal_angle_deg, psnr
    from ..core.fileio import linear_to_srgb

    hwc = lambda t: t.double().numpy().transpose(1, 2, 0)
    return {"diffuse_srgb": psnr(hwc(linear_to_srgb(maps.diffuse)), hwc(linear_to_srgb(gt.diffuse)), obs),
            "diffuse_linear": psnr(hwc(maps.diffuse), hwc(gt.diffuse), obs),
            "specular": psnr(maps.specular[0].numpy(), gt.specular[0].numpy(), obs),
            "normal_deg": normal_angle_deg(maps.normal, gt.normal, obs)}


def specular_stats(spec: torch.Tensor, obs: np.ndarray) -> dict:
    s = spec[0].double().numpy()[obs]
    return {"mean": float(s.mean()), "p5": float(np.percentile(s, 5)), "p95": float(np.percentile(s, 95))}


def reference_maps(gt, obs: np.ndarray) -> dict:
    """The figures of maps that need no fit, against the truth (observed texels): the truth at half resolution
    (area-averaged down, bilinear up), a constant specular at the true mean, the 16 x 16-block means."""
    from ..core.maps import Maps, resample

    n = gt.resolution
    half = Maps(*(resample(resample(t, max(n // 2, 8)), n) for t in (gt.diffuse, gt.specular, gt.normal,
                                                                        gt.roughness)))
    half = Maps(half.diffuse, half.specular, F.normalize(half.normal, dim=0), half.roughness)
    s = gt.specular[0].double().numpy()
    so = s[obs]
    level = -10 * math.log10(float(np.mean((so - so.mean()) ** 2)) + 1e-12)
    blocks = block_mean(gt.specular)[0].numpy()
    return {"truth_half": map_figures(half, gt, obs),
            "specular_constant_at_true_mean": level,
            "specular_block16": _psnr(blocks, s, obs)}


def heldout_figures(capture, maps, lighting, held: list[int], cache_dir=None) -> dict:
    """Held-out PSNR against the noisy frames and against the noise-free ones (None where a capture has no
    gt/clean), the mean over the views."""
    from ..core.reconstruct import render_views
    from .families import clean_frame

    noisy, clean = [], []
    for i, r in zip(held, render_views(maps, capture, held, lighting, cache_dir)):
        m = capture.load_mask(i)
        noisy.append(_psnr(r, capture.load_image(i), m))
        c = clean_frame(capture, i)
        if c is not None:
            clean.append(_psnr(r, c, m))
    return {"noisy": float(np.mean(noisy)) if noisy else float("nan"),
            "clean": float(np.mean(clean)) if clean and len(clean) == len(held) else None}


def relit_figures(capture, maps, intensity, gt, true_intensity, held: list[int], extra: dict | None = None,
                  cache_dir=None) -> dict:
    """PSNR (mean over the held-out views, inside the masks) of the maps relit against the truth relit; the
    `extra` maps (name -> Maps, e.g. truth_variants and the truth at N/2) against the same."""
    out = {"result": [], **{k: [] for k in (extra or {})}}
    for i in held:
        m = capture.load_mask(i)
        want = relight(gt, capture, i, true_intensity, cache_dir=cache_dir)
        out["result"].append(_psnr(relight(maps, capture, i, intensity, cache_dir=cache_dir), want, m))
        for k, mp in (extra or {}).items():
            out[k].append(_psnr(relight(mp, capture, i, true_intensity, cache_dir=cache_dir), want, m))
    return {k: float(np.mean(v)) for k, v in out.items()}


def round2_row(capture, maps, lighting, gt, true_lighting, train: list[int], held: list[int], obs: np.ndarray,
               cache_dir=None) -> dict:
    """Every round-2 figure of one reconstruction (maps under its lighting) of a synthetic capture (gt, the
    true lighting); obs: the observed texels of the training views at the maps' resolution."""
    from ..core.evaluate import chi2_of_maps
    from ..core.maps import read_maps

    n = maps.resolution
    gt_n = gt if gt.resolution == n else read_maps(capture.gt_dir, resolution=n)
    half = read_maps(capture.gt_dir, resolution=max(n // 2, 16))
    row = {"maps": map_figures(maps, gt_n, obs), "specular_stats": specular_stats(maps.specular, obs),
           "specular_stats_truth": specular_stats(gt_n.specular, obs), "references": reference_maps(gt_n, obs)}
    row["heldout"] = heldout_figures(capture, maps, lighting, held, cache_dir)
    row["heldout_truth_half"] = heldout_figures(capture, half, true_lighting, held, cache_dir)
    row["chi2_train"] = chi2_of_maps(capture, maps, lighting, train, cache_dir=cache_dir)["chi2"]
    row["chi2_heldout"] = chi2_of_maps(capture, maps, lighting, held, cache_dir=cache_dir)["chi2"]
    row["chi2_train_truth"] = chi2_of_maps(capture, gt, true_lighting, train, cache_dir=cache_dir)["chi2"]
    row["chi2_heldout_truth"] = chi2_of_maps(capture, gt, true_lighting, held, cache_dir=cache_dir)["chi2"]
    extra = {"truth_half": half, **truth_variants(gt, _obs_at(obs, gt.resolution))}
    row["relit"] = relit_figures(capture, maps, lighting.flash_intensity, gt, true_lighting.flash_intensity, held,
                                 extra, cache_dir)
    return row


def _obs_at(obs: np.ndarray, n: int) -> np.ndarray:
    """The observed-texel mask at another resolution (nearest)."""
    if obs.shape[0] == n:
        return obs
    idx = (np.arange(n) * obs.shape[0]) // n
    return obs[np.ix_(idx, idx)]


def format_round2(rows: list[dict]) -> str:
    """One markdown table, a row per (subject, method): the round-2 figures beside their references."""
    head = ("| family | subject | method | held-out, noise-free (noisy; truth N/2) | chi^2 train / held-out (truth) | "
            "diffuse sRGB / linear (truth N/2) | specular (const. at true mean; 16x16 blocks) | "
            "specular mean p5-p95 (truth) | normal (flat; truth N/2) | relit (truth N/2; const. spec; flat normals) |")
    lines = [head, "| " + " | ".join(["---"] * 10) + " |"]
    f = lambda x: "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.2f}"
    for r in rows:
        q = r["round2"]
        mp, ref, th = q["maps"], q["references"], q["references"]["truth_half"]
        s, st = q["specular_stats"], q["specular_stats_truth"]
        rl = q["relit"]
        lines.append(
            f"| {r.get('family', '-')} | {r['subject']} | {r['method']} | "
            f"{f(q['heldout']['clean'])} dB ({f(q['heldout']['noisy'])}; {f(q['heldout_truth_half']['clean'])}) | "
            f"{f(q['chi2_train'])} / {f(q['chi2_heldout'])} ({f(q['chi2_train_truth'])} / {f(q['chi2_heldout_truth'])}) | "
            f"{f(mp['diffuse_srgb'])} / {f(mp['diffuse_linear'])} dB ({f(th['diffuse_srgb'])}) | "
            f"{f(mp['specular'])} dB ({f(ref['specular_constant_at_true_mean'])}; {f(ref['specular_block16'])}) | "
            f"{s['mean']:.2f} ({s['p5']:.2f}-{s['p95']:.2f}) ({st['mean']:.2f}, {st['p5']:.2f}-{st['p95']:.2f}) | "
            f"{mp['normal_deg']:.2f} deg ({r.get('flat_normal_angle_deg', float('nan')):.2f}; {th['normal_deg']:.2f}) | "
            f"{f(rl['result'])} dB ({f(rl['truth_half'])}; {f(rl['truth_constant_specular'])}; "
            f"{f(rl['truth_flat_normals'])}) |")
    return "\n".join(lines)
