"""The phase after sampling, studied on one sampler run per subject (issue 30, "the frames first").

`python -m dora_face.benchmarks.refine_study --subjects biophysical-dev600,measured-dev700 --variants default,long`

runs `dora reconstruct` at the 1K defaults on each subject's capture (benchmarks/families.py, 20 + 4 views,
sigma 0.01) up to the end of sampling, keeps the posterior samples (work/samples/<subject>_<k>.pt, so a later
call skips the sampler), and then, instead of the default data-consistency phase alone, runs each variant of
the phase after sampling (VARIANTS: core.consistency.Refine settings and what the anchor is) on the same
samples, followed by the pipeline's own fill and normal band limit. Every variant is measured by the round-2
figures (benchmarks/ood_metrics.py): maps, held-out views against the noise-free frames, chi^2, relit.

The samples are the sampler's, unchanged: a variant differs from the default only in what follows them, so one
sampler run (about 6 min at 1K on 2 quiet cores) serves every variant (about 1 min each, with its figures).
Choose on dev subjects only (families.protocol()); report on the bench subjects of the family left out.
`--table` prints the JSON's rows as markdown. scripts/replay_refine.py is the older replay: from a result folder's
PNG maps (one sample, band-limited once already), with the frames' oracle bounds (--oracle).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

# name -> (Refine overrides, anchor transform or None, what it tests)
VARIANTS: dict[str, tuple[dict, str | None, str]] = {
    "none": ({"iters": 0}, None, "the samples' consensus, no data-consistency phase"),
    "default": ({}, None, "today's phase (core.settings defaults)"),
    "long": ({"iters": 120}, None, "4x the iterations: is the phase stopped short of the frames?"),
    "spec16": ({"coarse_specular": 16}, None, "a finer free specular field (64 texels)"),
    "spec-tau": ({"tau": (0.02, 0.06, 0.02)}, None, "a looser specular anchor (the default since)"),
    "first": ({"tilt": 0.005, "tau": (0.02, 0.02, 0.02)}, None, "the phase before both changes of issue 30"),
    "tau2": ({"tau": (0.02, 0.02, 0.02)}, None, "every texel anchor 0.02, before the specular's became 0.06"),
    "flat-anchor": ({}, "flat_normals", "the normals' anchor flat: the prior's normal detail dropped"),
    "ntau": ({"tau": (0.02, 0.02, 0.005)}, None, "a tighter anchor on the normals' texels"),
    "nfreeze": ({"tau": (0.02, 0.02, 0.001)}, None, "the normals' texels held; only the coarse field moves them"),
    "flat-freeze": ({"tau": (0.02, 0.02, 0.001)}, "flat_normals", "flat normals, held; only the coarse field"),
    "tilt-strong": ({"tilt": 0.001}, None, "a 5x tighter prior on the normal field's cell tilts"),
    "no-nfield": ({"coarse_normal": 0}, None, "no free normal field (the diffuse keeps its own)"),
    "nfield16": ({"coarse_normal": 16}, None, "a free normal field of 16 cells (64 texels)"),
    "hp-nofield": ({"coarse_normal": 0}, "highpass_normals", "the prior's normal tilt at 16 texels removed, no normal field"),
    "flat-nofield": ({"coarse_normal": 0}, "flat_normals", "flat normals, no normal field: the texels move within tau"),
    "tilt5": ({"tilt": 0.005}, None, "the tilt prior before 0.002 became the default"),
    "tilt2": ({"tilt": 0.002}, None, "a 2.5x tighter tilt prior than 0.005 (the default since)"),
    "tilt05": ({"tilt": 0.0005}, None, "a 10x tighter tilt prior"),
    "tilt1-ntau": ({"tilt": 0.001, "tau": (0.02, 0.02, 0.01)}, None, "tilt 0.001 and the normals' texels half as free"),
    "tilt1-spec16": ({"tilt": 0.001, "coarse_specular": 16}, None, "tilt 0.001 and a 64-texel specular field"),
    "spec-smooth": ({}, "smooth_specular", "the prior's specular pattern finer than 32 texels dropped"),
    "tilt1-spec-smooth": ({"tilt": 0.001}, "smooth_specular", "tilt 0.001 and the smooth specular anchor"),
}


class _SamplesTaken(Exception):
    """Raised by the patched phase once the variants ran: the pipeline writes nothing."""


def _anchor(x: torch.Tensor, how: str | None) -> torch.Tensor:
    if how is None:
        return x
    if how == "flat_normals":
        x = x.clone()
        x[4:6] = 0.0
        x[6] = 1.0
        return x
    if how == "highpass_normals":  # each 16-texel cell's mean tangent removed: the prior keeps only its detail
        import torch.nn.functional as F

        x = x.clone()
        t = x[4:6]
        n = x.shape[-1]
        x[4:6] = t - F.interpolate(F.avg_pool2d(t[None], 16), size=(n, n), mode="bilinear", align_corners=False)[0]
        return x
    if how == "smooth_specular":
        from ..core.consistency import gaussian_blur

        x = x.clone()
        x[3:4] = gaussian_blur(x[3:4], 16.0)
        return x
    raise ValueError(how)


def _figures(capture, maps, lighting, gt, train, held, obs) -> dict:
    from ..core.evaluate import chi2_of_maps
    from .ood_metrics import heldout_figures, map_figures, relit_figures, specular_stats

    from ..core.evaluate import ssim
    from ..core.reconstruct import render_views

    ss = [ssim(r, capture.load_image(i), capture.load_mask(i)) for i, r in zip(held, render_views(maps, capture, held,
                                                                                                  lighting))]
    return {"maps": map_figures(maps, gt, obs), "specular_stats": specular_stats(maps.specular, obs),
            "heldout_ssim": float(np.mean(ss)),
            "heldout": heldout_figures(capture, maps, lighting, held),
            "chi2_train": chi2_of_maps(capture, maps, lighting, train)["chi2"],
            "chi2_heldout": chi2_of_maps(capture, maps, lighting, held)["chi2"],
            "relit": relit_figures(capture, maps, lighting.flash_intensity, gt, lighting.flash_intensity,
                                   held)["result"]}


def study(subject: str, work: Path, variants: list[str], views: int = 20, holdout: int = 4) -> list[dict]:
    from ..core import consistency as C
    from ..core import posterior as P
    from ..core.api import ReconstructConfig, reconstruct
    from ..core.capture import Lighting, load_capture
    from ..core.evaluate import normal_angle_deg, observed_texels
    from ..core.fileio import read_json
    from ..core.maps import Maps, model_to_maps, read_maps
    from ..core.settings import DEFAULT_FILL_BELOW, DEFAULT_NORMAL_BAND
    from .ood_metrics import round2_row
    from .subjects import ensure_subject

    if "-dev" in subject:
        from .families import ensure_family_subject

        cap_dir = ensure_family_subject(subject, work, 1024, views + holdout)
    else:
        cap_dir = ensure_subject(subject, work, 1024, views + holdout)
    cap = load_capture(cap_dir, require_ict=False)
    train, held = cap.select_views(views, holdout)
    gt = read_maps(cap.gt_dir, resolution=1024)
    true_lt = Lighting.from_json(read_json(cap.gt_dir / "lighting.json"))
    obs = observed_texels(cap, train, 1024)
    flat = normal_angle_deg(Maps.constant(1024).normal, gt.normal, obs)
    (work / "samples").mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    orig_sample, orig_refine, count = P.sample_dps, C.refine_maps, [0]

    def sample(prior, x, sigmas, **kw):
        f = work / "samples" / f"{subject}_{count[0]}.pt"
        count[0] += 1
        if f.is_file():
            return torch.load(f)
        out = orig_sample(prior, x, sigmas, **kw)
        torch.save(out.cpu(), f)
        return out

    def phase(x_dps, px, lights, roughness, settings, noise_var, confidence, cancel, callback=None,
              renderer=None, layout=None):
        footprint = C.pixel_footprint(px, x_dps.shape[-1])
        for name in variants:
            over, how, _ = VARIANTS[name]
            t0 = time.perf_counter()
            s = replace(settings, **over)
            x = _anchor(x_dps, how)
            if s.iters:
                x = orig_refine(x, px, lights, roughness, s, noise_var, confidence, renderer=renderer, layout=layout)
            x = C.smooth_unobserved(x, confidence, c0=DEFAULT_FILL_BELOW)
            x = C.band_limit_normals(x, footprint, DEFAULT_NORMAL_BAND)
            dt = time.perf_counter() - t0
            maps = model_to_maps(x.cpu(), roughness, layout)
            row = {"subject": subject, "variant": name, "phase_s": dt, "flat_normal_deg": flat,
                   **_figures(cap, maps, true_lt, gt, train, held, obs)}
            if not rows:  # the references, once per subject
                r2 = round2_row(cap, maps, true_lt, read_maps(cap.gt_dir), true_lt, train, held, obs)
                row["references"] = {k: r2[k] for k in ("references", "specular_stats_truth", "heldout_truth_half",
                                                        "chi2_train_truth")} | {"relit": r2["relit"]}
            rows.append(row)
            print(_line(row), flush=True)
        raise _SamplesTaken

    P.sample_dps, C.refine_maps = sample, phase
    try:
        out = work / "scratch" / subject
        reconstruct(ReconstructConfig(capture=cap_dir, out=out, views=views, holdout=holdout, force=True,
                                      preview_every=0, resolution=1024))
    except _SamplesTaken:
        pass
    finally:
        P.sample_dps, C.refine_maps = orig_sample, orig_refine
    return rows


def _line(r: dict) -> str:
    m, s = r["maps"], r["specular_stats"]
    return (f"{r['subject']:>20} {r['variant']:>12}: held-out clean {r['heldout']['clean']:.2f} (noisy "
            f"{r['heldout']['noisy']:.2f}) dB, SSIM {r.get('heldout_ssim', float('nan')):.4f}, chi2 {r['chi2_train']:.2f}/{r['chi2_heldout']:.2f}, diffuse "
            f"{m['diffuse_srgb']:.2f}, specular {m['specular']:.2f} (mean {s['mean']:.3f}), normals "
            f"{m['normal_deg']:.2f} deg (flat {r['flat_normal_deg']:.2f}), relit {r['relit']:.2f} dB, "
            f"{r['phase_s']:.0f} s")


def format_table(rows: list[dict]) -> str:
    """A markdown table of the rows (the last one per subject and variant), each subject's references first."""
    last: dict = {}
    for r in rows:
        last[(r["subject"], r["variant"])] = r
    refs = {r["subject"]: r["references"] for r in rows if "references" in r}
    out = ["| subject | variant | held-out, noise-free (noisy) | chi^2 train / held-out | diffuse sRGB | specular "
           "(mean) | normals (flat) | relit |", "| " + " | ".join(["---"] * 8) + " |"]
    for subject in dict.fromkeys(s for s, _ in last):
        q = refs.get(subject)
        if q:
            th, st = q["references"]["truth_half"], q["specular_stats_truth"]
            out.append(f"| {subject} | truth at N/2 (16x16 blocks; const.) | {q['heldout_truth_half']['clean']:.2f} dB | "
                       f"{q['chi2_train_truth']:.2f} (truth) | {th['diffuse_srgb']:.2f} dB | "
                       f"{th['specular']:.2f} ({q['references']['specular_block16']:.2f}; "
                       f"{q['references']['specular_constant_at_true_mean']:.2f}) dB (truth {st['mean']:.3f}) | "
                       f"{th['normal_deg']:.2f} deg | {q['relit']['truth_half']:.2f} dB |")
        for (s, v), r in last.items():
            if s != subject:
                continue
            m, sp = r["maps"], r["specular_stats"]
            out.append(f"| {s} | {v} | {r['heldout']['clean']:.2f} ({r['heldout']['noisy']:.2f}) dB | "
                       f"{r['chi2_train']:.2f} / {r['chi2_heldout']:.2f} | {m['diffuse_srgb']:.2f} dB | "
                       f"{m['specular']:.2f} dB ({sp['mean']:.3f}) | {m['normal_deg']:.2f} deg "
                       f"({r['flat_normal_deg']:.2f}) | {r['relit']:.2f} dB |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", default="", help="comma-separated: dev subjects to choose on, bench to report")
    ap.add_argument("--variants", default="none,default", help=f"comma-separated, of: {', '.join(VARIANTS)}")
    ap.add_argument("--work", type=Path, default=Path("runs/fidelity"))
    ap.add_argument("--json", type=Path, default=None, help="append the rows here (default work/refine_study.json)")
    ap.add_argument("--table", action="store_true", help="print the table of the JSON's rows and stop")
    a = ap.parse_args(argv)
    out = a.json or a.work / "refine_study.json"
    if a.table:
        print(format_table(json.loads(out.read_text())["rows"]))
        return 0
    variants = [v.strip() for v in a.variants.split(",")]
    for v in variants:
        if v not in VARIANTS:
            ap.error(f"unknown variant {v!r}; choose from {', '.join(VARIANTS)}")
    old = json.loads(out.read_text())["rows"] if out.is_file() else []
    for s in a.subjects.split(","):
        rows = study(s.strip(), a.work, variants)
        old += rows
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"rows": old}, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
