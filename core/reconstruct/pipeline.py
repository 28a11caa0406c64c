"""`reconstruct()`: capture folder -> reflectance maps (the engine behind core.api.reconstruct).

Stages: check the settings and --out, load and validate the capture (every
training frame and mask is decoded before anything is written), pick V training
views (and K held-out ones), rasterize them once (cached in the user cache
folder, core/cache.py), estimate the lighting
when lighting.json lacks it (lighting.py), then either patch-level DPS with the
prior (`method="dps"`, the product) or direct Adam optimization of the maps
without a prior (`method="optimize"`, baseline.py), and write the contract's
output files through a staging folder that publish.py (core/outdir.py) publishes
all or nothing: the output folder holds the previous result or the complete new
one, never a mix, whatever stops the run.
"""

from __future__ import annotations

import platform
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..capture import LIGHTING_FIELDS, Capture, capture_fingerprint, load_capture
from ..errors import CaptureError, DoraError, SettingsError, check_cancel
from ..fileio import write_json, write_png
from ..maps import LAYOUT, LAYOUTS, model_to_maps, write_maps
from ..mesh import ICT_TEMPLATE_ID
from ..raster import default_cache_dir, rasterize_views
from ..render import Lights, MapRenderer, PixelSet, observed_texels
from ..results import Progress, ProgressFn, ReconstructResult
from ..settings import (DEFAULT_DPS_STEPS, DEFAULT_OPTIMIZE_STEPS, DEFAULT_REFINE_TAU, OUTPUT_FILES, ReconstructConfig, denoiser_batch,
                        resolve_tiling)
from .baseline import LR, SMOOTHNESS, optimize_maps, quick_fit
from .. import resources
from .lighting import estimate_lighting
from .preview import _diffuse_preview, write_preview
from . import publish


@dataclass
class SampleRun:
    """What a sampling stage returns: the maps [7, N, N] (model space), the settings it used (for report.json),
    the loss per step and, for DPS, the per-step timings; the confidence map [N, N] and the fit to the frames
    (chi^2, noise; report.json's "fit")."""
    x: torch.Tensor
    used: dict
    losses: list[float] = field(default_factory=list)
    step_times: list[dict] = field(default_factory=list)
    confidence: torch.Tensor | None = None
    fit: dict = field(default_factory=dict)


class _Clock:
    def __init__(self):
        self.t0 = time.perf_counter()
        self.marks: dict[str, float] = {}

    def mark(self, name: str, since: float) -> float:
        dt = time.perf_counter() - since
        self.marks[name] = self.marks.get(name, 0.0) + dt
        return dt

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.t0


def _peak_rss_gb() -> float:
    return resources.peak_rss_bytes() / 1024.0**3


def _check_settings(cfg: ReconstructConfig) -> None:
    cfg.validate()
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise SettingsError("--device cuda was asked for, but torch sees no CUDA GPU. Use --device cpu, or install "
                            "a CUDA build of torch.")


def _select_device_and_threads(cfg: ReconstructConfig) -> torch.device:
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    return torch.device(cfg.device)


def reconstruct(cfg: ReconstructConfig, progress: ProgressFn | None = None,
                cancel: threading.Event | None = None) -> ReconstructResult:
    """Run a reconstruction (see the module docstring). Raises DoraError subclasses for user mistakes and
    Cancelled when `cancel` is set; in both cases nothing is left in the output folder but what was there."""
    _check_settings(cfg)
    publish.check_target(cfg.out, cfg.capture, cfg.force, OUTPUT_FILES)
    # one writer per result folder, from here (or from creating OUT) to the end of publishing (core/outdir.py)
    with publish.Writer(cfg.out) as writer:
        return _reconstruct(cfg, writer, progress, cancel)


