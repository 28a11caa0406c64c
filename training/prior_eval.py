"""Evidence that a prior learned region-dependent skin statistics: `dora eval-prior CKPT [--data DIR]`.

At the five reference UV positions (dataset.REGIONS) it samples patches with
`core.sampling` (deterministic DDIM from seeded noise) and compares them with
real patches of held-out subjects at the same positions:

- per-channel mean and std (model space, LAYOUT channels);
- a radially averaged power spectrum distance: mean over radial frequency
  bins (DC excluded) and channels of |log10 P_sample(f) - log10 P_real(f)|,
  next to the same distance between real patches of two halves of the
  subjects (the noise floor) and between real patches of this region and of
  the other regions (what "wrong region" costs);
- calibration: how often a sampled patch's level or contrast falls outside
  the range of the real patches there, per channel, next to the rate a
  calibrated sampler gives (`calibration`);
- the UV-conditioning effect: lip minus forehead redness (chromaticity
  r / (r + g + b) of the linear diffuse albedo) and specular albedo, for
  samples and for real patches. A `cond=none` prior cannot show it: its
  samples do not depend on where they are drawn.

Also the sample grid used in training and the docs (`sample_grid`).
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from ..core.errors import DoraError
from ..core.fileio import srgb_to_linear, write_image_8bit
from ..core.maps import LAYOUT, ModelSpace, uv_grid
from ..core.sampling import initial_noise, karras_sigmas, sample_ddim
from ..core.prior.edm import Prior
from .dataset import REGIONS, ScanDataset, patch_origin, reference_uvs

# ----------------------------------------------------------------------------- sampling


def region_uv_patches(config, regions=REGIONS, template=None) -> dict[str, tuple[int, int, torch.Tensor]]:
    """region -> (row0, col0, uv [2, p, p]) of the reference patch at the prior's map resolution."""
    uvs = reference_uvs(template)
    n, p = config.map_resolution, config.patch_size
    out = {}
    for r in regions:
        row0, col0 = patch_origin(uvs[r], n, p)
        out[r] = (row0, col0, uv_grid(n, row0, col0, p))
    return out


@torch.no_grad()
def sample_regions(prior: Prior, n: int, seed: int = 0, steps: int = 32, regions=REGIONS,
                   bf16: bool = True, batch: int = 40, template=None) -> dict[str, torch.Tensor]:
    """region -> [n, 7, p, p] float32 samples (deterministic DDIM from seeded noise), in LAYOUT units.

    Paired design: sample i of every region starts from the same noise, so
    differences between regions come from the condition alone (for a
    `cond=none` prior they are exactly zero) and paired statistics apply.
    """
    dev = next(prior.parameters()).device
    pos = region_uv_patches(prior.config, regions, template)
    uv = torch.cat([pos[r][2][None].expand(n, -1, -1, -1) for r in regions]).to(dev)
    p = prior.config.patch_size
    sigmas = karras_sigmas(steps, device=dev)
    x = initial_noise((n, prior.config.channels, p, p), float(sigmas[0]), seed, device=dev).repeat(len(regions), 1, 1, 1)
    out = []
    was_training = prior.training
    prior.eval()
    for i in range(0, len(uv), batch):
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
            out.append(sample_ddim(prior, x[i:i + batch], sigmas, extra_args={"uv": uv[i:i + batch]}).float())
    prior.train(was_training)
    xs = torch.cat(out).cpu()
    if (space := ModelSpace.of(prior)) is not None:  # statistics and pictures in LAYOUT units
        xs = space.to_standard(xs)
    xs = xs.clamp(-1, 1)
    return {r: xs[k * n:(k + 1) * n] for k, r in enumerate(regions)}


