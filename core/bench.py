"""Benchmarks that print numbers (never asserted in tests): `dora bench render`, `dora bench reconstruct`.

Each case runs in its own spawned process so that its peak resident memory
(ru_maxrss) is its own.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import time
from pathlib import Path

import numpy as np


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _timeit(fn, repeat: int = 3) -> float:
    """Best of `repeat` wall times (s) after one warm-up call."""
    fn()
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def sweep_cameras(n: int, width: int = 960, height: int = 720, seed: int = 0):
    from .mesh import load_template
    from .synth import face_centre, phone_sweep

    t = load_template()
    return t, phone_sweep(n, face_centre(t), np.random.default_rng(seed), width, height)


# ----------------------------------------------------------------------------- render cases


def _case_raster(q, views: int):
    from .raster import rasterize_view

    t, cams = sweep_cameras(views)
    times = []
    for c in cams:
        t0 = time.perf_counter()
        gb = rasterize_view(t.mesh, c)
        times.append(time.perf_counter() - t0)
    q.put({"raster_s_per_view": float(np.mean(times)), "raster_s_max": float(np.max(times)),
           "pixels_per_view": len(gb), "peak_rss_mb": peak_rss_mb()})


def _views_pixelset(views: int):
    import torch

    from .raster import rasterize_views
    from .render import PixelSet

    t, cams = sweep_cameras(views)
    gbs = rasterize_views(t.mesh, cams)
    return PixelSet.from_gbuffers(gbs), torch


def _lights(torch):
    from .render import Lights

    sh = torch.zeros(9, 3)
    sh[0] = -0.3
    return Lights(torch.full((3,), 2500.0), sh)


def _random_maps(torch, n: int):
    g = torch.Generator().manual_seed(0)
    m = torch.rand(8, n, n, generator=g)
    m[4:6] = m[4:6] * 0.2 - 0.1
    m[6] = 1.0
    m[7] = 0.4
    return m


def _case_full(q, views: int, resolution: int, threads: int | None):
    px, torch = _views_pixelset(views)
    if threads:
        torch.set_num_threads(threads)
    from .render import MapRenderer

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
           "forward_s": _timeit(fwd), "forward_backward_s": _timeit(step), "peak_rss_mb": peak_rss_mb()})


def _case_patch(q, views: int, resolution: int, patch: int, threads: int | None):
    px, torch = _views_pixelset(views)
    if threads:
        torch.set_num_threads(threads)
    import torch.nn.functional as F

    from .render import MapRenderer, Patch, PatchRenderer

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
    t_ours = _timeit(ours)
    t_naive = _timeit(naive)
    q.put({"resolution": resolution, "patch": patch, "patch_pixels": len(idx), "setup_s": setup,
           "patch_forward_backward_s": t_ours, "naive_forward_backward_s": t_naive, "speedup": t_naive / t_ours,
           "peak_rss_mb": peak_rss_mb()})


def run_case(fn, *args) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=fn, args=(q, *args))
    p.start()
    out = q.get()
    p.join()
    return out


def bench_render(views: int = 20, threads: int | None = None, big: bool = True) -> dict:
    res = {}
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


# ----------------------------------------------------------------------------- CLI


def _cmd_bench(args: argparse.Namespace) -> int:
    if args.what == "render":
        res = bench_render(args.views, args.threads, big=not args.quick)
    else:
        res = bench_reconstruct(args)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


def add_commands(sub) -> None:
    p = sub.add_parser("bench", help="print speed and memory numbers for this machine",
                       description="Benchmarks (numbers, not pass/fail).")
    p.add_argument("what", choices=["render", "reconstruct"])
    p.add_argument("--views", type=int, default=20)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--quick", action="store_true", help="skip the largest cases")
    p.add_argument("--json", type=Path, default=None, help="also write the numbers as JSON")
    p.add_argument("--resolution", type=int, default=1024)
    p.add_argument("--steps", type=int, default=3, help="reconstruct: sampling steps to time")
    p.add_argument("--prior", type=Path, default=None)
    p.add_argument("--patch", type=int, default=None)
    p.add_argument("--pad", type=int, default=None)
    p.set_defaults(func=_cmd_bench)