def _reconstruct(cfg: ReconstructConfig, writer, progress, cancel) -> ReconstructResult:
    clock = _Clock()
    emit = progress or (lambda p: None)

    def report_stage(stage: str, message: str) -> None:
        check_cancel(cancel)
        emit(Progress(stage=stage, message=message, elapsed=clock.elapsed))

    device = _select_device_and_threads(cfg)
    report_stage("load", f"reading {cfg.capture}")
    t = time.perf_counter()
    capture = load_capture(cfg.capture, require_ict=cfg.method == "dps", views=cfg.views + cfg.holdout,
                           ict_dir=cfg.ict_dir)
    prior = None
    resolution = cfg.resolution
    if cfg.method == "dps":
        prior = _load_checked_prior(cfg.prior, device)
        resolution = resolution or int(prior.config.map_resolution)
    resolution = resolution or 1024
    if prior is not None:  # the tiling against the map and the U-Net, before any work
        resolve_tiling(resolution, device.type, cfg.patch, cfg.pad, prior.config, multiple=_size_multiple(prior),
                       no_overlap=cfg.no_overlap)
    train_idx, held_idx = capture.select_views(cfg.views, cfg.holdout)
    # peak memory and time, before anything is decoded; refused (one line, what would fit) beyond the machine
    estimate = resources.check(resources.job_of(cfg, capture, train_idx, resolution, prior, device.type),
                               cfg.force_memory)
    report_stage("estimate", estimate.line())
    cache = default_cache_dir(root=cfg.cache_dir)
    # every frame and mask is decoded here, before anything is written: a damaged file fails now
    images = [capture.load_image(i) for i in train_idx]
    masks = [capture.load_mask(i) for i in train_idx]
    _check_masks(capture, train_idx, masks)
    for i in held_idx:
        capture.load_image(i)
    clock.mark("load", t)
    staging = None
    try:
        report_stage("raster", f"rasterizing {len(train_idx)} views (once; cached)")
        t = time.perf_counter()
        gbs = rasterize_views(capture.mesh, [capture.frames[i].camera for i in train_idx], cache)
        px = PixelSet.from_gbuffers(gbs, images, masks, device=device)
        noise = _frame_noise(capture, train_idx, images, masks)
        del gbs, images
        if int(px.mask.sum()) == 0:
            raise DoraError(f"{capture.folder}: no masked face pixel in the {len(train_idx)} training views; "
                            "check the masks (white = skin) and that the mesh and cameras are registered.")
        clock.mark("raster", t)

        t = time.perf_counter()
        lighting_info: dict = {"source": "lighting.json", "estimated": []}
        lighting = capture.lighting
        if not lighting.complete:
            report_stage("lighting", "estimating the lighting from the frames")
            lighting, lighting_info = estimate_lighting(px, lighting, seed=cfg.seed, cancel=cancel)
            lighting_info["source"] = "estimated"
        given = list(capture.lighting.given)
        # where each lighting.json field came from, so that an estimate never passes for a measurement
        lighting_info = {"given": given, "estimated": lighting_info["estimated"],
                         "defaults": [f for f in LIGHTING_FIELDS if f not in given
                                      and f not in lighting_info["estimated"]]} | lighting_info
        lights = Lights.from_lighting(lighting, device=device)
        clock.mark("lighting", t)

        t = time.perf_counter()
        if cfg.method == "dps":
            run = _run_dps(cfg, prior, px, lights, resolution, lighting.roughness, noise, emit=emit, clock=clock,
                           cancel=cancel, device=device)
        else:
            run = _run_optimize(cfg, px, lights, resolution, lighting.roughness, emit=emit, clock=clock,
                                cancel=cancel)
            from ..consistency import confidence_map

            run.confidence = confidence_map(px, resolution)
            run.fit = _fit_stats(run.x, px, lights, lighting.roughness, noise)
        x, settings_used, losses, step_times = run.x, run.used, run.losses, run.step_times
        clock.mark("sample", t)

        report_stage("write", f"writing maps to {cfg.out}")
        t = time.perf_counter()
        staging = publish.prepare(cfg.out, writer, resources.result_bytes(resolution))
        maps = model_to_maps(x.cpu(), lighting.roughness, getattr(prior, "layout", None))
        write_maps(staging.path, maps)
        write_png(staging.path / "confidence.png", run.confidence.cpu().numpy(), bits=16)
        write_json(staging.path / "lighting.json", lighting.to_json())
        preview_path = staging.path / "preview.png"
        write_preview(preview_path, maps, capture, train_idx, held_idx, lighting, confidence=run.confidence,
                      cache_dir=cache)
        clock.mark("write", t)
        report = {
            "dora_face_version": _version(),
            "capture": str(Path(cfg.capture).resolve()),
            "capture_fingerprint": capture_fingerprint(cfg.capture),
            "method": cfg.method,
            "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()} | settings_used,
            "resolution": resolution,
            "views": {"train": train_idx, "holdout": held_idx,
                      "train_files": [capture.frames[i].file_path for i in train_idx],
                      "holdout_files": [capture.frames[i].file_path for i in held_idx]},
            "lighting": lighting_info,
            "prior": None if prior is None else {"path": str(cfg.prior or "demo"), "config": prior.config.to_dict()},
            "loss_curve": losses,
            "step_timings_s": _mean_timings(step_times),
            "timings_s": clock.marks | {"total": clock.elapsed},
            "peak_rss_gb": _peak_rss_gb(),
            "estimate": estimate.to_json(),
            "peak_cuda_gb": (torch.cuda.max_memory_allocated() / 1024**3) if device.type == "cuda" else None,
            "machine": {"torch": torch.__version__, "threads": torch.get_num_threads(), "device": str(device),
                        "cpu": platform.processor() or platform.machine()},
            "texels_observed": int(observed_texels(px, resolution).sum()),
            # chi^2 = L_pho / (n sigma_n^2) over the n masked training pixel values (3 per pixel), sigma_n the
            # capture's noise when known, else estimated from the frames: ~1 when the maps explain the frames
            # down to the noise. chi2_dps: before the data-consistency phase.
            "fit": run.fit,
        }
        write_json(staging.path / "report.json", report)
        files = publish.publish(staging, OUTPUT_FILES)
    except BaseException:
        if staging is not None:
            staging.discard()  # and OUT itself when this run created it
        raise
    emit(Progress(stage="done", message=f"done in {clock.elapsed:.0f} s", elapsed=clock.elapsed))
    return ReconstructResult(out_dir=Path(cfg.out), files=files, report=report, lighting=lighting.to_json())


