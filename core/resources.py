"""Resources known up front: a reconstruction's peak memory and time, estimated before anything is decoded.

`estimate(job)` takes what decides a run's size - the face pixels of the
training views, the map resolution, the denoiser's windows, the method and its
steps, the device - and returns an `Estimate`: peak resident memory and time.
`check(estimate, force)` refuses a run whose peak exceeds the memory available
(`available_memory()`: MemAvailable, or a smaller cgroup limit) with one line
that says what would fit: fewer views, a lower resolution, or `--device cuda`;
`--force-memory` runs it all the same.

The face pixels come from geometry, not from decoding frames: the mesh's
front-facing triangles projected into each training camera (`face_pixels`), in
milliseconds; the rasterizer finds 0.96 of that area (self-occlusion).

The model (core/reconstruct/pipeline.py's stages; docs/reconstruction.md,
"Memory known up front", has the measurements it was fitted to and checked
against):

    peak = BASE + PER_PIXEL * pixels + PER_TEXEL * N^2 + PER_WINDOW_PIXEL * batch * window^2 * prior width

- BASE: the process (torch, numba's kernel, the prior's weights, the capture's
  mesh and cameras).
- PER_PIXEL: the pixel set and G-buffers of the training views (positions,
  frames, mip footprints, targets), the per-window pixel tables (each pixel in
  1.5 windows on average with the default overlap) and the full-map renderer
  of the data-consistency phase.
- PER_TEXEL: the maps, their samples, blend weights, the mip pyramids and
  the data-consistency phase's Adam state.
- PER_WINDOW_PIXEL: the denoiser's activations for one batch of windows, kept
  for the guidance gradient (the demo prior = 1; another prior scales by its
  channel widths).

Time is rougher (it depends on the CPU and what else runs on it): per step
the denoiser's windows and the rendering of the windows' pixels, per
data-consistency iteration the full-map render, scaled by the thread count
from the 2-core machine of docs/reconstruction.md; shown as "about".

Torch-free (numpy and the standard library): the Blender panel computes the
estimate on its UI thread before Reconstruct starts.
"""

from __future__ import annotations

import json
import math
import os
import struct
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from .errors import SettingsError
from .settings import (DEFAULT_DPS_STEPS, DEFAULT_OPTIMIZE_STEPS, DEMO_PRIOR, MAP_FILES, EXR_MAPS,
                       ReconstructConfig, default_tiling, denoiser_batch, resolve_tiling)

GB = 1024**3

# ---- the memory model's coefficients (bytes), fitted to the peaks `dora bench memory` measured (VmHWM of fresh
# processes: 64^2 to 2048^2 maps, 1.9 to 4.6 M face pixels; docs/reconstruction.md, "Memory known up front")
BASE = 0.635e9  # the process: python, torch, numba's kernel, the capture's mesh and cameras
PER_PIXEL = 930.0  # per face pixel of the training views
PER_TEXEL = 350.0  # per texel of the N x N maps
PER_WINDOW_PIXEL = 3200.0  # per pixel of one denoiser batch (batch x window^2), demo prior
OPTIMIZE_PER_PIXEL = 665.0  # --method optimize: the full-map renderer and its Adam, no windows
# the rasterizer finds this share of the mesh's projected front-facing area (self-occlusion; 0.96 measured)
RASTER_SHARE = 0.96

# ---- time (seconds on one thread of the reference machine; divided by the threads' speed-up). Fitted to `dora
# demo` (1K, 20 views of 960x720, 50 steps of 16 windows of 320^2, 30 refine iterations) on a quiet 2-core AMD EPYC
# (AVX2, fp32): report.json's per-step denoise + backward 4.95 s, render + blend 0.71 s, refine 30.9 s, the rest
# 14.5 s; the whole run 336 s, estimated 330 s. A CPU with AMX runs the denoiser about 2x faster (bf16), a busy
# one slower.
T_SETUP = 14.0
T_PER_WINDOW_PIXEL = 5.3e-6  # denoiser forward + input gradient, per window pixel, per step
T_PER_PIXEL_STEP = 1.75e-7  # rendering forward and backward, per window pixel of the frames, per step
T_PER_PIXEL_ITER = 4.0e-7  # the full-map render forward and backward, per pixel, per iteration
THREAD_EXPONENT = 0.8  # speed-up = threads ** this (memory-bound work does not scale linearly)

