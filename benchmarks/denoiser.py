"""`dora bench denoiser`: the denoiser's forward on this CPU, beside the core's peak for the path that runs.

Prints the CPU (model, the flags that choose the path: avx2, avx512f, avx512_bf16, amx_bf16), which path the
reconstruction takes (bf16 autocast where amx_bf16 or avx512_bf16, fp32 elsewhere: core/reconstruct/pipeline.py
`_bf16_helps`), and for one batch of the 1K default's windows (320^2, `denoiser_batch("cpu")` per call) the
FLOPs (torch's FlopCounterMode: convolutions and matmuls; the CPU attention kernel is not counted), the best
wall time and the GFLOP/s it makes, against the peak threads x clock x FLOPs per cycle of that path. On fp32
CPUs it also times the forward with the U-Net channels-last and contiguous (`Prior.set_memory_format`),
interleaved, best of each. The pipeline keeps channels-last on every path: on the AVX2-only AMD EPYC it was also
the faster fp32 format (docs/reconstruction.md, "The denoiser on each CPU"); a CPU where this bench says
otherwise is the evidence to switch on.

The peak's FLOPs per cycle per core are assumptions, stated in the output: fp32 FMA 32 with AVX2 (2 x 8-lane FMA)
and 64 with AVX-512 (2 x 16-lane; 32 where the core has one 512-bit FMA unit or splits it in two halves, as AMD
Zen 4 does); bf16 128 with AVX512_BF16 (2 x vdpbf16ps, 32 pairs) and 1024 with AMX (one TMUL). The clock is
/proc/cpuinfo's "cpu MHz" (a VM reports its nominal clock; turbo is not counted).
"""

from __future__ import annotations

import time
from pathlib import Path

FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")


def cpu_info() -> dict:
    """{"model", "flags" (the ones in FLAGS present), "mhz"} from /proc/cpuinfo (empty where there is none)."""
    model, flags, mhz = "unknown", set(), None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            k, _, v = line.partition(":")
            k, v = k.strip(), v.strip()
            if k == "model name" and model == "unknown":
                model = v
            elif k == "flags" and not flags:
                flags = set(v.split())
            elif k == "cpu MHz" and mhz is None:
                mhz = float(v)
    except OSError:
        pass
    return {"model": model, "flags": [f for f in FLAGS if f in flags], "mhz": mhz}


def flops_per_cycle(path: str, flags: list[str]) -> tuple[int, str]:
    """(FLOPs per cycle per core, what that assumes) for the path that runs ("bf16" or "fp32")."""
    if path == "bf16":
        if "amx_bf16" in flags:
            return 1024, "AMX bf16: 1024 FLOPs/cycle/core (one TMUL)"
        return 128, "AVX512_BF16: 128 FLOPs/cycle/core (2 x vdpbf16ps)"
    if "avx512f" in flags:
        return 64, "AVX-512 fp32 FMA: 64 FLOPs/cycle/core (2 x 16 lanes; 32 with one 512-bit FMA unit)"
    if "avx2" in flags and "fma" in flags:
        return 32, "AVX2 fp32 FMA: 32 FLOPs/cycle/core (2 x 8 lanes)"
    return 8, "SSE fp32: 8 FLOPs/cycle/core"


def _window_batch(prior, resolution: int = 1024):
    import torch

    from ..core.maps import uv_grid
    from ..core.posterior import patch_grid, split_patches
    from ..core.settings import default_tiling, denoiser_batch

    p, pad = default_tiling(resolution, "cpu", prior.config)
    patches = patch_grid(resolution, p, pad)[: denoiser_batch("cpu")]
    g = torch.Generator().manual_seed(0)
    x = split_patches(torch.randn(7, resolution, resolution, generator=g), patches)
    uv = split_patches(uv_grid(resolution), patches)
    return x, torch.full((len(patches),), 1.0), uv, patches[0].size


def bench_denoiser(args=None, rounds: int = 3) -> dict:
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from ..core.prior.checkpoint import load_prior
    from ..core.reconstruct.pipeline import _bf16_helps
    from .cases import best_time

    threads = getattr(args, "threads", None)
    if threads:
        torch.set_num_threads(int(threads))
    info = cpu_info()
    bf16 = _bf16_helps(torch.device("cpu"))
    path = "bf16" if bf16 else "fp32"
    prior = load_prior(getattr(args, "prior", None))
    x, sig, uv, size = _window_batch(prior)

    def fwd():
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            return prior(x, sig, uv)

    with FlopCounterMode(display=False) as fc:
        fwd()
    flops = fc.get_total_flops()
    per_cycle, assumed = flops_per_cycle(path, info["flags"])
    n = torch.get_num_threads()
    peak = n * (info["mhz"] or 0.0) * 1e6 * per_cycle / 1e9
    res = {"cpu": info, "threads": n, "path": path, "windows": len(x), "window": size,
           "gflop_forward": flops / 1e9, "peak_gflops": peak, "peak_assumes": assumed}
    formats = {"channels_last": torch.channels_last, "contiguous": torch.contiguous_format}
    times = {k: float("inf") for k in formats}
    order = list(formats) if path == "fp32" else ["channels_last"]  # bf16: channels-last, as the pipeline runs it
    for _ in range(rounds):  # interleaved, so that a load change on the machine hits both
        for k in order:
            if hasattr(prior, "set_memory_format"):
                prior.set_memory_format(formats[k])
            times[k] = min(times[k], best_time(fwd, repeat=1))
    prior.set_memory_format(torch.channels_last) if hasattr(prior, "set_memory_format") else None
    res["forward_s"] = {k: times[k] for k in order}
    best = min(order, key=lambda k: times[k])
    res["best_format"] = best
    res["gflops"] = flops / 1e9 / times[best]
    res["fraction_of_peak"] = res["gflops"] / peak if peak else None
    return res


def print_denoiser(r: dict) -> None:
    c = r["cpu"]
    print(f"CPU: {c['model']}; flags: {', '.join(c['flags']) or 'none of ' + ', '.join(FLAGS)}; "
          f"{r['threads']} threads; clock {c['mhz'] or 0:.0f} MHz (/proc/cpuinfo, assumed for the peak)")
    print(f"path: {'bf16 autocast (AMX or AVX512_BF16)' if r['path'] == 'bf16' else 'fp32 (no bf16 instructions)'}")
    print(f"denoiser forward, {r['windows']} windows of {r['window']}^2: {r['gflop_forward']:.1f} GFLOP counted")
    for k, t in r["forward_s"].items():
        print(f"  {k}: {t:.3f} s -> {r['gflop_forward'] / t:.1f} GFLOP/s")
    frac = r["fraction_of_peak"]
    print(f"  best ({r['best_format']}): {r['gflops']:.1f} GFLOP/s of a {r['peak_gflops']:.0f} GFLOP/s peak"
          + (f" ({100 * frac:.0f} %)" if frac else "") + f"; peak assumes {r['peak_assumes']}")


def main(argv=None) -> int:
    import argparse
    import json

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--prior", type=Path, default=None)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    t = time.perf_counter()
    r = bench_denoiser(a, a.rounds)
    print_denoiser(r)
    print(f"({time.perf_counter() - t:.0f} s)")
    if a.json:
        a.json.write_text(json.dumps(r, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