def _size_multiple(prior) -> int:
    """Window sides must be multiples of this: our U-Net's config says it, an imported prior's network does."""
    return int(getattr(prior.config, "downsampling", None) or getattr(getattr(prior, "net", None), "downsampling",
                                                                      None) or 1)


def _check_masks(capture: Capture, idx: list[int], masks: list) -> None:
    for i, m in zip(idx, masks):
        if m is not None and not m.any():
            raise CaptureError(capture.frames[i].mask_path, "the mask is all black: no skin pixel to fit.",
                               "paint the skin white (> 127), or delete the mask to use every pixel the mesh covers.")


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("dora-face")
    except Exception:
        return "unknown"


def _mean_timings(step_times: list[dict]) -> dict:
    if not step_times:
        return {}
    keys = step_times[0].keys()
    return {k: float(np.mean([s[k] for s in step_times])) for k in keys}


def _load_checked_prior(path: Path | None, device: torch.device):
    from ..prior.checkpoint import load_prior

    prior = load_prior(path, device=device)
    c = prior.config
    if getattr(c, "layout", LAYOUT["id"]) not in LAYOUTS:
        raise SettingsError(f"the prior {path or '(demo)'} was trained for the channel layout {c.layout!r}; this "
                            f"version reconstructs {LAYOUT['id']!r}. Retrain it with `dora train-prior`.")
    if getattr(c, "template_id", ICT_TEMPLATE_ID) != ICT_TEMPLATE_ID:
        raise SettingsError(f"the prior {path or '(demo)'} was trained for the UV template {c.template_id!r}, not "
                            f"{ICT_TEMPLATE_ID!r} (ICT-FaceKit). Use a prior trained on ICT-registered scans.")
    prior.eval()
    for p in prior.parameters():
        p.requires_grad_(False)
    return prior


