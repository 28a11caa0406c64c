"""`dora bench fidelity`: the out-of-distribution fidelity benchmark (issue 9), the first measure of any change
to reconstruction. Nothing may be trained or tuned on its subjects (tune on subjects.DEV_SEEDS).

For each subject (subjects.ALL_SUBJECT_NAMES: the in-distribution demo subject, then OOD subjects of three
skin families (benchmarks/families.py: ood_skin.py's colorimetric one, skin_biophysical.py, skin_measured.py),
one rendered by Cycles with an unknown ambient and one by Cycles with subsurface scattering) it makes the
capture once (cached under --work; truth maps at --map-resolution, default 1024), reconstructs at the defaults with DPS and, unless --no-optimize, with the prior-free
`--method optimize` (each in its own process, so wall time and peak RSS are its own; results are cached
too, --rerun redoes them; `--prior CKPT` samples DPS with that prior instead of the shipped one), and prints
one table, a row per subject and method:

- held-out PSNR / SSIM (core.evaluate, the paper's Table 1 protocol) and, as the reference, the held-out
  PSNR that the TRUE maps give at half the map resolution (under the true lighting when lighting.json was
  complete, else under the reconstruction's lighting);
- diffuse PSNR (sRGB and linear), specular PSNR, normal mean angle next to a flat normal map's, all over
  the texels the training views observe;
- chi^2 per observed value on the training views, L_pho / (n sigma^2) (core.evaluate.chi2_of_maps, sigma
  from the capture's known noise);
- wall time and peak RSS of the reconstruction;

and a second table, the round-2 figures (benchmarks/ood_metrics.py: held-out PSNR against the noise-free
frames, chi^2 on the held-out views, the specular's mean and spread, a relit view under a side light, and
their references), the Cycles-rendered subjects apart.

It writes fidelity.json and, per row, error pictures into --work/pictures: a held-out frame, its
re-render, the true maps' re-render and 4x the error; the maps next to the truth.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..core.errors import SettingsError
from ..core.fileio import read_json, write_json
from .subjects import ALL_SUBJECT_NAMES, ensure_subject

HOLDOUT = 4


def _case_reconstruct(q, kwargs: dict):
    from ..core.api import ReconstructConfig, reconstruct

    t0 = time.perf_counter()

    def progress(p):  # a line every 10 steps: a 1K run on a shared CPU takes long
        if p.stage == "sample" and (p.step % 10 == 0 or p.step == p.total):
            print(f"  [{kwargs['method']}] step {p.step}/{p.total} at {p.elapsed:.0f} s", flush=True)
        elif p.stage not in ("sample", "done"):
            print(f"  [{kwargs['method']}] {p.message}", flush=True)

    res = reconstruct(ReconstructConfig(**kwargs), progress)
    q.put({"wall_s": time.perf_counter() - t0, "peak_rss_gb": res.report["peak_rss_gb"]})


def run_reconstruction(capture: Path, out: Path, method: str, resolution: int, steps: int | None, views: int,
                       rerun: bool, prior: Path | None = None, guidance: str = "dps", seed: int = 0) -> dict:
    """report.json of the reconstruction, made in a spawned process unless a matching one is cached
    (prior: a checkpoint for DPS; None: the shipped demo prior; guidance: DPS's, --guidance)."""
    from .cases import run_case

    rp = out / "report.json"
    stamp = out.parent / f"{out.name}.code"  # beside OUT: the reconstruction's own files stay the contract's
    code = code_fingerprint()
    if rp.is_file() and not rerun:
        rep = read_json(rp)
        st = rep.get("settings", {})
        same_code = stamp.is_file() and stamp.read_text().strip() == code
        if same_code and st.get("method") == method and rep.get("resolution") == resolution and \
                st.get("views") == views and st.get("steps") == (steps or st.get("steps")) and \
                st.get("guidance", "dps") == guidance and st.get("seed", 0) == seed and \
                (rep.get("prior") or {}).get("path", "demo") == str(prior or "demo"):
            return rep
    kw = dict(capture=capture, out=out, method=method, resolution=resolution, steps=steps, views=views,
              holdout=HOLDOUT, force=True, seed=seed, preview_every=0, prior=prior, guidance=guidance)
    run_case(_case_reconstruct, kw)
    stamp.write_text(code + "\n")
    return read_json(rp)


def code_fingerprint() -> str:
    """SHA-256 over the engine's sources (core/**/*.py): a cached reconstruction is reused only when the code
    that made it is the code under test (a changed default must not be measured by an old result)."""
    import hashlib

    root = Path(__file__).resolve().parents[1] / "core"
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


def truth_reference(capture, gt_dir: Path, lighting, held: list[int], resolution: int) -> dict:
    """Held-out PSNR / SSIM of the true maps at half resolution."""
    from ..core.evaluate import psnr, ssim
    from ..core.maps import read_maps
    from ..core.reconstruct import render_views

    half = read_maps(gt_dir, resolution=max(resolution // 2, 16))
    renders = render_views(half, capture, held, lighting)
    ps, ss = [], []
    for i, r in zip(held, renders):
        img, m = capture.load_image(i), capture.load_mask(i)
        ps.append(psnr(r, img, m))
        ss.append(ssim(r, img, m))
    return {"psnr": float(np.mean(ps)), "ssim": float(np.mean(ss)), "resolution": half.resolution}


def error_pictures(work: Path, tag: str, capture, recon_maps, gt_maps, lighting, true_lighting, view: int) -> list[Path]:
    from PIL import Image

    from ..core.fileio import linear_to_srgb, write_image_8bit
    from ..core.maps import read_maps
    from ..core.reconstruct import render_views

    def tile(a, size=256):
        a = np.clip(np.asarray(a, np.float32), 0, 1)
        if a.ndim == 2:
            a = np.repeat(a[..., None], 3, 2)
        im = Image.fromarray((a * 255 + 0.5).astype(np.uint8))
        s = size / max(im.size)
        im = im.resize((max(1, round(im.size[0] * s)), max(1, round(im.size[1] * s))), Image.BILINEAR)
        c = np.zeros((size, size, 3), np.float32)
        b = np.asarray(im, np.float32) / 255
        y0, x0 = (size - b.shape[0]) // 2, (size - b.shape[1]) // 2
        c[y0:y0 + b.shape[0], x0:x0 + b.shape[1]] = b
        return c

    d = work / "pictures"
    d.mkdir(parents=True, exist_ok=True)
    frame = capture.load_image(view)
    mask = capture.load_mask(view)
    rec = render_views(recon_maps, capture, [view], lighting)[0]
    half = read_maps(capture.gt_dir, resolution=max(recon_maps.resolution // 2, 16))
    tru = render_views(half, capture, [view], true_lighting)[0]
    m3 = mask[..., None] if mask is not None else 1.0
    row = [frame, rec, np.abs(frame - rec) * 4 * m3, tru, np.abs(frame - tru) * 4 * m3]
    p1 = d / f"{tag}_heldout.png"
    write_image_8bit(p1, np.concatenate([tile(a, 320) for a in row], 1))
    hwc = lambda t: t.detach().float().numpy().transpose(1, 2, 0)
    maps_row = []
    for m in (recon_maps, gt_maps):
        maps_row.append([hwc(linear_to_srgb(m.diffuse)), hwc(m.specular)[..., 0], hwc((m.normal + 1) / 2)])
    err = [np.abs(maps_row[0][k] - maps_row[1][k]) * (4 if k < 2 else 8) for k in range(3)]
    rows = [np.concatenate([tile(a) for a in r], 1) for r in (maps_row[0], maps_row[1], err)]
    p2 = d / f"{tag}_maps.png"
    write_image_8bit(p2, np.concatenate(rows, 0))
    return [p1, p2]


def evaluate_row(work: Path, name: str, method: str, cap_dir: Path, rec_dir: Path, report: dict) -> dict:
    import torch

    from ..core.capture import Lighting, load_capture
    from ..core.evaluate import chi2_of_maps, estimate_noise_sigma, evaluate, normal_angle_deg, observed_texels
    from ..core.maps import Maps, read_maps

    cap = load_capture(cap_dir, require_ict=False)
    m = evaluate(cap_dir, rec_dir)
    maps = read_maps(rec_dir)
    n = maps.resolution
    lighting = Lighting.from_json(read_json(rec_dir / "lighting.json"))
    train, held = report["views"]["train"], report["views"]["holdout"]
    gt = read_maps(cap.gt_dir, resolution=n)
    obs = observed_texels(cap, train, n)
    flat = Maps.constant(n).normal
    true_lt = Lighting.from_json(read_json(cap.gt_dir / "lighting.json"))
    true_lt = true_lt if (cap_dir / "lighting.json").is_file() and cap.lighting.complete else lighting
    chi = chi2_of_maps(cap, maps, lighting, train)
    chi_true = chi2_of_maps(cap, gt, true_lt, train)
    sig_est = estimate_noise_sigma([cap.load_image(i) for i in train], [cap.load_mask(i) for i in train])
    ref = truth_reference(cap, cap.gt_dir, true_lt, held, n)
    pics = error_pictures(work, f"{name}_{method}", cap, maps, gt, lighting, true_lt, held[0] if held else train[0])
    refs = map_references(gt, obs, report["settings"])
    from .ood_metrics import round2_row

    round2 = round2_row(cap, maps, lighting, read_maps(cap.gt_dir), true_lt, train, held, obs)
    return {
        "family": family_of(name), "round2": round2,
        "subject": name, "method": method, "resolution": n, "steps": report["settings"].get("steps"),
        "views": len(train), "holdout": held,
        "heldout_psnr": m["psnr"], "heldout_ssim": m["ssim"],
        "diffuse_psnr_srgb": m["diffuse_psnr"], "diffuse_psnr_linear": m["diffuse_psnr_linear"],
        "specular_psnr": m["specular_psnr"], "normal_angle_deg": m["normal_angle_deg"],
        "flat_normal_angle_deg": normal_angle_deg(flat, gt.normal, obs),
        "specular_mean": float(maps.specular[0].numpy()[obs].mean()),
        "specular_mean_truth": float(gt.specular[0].numpy()[obs].mean()),
        "specular_corr": float(np.corrcoef(maps.specular[0].numpy()[obs], gt.specular[0].numpy()[obs])[0, 1]),
        "chi2": chi["chi2"], "residual_mse": chi["mse"], "sigma": chi["sigma"], "sigma_source": chi["sigma_source"],
        "chi2_estimated_sigma": chi["L_pho"] / (chi["n"] * sig_est**2), "sigma_estimated": sig_est,
        "chi2_true_maps": chi_true["chi2"], "residual_mse_true_maps": chi_true["mse"],
        "truth_half_heldout_psnr": ref["psnr"], "truth_half_heldout_ssim": ref["ssim"],
        "lighting": report.get("lighting", {}).get("source"),
        "wall_s": report["timings_s"]["total"], "peak_rss_gb": report["peak_rss_gb"],
        "pictures": [str(p) for p in pics],
        "seam_score_diffuse": m["seam_score_diffuse"],
        **refs,
    }


def map_references(gt, obs: np.ndarray, settings: dict) -> dict:
    """What two partial truths give, printed beside the maps so that each figure has its scale:

    - specular_psnr_level_only: a constant specular map at the truth's mean (observed texels), i.e. the level
      known exactly and no layout at all;
    - normal_angle_truth_band_limited: the true normal map through the pipeline's band limit (the run's
      normal_band x pixel footprint; 0 when the run kept all detail), the error the band limit alone costs, a
      floor for any band-limited estimate."""
    from ..core.evaluate import normal_angle_deg
    from ..core.maps import maps_to_model, model_to_maps
    from ..core.consistency import band_limit_normals

    s = gt.specular[0].numpy()[obs]
    level_only = -10 * np.log10(float(np.mean((s - s.mean()) ** 2)) + 1e-12)
    band, fp = settings.get("normal_band") or 0.0, settings.get("pixel_footprint_texels") or 0.0
    limited = model_to_maps(band_limit_normals(maps_to_model(gt), fp, band)) if band > 0 and fp > 0 else gt
    return {"specular_psnr_level_only": level_only,
            "normal_angle_truth_band_limited": normal_angle_deg(limited.normal, gt.normal, obs)}


def format_table(rows: list[dict]) -> str:
    head = ("| subject | method | held-out PSNR / SSIM | truth at N/2 | diffuse sRGB | diffuse linear | "
            "specular (level only) | normal (flat map; truth band-limited) | chi^2 (true maps) | wall | peak RSS |")
    lines = [head, "| " + " | ".join(["---"] * 11) + " |"]
    for r in rows:
        lines.append(
            f"| {r['subject']} | {r['method']} | {r['heldout_psnr']:.2f} dB / {r['heldout_ssim']:.3f} | "
            f"{r['truth_half_heldout_psnr']:.2f} dB | {r['diffuse_psnr_srgb']:.2f} dB | "
            f"{r['diffuse_psnr_linear']:.2f} dB | {r['specular_psnr']:.2f} dB ({r['specular_psnr_level_only']:.2f}) | "
            f"{r['normal_angle_deg']:.2f} deg ({r['flat_normal_angle_deg']:.2f}; "
            f"{r['normal_angle_truth_band_limited']:.2f}) | "
            f"{r['chi2']:.2f} ({r['chi2_true_maps']:.2f}) | {r['wall_s'] / 60:.1f} min | {r['peak_rss_gb']:.2f} GB |")
    return "\n".join(lines)


def family_of(name: str) -> str:
    """The skin family of a subject (benchmarks/families.py), "(Cycles...)" where Cycles rendered it."""
    from .families import SSS_SUBJECT, bench_subjects
    from .subjects import BENCH_SUBJECTS

    if name == "demo":
        return "in-distribution"
    if name in SSS_SUBJECT:
        return f"{SSS_SUBJECT[name][0]} (Cycles, subsurface)"
    if name in BENCH_SUBJECTS and BENCH_SUBJECTS[name][3] == "cycles":
        return "colorimetric (Cycles)"
    return bench_subjects()[name][0]


def run(args) -> dict:
    work = Path(args.work)
    names = [s.strip() for s in args.subjects.split(",")] if args.subjects else list(ALL_SUBJECT_NAMES)
    for s in names:
        if s not in ALL_SUBJECT_NAMES:
            raise SettingsError(f"--subjects: unknown subject {s!r}; choose from {', '.join(ALL_SUBJECT_NAMES)}.")
    n = args.resolution
    if n < 16 or n & (n - 1):
        raise SettingsError(f"--resolution must be a power of two >= 16 (got {n}).")
    guidances = [g.strip() for g in (getattr(args, "guidance", None) or "dps").split(",")]
    seeds = [int(x) for x in str(getattr(args, "seeds", None) or "0").split(",")]
    # (row name, method, guidance, seed): DPS's sampler under each guidance and seed, then the prior-free fit
    methods = [(g if s == 0 else f"{g}-s{s}", "dps", g, s) for g in guidances for s in seeds]
    methods += [] if args.no_optimize else [("optimize", "optimize", "dps", 0)]
    rows = []
    out_json = Path(args.json) if args.json else work / "fidelity.json"
    for name in names:
        t0 = time.perf_counter()
        cap = ensure_subject(name, work, getattr(args, "map_resolution", None) or 1024, args.views + HOLDOUT)
        print(f"[fidelity] {name}: capture {cap} ({time.perf_counter() - t0:.0f} s)", flush=True)
        for label, method, guidance, seed in methods:
            rec = work / "recon" / f"{name}_{label}_{n}_{args.steps or 'default'}_{args.views}"
            t0 = time.perf_counter()
            rep = run_reconstruction(cap, rec, method, n, args.steps, args.views, args.rerun,
                                     args.prior if method == "dps" else None, guidance, seed)
            row = evaluate_row(work, name, label, cap, rec, rep)
            rows.append(row)
            print(f"[fidelity] {name} {label}: held-out {row['heldout_psnr']:.2f} dB, chi^2 {row['chi2']:.2f} "
                  f"({time.perf_counter() - t0:.0f} s with evaluation)", flush=True)
            write_json(out_json, {"rows": rows})
    print()
    print(format_table(rows))
    print(f"\nchi^2 = L_pho / (n sigma^2) on the training views, sigma the capture's known noise (in brackets: the "
          f"true maps at N); truth at N/2: held-out PSNR of the true maps at half resolution; specular's level "
          f"only: a constant map at the truth's mean; truth band-limited: the true normals through the run's band "
          f"limit. JSON: {out_json}; pictures: {work / 'pictures'}")
    from .ood_metrics import format_round2

    model = [r for r in rows if "Cycles" not in r["family"]]
    cycles = [r for r in rows if "Cycles" in r["family"]]
    print("\nRound 2 (docs/reconstruction.md, \"The OOD benchmark, round 2\"): the model-rendered subjects")
    print(format_round2(model))
    if cycles:
        print("\nRendered by Cycles (another renderer, an unknown ambient; with subsurface scattering where named): "
              "the truth's own chi^2 in brackets is the floor")
        print(format_round2(cycles))
    print("\nheld-out noise-free: against gt/clean (the truth's frames without noise; n/a where a capture has "
          "none); relit: a held-out camera's view under a point light 25 cm right and 15 cm up of it, no ambient, "
          "against the true maps under the same light; truth N/2: the true maps at half resolution")
    return {"rows": rows}
