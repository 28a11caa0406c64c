"""`dora reconstruct`: capture folder -> reflectance maps, through the one typed entry `reconstruct()`.

Stages: check the settings and --out, load and validate the capture (every
training frame and mask is decoded before anything is written), pick V training
views (and K held-out ones), rasterize them once (cached in the user cache
folder, core/cache.py), estimate the lighting when lighting.json lacks it, then
either patch-level DPS with the prior (`method="dps"`, the product) or direct
Adam optimization of the maps without a prior (`method="optimize"`, the
CoRA-like baseline), and write the contract's output files into a staging
folder that core/outdir.py publishes all or nothing: the output folder holds
the previous result or the complete new one, never a mix, whatever stops the run.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import resource
import shutil
import threading
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from .api import DEFAULT_ZETA, Progress, ProgressFn, ReconstructConfig, ReconstructResult
from .capture import LIGHTING_FIELDS, Capture, Lighting, capture_fingerprint, load_capture
from . import outdir
from .errors import Cancelled, CaptureError, DoraError, SettingsError
from .fileio import linear_to_srgb, write_image_8bit, write_json
from .maps import LAYOUT, Maps, model_to_maps, write_maps
from .mesh import ICT_TEMPLATE_ID
from .raster import default_cache_dir, rasterize_views
from .render import Lights, MapRenderer, PixelSet

OUTPUT_FILES = ("diffuse_albedo.png", "diffuse_albedo.exr", "specular_albedo.png", "normal.png", "normal.exr",
                "roughness.png", "lighting.json", "report.json", "preview.png")

DEFAULT_DPS_STEPS = 50
DEFAULT_OPTIMIZE_STEPS = 300


def default_tiling(resolution: int, device: str) -> tuple[int, int]:
    """(p, p_pad). CPU: 256 + 2 * 32 = 320^2 windows (at 1K a 4 x 4 grid; at 4K 16 x 16, so memory is set by
    the window and the batch, not by the map), N/4 for smaller maps. CUDA: the paper's 448 + 2 * 64 = 576."""
    if device == "cuda":
        return (448, 64) if resolution >= 2048 else (max(32, resolution // 4), max(4, resolution // 32))
    p = min(256, max(32, resolution // 4))
    return p, max(4, p // 8)


# ============================================================================ helpers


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
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0**2


def _check_settings(cfg: ReconstructConfig) -> None:
    if cfg.method not in ("dps", "optimize"):
        raise SettingsError(f"--method must be 'dps' or 'optimize' (got {cfg.method!r}).")
    if cfg.guidance not in ("dps", "x0"):
        raise SettingsError(f"--guidance must be 'dps' or 'x0' (got {cfg.guidance!r}).")
    if cfg.blend not in ("feather", "mean"):
        raise SettingsError(f"--blend must be 'feather' or 'mean' (got {cfg.blend!r}).")
    if cfg.steps is not None and cfg.steps < 1:
        raise SettingsError(f"--steps must be at least 1 (got {cfg.steps}).")
    if cfg.views < 1:
        raise SettingsError(f"--views must be at least 1 (got {cfg.views}).")
    if cfg.zeta < 0 or not math.isfinite(cfg.zeta):
        raise SettingsError(f"--zeta must be a finite number >= 0 (got {cfg.zeta}).")
    if cfg.resolution is not None and (cfg.resolution < 16 or cfg.resolution & (cfg.resolution - 1)):
        raise SettingsError(f"--resolution must be a power of two >= 16 (got {cfg.resolution}).")
    if cfg.patch is not None and cfg.patch < 1:
        raise SettingsError(f"--patch must be at least 1 (got {cfg.patch}); leave it out for the default tiling.")
    if cfg.pad is not None and cfg.pad < 0:
        raise SettingsError(f"--pad must be >= 0 (got {cfg.pad}).")
    if cfg.patch is not None and cfg.pad is not None and cfg.pad >= cfg.patch:
        raise SettingsError(f"--pad ({cfg.pad}) must be smaller than --patch ({cfg.patch}).")
    if cfg.device not in ("cpu", "cuda"):
        raise SettingsError(f"--device must be 'cpu' or 'cuda' (got {cfg.device!r}).")
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise SettingsError("--device cuda was asked for, but torch sees no CUDA GPU. Use --device cpu, or install "
                            "a CUDA build of torch.")


def check_tiling(resolution: int, p: int, pad: int, multiple: int) -> None:
    """Refuse a tiling that cannot work, naming the sizes that do: p at most the map, the window p + 2 p_pad
    inside the map (unless p is the whole map: one tile) and a multiple of the U-Net's downsampling."""
    def ok(q: int) -> bool:
        if q == resolution:
            return True  # one tile: the window is the map
        return pad < q and q + 2 * pad <= resolution and (q + 2 * pad) % multiple == 0

    works = [q for q in (2**k for k in range(1, resolution.bit_length())) if q <= resolution and ok(q)]
    hint = (f"Fix: with --pad {pad} on a {resolution}^2 map and this prior (multiples of {multiple}), use --patch "
            + ", ".join(map(str, works)) + "." if works else f"Fix: use a smaller --pad (and --patch a multiple of "
            f"{multiple}).")
    if p > resolution:
        raise SettingsError(f"--patch {p} is larger than the {resolution}^2 map (it would silently be one tile). "
                            + hint)
    if p == resolution:
        return
    if pad >= p:
        raise SettingsError(f"--pad ({pad}) must be smaller than --patch ({p}). " + hint)
    if p + 2 * pad > resolution:
        raise SettingsError(f"--patch {p} with --pad {pad} makes {p + 2 * pad}^2 windows, larger than the "
                            f"{resolution}^2 map. " + hint)
    if (p + 2 * pad) % multiple:
        raise SettingsError(f"--patch {p} with --pad {pad} makes {p + 2 * pad}^2 windows, but the prior's U-Net "
                            f"needs multiples of {multiple}. " + hint)


def _tiling(cfg: ReconstructConfig, resolution: int, device: torch.device) -> tuple[int, int]:
    p_def, pad_def = default_tiling(resolution, device.type)
    p = cfg.patch or p_def
    pad = cfg.pad if cfg.pad is not None else min(pad_def, max(p - 1, 0))
    return p, pad


def _check_masks(capture: Capture, idx: list[int], masks: list) -> None:
    for i, m in zip(idx, masks):
        if m is not None and not m.any():
            raise CaptureError(capture.frames[i].mask_path, "the mask is all black: no skin pixel to fit.",
                               "paint the skin white (> 127), or delete the mask to use every pixel the mesh covers.")


def _select_device_and_threads(cfg: ReconstructConfig) -> torch.device:
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    return torch.device(cfg.device)


# ============================================================================ lighting


def estimate_lighting(px: PixelSet, given: Lighting, steps: int = 400, resolution: int = 64, seed: int = 0,
                      cancel: threading.Event | None = None) -> tuple[Lighting, dict]:
    """Estimate what lighting.json lacks (flash intensity and/or SH) by Adam over the frames, jointly with
    smooth low-resolution diffuse and specular albedo maps (flat normals, the capture's roughness).

    The flash intensity and the albedos share one global scale (doubling both halves nothing in the
    images), so when the flash is unknown it is taken white (phone JPEGs are white-balanced) and the scale
    is fixed by making the median diffuse luminance of the observed face 0.25, a typical skin value.
    """
    dev = px.normal.device
    n = resolution
    sel = torch.nonzero(px.mask).reshape(-1)
    if len(sel) > 300_000:  # a fixed random subset is plenty for 9 + 3 parameters and two small maps
        g = torch.Generator().manual_seed(seed)
        sel = sel[torch.randperm(len(sel), generator=g)[:300_000].to(dev)]
    sub = px.subset(sel)
    mr = MapRenderer(sub, n)
    albedo_logit = _initial_albedo_logit(sub, mr, given, n).requires_grad_(True)
    spec_logit = torch.full((1, n, n), -0.4, device=dev, requires_grad=True)
    if given.sh is not None:
        sh = torch.as_tensor(given.sh, dtype=torch.float32, device=dev)
    else:
        sh = torch.zeros(9, 3, device=dev)
        sh[0] = -0.3
        sh.requires_grad_(True)
    est_flash = given.flash_intensity is None
    log_flash = torch.tensor(math.log(2500.0), device=dev, requires_grad=est_flash)
    groups = [{"params": [albedo_logit, spec_logit], "lr": 0.05}]
    if given.sh is None:
        groups.append({"params": [sh], "lr": 0.01})
    if est_flash:
        groups.append({"params": [log_flash], "lr": 0.01})
    opt = torch.optim.Adam(groups)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps, eta_min=1e-4)
    const = torch.zeros(4, n, n, device=dev)
    const[2] = 1.0  # flat tangent-space normal
    const[3] = given.roughness
    lum_w = torch.tensor([0.2126, 0.7152, 0.0722], device=dev).view(3, 1, 1)
    tv = lambda t: (t[:, 1:] - t[:, :-1]).abs().mean() + (t[:, :, 1:] - t[:, :, :-1]).abs().mean()
    history = []
    for it in range(steps):
        if cancel is not None and cancel.is_set():
            raise Cancelled()
        albedo = torch.sigmoid(albedo_logit)
        if est_flash:
            albedo = albedo * (0.25 / (albedo * lum_w).sum(0).median().clamp_min(1e-4))
        maps = torch.cat([albedo.clamp(0, 1), torch.sigmoid(spec_logit), const], 0)
        flash = torch.exp(log_flash).expand(3) if est_flash else \
            torch.as_tensor(given.flash_intensity, dtype=torch.float32, device=dev)
        pred = mr.render(maps, Lights(flash, sh, given.softplus_beta, given.transfer))
        # smoothness keeps the low-resolution maps from explaining shading
        loss = ((pred - sub.target) ** 2).mean() + 1e-3 * (tv(albedo_logit) + tv(spec_logit))
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        history.append(float(loss.detach()))
    flash_v = np.repeat(math.exp(float(log_flash.detach())), 3) if est_flash else np.asarray(given.flash_intensity, float)
    out = Lighting(flash_intensity=flash_v, sh=sh.detach().cpu().double().numpy(), softplus_beta=given.softplus_beta,
                   transfer=given.transfer, roughness=given.roughness)
    return out, {"estimated": [k for k, v in (("flash_intensity", est_flash), ("sh", given.sh is None)) if v],
                 "loss_first": history[0], "loss_last": history[-1], "steps": steps, "resolution": n}


def _initial_albedo_logit(sub: PixelSet, mr: MapRenderer, given: Lighting, n: int) -> torch.Tensor:
    """A data-driven start: per texel, the mean of I_lin / F over the pixels that see it, where F is the flash
    shading of a white Lambert-like surface (ambient ignored), so the joint fit starts near the right colours."""
    from .render import decode

    dev = sub.normal.device
    flash = torch.as_tensor(given.flash_intensity if given.flash_intensity is not None else [2500.0] * 3,
                            dtype=torch.float32, device=dev)
    white = torch.zeros(8, n, n, device=dev)
    white[0:3] = 1.0
    white[6] = 1.0
    white[7] = given.roughness
    with torch.no_grad():
        f = mr.render(white, Lights(flash, torch.full((9, 3), -10.0, device=dev), given.softplus_beta, 1.0),
                      flash_only=True)
        ratio = decode(sub.target, given.transfer) / f.clamp_min(1e-3)
        ok = (f > 0.02).all(1)
        X = (sub.X[ok] * n).long().clamp(0, n - 1)
        Y = (sub.Y[ok] * n).long().clamp(0, n - 1)
        idx = Y * n + X
        acc = torch.zeros(n * n, 3, device=dev).index_add_(0, idx, ratio[ok].clamp(0, 1))
        cnt = torch.zeros(n * n, device=dev).index_add_(0, idx, torch.ones(len(idx), device=dev))
        mean = acc.sum(0) / cnt.sum().clamp_min(1)
        c = torch.where(cnt[:, None] > 0, acc / cnt.clamp_min(1)[:, None], mean).clamp(0.02, 0.95)
        c = c.T.reshape(3, n, n)
    return torch.logit(c)


# ============================================================================ prior-free baseline


def optimize_maps(px: PixelSet, lights: Lights, resolution: int, steps: int, roughness: float, seed: int = 0,
                  smooth: float = 2e-3, callback=None, cancel: threading.Event | None = None) -> torch.Tensor:
    """The prior-free comparison point: Adam on full maps through the same renderer, with a mild total-variation
    regularizer. Returns [7, N, N] in model space (like the sampler)."""
    dev = px.normal.device
    torch.manual_seed(seed)
    n = resolution
    sel = torch.nonzero(px.mask).reshape(-1)
    sub = px.subset(sel)
    mr = MapRenderer(sub, n)
    x = torch.zeros(7, n, n, device=dev)
    x[0:3] = 0.0  # sRGB 0.5
    x[3] = -0.2  # s = 0.4
    x[6] = 1.0  # flat normals
    x.requires_grad_(True)
    opt = torch.optim.Adam([x], lr=0.02)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps, eta_min=0.002)
    npx = max(len(sub), 1)
    for it in range(steps):
        if cancel is not None and cancel.is_set():
            raise Cancelled()
        m = model_to_maps(x, roughness)
        mat = torch.cat([m.diffuse, m.specular, m.normal, m.roughness], 0)
        err = ((mr.render(mat, lights) - sub.target) ** 2).sum()
        tv = (x[:, 1:] - x[:, :-1]).abs().sum() + (x[:, :, 1:] - x[:, :, :-1]).abs().sum()
        loss = err / npx + smooth * tv / (n * n)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if callback is not None:
            callback(it, steps, float(err.detach()), x.detach())
    return x.detach()


# ============================================================================ the entry


def reconstruct(cfg: ReconstructConfig, progress: ProgressFn | None = None,
                cancel: threading.Event | None = None) -> ReconstructResult:
    """Run a reconstruction (see the module docstring). Raises DoraError subclasses for user mistakes and
    Cancelled when `cancel` is set; in both cases nothing is left in the output folder but what was there."""
    _check_settings(cfg)
    outdir.check_target(cfg.out, cfg.capture, cfg.force, OUTPUT_FILES)
    clock = _Clock()
    emit = progress or (lambda p: None)

    def report_stage(stage: str, message: str) -> None:
        if cancel is not None and cancel.is_set():
            raise Cancelled()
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
    if prior is not None:
        p, pad = _tiling(cfg, resolution, device)
        check_tiling(resolution, p, 0 if cfg.no_overlap else pad, multiple=prior.config.downsampling)
    train_idx, held_idx = capture.select_views(cfg.views, cfg.holdout)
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
        losses: list[float] = []
        step_times: list[dict] = []
        settings_used: dict
        if cfg.method == "dps":
            x, settings_used = _run_dps(cfg, prior, px, lights, resolution, lighting.roughness, losses, step_times,
                                        emit, clock, cancel, device)
        else:
            x, settings_used = _run_optimize(cfg, px, lights, resolution, lighting.roughness, losses, emit, clock,
                                             cancel)
        clock.mark("sample", t)

        report_stage("write", f"writing maps to {cfg.out}")
        t = time.perf_counter()
        staging = outdir.prepare(cfg.out)
        maps = model_to_maps(x.cpu(), lighting.roughness)
        write_maps(staging.path, maps)
        write_json(staging.path / "lighting.json", lighting.to_json())
        preview_path = staging.path / "preview.png"
        write_preview(preview_path, maps, capture, train_idx, held_idx, lighting, cache_dir=cache)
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
            "peak_cuda_gb": (torch.cuda.max_memory_allocated() / 1024**3) if device.type == "cuda" else None,
            "machine": {"torch": torch.__version__, "threads": torch.get_num_threads(), "device": str(device),
                        "cpu": platform.processor() or platform.machine()},
            "texels_observed": int(_observed_texels(px, resolution).sum()),
        }
        write_json(staging.path / "report.json", report)
        files = outdir.publish(staging, OUTPUT_FILES)
    except BaseException:
        if staging is not None:
            staging.discard()
        raise
    emit(Progress(stage="done", message=f"done in {clock.elapsed:.0f} s", elapsed=clock.elapsed))
    return ReconstructResult(out_dir=Path(cfg.out), files=files, report=report, lighting=lighting.to_json())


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


def _observed_texels(px: PixelSet, resolution: int) -> np.ndarray:
    """bool [N, N]: texels that some masked training pixel samples (at its footprint centre)."""
    m = px.mask
    X = (px.X[m] * resolution).long().clamp(0, resolution - 1)
    Y = (px.Y[m] * resolution).long().clamp(0, resolution - 1)
    out = torch.zeros(resolution * resolution, dtype=torch.bool)
    out[(Y * resolution + X).cpu()] = True
    return out.reshape(resolution, resolution).numpy()


def _load_checked_prior(path: Path | None, device: torch.device):
    from .prior.checkpoint import load_prior

    prior = load_prior(path, device=device)
    c = prior.config
    if getattr(c, "layout", LAYOUT["id"]) != LAYOUT["id"]:
        raise SettingsError(f"the prior {path or '(demo)'} was trained for the channel layout {c.layout!r}; this "
                            f"version reconstructs {LAYOUT['id']!r}. Retrain it with `dora train-prior`.")
    if getattr(c, "template_id", ICT_TEMPLATE_ID) != ICT_TEMPLATE_ID:
        raise SettingsError(f"the prior {path or '(demo)'} was trained for the UV template {c.template_id!r}, not "
                            f"{ICT_TEMPLATE_ID!r} (ICT-FaceKit). Use a prior trained on ICT-registered scans.")
    prior.eval()
    for p in prior.parameters():
        p.requires_grad_(False)
    return prior


def _run_dps(cfg, prior, px, lights, resolution, roughness, losses, step_times, emit, clock, cancel, device):
    from .posterior import DPSSettings, PatchDPS

    p, pad = _tiling(cfg, resolution, device)
    steps = cfg.steps or DEFAULT_DPS_STEPS
    s = DPSSettings(steps=steps, p=p, p_pad=pad, zeta=cfg.zeta, guidance=cfg.guidance, no_overlap=cfg.no_overlap,
                    blend=cfg.blend, seed=cfg.seed, roughness=roughness, bf16=_bf16_helps(device),
                    batch=4 if device.type == "cpu" else 8)
    dps = PatchDPS(prior, px, lights, resolution, s, device=device)
    t_start = time.perf_counter()

    def cb(info, x):
        losses.append(info.loss)
        step_times.append(info.timings)
        done = info.i + 1
        el = time.perf_counter() - t_start
        preview = None
        if info.x0 is not None:
            preview = _diffuse_preview(info.x0)
        emit(Progress(stage="sample", step=done, total=steps, loss=info.loss, elapsed=clock.elapsed,
                      eta=el / done * (steps - done), preview=preview,
                      message=f"step {done}/{steps}, L_pho {info.loss:.4g}"))

    x = dps.run(callback=cb, cancel=cancel, x0_every=cfg.preview_every)
    used = {"p": p, "p_pad": 0 if cfg.no_overlap else pad, "steps": steps, "n_patches": len(dps.patches),
            "pixel_coverage": dps.pixel_coverage,
            "patch_size": dps.patches[0].size, "sigma_max": s.sigma_max, "sigma_min": s.sigma_min, "rho": s.rho,
            "bf16": s.bf16, "batch": s.batch}
    return x, used


def _run_optimize(cfg, px, lights, resolution, roughness, losses, emit, clock, cancel):
    steps = cfg.steps or DEFAULT_OPTIMIZE_STEPS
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
    return x, {"steps": steps, "optimizer": "adam", "lr": 0.02, "smoothness": 2e-3}


def _bf16_helps(device: torch.device) -> bool:
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    # bf16 autocast pays off on CPUs with AMX or AVX-512 BF16 (measured 2-3x); elsewhere it is slower than fp32.
    try:
        flags = Path("/proc/cpuinfo").read_text()
        return "amx_bf16" in flags or "avx512_bf16" in flags
    except OSError:
        return torch.backends.mkldnn.is_available() and platform.machine() in ("x86_64", "AMD64")


def _diffuse_preview(x0: torch.Tensor, size: int = 256) -> np.ndarray:
    """uint8 [h, w, 3] sRGB preview of the diffuse channels of a model-space map."""
    d = ((x0[0:3].float().cpu() + 1) * 0.5).clamp(0, 1)
    if d.shape[-1] > size:
        d = torch.nn.functional.interpolate(d[None], size=(size, size), mode="area")[0]
    return (d.permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)


# ============================================================================ preview


def render_views(maps: Maps, capture: Capture, indices: list[int], lighting: Lighting,
                 cache_dir: Path | None = None) -> list[np.ndarray]:
    """Re-render frames `indices` of a capture from maps (used for previews and evaluation)."""
    gbs = rasterize_views(capture.mesh, [capture.frames[i].camera for i in indices],
                          cache_dir or default_cache_dir())
    px = PixelSet.from_gbuffers(gbs)
    mat = torch.cat([maps.diffuse, maps.specular, maps.normal, maps.roughness], 0)
    with torch.no_grad():
        v = MapRenderer(px, maps.resolution).render(mat, Lights.from_lighting(lighting))
    return px.to_images(v)


def write_preview(path: Path, maps: Maps, capture: Capture, train_idx: list[int], held_idx: list[int],
                  lighting: Lighting, tile: int = 320, cache_dir: Path | None = None) -> None:
    """One picture: diffuse, specular, normal; then a frame next to its re-render (held-out if any)."""
    from PIL import Image

    def fit(a: np.ndarray) -> np.ndarray:
        a = np.clip(a, 0, 1)
        im = Image.fromarray((a * 255 + 0.5).astype(np.uint8))
        w, h = im.size
        s = tile / max(w, h)
        im = im.resize((max(1, round(w * s)), max(1, round(h * s))), Image.BILINEAR)
        canvas = np.zeros((tile, tile, 3), np.float32)
        arr = np.asarray(im, np.float32) / 255
        if arr.ndim == 2:
            arr = arr[..., None]
        arr = np.broadcast_to(arr, arr.shape[:2] + (3,))
        y0, x0 = (tile - arr.shape[0]) // 2, (tile - arr.shape[1]) // 2
        canvas[y0:y0 + arr.shape[0], x0:x0 + arr.shape[1]] = arr
        return canvas

    hwc = lambda t: t.detach().cpu().numpy().transpose(1, 2, 0)
    row1 = [fit(hwc(linear_to_srgb(maps.diffuse))), fit(np.repeat(hwc(maps.specular), 3, 2)),
            fit(hwc((maps.normal + 1) / 2))]
    view = held_idx[0] if held_idx else train_idx[len(train_idx) // 2]
    frame = capture.load_image(view)
    rendered = render_views(maps, capture, [view], lighting, cache_dir)[0]
    row2 = [fit(frame), fit(rendered), fit(np.abs(frame - rendered) * 4)]
    write_image_8bit(path, np.concatenate([np.concatenate(row1, 1), np.concatenate(row2, 1)], 0))


# ============================================================================ CLI


def _cmd_reconstruct(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    cfg = ReconstructConfig(capture=args.capture, out=args.out, prior=args.prior, resolution=args.resolution,
                            method=args.method, guidance=args.guidance, steps=args.steps, patch=args.patch,
                            pad=args.pad, zeta=args.zeta, views=args.views, holdout=args.holdout,
                            no_overlap=args.no_overlap, blend=args.blend, seed=args.seed, device=args.device,
                            threads=args.threads, force=args.force, ict_dir=args.ict_dir, preview_every=0,
                            cache_dir=getattr(args, "cache_dir", None))
    bar = None

    def progress(p: Progress) -> None:
        nonlocal bar
        if p.stage == "sample":
            if bar is None:
                bar = tqdm(total=p.total, desc=cfg.method, unit="step", dynamic_ncols=True)
            bar.update(p.step - bar.n)
            if p.loss is not None:
                bar.set_postfix(L_pho=f"{p.loss:.4g}")
        elif p.stage != "done":
            tqdm.write(f"[{p.elapsed:6.1f} s] {p.message}")

    try:
        res = reconstruct(cfg, progress)
    finally:
        if bar is not None:
            bar.close()
    rep = res.report
    print(f"wrote {len(res.files)} files to {res.out_dir} in {rep['timings_s']['total']:.0f} s "
          f"(peak RSS {rep['peak_rss_gb']:.2f} GB); preview: {res.files.get('preview.png')}")
    print(lighting_summary(rep["lighting"], res.out_dir))
    return 0


def lighting_summary(info: dict, out: Path) -> str:
    """One line: which lighting fields the capture gave, which were estimated (and where that went)."""
    parts = [f"given by lighting.json: {', '.join(info['given']) or 'nothing'}"]
    if info["estimated"]:
        parts.append(f"estimated from the frames: {', '.join(info['estimated'])} (written to "
                     f"{Path(out) / 'lighting.json'} only)")
    if info["defaults"]:
        parts.append(f"defaults: {', '.join(info['defaults'])}")
    return "lighting: " + "; ".join(parts)


def add_reconstruct_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--prior", type=Path, default=None, help="prior checkpoint (default: the shipped demo prior)")
    p.add_argument("--resolution", type=int, default=None, help="map resolution N (default: the prior's)")
    p.add_argument("--method", choices=["dps", "optimize"], default="dps")
    p.add_argument("--guidance", choices=["dps", "x0"], default="dps")
    p.add_argument("--steps", type=int, default=None,
                   help=f"sampling steps (dps, default {DEFAULT_DPS_STEPS}) or iterations (optimize, default "
                        f"{DEFAULT_OPTIMIZE_STEPS})")
    p.add_argument("--patch", type=int, default=None,
                   help="tile size p (default on CPU: 256, N/4 for smaller maps; CUDA: 448)")
    p.add_argument("--pad", type=int, default=None, help="overlap padding p_pad (default on CPU: p/8; CUDA: 64)")
    p.add_argument("--zeta", type=float, default=DEFAULT_ZETA, help="guidance strength zeta' (zeta_t = zeta'/sqrt(L_pho))")
    p.add_argument("--views", type=int, default=20, help="training views V, sampled uniformly")
    p.add_argument("--holdout", type=int, default=0, help="frames K left out for `dora evaluate`")
    p.add_argument("--no-overlap", action="store_true", help="independent patches (the paper's baseline)")
    p.add_argument("--blend", choices=["feather", "mean"], default="feather",
                   help="overlap blending: feathered weights (default) or the paper's plain mean")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    p.add_argument("--threads", type=int, default=None, help="CPU threads for torch")
    p.add_argument("--ict-dir", type=Path, default=None, help="ICT template folder (default: $DORA_ICT_DIR)")
    p.add_argument("--cache-dir", type=Path, default=None,
                   help="folder for the rasterization cache (default: $DORA_CACHE_DIR, else "
                        "$XDG_CACHE_HOME/dora-face; bounded to 4 GiB, least recently used first)")


def add_commands(sub) -> None:
    p = sub.add_parser("reconstruct", help="reconstruct reflectance maps from a capture folder",
                       description="Reconstruct diffuse albedo, specular albedo and normal maps (docs/capture_format.md).")
    p.add_argument("capture", type=Path)
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--force", action="store_true", help="replace the result files in a non-empty --out")
    add_reconstruct_arguments(p)
    p.set_defaults(func=_cmd_reconstruct)