def real_regions(data: ScanDataset, regions=REGIONS, subjects=None, jitter: int = 0, per_subject: int = 1,
                 seed: int = 0, template=None) -> dict[str, torch.Tensor]:
    """region -> [S * per_subject, 7, p, p] real patches at the reference positions (optionally jittered)."""
    pos = region_uv_patches(data.config, regions, template)
    subjects = range(len(data)) if subjects is None else subjects
    g = torch.Generator().manual_seed(seed)
    lim = data.n - data.p
    out = {}
    for r in regions:
        row0, col0, _ = pos[r]
        xs = []
        for _ in range(per_subject):  # subjects in the inner loop: the first len(subjects) are all different
            for s in subjects:
                dr, dc = (torch.randint(-jitter, jitter + 1, (2,), generator=g).tolist() if jitter else (0, 0))
                xs.append(data.crop(s, min(max(row0 + dr, 0), lim), min(max(col0 + dc, 0), lim))[0])
        out[r] = torch.stack(xs)
        if data.space is not None:  # LAYOUT units, as sample_regions gives
            out[r] = data.space.to_standard(out[r])
    return out


# ----------------------------------------------------------------------------- pictures


def patch_tiles(x: torch.Tensor) -> np.ndarray:
    """[7, p, p] model space -> [3p, p, 3] display image: diffuse (sRGB), specular (grey), normal ((n+1)/2)."""
    x = x.float().clamp(-1, 1)
    d = (x[0:3] + 1) / 2  # the model's diffuse channels are sRGB-encoded already
    s = ((x[3:4] + 1) / 2).expand(3, -1, -1)
    nm = (torch.nn.functional.normalize(x[4:7], dim=0, eps=1e-6) + 1) / 2
    return torch.cat([d, s, nm], dim=1).permute(1, 2, 0).numpy()


def sample_grid(samples: dict[str, torch.Tensor], real: dict[str, torch.Tensor] | None = None, k: int = 4,
                scale: int = 2, label: bool = True) -> np.ndarray:
    """A float [H, W, 3] grid: one row per region, k real patches | k samples; each patch = diffuse/spec/normal."""
    gap = 4
    rows = []
    for r, xs in samples.items():
        cells = []
        if real is not None:
            cells += [patch_tiles(t) for t in real[r][:k]]
            cells.append(np.ones((cells[0].shape[0], gap * 2, 3)))
        cells += [patch_tiles(t) for t in xs[:k]]
        row = np.concatenate([np.concatenate([c, np.ones((c.shape[0], gap, 3))], axis=1) for c in cells], axis=1)
        rows += [row, np.ones((gap, row.shape[1], 3))]
    img = np.concatenate(rows, axis=0)
    if scale > 1:
        img = img.repeat(scale, 0).repeat(scale, 1)
    if label:
        img = _label_rows(img, list(samples), real is not None)
    return img


def _label_rows(img: np.ndarray, names: list[str], with_real: bool) -> np.ndarray:
    from PIL import Image, ImageDraw

    margin = 72
    h, w, _ = img.shape
    canvas = np.ones((h + 18, w + margin, 3))
    canvas[18:, margin:] = img
    im = Image.fromarray((canvas * 255).astype(np.uint8))
    draw = ImageDraw.Draw(im)
    row_h = h / len(names)
    for i, n in enumerate(names):
        draw.text((4, 18 + i * row_h + row_h / 2 - 6), n, fill=(0, 0, 0))
    header = "real (held-out / training data)   |   samples" if with_real else "samples"
    draw.text((margin, 3), header, fill=(0, 0, 0))
    return np.asarray(im).astype(np.float64) / 255


def write_grid(path: str | Path, samples, real=None, k: int = 4, scale: int = 2) -> Path:
    write_image_8bit(path, sample_grid(samples, real, k=k, scale=scale))
    return Path(path)


# ----------------------------------------------------------------------------- statistics


def radial_power_spectrum(x: torch.Tensor) -> torch.Tensor:
    """[n, C, p, p] -> [C, p // 2] radially averaged power spectrum (per-patch mean removed, averaged over n)."""
    x = x.double()
    x = x - x.mean(dim=(-2, -1), keepdim=True)
    p = x.shape[-1]
    win = torch.hann_window(p, periodic=False, dtype=torch.float64)
    x = x * (win[:, None] * win[None, :])
    pw = torch.fft.fft2(x).abs().pow(2).mean(0)  # [C, p, p]
    f = torch.fft.fftfreq(p, d=1.0 / p, dtype=torch.float64)
    r = torch.sqrt(f[:, None] ** 2 + f[None, :] ** 2).round().long().flatten()
    nb = p // 2
    keep = r < nb
    out = torch.zeros(x.shape[1], nb, dtype=torch.float64)
    cnt = torch.zeros(nb, dtype=torch.float64).index_add_(0, r[keep], torch.ones(int(keep.sum()), dtype=torch.float64))
    for c in range(x.shape[1]):
        out[c].index_add_(0, r[keep], pw[c].flatten()[keep])
    return out / cnt.clamp_min(1)


