"""Benchmarks that print numbers (never asserted in tests): `dora bench render`, `dora bench reconstruct`,
`dora bench fidelity` (benchmarks/fidelity.py: the out-of-distribution fidelity table), `dora bench memory`
(benchmarks/memory.py: the up-front memory estimate against measured peaks), `dora bench ui`
(benchmarks/ui_latency.py: the Blender side's draw-time calls).

Source checkouts only: benchmarks/ is outside the extension zip. core/cli.py finds `add_commands` here through
the `dora_face.commands` entry point group (pyproject.toml), so core never imports benchmarks/.

Each case runs in its own spawned process (benchmarks/cases.py) so that its peak resident memory
(VmHWM, core.resources.peak_rss_bytes) is its own.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from ..core.settings import DEFAULT_ROUGHNESS
from .cases import best_time, peak_rss_mb, run_case


def sweep_cameras(n: int, width: int = 960, height: int = 720, seed: int = 0):
    from ..core.mesh import load_template
    from ..core.synth import face_centre, phone_sweep

    t = load_template()
    return t, phone_sweep(n, face_centre(t), np.random.default_rng(seed), width, height)


# ----------------------------------------------------------------------------- render cases


def _case_raster(q, views: int):
    from ..core.raster import rasterize_view

    t, cams = sweep_cameras(views)
    times = []
    for c in cams:
        t0 = time.perf_counter()
        gb = rasterize_view(t.mesh, c)
        times.append(time.perf_counter() - t0)
    q.put({"raster_s_per_view": float(np.mean(times)), "raster_s_max": float(np.max(times)),
           "pixels_per_view": len(gb), "peak_rss_mb": peak_rss_mb()})


def _views_pixelset(views: int, cached: bool = False):
    import torch

    from ..core.raster import default_cache_dir, rasterize_views
    from ..core.render import PixelSet

    t, cams = sweep_cameras(views)
    gbs = rasterize_views(t.mesh, cams, default_cache_dir() if cached else None)
    return PixelSet.from_gbuffers(gbs), torch


def _lights(torch):
    from ..core.render import Lights

    sh = torch.zeros(9, 3)
    sh[0] = -0.3
    return Lights(torch.full((3,), 2500.0), sh)


def _random_maps(torch, n: int):
    g = torch.Generator().manual_seed(0)
    m = torch.rand(8, n, n, generator=g)
    m[4:6] = m[4:6] * 0.2 - 0.1
    m[6] = 1.0
    m[7] = DEFAULT_ROUGHNESS
    return m


def _case_full(q, views: int, resolution: int, threads: int | None):
    px, torch = _views_pixelset(views)
    if threads:
        torch.set_num_threads(threads)
    from ..core.render import MapRenderer

    lights = _lights(torch)
    t0 = time.perf_counter()
    mr = MapRenderer(px, resolution)
    setup = time.perf_counter() - t0
    maps = _random_maps(torch, resolution).requires_grad_(True)
    target = torch.rand(len(px), 3)

    def step():
        maps.grad = None
        loss = ((mr.render(maps, lights) - target) ** 2).sum()
        loss.backward()

    def fwd():
        with torch.no_grad():
            mr.render(maps, lights)

    step()  # builds the backward CSR once
    q.put({"resolution": resolution, "views": views, "pixels": len(px), "setup_s": setup,
           "forward_s": best_time(fwd), "forward_backward_s": best_time(step), "peak_rss_mb": peak_rss_mb()})


def _case_patch(q, views: int, resolution: int, patch: int, threads: int | None):
    px, torch = _views_pixelset(views)
    if threads:
        torch.set_num_threads(threads)
    import torch.nn.functional as F

    from ..core.render import MapRenderer, Patch, PatchRenderer

    lights = _lights(torch)
    full_maps = _random_maps(torch, resolution)
    r0 = c0 = resolution // 2 - patch // 2
    t0 = time.perf_counter()
    pr = PatchRenderer(px, resolution, [Patch(r0, c0, patch)])
    setup = time.perf_counter() - t0
    mr = MapRenderer(px, resolution)
    p = full_maps[:, r0:r0 + patch, c0:c0 + patch].clone().requires_grad_(True)
    idx = pr.pixels(0)
    target = torch.rand(len(idx), 3)
    full_target = torch.rand(len(px), 3)

    def ours():
        p.grad = None
        ((pr.render(0, p, lights) - target) ** 2).sum().backward()

    def naive():
        # the naive way: pad the patch into a full-size map and render every pixel of every view
        p.grad = None
        padded = F.pad(p, (c0, resolution - c0 - patch, r0, resolution - r0 - patch))
        ((mr.render(padded, lights) - full_target) ** 2).sum().backward()

    ours()
    naive()
    t_ours = best_time(ours)
    t_naive = best_time(naive)
    q.put({"resolution": resolution, "patch": patch, "patch_pixels": len(idx), "setup_s": setup,
           "patch_forward_backward_s": t_ours, "naive_forward_backward_s": t_naive, "speedup": t_naive / t_ours,
           "peak_rss_mb": peak_rss_mb()})


# Bytes a one-pass fused render must move per pixel, forward and backward (the floor of `_case_step`): its
# 8 trilinear taps (int32 texel index + float32 weight: 64 B), its geometry (T, B, N, view vector, 1/d^2:
# 13 float32, 52 B) and target (12 B) read once forward; backward the same 64 B of taps again to scatter the
# 8 channels' gradient to the texels (the per-pixel gradient kept in registers). The texel tables (a patch's
# mip pyramid, a few MB) are left out: they stay in cache and are shared by many pixels.
FLOOR_BYTES_PER_PIXEL = 64 + 52 + 12 + 64


def measured_bandwidth_gbs(mb: int = 512) -> float:
    """A STREAM-like copy bandwidth of this machine (GB/s, read + write), best of 5 big torch copies."""
    import torch

    a = torch.ones(mb * 2**18)
    b = torch.empty_like(a)
    return 2 * a.numel() * 4 / best_time(lambda: b.copy_(a), repeat=5) / 1e9


RENDERERS = ("eager", "block", "compiled")  # autograd through render.shade; the torch block; render.numba_kernel


def _case_step(q, views: int, resolution: int, threads: int | None, repeat: int):
    """The render's share of one DPS step at `resolution` with the CPU tiling: every patch's pixels rendered,
    their sum of squared errors, and its gradient back to the patch maps; each renderer in turn."""
    px, torch = _views_pixelset(views, cached=True)
    if threads:
        torch.set_num_threads(threads)
    from ..core.posterior import patch_grid, split_patches
    from ..core.render import PatchRenderer, mip_table, squared_error
    from ..core.settings import default_tiling

    lights = _lights(torch)
    px.target = torch.rand(len(px), 3, generator=torch.Generator().manual_seed(1))
    t0 = time.perf_counter()
    patches = patch_grid(resolution, *default_tiling(resolution, "cpu"))
    pr = PatchRenderer(px, resolution, patches, only_masked=True, interior_only=True)
    setup = time.perf_counter() - t0
    maps = split_patches(_random_maps(torch, resolution), patches)
    pixels = sum(len(pr.pixels(k)) for k in range(len(patches)))
    mats = []
    with torch.no_grad():
        for k in range(len(patches)):
            mats.append(pr.samplers[k].sample(mip_table(maps[k], pr.levels[k])))

    from ..core.render import fused as RD

    def use(renderer: str):  # "eager" (autograd through render.shade), "block" (the torch block), "compiled"
        pr.fused = renderer != "eager"
        RD.SHADE_KERNEL = "torch" if renderer == "block" else "numba"

    def step(renderer: str, grad: bool = True):
        use(renderer)
        xp = maps.clone().requires_grad_(grad)
        with torch.set_grad_enabled(grad):  # unbind, as patch_losses does
            loss = sum(pr.sse(k, m, lights) for k, m in enumerate(xp.unbind(0)))
        if grad:
            loss.backward()

    def shading(renderer: str):  # the shading alone, on materials sampled beforehand
        use(renderer)
        for k, m in enumerate(mats):
            m = m.clone().requires_grad_(True)
            sub = pr._subset(k)
            squared_error(m, sub, lights, sub.target, fused=renderer != "eager").backward()

    cases = {}
    for r in RENDERERS:
        cases[f"{r}_s"] = lambda r=r: step(r)
        cases[f"{r}_shading_s"] = lambda r=r: shading(r)
    # without gradients the fused path is the torch block's whichever kernel (the compiled one is backward's)
    cases.update(eager_forward_s=lambda: step("eager", False), fused_forward_s=lambda: step("block", False))
    for fn in cases.values():  # warm-up: the CSR transposes, the cached geometry, the kernel's compilation
        fn()
    best = {k: float("inf") for k in cases}
    for _ in range(repeat):  # alternately, so that a load change on the machine hits both
        for k, fn in cases.items():
            t = time.perf_counter()
            fn()
            best[k] = min(best[k], time.perf_counter() - t)
    RD.SHADE_KERNEL = "auto"
    bw = measured_bandwidth_gbs()
    floor = FLOOR_BYTES_PER_PIXEL * pixels / (bw * 1e9)
    q.put({"resolution": resolution, "views": views, "patches": len(patches), "pixels": pixels,
           "setup_s": setup, **best, "bandwidth_gbs": bw, "floor_s": floor,
           "bytes_per_pixel": FLOOR_BYTES_PER_PIXEL, "threads": torch.get_num_threads(),
           "peak_rss_mb": peak_rss_mb()})


def print_step(r: dict) -> None:
    print(f"  {r['patches']} patches, {r['pixels'] / 1e6:.2f} M patch pixels (overlaps counted), "
          f"{r['threads']} threads; setup {r['setup_s']:.1f} s; peak RSS {r['peak_rss_mb'] / 1024:.2f} GB")
    print(f"  {'per step':34s} {'eager':>8s} {'block':>8s} {'compiled':>9s} {'block/compiled':>15s}")
    for key, what in (("", "forward + backward"), ("_shading", "shading alone, forward + backward")):
        e, b, c = (r[f"{n}{key}_s"] for n in RENDERERS)
        print(f"  {what:34s} {e:7.2f}s {b:7.2f}s {c:8.2f}s {b / c:14.2f}x")
    print(f"  {'forward only (no grad)':34s} {r['eager_forward_s']:7.2f}s {r['fused_forward_s']:7.2f}s")
    print(f"  floor: {r['bytes_per_pixel']} B/pixel x {r['pixels'] / 1e6:.2f} M pixels at {r['bandwidth_gbs']:.1f} GB/s"
          f" (copy bandwidth, measured now) = {r['floor_s']:.3f} s; compiled forward + backward = "
          f"{r['compiled_s'] / r['floor_s']:.1f}x the floor (the torch block {r['block_s'] / r['floor_s']:.1f}x)")


def bench_render(views: int = 20, threads: int | None = None, big: bool = True) -> dict:
    res = {}
    print(f"the render's share of a DPS step: 1024x1024 map, CPU tiling, {views} views 960x720, each renderer")
    res["step_1024"] = r = run_case(_case_step, views, 1024, threads, 3)
    print_step(r)
    print(f"rasterization: 960x720, ICT face region ({views} views of a phone sweep)")
    res["raster"] = r = run_case(_case_raster, min(views, 5))
    print(f"  {r['raster_s_per_view']:.2f} s per view (max {r['raster_s_max']:.2f}), "
          f"{r['pixels_per_view']} covered pixels")
    for n in ([1024, 4096] if big else [1024]):
        print(f"full-map render, {views} views 960x720, {n}x{n} map: forward + backward")
        res[f"full_{n}"] = r = run_case(_case_full, views, n, threads)
        print(f"  {r['pixels']} pixels; forward {r['forward_s']:.2f} s, forward+backward {r['forward_backward_s']:.2f} s;"
              f" one-time setup {r['setup_s']:.1f} s; peak RSS {r['peak_rss_mb'] / 1024:.2f} GB")
    print(f"patch render, 128x128 patch of a 1024 map, all {views} views, vs padding it to the full map")
    res["patch"] = r = run_case(_case_patch, views, 1024, 128, threads)
    print(f"  {r['patch_pixels']} pixels in the patch; ours {r['patch_forward_backward_s'] * 1000:.1f} ms, "
          f"naive {r['naive_forward_backward_s'] * 1000:.0f} ms: {r['speedup']:.0f}x faster; "
          f"peak RSS {r['peak_rss_mb'] / 1024:.2f} GB")
    return res


# ----------------------------------------------------------------------------- reconstruct


def measured_bf16_conv_gflops(device: str = "cpu") -> float:
    """What this machine does on a UNet-like bf16 3x3 convolution (64 -> 64 channels, 64x64, batch 16)."""
    import torch

    conv = torch.nn.Conv2d(64, 64, 3, padding=1).to(device).to(memory_format=torch.channels_last)
    x = torch.randn(16, 64, 64, 64, device=device).to(memory_format=torch.channels_last)
    flops = 2 * 16 * 64 * 64 * 64 * 64 * 9
    with torch.no_grad(), torch.autocast(device, dtype=torch.bfloat16):
        t = best_time(lambda: conv(x), repeat=5)
    return flops / t / 1e9


def bench_capture(resolution: int, views: int = 20, width: int = 960, height: int = 720) -> Path:
    """A synthetic capture for benchmarks, written once into the user cache."""
    import os

    from ..core.synth import SynthConfig, make_synthetic_capture

    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "dora_face"
    d = base / f"bench_capture_{views}x{width}x{height}_{min(resolution, 1024)}"
    if not (d / "transforms.json").is_file():
        make_synthetic_capture(d, SynthConfig(seed=0, views=views, width=width, height=height,
                                              map_resolution=min(resolution, 1024)), force=True)
    return d


def _case_reconstruct(q, resolution: int, steps: int, prior_path, patch, pad, views: int, naive: bool):
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from ..core.capture import load_capture
    from ..core.posterior import Guide, build_context, dps_step, split_patches
    from ..core.raster import default_cache_dir, rasterize_views
    from ..core.reconstruct.pipeline import _bf16_helps, _load_checked_prior
    from ..core.settings import default_tiling, denoiser_batch
    from ..core.render import Lights, MapRenderer, PixelSet
    from ..core.sampling import initial_noise, karras_sigmas

    t0 = time.perf_counter()
    cap = load_capture(bench_capture(resolution, views))
    idx = list(range(views))
    gbs = rasterize_views(cap.mesh, [cap.frames[i].camera for i in idx], default_cache_dir())
    px = PixelSet.from_gbuffers(gbs, [cap.load_image(i) for i in idx], [cap.load_mask(i) for i in idx])
    del gbs
    lights = Lights.from_lighting(cap.lighting)
    prior = _load_checked_prior(prior_path, torch.device("cpu"))
    p_def, pad_def = default_tiling(resolution, "cpu")
    p_used, pad_used = patch or p_def, pad if pad is not None else pad_def
    dps = build_context(px, lights, resolution, p_used, pad_used, batch=denoiser_batch("cpu"),
                        bf16=_bf16_helps(torch.device("cpu")))
    s = dps  # batch and bf16 below
    sigmas = karras_sigmas(max(steps, 2))
    guide = Guide()
    setup = time.perf_counter() - t0

    # FLOPs of one denoiser forward on one batch of patches
    x = initial_noise((7, resolution, resolution), float(sigmas[0]), 0)
    xp = split_patches(x, dps.patches[: s.batch])
    with FlopCounterMode(display=False) as fc, torch.no_grad():
        prior(xp, torch.full((len(xp),), 1.0), dps.uv_patches[: s.batch])
    flops_batch = fc.get_total_flops()
    flops_patch = flops_batch / len(xp)

    # The denoiser alone as a DPS step runs it (bf16 autocast, forward and the gradient to its input only: the
    # weights are frozen), on one batch: its FLOPs counted, not estimated, and its time without the renderer.
    sig_b, uv_b = torch.full((len(xp),), 1.0), dps.uv_patches[: s.batch]

    def denoiser_fwd_grad():
        xg = xp.clone().requires_grad_(True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=s.bf16):
            d = prior(xg, sig_b, uv_b)
        d.float().square().sum().backward()  # not autograd.grad: FlopCounterMode's hooks refuse it on a leaf
        return xg.grad

    with FlopCounterMode(display=False) as fc:
        denoiser_fwd_grad()
    flops_fb_batch = fc.get_total_flops()
    t_fb_batch = best_time(denoiser_fwd_grad, repeat=3)

    # Each step twice from the same state: as before the compiled kernel (the torch block's shading, batches
    # of 4 windows) and as today, alternately (so that a load change on the machine hits both); today's result
    # goes on.
    from ..core.render import fused as RD

    rows, block_rows = [], []
    for i in range(steps):
        for kernel, batch in (("torch", 4), ("auto", denoiser_batch("cpu"))):
            RD.SHADE_KERNEL, dps.batch = kernel, batch
            t = time.perf_counter()
            r = dps_step(prior, x, float(sigmas[i]), float(sigmas[i + 1]), dps, guide)
            r["timings"]["total"] = time.perf_counter() - t
            (rows if kernel == "auto" else block_rows).append(r["timings"])
        x = r["x"]
    # the first step also builds the per-patch sparse transposes: report it apart
    keep = rows[1:] if len(rows) > 1 else rows
    mean = {k: float(np.mean([r[k] for r in keep])) for k in keep[0]}
    keep_b = block_rows[1:] if len(block_rows) > 1 else block_rows
    mean_block = {k: float(np.mean([r[k] for r in keep_b])) for k in keep_b[0]}
    n_patches = len(dps.patches)
    n_batches = -(-n_patches // s.batch)
    fwd_bwd_flops = flops_fb_batch * n_batches  # per step, counted (the input gradient only)
    t_fb = t_fb_batch * n_batches
    out = {"resolution": resolution, "views": views, "pixels": len(px), "masked_pixels": int(px.mask.sum()),
           "p": p_used, "p_pad": pad_used, "patch_size": dps.patches[0].size, "n_patches": n_patches,
           "batch": s.batch, "bf16": s.bf16, "setup_s": setup, "first_step_s": rows[0]["total"],
           "step_s": mean, "step_s_torch_block": mean_block, "denoiser_gflop_per_patch_forward": flops_patch / 1e9,
           "denoiser_gflop_per_step_forward_backward": fwd_bwd_flops / 1e9,
           "denoiser_forward_backward_s": t_fb, "achieved_gflops": fwd_bwd_flops / 1e9 / max(t_fb, 1e-9),
           "peak_rss_mb": peak_rss_mb(), "threads": torch.get_num_threads()}
    if naive:
        # the naive way to render one patch: pad it into a full map and render every pixel of every view
        import torch.nn.functional as F

        from ..core.posterior import material_from_model

        k = max(range(n_patches), key=lambda j: len(dps.renderer.pixels(j)))
        qd = dps.patches[k]
        mr = MapRenderer(px.subset(torch.nonzero(px.mask).reshape(-1)), resolution)
        xk = split_patches(x, [qd]).requires_grad_(True)

        def ours():
            xk.grad = None
            mat = material_from_model(xk, DEFAULT_ROUGHNESS)[0]
            pred = dps.renderer.render(k, mat, lights)
            ((pred - px.target[dps.renderer.pixels(k)]) ** 2).sum().backward()

        tgt = px.target[px.mask]

        def naive_fn():
            xk.grad = None
            mat = material_from_model(xk, DEFAULT_ROUGHNESS)[0]
            full = F.pad(mat, (qd.col0, resolution - qd.col0 - qd.size, qd.row0, resolution - qd.row0 - qd.size))
            ((mr.render(full, lights) - tgt) ** 2).sum().backward()

        ours()
        naive_fn()
        t_o, t_n = best_time(ours, 2), best_time(naive_fn, 2)
        out.update(naive_patch_s=t_n, ours_patch_s=t_o, naive_ratio=t_n / t_o,
                   naive_render_per_step_s=t_n * n_patches)
    q.put(out)


def bench_reconstruct(args) -> dict:
    from ..core.settings import DEMO_PRIOR

    res: dict = {}
    peak = run_case(_peak_case)
    res["bf16_conv_gflops"] = peak
    print(f"this machine: bf16 3x3 conv {peak:.0f} GFLOP/s (64 channels, 64x64, batch 16)")
    prior = args.prior or DEMO_PRIOR
    n = args.resolution
    steps = args.steps or 3
    print(f"DPS on a {n}x{n} map, {args.views} views 960x720, prior {prior}: timing {steps} steps")
    r = run_case(_case_reconstruct, n, steps, prior, args.patch, args.pad, args.views, n <= 1024)
    res["reconstruct"] = r
    st = r["step_s"]
    print(f"  tiling: p={r['p']} p_pad={r['p_pad']} -> {r['n_patches']} patches of {r['patch_size']}^2, "
          f"batch {r['batch']}, bf16 {r['bf16']}; setup {r['setup_s']:.1f} s, first step {r['first_step_s']:.1f} s")
    print(f"  per step: denoiser forward {st['denoise']:.2f} s, rendering {st['render']:.2f} s, "
          f"backward {st['backward']:.2f} s, blending {st['blend']:.3f} s, total {st['total']:.2f} s")
    se = r["step_s_torch_block"]
    print(f"  the same steps as before the compiled kernel (the torch block's shading, batches of 4): rendering "
          f"{se['render']:.2f} s, backward {se['backward']:.2f} s, total {se['total']:.2f} s -> today/before "
          f"{st['total'] / se['total']:.2f}x")
    gflop = r["denoiser_gflop_per_step_forward_backward"]
    print(f"  denoiser: {r['denoiser_gflop_per_patch_forward']:.1f} GFLOP per patch forward, {gflop:.0f} GFLOP per "
          f"step forward + input gradient (counted; not the CPU attention kernel), "
          f"{r['denoiser_forward_backward_s']:.2f} s alone -> {r['achieved_gflops']:.0f} GFLOP/s = "
          f"{100 * r['achieved_gflops'] / peak:.0f}% of the bf16 conv rate (floor {gflop / peak:.2f} s)")
    print(f"  50 steps (the default 2 samples x 25) would take {50 * st['total'] / 60:.1f} min; "
          f"peak RSS {r['peak_rss_mb'] / 1024:.2f} GB")
    if "naive_ratio" in r:
        print(f"  rendering one patch: ours {1000 * r['ours_patch_s']:.0f} ms vs padding it to the full map "
              f"{1000 * r['naive_patch_s']:.0f} ms ({r['naive_ratio']:.0f}x); naive rendering alone would cost "
              f"{r['naive_render_per_step_s']:.0f} s per step")
    return res


def _peak_case(q):
    q.put(measured_bf16_conv_gflops())


# ----------------------------------------------------------------------------- CLI


def _cmd_bench(args: argparse.Namespace) -> int:
    if args.what == "fidelity":
        from .fidelity import run as run_fidelity

        res = run_fidelity(args)
    elif args.what == "memory":
        from .memory import bench_memory

        res = bench_memory(args.work if args.work != Path("runs/fidelity") else Path("runs/memory"))
    elif args.what == "ui":
        from .ui_latency import bench_ui

        res = bench_ui()
    elif args.what == "render":
        res = bench_render(args.views, args.threads, big=not args.quick)
    else:
        res = bench_reconstruct(args)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


def add_commands(sub) -> None:
    p = sub.add_parser("bench", help="print speed and memory numbers for this machine",
                       description="Benchmarks (numbers, not pass/fail).")
    p.add_argument("what", choices=["render", "reconstruct", "fidelity", "memory", "ui"])
    p.add_argument("--views", type=int, default=20)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--quick", action="store_true", help="skip the largest cases")
    p.add_argument("--json", type=Path, default=None, help="also write the numbers as JSON")
    p.add_argument("--resolution", type=int, default=1024)
    p.add_argument("--steps", type=int, default=None,
                   help="reconstruct: sampling steps to time (default 3); fidelity: sampling steps (default: the "
                        "method's)")
    p.add_argument("--prior", type=Path, default=None,
                   help="prior checkpoint (reconstruct: the timed one; fidelity: DPS's; default: the shipped one)")
    p.add_argument("--patch", type=int, default=None)
    p.add_argument("--pad", type=int, default=None)
    # fidelity's own options
    p.add_argument("--work", type=Path, default=Path("runs/fidelity"),
                   help="fidelity: folder for the subjects, reconstructions, pictures and JSON (all cached); "
                        "memory: its captures and runs (default runs/memory)")
    p.add_argument("--subjects", default=None,
                   help="fidelity: comma-separated subset of demo,ood-light,ood-medium,ood-dark,ood-cycles")
    p.add_argument("--map-resolution", type=int, default=1024,
                   help="fidelity: resolution of the subjects' truth maps (the subjects are made once per value)")
    p.add_argument("--no-optimize", action="store_true", help="fidelity: skip the prior-free --method optimize rows")
    p.add_argument("--rerun", action="store_true", help="fidelity: redo cached reconstructions")
    p.add_argument("--guidance", default="dps",
                   help="fidelity: comma-separated guidances of the DPS rows (dps, x0, prox), each a row")
    p.add_argument("--seeds", default="0", help="fidelity: comma-separated seeds of the DPS rows, each a row")
    p.set_defaults(func=_cmd_bench)
