"""`dora evaluate` and `dora demo`: how good is a reconstruction?

- Held-out views (the paper's Table 1 protocol): frames not used for the
  reconstruction (`dora reconstruct --holdout K` records them in report.json)
  are re-rendered from the maps with the lighting used, and compared inside
  the skin masks: PSNR and SSIM (Gaussian window 11, sigma 1.5) on the code
  values in [0, 1].
- Maps against gt/ (synthetic captures): PSNR of the diffuse albedo (sRGB
  encoded, as people look at it) and of the specular albedo (linear), and the
  mean angle between normals, over the texels the training views observe.
- Seam score: the mean gradient magnitude across patch-window borders divided
  by the same on lines 3-6 texels to either side (1.0 = no seam), on the
  diffuse map (sRGB) and the normal map, over observed texels. A map that was
  one tile has no borders: the score is None (JSON null, printed "n/a").

The reconstruction must come from the capture given: report.json's
`capture_fingerprint` (transforms.json and mesh.obj) must match, so a moved or
copied capture is fine and another one is refused.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from .capture import Capture, Lighting, capture_fingerprint, load_capture
from .errors import DoraError, SettingsError
from .fileio import linear_to_srgb, read_json, write_json
from .maps import read_maps
from .raster import default_cache_dir, rasterize_views
from .render import PixelSet
from .render import observed_texels as render_observed_texels
from .settings import add_config_arguments, config_from_args


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    d = (np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2
    if mask is not None:
        d = d[mask]
    mse = float(d.mean()) if d.size else float("nan")
    return float("inf") if mse == 0 else 10 * math.log10(1.0 / mse)


def ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean SSIM (Wang et al. 2004; Gaussian 11x11, sigma 1.5, K1 0.01, K2 0.03) over mask pixels."""
    x = torch.as_tensor(np.asarray(a, np.float64)).permute(2, 0, 1)[None]
    y = torch.as_tensor(np.asarray(b, np.float64)).permute(2, 0, 1)[None]
    c = x.shape[1]
    g = torch.exp(-((torch.arange(11, dtype=torch.float64) - 5) ** 2) / (2 * 1.5**2))
    g = g / g.sum()
    w = (g[:, None] * g[None, :]).expand(c, 1, 11, 11)
    blur = lambda t: F.conv2d(t, w, padding=5, groups=c)
    mx, my = blur(x), blur(y)
    sxx = blur(x * x) - mx**2
    syy = blur(y * y) - my**2
    sxy = blur(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    m = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx**2 + my**2 + c1) * (sxx + syy + c2))
    m = m.mean(1)[0].numpy()
    return float(m[mask].mean()) if mask is not None else float(m.mean())