def spectrum_distance(a: torch.Tensor, b: torch.Tensor) -> float:
    """Mean |log10 P_a - log10 P_b| over radial bins 1..p/2-1 and channels, for patch sets [n, C, p, p]."""
    pa, pb = radial_power_spectrum(a), radial_power_spectrum(b)
    eps = 1e-8  # a flat channel (e.g. constant specular) should not dominate the mean
    return float((pa[:, 1:] + eps).log10().sub((pb[:, 1:] + eps).log10()).abs().mean())


def redness(x: torch.Tensor) -> torch.Tensor:
    """[n, 7, p, p] -> [n] mean chromaticity r / (r + g + b) of the linear diffuse albedo."""
    lin = srgb_to_linear(((x[:, 0:3] + 1) / 2).clamp(0, 1))
    return (lin[:, 0] / lin.sum(1).clamp_min(1e-6)).mean(dim=(-2, -1))


def specular(x: torch.Tensor) -> torch.Tensor:
    """[n, 7, p, p] -> [n] mean specular albedo (linear, [0, 1])."""
    return ((x[:, 3] + 1) / 2).mean(dim=(-2, -1))


def _diff(a: torch.Tensor, b: torch.Tensor) -> tuple[float, float]:
    """Paired mean difference mean(a - b) and its standard error (a[i], b[i]: same noise / same subject)."""
    d = (a - b).double()
    se = float(d.std(unbiased=True)) / math.sqrt(len(d)) if len(d) > 1 else float("nan")
    return float(d.mean()), se


def calibration(samples: torch.Tensor, real: torch.Tensor) -> dict:
    """How often a sampled patch falls outside the truth's range, per channel.

    For each patch, its level (mean over the patch) and its contrast (std over
    the patch), per channel; the truth's range is [min, max] of that statistic
    over the real patches of the same region. `outside_mean[c]` and
    `outside_std[c]` are the fractions of samples outside it. A calibrated
    sampler draws patches exchangeable with the real ones, and then a draw
    falls outside the min..max of n real patches with probability 2 / (n + 1)
    (`expected`); much more means the prior's samples leave the data's range
    (too pale, too glossy, too rough a normal), much less that they huddle
    inside it (too little variety).
    """
    out = {"n_samples": len(samples), "n_real": len(real), "expected": 2.0 / (len(real) + 1)}
    for name, stat in (("mean", lambda x: x.mean(dim=(2, 3))), ("std", lambda x: x.std(dim=(2, 3)))):
        s, t = stat(samples.double()), stat(real.double())                     # [n, 7], [m, 7]
        lo, hi = t.min(0).values, t.max(0).values
        out[f"outside_{name}"] = ((s < lo) | (s > hi)).double().mean(0).tolist()
        out[f"real_{name}_range"] = [lo.tolist(), hi.tolist()]
    return out