AVAILABLE_ENV = "DORA_MEMORY_AVAILABLE"  # tests and what-ifs: pretend the machine has this much (e.g. 4G)


# ============================================================================ the job


@dataclass
class Job:
    """What decides a run's size; torch-free, built by `job_of` (the engine) or `job_for_config` (Blender)."""
    pixels: int  # face pixels over the training views (estimated from the mesh and the cameras)
    views: int
    frame_pixels: int  # W x H summed over the training views
    resolution: int
    method: str  # dps | optimize
    window: int  # the denoiser's window side (p + 2 p_pad)
    windows: int  # windows per step
    batch: int  # windows per denoiser call
    prior_width: float  # the denoiser's activations per window pixel, relative to the demo prior
    steps: int  # sampling steps in all (samples x steps), or optimize's iterations
    refine: int  # data-consistency iterations
    device: str
    threads: int
    view_pixels_max: int = 0  # the most face pixels of one training view (what fewer views are judged by)


@dataclass
class Estimate:
    job: Job
    peak_bytes: float  # resident memory of the process (CPU) or of the GPU (cuda)
    host_bytes: float  # resident memory of the process
    time_s: float
    available_bytes: int | None  # what the machine has now (None: unknown)
    available_what: str = "available RAM"

    @property
    def fits(self) -> bool:
        return self.available_bytes is None or self.peak_bytes <= self.available_bytes

    def line(self) -> str:
        """"estimate: peak memory 5.4 GB (22.1 GB available RAM), about 11 min on 2 threads"."""
        j = self.job
        mem = f"peak memory {_gb(self.peak_bytes)}"
        if j.device == "cuda":
            mem = f"peak GPU memory {_gb(self.peak_bytes)} (not yet checked on a GPU), process {_gb(self.host_bytes)}"
        avail = f" ({_gb(self.available_bytes)} {self.available_what})" if self.available_bytes else ""
        where = "on the GPU" if j.device == "cuda" else f"on {j.threads} thread{'s' * (j.threads != 1)}"
        return (f"estimate: {mem}{avail}, about {_duration(self.time_s)} {where} "
                f"({j.views} views, {j.pixels / 1e6:.1f} M face pixels, {j.resolution}^2 maps)")

    def to_json(self) -> dict:
        return {"peak_gb": self.peak_bytes / GB, "host_gb": self.host_bytes / GB, "time_s": self.time_s,
                "available_gb": None if self.available_bytes is None else self.available_bytes / GB,
                "job": asdict(self.job)}


def _gb(b: float) -> str:
    return f"{b / GB:.1f} GB"


def _duration(s: float) -> str:
    if s < 90:
        return f"{max(1, round(s / 5) * 5):.0f} s"
    m = s / 60
    if m < 90:
        return f"{m:.0f} min"
    return f"{m / 60:.1f} h"


# ============================================================================ the model


def estimate(job: Job, available: int | None | str = "machine") -> Estimate:
    """Peak memory and time of `job` (see the module docstring); `available`: bytes, None (unknown) or
    "machine" (ask the machine now)."""
    n2 = float(job.resolution) ** 2
    if job.method == "dps":
        den = PER_WINDOW_PIXEL * job.batch * job.window**2 * job.prior_width
        work = PER_PIXEL * job.pixels + PER_TEXEL * n2 + den
    else:
        work = OPTIMIZE_PER_PIXEL * job.pixels + PER_TEXEL * n2
    host = BASE + work
    peak = host
    what = "available RAM"
    if job.device == "cuda":
        host = BASE + 0.25 * PER_PIXEL * job.pixels  # the frames and G-buffers pass through the host
        peak = work + 0.5 * GB  # the CUDA context and caching allocator
        what = "free GPU memory"
    if available == "machine":
        available = available_gpu_memory() if job.device == "cuda" else available_memory()
    return Estimate(job, peak, host, estimate_time(job), available, what)