def normal_angle_map(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """[N, N] angle in degrees between normal maps a and b [3, N, N] (each normalised first)."""
    cos = (F.normalize(a, dim=0) * F.normalize(b, dim=0)).sum(0).clamp(-1, 1)
    return torch.rad2deg(torch.acos(cos))


def normal_angle_deg(a: torch.Tensor, b: torch.Tensor, mask: np.ndarray) -> float:
    return float(normal_angle_map(a, b).numpy()[mask].mean())


# ============================================================================ noise and chi^2

# The estimators live in core/noise.py (the engine uses them too, and must not import this front end).
from .noise import _QUANT_VAR, estimate_noise_sigma, known_noise_sigma  # noqa: E402,F401


def chi2_of_maps(capture: Capture, maps, lighting: Lighting, frames: list[int], sigma: float | None = None,
                 cache_dir: Path | None = None) -> dict:
    """Final chi^2 per observed value: the maps re-rendered into the frames, L_pho / (n sigma^2), where
    L_pho is the sum of squared residuals over the masked pixels' RGB values and n their count.

    sigma: given; else the capture's known noise (known_noise_sigma); else estimated from the frames
    (estimate_noise_sigma). 1.0 = the maps explain the frames down to the noise. cache_dir: the G-buffer folder."""
    from .reconstruct import render_views

    renders = render_views(maps, capture, frames, lighting, cache_dir)
    sq, n = 0.0, 0
    imgs, ms = [], []
    for i, r in zip(frames, renders):
        img = capture.load_image(i)
        m = capture.load_mask(i)
        if m is None:
            m = r.sum(-1) > 0
        d = (np.asarray(r, np.float64) - img)[m]
        sq += float((d**2).sum())
        n += d.size
        imgs.append(img)
        ms.append(m)
    source = "given"
    if sigma is None:
        sigma = known_noise_sigma(capture, frames)
        source = "known (transforms.json dora_synthetic)"
    if sigma is None:
        sigma = estimate_noise_sigma(imgs, ms)
        source = "estimated from the frames"
    return {"chi2": sq / (max(n, 1) * sigma**2), "mse": sq / max(n, 1), "sigma": float(sigma),
            "sigma_source": source, "n": n, "L_pho": sq}


def observed_texels(capture: Capture, frames: list[int], resolution: int, cache_dir: Path | None = None) -> np.ndarray:
    """bool [N, N]: texels seen by masked pixels of the given frames (cache_dir: the G-buffer folder)."""
    gbs = rasterize_views(capture.mesh, [capture.frames[i].camera for i in frames], cache_dir or default_cache_dir())
    px = PixelSet.from_gbuffers(gbs, masks=[capture.load_mask(i) for i in frames])
    return render_observed_texels(px, resolution)  # the reconstruction's own definition


def patch_borders(resolution: int, report: dict) -> list[int]:
    """Row/column indices where a patch window starts or ends, and the tile boundaries between them
    (excluding the map edges): wherever two patches' estimates can meet."""
    from .posterior import patch_grid
    from .settings import default_tiling

    st = report.get("settings", {})
    p = st.get("p") or default_tiling(resolution, "cpu")[0]
    pad = st.get("p_pad")
    if pad is None:
        pad = default_tiling(resolution, "cpu")[1]
    lines = set()
    for q in patch_grid(resolution, p, pad) + patch_grid(resolution, p, 0):
        lines.update({q.row0, q.row0 + q.size})
    return sorted(l for l in lines if 0 < l < resolution)


def seam_score(x: torch.Tensor, borders: list[int], mask: np.ndarray, offsets=(8, 16)) -> float:
    """Mean |finite difference| across the patch-window border lines divided by the same on lines 8 and 16
    texels to either side (which see the same kind of content), over observed texel pairs. 1.0 = no seam.

    The reference lines keep the borders' alignment to powers of two: where a frame has fewer pixels than
    the map has texels, mipmapped lookups put gradient into 2^k-texel blocks, so a map fitted without a
    prior differs about 3x more across lines at multiples of 8 than across odd ones (measured on the demo
    subject), and the borders (multiples of 32 with the default tiling) must not be compared with odd lines."""
    x = x.double()
    m = torch.as_tensor(mask)
    dx = (x[:, :, 1:] - x[:, :, :-1]).abs().sum(0)  # difference between columns j and j+1 at index j
    dy = (x[:, 1:, :] - x[:, :-1, :]).abs().sum(0)
    mx = m[:, 1:] & m[:, :-1]
    my = m[1:, :] & m[:-1, :]
    n = x.shape[-1]
    at = torch.zeros(n - 1, dtype=torch.bool)
    ref = torch.zeros(n - 1, dtype=torch.bool)
    for b in borders:
        at[b - 1] = True
        for o in offsets:
            for j in (b - 1 - o, b - 1 + o):
                if 0 <= j < n - 1:
                    ref[j] = True
    ref &= ~at

    def mean_on(lines):
        v = torch.cat([dx[:, lines][mx[:, lines]], dy[lines, :][my[lines, :]]])
        return v.mean() if len(v) else torch.tensor(float("nan"), dtype=torch.float64)

    return float(mean_on(at) / mean_on(ref).clamp_min(1e-12))


def check_same_capture(report: dict, rpath: Path, capture_dir: str | Path, warn=None) -> None:
    """Refuse a reconstruction of another capture (fingerprints differ); warn when an old report without a
    fingerprint names another folder."""
    given = Path(capture_dir).resolve()
    made_from = report.get("capture")
    fp = report.get("capture_fingerprint")
    if fp is not None:
        if fp != capture_fingerprint(given):
            raise DoraError(f"{rpath}: this reconstruction was made from {made_from}, whose transforms.json and "
                            f"mesh.obj differ from those of {given}. Fix: evaluate it against the capture it was "
                            "made from.")
    elif made_from is not None and Path(made_from) != given:
        (warn or _warn)(f"{rpath} names the capture {made_from}, not {given}, and has no fingerprint to compare; "
                        "the metrics are only meaningful if both are the same capture.")


def _warn(msg: str) -> None:
    print(f"dora: warning: {msg}", file=sys.stderr)


def evaluate(capture_dir: str | Path, recon_dir: str | Path, max_views: int = 8,
             cache_dir: str | Path | None = None) -> dict:
    recon_dir = Path(recon_dir)
    from .outdir import recover

    note = recover(recon_dir)  # a publish cut short by SIGKILL is undone before anything is read
    if note:
        _warn(note)
    rpath = recon_dir / "report.json"
    if not rpath.is_file():
        raise DoraError(f"{rpath} is missing: {recon_dir} is not the output of `dora reconstruct`.")
    report = read_json(rpath)
    capture = load_capture(capture_dir, require_ict=False)
    check_same_capture(report, rpath, capture_dir)
    maps = read_maps(recon_dir)
    lighting = Lighting.from_json(read_json(recon_dir / "lighting.json"), recon_dir / "lighting.json")
    n = maps.resolution
    train = report["views"]["train"]
    held = report["views"]["holdout"][:max_views]
    out: dict = {"capture": str(capture_dir), "reconstruction": str(recon_dir), "method": report.get("method"),
                 "resolution": n}

    from .reconstruct import render_views

    views = held if held else train[:max_views]
    out["image_metrics_on"] = "held-out views" if held else "training views (no --holdout was used)"
    ps, ss = [], []
    cache = default_cache_dir(root=cache_dir)
    renders = render_views(maps, capture, views, lighting, cache)
    for i, r in zip(views, renders):
        img = capture.load_image(i)
        m = capture.load_mask(i)
        if m is None:
            m = r.sum(-1) > 0
        ps.append(psnr(r, img, m))
        ss.append(ssim(r, img, m))
    out["psnr"] = float(np.mean(ps))
    out["ssim"] = float(np.mean(ss))
    out["per_view"] = [{"frame": i, "psnr": p, "ssim": s} for i, p, s in zip(views, ps, ss)]

    obs = observed_texels(capture, train, n, cache)
    out["observed_texel_fraction"] = float(obs.mean())
    if capture.gt_dir is not None:
        gt = read_maps(capture.gt_dir, resolution=n)
        enc = lambda t: linear_to_srgb(t).numpy().transpose(1, 2, 0)
        out["diffuse_psnr"] = psnr(enc(maps.diffuse), enc(gt.diffuse), obs)
        out["diffuse_psnr_linear"] = psnr(maps.diffuse.numpy().transpose(1, 2, 0), gt.diffuse.numpy().transpose(1, 2, 0),
                                          obs)
        out["specular_psnr"] = psnr(maps.specular.numpy()[0], gt.specular.numpy()[0], obs)
        out["normal_angle_deg"] = normal_angle_deg(maps.normal, gt.normal, obs)
    borders = patch_borders(n, report)
    # one tile (or no observed texel on a border): no seam to score; None is JSON null, never NaN
    score = lambda x: (lambda v: v if borders and math.isfinite(v) else None)(seam_score(x, borders, obs))
    out["seam_score_diffuse"] = score(linear_to_srgb(maps.diffuse))
    out["seam_score_normal"] = score(maps.normal)
    if capture.gt_dir is not None:
        gt = read_maps(capture.gt_dir, resolution=n)
        out["seam_score_diffuse_gt"] = score(linear_to_srgb(gt.diffuse))
    return out


def format_metrics(m: dict) -> str:
    lines = [f"{m['method']} at {m['resolution']}^2 - {m['image_metrics_on']}: "
             f"PSNR {m['psnr']:.2f} dB, SSIM {m['ssim']:.4f}"]
    if "diffuse_psnr" in m:
        lines.append(f"maps vs truth (observed texels, {100 * m['observed_texel_fraction']:.0f}% of the map): "
                     f"diffuse PSNR {m['diffuse_psnr']:.2f} dB, specular PSNR {m['specular_psnr']:.2f} dB, "
                     f"normal error {m['normal_angle_deg']:.2f} deg")
    if m["seam_score_diffuse"] is None:
        lines.append("seam score: n/a (one tile)")
    else:
        gt = m.get("seam_score_diffuse_gt")
        lines.append(f"seam score (1.0 = no seam): diffuse {m['seam_score_diffuse']:.3f}, "
                     f"normal {m['seam_score_normal']:.3f}" + (f" (truth: {gt:.3f})" if gt is not None else ""))
    return "\n".join(lines)


def check_json_target(path: Path | None) -> None:
    """--json must name a file that can be written: checked before the (minutes of) evaluation."""
    if path is None:
        return
    path = Path(path)
    if path.is_dir():
        raise SettingsError(f"--json {path}: is a folder. Fix: give a file name, e.g. --json {path / 'metrics.json'}.")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise SettingsError(f"--json {path}: the folder {parent} does not exist. Fix: create it, or choose another "
                            "path.")
    if not os.access(parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise SettingsError(f"--json {path}: cannot be written (permission denied). Fix: check the permissions, or "
                            "choose another path.")


def _cmd_evaluate(args: argparse.Namespace) -> int:
    check_json_target(args.json)
    m = evaluate(args.capture, args.recon, cache_dir=args.cache_dir)
    print(format_metrics(m))
    if args.json:
        try:
            write_json(args.json, m)
        except OSError as e:
            raise SettingsError(f"--json {args.json}: cannot be written ({e.strerror or e}). Fix: choose another "
                                "path.") from None
    return 0


# ============================================================================ demo

# The reconstruction settings `dora demo` exposes (generated from ReconstructConfig; the rest keep their defaults).
DEMO_FIELDS = ("method", "prior", "resolution", "steps", "zeta", "views", "holdout", "seed", "device")


def _cmd_demo(args: argparse.Namespace) -> int:
    from .synth import SynthConfig, make_synthetic_capture

    out = Path(args.out)
    cap = out / "capture"
    rec = out / ("reconstruction" if args.method == "dps" else f"reconstruction_{args.method}")
    t0 = time.perf_counter()
    if not (cap / "transforms.json").is_file():
        n = args.map_resolution
        print(f"[demo] writing a synthetic capture to {cap} ({args.views + args.holdout} frames "
              f"{args.width}x{args.height}, {n}^2 truth maps)")
        make_synthetic_capture(cap, SynthConfig(seed=args.seed, views=args.views + args.holdout, width=args.width,
                                                height=args.height, map_resolution=n), force=True)
    else:
        print(f"[demo] reusing the synthetic capture in {cap}")
    from .reconstruct.command import run_in_console

    cfg = config_from_args(args, DEMO_FIELDS, capture=cap, out=rec, force=True, preview_every=0)
    print(f"[demo] reconstructing with {args.method} into {rec}")
    run_in_console(cfg)
    print("[demo] evaluating on the held-out frames and against the truth")
    m = evaluate(cap, rec)
    write_json(rec / "metrics.json", m)
    print(format_metrics(m))
    print(f"[demo] done in {time.perf_counter() - t0:.0f} s; look at {rec / 'preview.png'}")
    return 0


def add_commands(sub) -> None:
    p = sub.add_parser("evaluate", help="metrics of a reconstruction (held-out views, truth maps, seams)")
    p.add_argument("capture", type=Path)
    p.add_argument("recon", type=Path, help="the output folder of `dora reconstruct`")
    p.add_argument("--json", type=Path, default=None, help="also write the metrics as JSON")
    p.add_argument("--cache-dir", type=Path, default=None, help="rasterization cache folder (as dora reconstruct's)")
    p.set_defaults(func=_cmd_evaluate)

    d = sub.add_parser("demo", help="the main job on a built-in synthetic subject: synth -> reconstruct -> evaluate")
    d.add_argument("--out", type=Path, default=Path("dora_demo"))
    d.add_argument("--map-resolution", type=int, default=1024, help="resolution of the synthetic truth maps")
    d.add_argument("--width", type=int, default=960)
    d.add_argument("--height", type=int, default=720)
    add_config_arguments(d, include=DEMO_FIELDS, defaults={"holdout": 4})
    d.set_defaults(func=_cmd_demo)
