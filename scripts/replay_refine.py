"""Replay the data-consistency phase on saved DPS stages, to choose its settings on dev subjects without
re-sampling (docs/reconstruction.md, "A prior on the normals' tilt", "The posterior mean").

    dora reconstruct SUBJECT --out RUN --resolution 1024 --views 20 --holdout 4 --refine 0 --fill-below 0 \
        --posterior-samples 1 [--steps S] [--seed K]          # the DPS stage alone, once per seed
    python scripts/replay_refine.py SUBJECT RUN[,RUN2,...] --tilt 0,0.005,0.002 [--out PREFIX]
    python scripts/replay_refine.py SUBJECT RUN,RUN2 --sweep tau=0.02:0.02:0.02,0.02:0.1:0.02 [--set iters=60]
    python scripts/replay_refine.py SUBJECT RUN --oracle specular     # the frames' own bound on specular

Several RUNs are combined first (their plain mean; --consensus: the pipeline's consensus_mean). Each value of
--tilt (or of --sweep's field, any `posterior.Refine` field; a tuple's items joined by ':'; --set fixes others)
runs the shipped phase (`posterior.refine_maps`), the fill and the band limit, then prints chi^2 and the maps
against SUBJECT/gt over the observed texels (normal: mean angle; low 8 / 32: both blurred at 8 / 32 texels); --out
also writes the maps and the held-out PSNR. The saved DPS maps went through the band limit once already, so the
normals here are band-limited twice (the same for every variant). Use dev subjects (benchmarks/subjects.py
DEV_SEEDS), never the benchmark's.

--oracle specular|normal: the other maps held at the truth, that map fitted to the frames alone (specular from a
constant 0.3, or with --oracle-cells C only a free C x C field on it; normals from the flat map; no prior, no
smoothing; 200 Adam iterations of the same phase at lr 0.02): what the frames say about it when everything else
is known, a bound for any prior-free estimate at this capture's resolution. Also prints the truth band-limited as
the pipeline does, what the band limit alone costs."""
from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import numpy as np
import torch

from dora_face.core.capture import load_capture, Lighting
from dora_face.core.raster import rasterize_views, default_cache_dir
from dora_face.core.render import PixelSet, Lights, MapRenderer, observed_texels
from dora_face.core.maps import read_maps, maps_to_model, model_to_maps, write_maps
from dora_face.core.fileio import read_json, linear_to_srgb
from dora_face.core import posterior as P
from dora_face.core import consistency as C
from dora_face.core.evaluate import evaluate, normal_angle_map