def estimate_time(job: Job) -> float:
    speed = max(1, job.threads) ** THREAD_EXPONENT
    overlap = 1.0 if job.windows <= 1 else 1.56  # the default pad makes each pixel fall in ~1.56 windows
    if job.method == "dps":
        per_step = (T_PER_WINDOW_PIXEL * job.windows * job.window**2 * job.prior_width
                    + T_PER_PIXEL_STEP * overlap * job.pixels)
        t = job.steps * per_step + job.refine * T_PER_PIXEL_ITER * job.pixels
    else:
        t = job.steps * (T_PER_PIXEL_ITER * job.pixels + 4 * T_PER_PIXEL_ITER * job.resolution**2)
    t = T_SETUP + t / speed
    return t / 20.0 if job.device == "cuda" else t  # a rough GPU speed-up (not yet measured)


def result_bytes(resolution: int) -> int:
    """An upper bound on a result folder's size at N x N (uncompressed: the PNGs and EXRs are smaller)."""
    n2 = resolution * resolution
    png = sum(n2 * ch * 2 for _, ch in MAP_FILES.values())  # 16-bit
    exr = sum(n2 * MAP_FILES[m][1] * 4 for m in EXR_MAPS)  # float
    confidence = n2 * 2
    preview = 4 * 320 * 2 * 320 * 3  # 2 rows of up to 4 tiles of 320^2, 8-bit RGB
    return png + exr + confidence + preview + 64 * 1024  # + lighting.json, report.json


# ============================================================================ the machine


def peak_rss_bytes() -> int:
    """This process's peak resident memory: VmHWM in /proc/self/status on Linux, where ru_maxrss would not do: it
    carries the parent's peak across fork and exec, so a run started by a large process (Blender, a benchmark's
    driver, pytest) would report its parent's peak. Elsewhere ru_maxrss (bytes on macOS, KiB otherwise); 0 where
    neither exists."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        import resource
    except ImportError:  # pragma: no cover - Windows
        return 0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak if sys.platform == "darwin" else peak * 1024)


def available_memory() -> int | None:
    """Bytes a new allocation can get now without swapping: MemAvailable (Linux), a smaller cgroup limit's
    headroom, or the platform's figure; None when unknown. $DORA_MEMORY_AVAILABLE overrides (e.g. 4G)."""
    if os.environ.get(AVAILABLE_ENV):
        return _parse_bytes(os.environ[AVAILABLE_ENV])
    avail = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                avail = int(line.split()[1]) * 1024
                break
    except (OSError, ValueError, IndexError):
        avail = _platform_available()
    cg = _cgroup_headroom()
    if cg is not None:
        avail = cg if avail is None else min(avail, cg)
    return avail


def _cgroup_headroom() -> int | None:
    for limit, usage in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                         ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            lim = Path(limit).read_text().strip()
            if lim == "max" or int(lim) >= 1 << 60:
                return None
            return max(0, int(lim) - int(Path(usage).read_text().strip()))
        except (OSError, ValueError):
            continue
    return None


def _platform_available() -> int | None:
    if sys.platform == "win32":  # pragma: no cover - Windows only
        import ctypes

        class MemoryStatus(ctypes.Structure):
            _fields_ = [("dwLength", ctypes.c_ulong), ("dwMemoryLoad", ctypes.c_ulong),
                        ("ullTotalPhys", ctypes.c_ulonglong), ("ullAvailPhys", ctypes.c_ulonglong),
                        ("ullTotalPageFile", ctypes.c_ulonglong), ("ullAvailPageFile", ctypes.c_ulonglong),
                        ("ullTotalVirtual", ctypes.c_ulonglong), ("ullAvailVirtual", ctypes.c_ulonglong),
                        ("ullAvailExtendedVirtual", ctypes.c_ulonglong)]

        st = MemoryStatus()
        st.dwLength = ctypes.sizeof(MemoryStatus)
        if ctypes.windll.kernel32.GlobalMemoryStatusEx(ctypes.byref(st)):
            return int(st.ullAvailPhys)
        return None
    try:  # macOS and other POSIX: free pages (an underestimate on macOS, which also counts the file cache)
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def available_gpu_memory() -> int | None:
    """Free memory of the CUDA device, if torch is already imported (never imported here: the UI thread)."""
    torch = sys.modules.get("torch")
    if torch is None:
        return None
    try:
        if torch.cuda.is_available():
            return int(torch.cuda.mem_get_info()[0])
    except Exception:
        return None
    return None


def _parse_bytes(text: str) -> int:
    t = text.strip().upper().rstrip("B").rstrip("I")
    mult = {"K": 1024, "M": 1024**2, "G": 1024**3, "T": 1024**4}.get(t[-1:], 1)
    return int(float(t[:-1] if t[-1:] in "KMGT" else t) * mult)