def _run_dps(cfg, prior, px, lights, resolution, roughness, noise, *, emit, clock, cancel, device) -> SampleRun:
    """Sampling (one or several posterior samples, from noise or a warm start), the data-consistency phase and
    the fill of unobserved texels."""
    from .. import consistency as C
    from .. import posterior as P
    from ..sampling import RHO, SIGMA_MAX, SIGMA_MIN, initial_noise, karras_sigmas

    p, pad = resolve_tiling(resolution, device.type, cfg.patch, cfg.pad, prior.config,
                            multiple=_size_multiple(prior), no_overlap=cfg.no_overlap)
    steps = cfg.steps or DEFAULT_DPS_STEPS
    batch = denoiser_batch(device.type)
    bf16 = _bf16_helps(device)
    if bf16 and hasattr(prior, "set_weight_dtype"):  # an imported prior: a large network, bf16 weights
        prior.set_weight_dtype(torch.bfloat16)
    # an imported prior's own noise range (its config.json)
    sigma_min = float(getattr(prior.config, "sigma_min", None) or SIGMA_MIN)
    sigma_max = float(getattr(prior.config, "sigma_max", None) or SIGMA_MAX)
    layout, space = P.prior_space(prior)  # the sampler works in the prior's model space
    ctx = P.build_context(px, lights, resolution, p, pad, roughness=roughness, blend=cfg.blend,
                          no_overlap=cfg.no_overlap, batch=batch, bf16=bf16, device=device,
                          layout=layout, space=space)
    prox = None
    if cfg.guidance == "prox":
        from ..guidance import Prox

        prox = Prox(iters=cfg.prox_iters, r=cfg.prox_r, eta=cfg.prox_eta, seed=cfg.seed)
    guide = P.Guide(zeta=cfg.zeta, mode=cfg.guidance, taper_sigma=cfg.zeta_taper, prox=prox)
    noise_var = noise["sigma"] ** 2
    confidence = C.confidence_map(px, resolution).to(device)
    samples = max(1, cfg.posterior_samples)
    refine = C.Refine(iters=cfg.refine, coarse=cfg.refine_coarse, coarse_specular=cfg.refine_coarse_specular,
                      tilt=cfg.refine_tilt, tau=DEFAULT_REFINE_TAU)
    total = samples * steps
    losses: list[float] = []
    step_times: list[dict] = []
    t_start = time.perf_counter()

    def on_step(d: dict) -> None:
        losses.append(d["loss"])
        step_times.append(d["timings"])
        done = len(losses)
        el = time.perf_counter() - t_start
        emit(Progress(stage="sample", step=done, total=total, loss=d["loss"], elapsed=clock.elapsed,
                      eta=el / done * (total - done), message=f"step {done}/{total}, L_pho {d['loss']:.4g}",
                      preview=None if d["denoised"] is None else _diffuse_preview(d["denoised"], layout)))

    def on_refine(d: dict) -> None:
        emit(Progress(stage="refine", step=d["i"] + 1, total=d["steps"], loss=d["chi2"], elapsed=clock.elapsed,
                      message=f"data consistency {d['i'] + 1}/{d['steps']}, chi2 {d['chi2']:.3f}"))

    if cfg.warm_start > 0:
        # WildCap-style: a quick prior-free fit, noised to an intermediate sigma, replaces the pure-noise start
        # and the steps above that sigma (where the frames cannot be seen through the noise anyway).
        t = time.perf_counter()
        x_init = quick_fit(px, lights, resolution, roughness, cfg.seed, cancel).to(device)
        x_init = P.to_prior_space(x_init, roughness, layout, space)  # LAYOUT units -> the prior's model space
        clock.mark("warm_start", t)
        sigmas = karras_sigmas(steps, sigma_min, min(cfg.warm_start, sigma_max), RHO)
    else:
        x_init = None
        sigmas = karras_sigmas(steps, sigma_min, sigma_max, RHO)
    xs = []
    for k in range(samples):
        x = initial_noise((7, resolution, resolution), float(sigmas[0]), cfg.seed + k, device)
        if x_init is not None:
            x = x + x_init
        xs.append(P.sample_dps(prior, x, sigmas, callback=on_step, ctx=ctx, guide=guide,
                               x0_every=cfg.preview_every, cancel=cancel))
    n_patches, patch_size, coverage, bf16 = len(ctx.patches), ctx.patches[0].size, ctx.pixel_coverage, ctx.bf16
    del ctx  # the per-patch pixel tables: free them before the full-map renderer is built (peak memory)
    # the posterior mean of `samples` samples, with the detail they disagree on shrunk away (one: the sample)
    x = C.consensus_mean(torch.stack(xs))
    mr = MapRenderer(px.subset(torch.nonzero(px.mask).reshape(-1)), resolution)
    fit = {"noise_sigma": noise["sigma"], "noise_source": noise["source"]}
    after_dps = C.residual_stats(x, px, lights, roughness, mr, layout)
    fit["chi2_dps"] = after_dps["residual_ms"] / noise_var
    if samples > 1:
        fit["sample_spread"] = float(torch.stack(xs).std(0).mean())
    del xs
    if refine.iters:
        t = time.perf_counter()
        x = C.refine_maps(x, px, lights, roughness, refine, noise_var, confidence, cancel,
                          callback=on_refine, renderer=mr, layout=layout)
        clock.mark("refine", t)
    if cfg.fill_below > 0:
        x = C.smooth_unobserved(x, confidence, c0=cfg.fill_below)
    footprint = C.pixel_footprint(px, resolution)
    x = C.band_limit_normals(x, footprint, cfg.normal_band)
    final = C.residual_stats(x, px, lights, roughness, mr, layout)
    fit |= {"residual_ms": final["residual_ms"], "n_values": final["n_values"],
            "chi2": final["residual_ms"] / noise_var}
    used = {"p": p, "p_pad": 0 if cfg.no_overlap else pad, "steps": steps, "n_patches": n_patches,
            "pixel_coverage": coverage, "patch_size": patch_size,
            "sigma_max": float(sigmas[0]), "sigma_min": sigma_min, "rho": RHO, "bf16": bf16, "batch": batch,
            "zeta_taper": cfg.zeta_taper, "warm_start": cfg.warm_start, "posterior_samples": samples,
            "refine": refine.iters, "refine_lr": refine.lr, "refine_tau": list(refine.tau),
            "refine_coarse": refine.coarse,
            "refine_coarse_specular": refine.coarse_specular, "refine_coarse_lr": refine.coarse_lr,
            "refine_tilt": refine.tilt,
            "fill_below": cfg.fill_below, "normal_band": cfg.normal_band, "pixel_footprint_texels": footprint}
    return SampleRun(x, used, losses, step_times, confidence, fit)