def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("cap"); ap.add_argument("recs")
    ap.add_argument("--tilt", default="0"); ap.add_argument("--coarse", type=int, default=64)
    ap.add_argument("--coarse-spec", type=int, default=8); ap.add_argument("--iters", type=int, default=30)
    ap.add_argument("--out", default=None); ap.add_argument("--label", default="")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--sweep", default=None, help="FIELD=V1,V2,...: one run per value of a Refine field")
    ap.add_argument("--set", action="append", default=[], help="FIELD=VALUE: a Refine field for every run")
    ap.add_argument("--oracle", choices=("specular", "normal"), default=None)
    ap.add_argument("--oracle-cells", type=int, default=0, help="--oracle specular: fit only a specular field "
                    "of C x C cells (texels held), what the frames tell at that scale")
    ap.add_argument("--truth-anchor", default="", help="diffuse,specular,normal: those channels of the start "
                    "replaced by the truth (a diagnostic: which map's error biases the others)")
    ap.add_argument("--consensus", default="", help="LEVELS[/WINDOW], e.g. 5/4: the samples combined by "
                    "posterior.consensus_mean instead of their plain mean")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    cap_dir = Path(a.cap); recs = [Path(r) for r in a.recs.split(",")]
    rep = read_json(recs[0] / "report.json")
    cap = load_capture(cap_dir, require_ict=False)
    train = rep["views"]["train"]; n = rep["resolution"]
    images = [cap.load_image(i) for i in train]; masks = [cap.load_mask(i) for i in train]
    gbs = rasterize_views(cap.mesh, [cap.frames[i].camera for i in train], default_cache_dir())
    px = PixelSet.from_gbuffers(gbs, images, masks)
    sub = px.subset(torch.nonzero(px.mask).reshape(-1))
    lt = Lighting.from_json(read_json(recs[0] / "lighting.json"), recs[0] / "lighting.json")
    lights = Lights.from_lighting(lt); r = lt.roughness
    sig = rep["fit"]["noise_sigma"]
    gt = read_maps(cap.gt_dir, resolution=n)
    mr = MapRenderer(sub, n)
    o = torch.as_tensor(observed_texels(sub, n)).bool()
    nval = sub.target.numel()
    flat_map = torch.zeros_like(gt.normal)
    flat_map[2] = 1
    flat = normal_angle_map(flat_map, gt.normal)[o].mean()

    def metrics(x):
        m = model_to_maps(x.detach(), r)
        with torch.no_grad():
            chi = float(mr.sse(P.material_from_model(x, r), lights)) / (nval * sig**2)
        ps = lambda a, b: -10 * np.log10(float(((a - b) ** 2)[..., o].mean()))
        ang = normal_angle_map(m.normal, gt.normal)[o].mean()
        lo = lambda s: normal_angle_map(C.gaussian_blur(m.normal, s), C.gaussian_blur(gt.normal, s))[o].mean()
        return (f"chi2 {chi:.3f} diff {ps(linear_to_srgb(m.diffuse), linear_to_srgb(gt.diffuse)):.2f} "
                f"spec {ps(m.specular, gt.specular):.2f} "
                f"(mean {m.specular[0][o].mean():.3f} vs {gt.specular[0][o].mean():.3f}) "
                f"normal {ang:.3f} (flat {flat:.3f}) low8 {lo(8):.3f} low32 {lo(32):.3f}")

    xs = [maps_to_model(read_maps(d)) for d in recs]
    if a.consensus:
        lv, _, win = a.consensus.partition("/")
        anchor = C.consensus_mean(torch.stack(xs), levels=int(lv), window=float(win or 4))
    else:
        anchor = torch.stack(xs).mean(0)
    xg = maps_to_model(gt)  # the truth in model units
    for ch in filter(None, a.truth_anchor.split(",")):
        sl = {"diffuse": C.DIFFUSE, "specular": C.SPECULAR, "normal": C.NORMAL}[ch]
        anchor[sl] = xg[sl]
    print(f"== {a.label} {cap_dir.name} samples {len(recs)}", flush=True)
    print("dps  :", metrics(anchor), flush=True)
    conf = C.confidence_map(sub, n)
    if a.oracle:
        t0 = time.time()
        start, tau = xg.clone(), [1e-4, 1e-4, 1e-4]
        if a.oracle == "specular":  # from specular albedo 0.3, no anchor (or only a free field of C cells)
            start[C.SPECULAR], tau[1] = 2 * 0.3 - 1, (1e-4 if a.oracle_cells else 10.0)
        else:
            start[C.NORMAL], tau[2] = torch.tensor([0.0, 0.0, 1.0]).view(3, 1, 1), 10.0  # from the flat map
        R = C.Refine(iters=200, lr=0.02, tau=tuple(tau), smooth=0, coarse=0, coarse_specular=a.oracle_cells,
                     coarse_lr=0.03, tilt=0)
        x = C.refine_maps(start, px, lights, r, R, sig**2, None, renderer=mr)
        fp = C.pixel_footprint(px, n)
        print("truth:", metrics(xg), flush=True)
        print(f"truth, normals band-limited at 0.5 x footprint {fp:.2f}:",
              metrics(C.band_limit_normals(xg, fp, 0.5)), flush=True)
        print(f"oracle {a.oracle}:", metrics(x), f"{time.time()-t0:.0f}s", flush=True)
        if a.oracle == "normal":
            print("oracle normal, band-limited:", metrics(C.band_limit_normals(x, fp, 0.5)), flush=True)
        return
    base = dict(iters=a.iters, coarse=a.coarse, coarse_specular=a.coarse_spec)
    for kv in a.set:
        k, v = kv.split("=", 1)
        base[k] = parse_field(k, v)
    if a.sweep:
        field, vals = a.sweep.split("=", 1)
        runs = [(f"{field}={v}", {**base, field: parse_field(field, v)}) for v in vals.split(",")]
    else:
        runs = [(f"tilt {t}", {**base, "tilt": float(t)}) for t in a.tilt.split(",")]
    for label, kw in runs:
        t0 = time.time()
        R = C.Refine(**kw)
        x = C.refine_maps(anchor, px, lights, r, R, sig**2, conf, renderer=mr)
        x = C.smooth_unobserved(x, conf, c0=0.2)
        x = C.band_limit_normals(x, C.pixel_footprint(px, n), 0.5)
        print(f"{label}:", metrics(x), f"{time.time()-t0:.0f}s", flush=True)
        if a.out:
            out = Path(f"{a.out}_{label.replace(' ', '').replace('=', '')}"); out.mkdir(parents=True, exist_ok=True)
            write_maps(out, model_to_maps(x, r))
            shutil.copy(recs[0] / "report.json", out); shutil.copy(recs[0] / "lighting.json", out)
            e = evaluate(cap_dir, out)
            print(f"  eval: held-out {e['psnr']:.2f}/{e['ssim']:.4f}", flush=True)


def parse_field(field: str, value: str):
    """A Refine field's value from text: a tuple's items joined by ':', else the field's own type."""
    default = getattr(C.Refine(), field)
    if isinstance(default, tuple):
        return tuple(float(v) for v in value.split(":"))
    return type(default)(value)


if __name__ == "__main__":
    main()