def evaluate(prior: Prior, data: ScanDataset, n: int = 16, seed: int = 0, steps: int = 32,
             bf16: bool = True, per_subject: int = 4, template=None) -> dict:
    """All the numbers `dora eval-prior` prints, as a dict (plus the samples and real patches)."""
    samples = sample_regions(prior, n, seed=seed, steps=steps, bf16=bf16, template=template)
    real = real_regions(data, jitter=data.p // 8, per_subject=per_subject, seed=seed, template=template)
    half = len(data) // 2
    real_a = real_regions(data, subjects=range(half), jitter=data.p // 8, per_subject=per_subject, seed=seed + 1,
                          template=template) if half >= 1 else None
    real_b = real_regions(data, subjects=range(half, len(data)), jitter=data.p // 8, per_subject=per_subject,
                          seed=seed + 2, template=template) if half >= 1 else None
    regions = {}
    for r in REGIONS:
        s, t = samples[r], real[r]
        others = torch.cat([real[o] for o in REGIONS if o != r])
        regions[r] = {
            "sample_mean": s.mean(dim=(0, 2, 3)).tolist(), "sample_std": s.std(dim=(0, 2, 3)).tolist(),
            "real_mean": t.mean(dim=(0, 2, 3)).tolist(), "real_std": t.std(dim=(0, 2, 3)).tolist(),
            "psd_sample_vs_real": spectrum_distance(s, t),
            "psd_real_vs_real": spectrum_distance(real_a[r], real_b[r]) if real_a is not None else float("nan"),
            "psd_other_regions_vs_real": spectrum_distance(others, t),
            "mean_abs_err": float((s.mean(dim=(0, 2, 3)) - t.mean(dim=(0, 2, 3))).abs().mean()),
            "mean_abs_err_nearest_other_region": min(
                float((s.mean(dim=(0, 2, 3)) - real[o].mean(dim=(0, 2, 3))).abs().mean()) for o in REGIONS if o != r),
            "calibration": calibration(s, t),
        }
    effect = {}
    for name, fn in (("redness", redness), ("specular", specular)):
        effect[name] = {"samples": _diff(fn(samples["lip"]), fn(samples["forehead"])),
                        "real": _diff(fn(real["lip"]), fn(real["forehead"]))}
    return {"regions": regions, "effect": effect, "samples": samples, "real": real,
            "n_samples": n, "n_real": len(real[REGIONS[0]]), "seed": seed, "steps": steps,
            "cond": prior.config.cond}


def format_report(res: dict, prior: Prior, data_desc: str) -> str:
    ch = LAYOUT["channels"]
    short = ["dR", "dG", "dB", "spec", "nx", "ny", "nz"]
    lines = [f"prior: {getattr(prior, 'source', '?')}  (cond={prior.config.cond}, "
             f"{prior.config.map_resolution}^2 maps, {prior.config.patch_size}^2 patches, "
             f"{prior.n_params() / 1e6:.2f} M parameters)",
             f"real patches: {data_desc}; {res['n_real']} per region (jittered +-{prior.config.patch_size // 8} px); "
             f"samples: {res['n_samples']} per region, DDIM {res['steps']} steps, seed {res['seed']}",
             "", "per-channel mean / std (model space [-1, 1]; channels " + ", ".join(ch) + ")"]
    for r, v in res["regions"].items():
        lines.append(f"  {r:9s} " + "  ".join(f"{short[c]:>4s} {v['sample_mean'][c]:+.3f}/{v['sample_std'][c]:.3f}"
                                               for c in range(7)) + "   samples")
        lines.append(f"  {'':9s} " + "  ".join(f"{short[c]:>4s} {v['real_mean'][c]:+.3f}/{v['real_std'][c]:.3f}"
                                               for c in range(7)) + "   real")
    lines += ["", "region mean error (mean |sample mean - real mean| over channels) and radially averaged power "
              "spectrum distance (mean |log10 P_s - log10 P_r|):",
              f"  {'region':9s} {'mean err':>9s} {'vs nearest other region':>24s} {'PSD dist':>9s} "
              f"{'real-vs-real floor':>19s} {'other regions':>14s}"]
    for r, v in res["regions"].items():
        lines.append(f"  {r:9s} {v['mean_abs_err']:9.4f} {v['mean_abs_err_nearest_other_region']:24.4f} "
                     f"{v['psd_sample_vs_real']:9.3f} {v['psd_real_vs_real']:19.3f} {v['psd_other_regions_vs_real']:14.3f}")
    cal = next(iter(res["regions"].values()))["calibration"]
    lines += ["", f"calibration: fraction of samples whose patch mean (level) / patch std (contrast) falls outside "
              f"the range of the {cal['n_real']} real patches of the region (calibrated: about "
              f"{cal['expected']:.3f}; more: samples leave the data's range, less: too little variety)"]
    for r, v in res["regions"].items():
        c = v["calibration"]
        lines.append(f"  {r:9s} " + "  ".join(f"{short[k]:>4s} {c['outside_mean'][k]:.2f}/{c['outside_std'][k]:.2f}"
                                               for k in range(7)))
    lines += ["", "UV-conditioning effect (lip minus forehead, paired: same noise for samples, same subject for "
              "real patches; +- standard error):"]
    for name, label in (("redness", "redness r/(r+g+b)"), ("specular", "specular albedo")):
        (ds, ses), (dr, ser) = res["effect"][name]["samples"], res["effect"][name]["real"]
        lines.append(f"  {label:18s} samples {ds:+.4f} +- {ses:.4f}   real {dr:+.4f} +- {ser:.4f}")
    (dr_s, se_r), (ds_s, se_s) = res["effect"]["redness"]["samples"], res["effect"]["specular"]["samples"]
    shown = dr_s > 2 * se_r and ds_s < -2 * se_s
    if prior.config.cond == "none":
        zero = dr_s == 0.0 and ds_s == 0.0
        lines.append("  cond=none: the samples do not depend on their UV position; from the same noise the lip and "
                     f"forehead samples are {'identical (difference exactly 0)' if zero else 'NOT identical (unexpected)'}.")
    else:
        lines.append(f"  lip samples {'ARE' if shown else 'are NOT'} redder and less specular than forehead "
                     "samples (both beyond 2 standard errors)" )
    return "\n".join(lines)


# ----------------------------------------------------------------------------- held-out data


def heldout_procedural(n_subjects: int, resolution: int, seed: int, folder: Path) -> Path:
    """Write n procedural subjects (seeds distinct from training) for evaluation."""
    from .procedural import write_dataset

    write_dataset(folder, n_subjects, resolution=resolution, seed=seed, progress=False)
    return folder


# ----------------------------------------------------------------------------- CLI


def add_commands(sub) -> None:
    p = sub.add_parser("eval-prior", help="evidence that a prior learned: region statistics, spectra, UV effect",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("ckpt", nargs="?", default=None, help="prior checkpoint (default: the shipped demo prior)")
    p.add_argument("--data", type=Path, default=None,
                   help="held-out subject folders (default: generate 8 procedural subjects with held-out seeds)")
    p.add_argument("--n", type=int, default=16, help="samples per region")
    p.add_argument("--steps", type=int, default=32, help="DDIM steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--grid", type=Path, default=None,
                   help="sample grid PNG (default: beside --json, else beside the checkpoint; the shipped prior's: here)")
    p.add_argument("--json", type=Path, default=None, help="also write the numbers as JSON")
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-bf16", dest="bf16", action="store_false", help="sample in float32")
    p.set_defaults(func=_cmd_eval)


def _cmd_eval(args) -> int:
    from ..core.prior.checkpoint import DEMO_PRIOR, load_prior

    torch.manual_seed(args.seed)
    prior = load_prior(args.ckpt, device=args.device)
    cfg = prior.config
    if getattr(cfg, "model_type", "") == "kdiffusion-image_v1":
        raise DoraError(f"{args.ckpt}: an imported prior (WildCap's); eval-prior compares a prior with the "
                        "procedural training data it was trained on, which this one was not. Fix: use it with "
                        "`dora reconstruct --prior`.")
    with tempfile.TemporaryDirectory(prefix="dora-eval-") as tmp:
        data_dir = args.data
        if data_dir is None:
            data_dir = heldout_procedural(8, cfg.map_resolution, 1_000_000 + args.seed, Path(tmp) / "heldout")
        data = ScanDataset(data_dir, cfg.replace(mirror=0.0), progress=sys.stderr.isatty())
        res = evaluate(prior, data, n=args.n, seed=args.seed, steps=args.steps, bf16=args.bf16)
    print(format_report(res, prior, f"{len(data)} subjects from {data_dir if args.data else 'procedural (held-out seeds)'}"))
    ckpt = Path(args.ckpt) if args.ckpt else DEMO_PRIOR
    name = ckpt.name.removesuffix(".safetensors") + ".eval-grid.png"
    # beside the JSON, else beside the checkpoint; never inside the installed package (the shipped prior)
    shipped = ckpt.resolve().parent == DEMO_PRIOR.resolve().parent
    grid = args.grid or (Path(args.json).with_name(name) if args.json else Path(name) if shipped else
                         ckpt.with_name(name))
    write_grid(grid, res["samples"], res["real"])
    print(f"sample grid: {grid}")
    if args.json:
        from ..core.fileio import write_json

        write_json(args.json, {k: v for k, v in res.items() if k not in ("samples", "real")})
    return 0