def _frame_noise(capture, train_idx, images, masks) -> dict:
    """The frames' noise std on the code values: the capture's when it says (synthetic captures), else
    estimated robustly from the frames (core/evaluate.py)."""
    from ..noise import estimate_noise_sigma, known_noise_sigma

    s = known_noise_sigma(capture, train_idx)
    if s is not None:
        return {"sigma": s, "source": "known (transforms.json dora_synthetic)"}
    return {"sigma": estimate_noise_sigma(images, masks), "source": "estimated from the frames"}


def _fit_stats(x, px, lights, roughness, noise) -> dict:
    from ..consistency import residual_stats

    r = residual_stats(x, px, lights, roughness)
    return {"noise_sigma": noise["sigma"], "noise_source": noise["source"], "residual_ms": r["residual_ms"],
            "n_values": r["n_values"], "chi2": r["residual_ms"] / noise["sigma"] ** 2}


def _run_optimize(cfg, px, lights, resolution, roughness, *, emit, clock, cancel) -> SampleRun:
    steps = cfg.steps or DEFAULT_OPTIMIZE_STEPS
    losses: list[float] = []
    t_start = time.perf_counter()

    def cb(it, total, err, x):
        losses.append(err)
        done = it + 1
        el = time.perf_counter() - t_start
        every = cfg.preview_every
        preview = _diffuse_preview(x) if every and (it % max(every, 1) == 0 or done == total) else None
        emit(Progress(stage="sample", step=done, total=total, loss=err, elapsed=clock.elapsed,
                      eta=el / done * (total - done), preview=preview, message=f"iteration {done}/{total}"))

    x = optimize_maps(px, lights, resolution, steps, roughness, seed=cfg.seed, callback=cb, cancel=cancel)
    return SampleRun(x, {"steps": steps, "optimizer": "adam", "lr": LR, "smoothness": SMOOTHNESS}, losses)


def _bf16_helps(device: torch.device) -> bool:
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    # bf16 autocast pays off on CPUs with AMX or AVX-512 BF16 (measured 2-3x); elsewhere it is slower than fp32.
    try:
        flags = Path("/proc/cpuinfo").read_text()
        return "amx_bf16" in flags or "avx512_bf16" in flags
    except OSError:
        return torch.backends.mkldnn.is_available() and platform.machine() in ("x86_64", "AMD64")