def threads_of(requested: int | None) -> int:
    """torch's default thread count (the physical cores it would use) when none is asked for."""
    if requested:
        return int(requested)
    torch = sys.modules.get("torch")
    if torch is not None:
        return int(torch.get_num_threads())
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


# ============================================================================ building the job


def face_pixels(mesh, cameras) -> int:
    """The face pixels the rasterizer will find in `cameras` (see `view_face_pixels`)."""
    return sum(view_face_pixels(mesh, cameras))


def view_face_pixels(mesh, cameras) -> list[int]:
    """Per camera, the face pixels the rasterizer will find: the projected area of the mesh's front-facing
    triangles in front of the camera, clipped to its frame, times RASTER_SHARE (core/raster.py's measured
    share). Milliseconds (numpy), nothing decoded."""
    tri = mesh.corner_v[mesh.triangle_corners]
    v = mesh.vertices[tri]  # [F, 3, 3]
    normal = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    centre = v.mean(1)
    counts = []
    for cam in cameras:
        xy, z = cam.project(mesh.vertices)
        xy = np.clip(xy, [0.0, 0.0], [float(cam.w), float(cam.h)])
        p = xy[tri]
        area = 0.5 * np.abs((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
                            - (p[:, 2, 0] - p[:, 0, 0]) * (p[:, 1, 1] - p[:, 0, 1]))
        front = (normal * (cam.position[None] - centre)).sum(1) > 0
        ok = (z[tri] > 1e-3).all(1) & front
        counts.append(int(float(area[ok].sum()) * RASTER_SHARE))
    return counts


def prior_width(config) -> float:
    """The denoiser's activations per window pixel relative to the demo prior: sum over levels of
    width x (blocks down and up + 1) / 4^level. 1 for an unknown network."""
    def act(widths, depths) -> float:
        return sum(w * (2 * d + 1) / 4**i for i, (w, d) in enumerate(zip(widths, depths)))

    if config is None:
        return 1.0
    widths = getattr(config, "widths", None)
    depths = getattr(config, "depths", None)
    model = getattr(config, "model", None)
    if widths is None and isinstance(model, dict):  # an imported k-diffusion prior
        widths, depths = model.get("widths"), model.get("depths")
    if not widths or not depths:
        return 1.0
    return act(widths, depths) / act(_DEMO_WIDTHS, _DEMO_DEPTHS)


_DEMO_WIDTHS = (32, 64, 128, 128)  # core/prior/config.py's defaults (the "demo" preset)
_DEMO_DEPTHS = (1, 1, 2, 1)


def job_of(cfg: ReconstructConfig, capture, train_idx: list[int], resolution: int, prior=None,
           device: str | None = None) -> Job:
    """The job of a run the engine has started: the loaded capture and prior (the prior's config is all that
    is read)."""
    config = getattr(prior, "config", None) if prior is not None else None
    multiple = int(getattr(config, "downsampling", None) or getattr(getattr(prior, "net", None), "downsampling",
                                                                     None) or 1)
    return _job(cfg, capture, train_idx, resolution, config, multiple, device or cfg.device)


def _job(cfg, capture, train_idx, resolution, config, multiple, device) -> Job:
    cams = [capture.frames[i].camera for i in train_idx]
    per_view = view_face_pixels(capture.mesh, cams)
    pixels = sum(per_view)
    if cfg.method == "dps":
        p, pad = resolve_tiling(resolution, device, cfg.patch, cfg.pad, config, multiple=multiple,
                                no_overlap=cfg.no_overlap)
        pad = 0 if cfg.no_overlap else pad
        window = min(p + 2 * pad, resolution)
        windows = max(1, math.ceil(resolution / p)) ** 2
        steps = (cfg.steps or DEFAULT_DPS_STEPS) * max(1, cfg.posterior_samples)
        refine = cfg.refine
    else:
        window, windows, steps, refine = 0, 0, cfg.steps or DEFAULT_OPTIMIZE_STEPS, 0
    return Job(pixels=pixels, views=len(cams), frame_pixels=sum(c.w * c.h for c in cams), resolution=resolution,
               method=cfg.method, window=window, windows=windows, batch=denoiser_batch(device),
               prior_width=prior_width(config) if cfg.method == "dps" else 0.0, steps=steps, refine=refine,
               device=device, threads=threads_of(cfg.threads), view_pixels_max=max(per_view, default=0))


def job_for_config(cfg: ReconstructConfig) -> Job:
    """The job of a config before anything runs (the Blender panel): reads transforms.json and mesh.obj, and the
    prior's config from its file's header; decodes no frame, imports no torch."""
    from .capture import load_capture

    capture = load_capture(cfg.capture, require_ict=False, views=cfg.views + cfg.holdout, ict_dir=cfg.ict_dir)
    train_idx, _ = capture.select_views(cfg.views, cfg.holdout)
    config, multiple = None, 1
    if cfg.method == "dps":
        config = read_prior_config(cfg.prior or DEMO_PRIOR)
        multiple = int(getattr(config, "downsampling", None) or 1) if config is not None else 1
    resolution = cfg.resolution or int(getattr(config, "map_resolution", None) or 1024)
    return _job(cfg, capture, train_idx, resolution, config, multiple, cfg.device)


def read_prior_config(path: str | Path):
    """The prior's config from its safetensors header (JSON metadata; no tensor read, no torch), as attributes;
    None when the file cannot be read (the engine reports that)."""
    try:
        with open(path, "rb") as f:
            n = struct.unpack("<Q", f.read(8))[0]
            if n > 100 * 1024**2:
                return None
            meta = json.loads(f.read(n)).get("__metadata__") or {}
        config = json.loads(meta.get("config") or "{}")
    except (OSError, ValueError, struct.error, AttributeError):
        return None
    ns = SimpleNamespace(**config)
    if getattr(ns, "widths", None) and not getattr(ns, "downsampling", None):
        ns.downsampling = 2 ** (len(ns.widths) - 1)
    if isinstance(config.get("kdiffusion"), dict):
        ns.model = config["kdiffusion"].get("model", {})
    return ns


# ============================================================================ the refusal


def check(job: Job | Estimate, force: bool = False) -> Estimate:
    """Estimate `job` (unless it is an estimate already) and refuse (SettingsError, one line) a run whose peak
    exceeds the memory available, saying what would fit; `force` (--force-memory) lets it run. Returns the
    estimate."""
    est = job if isinstance(job, Estimate) else estimate(job)
    if est.fits or force:
        return est
    raise SettingsError(refusal(est))


def refusal(est: Estimate) -> str:
    j = est.job
    avail = est.available_bytes or 0
    fixes = []
    views = _most_views(j, avail)
    if views and views < j.views:
        fixes.append(f"use --views {views} or fewer")
    res = _highest_resolution(j, avail)
    if res and res < j.resolution:
        fixes.append(f"--resolution {res}")
    if j.device != "cuda":
        fixes.append("--device cuda on a machine with a CUDA GPU")
    fixes.append("free memory (close other programs)")
    where = "the GPU has" if j.device == "cuda" else "this machine has"
    return (f"this run needs about {_gb(est.peak_bytes)} of memory at its peak ({j.views} views, "
            f"{j.resolution}^2 maps), but {where} {_gb(avail)} {est.available_what} now. Fix: "
            + ", or ".join(fixes) + "; or pass --force-memory to run anyway (the system may stop it).")


def _fits(job: Job, avail: int, **change) -> bool:
    return estimate(Job(**(asdict(job) | change)), available=avail).fits


def _most_views(job: Job, avail: int) -> int | None:
    per_view = job.view_pixels_max or job.pixels / max(1, job.views)  # the largest view: a safe suggestion
    for v in range(job.views - 1, 0, -1):
        if _fits(job, avail, views=v, pixels=int(per_view * v), frame_pixels=job.frame_pixels * v // job.views):
            return v
    return None


def _highest_resolution(job: Job, avail: int) -> int | None:
    n = job.resolution // 2
    while n >= 64:
        change: dict = {"resolution": n}
        if job.method == "dps":
            if job.windows == 1 and job.window == job.resolution:  # a one-window prior: the window is the map
                change |= {"window": n}
            else:  # the default tiling at that size
                p, pad = default_tiling(n, job.device)
                change |= {"window": min(p + 2 * pad, n), "windows": max(1, math.ceil(n / p)) ** 2}
        if _fits(job, avail, **change):
            return n
        n //= 2
    return None
