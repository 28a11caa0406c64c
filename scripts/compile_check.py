"""Is torch.compile worth it for the denoiser? Checks its input gradient and times it (docs/reconstruction.md,
"torch.compile of the denoiser").

    python scripts/compile_check.py            # gradient check on 2 windows of 64^2 (float32), ~3 min
    python scripts/compile_check.py --time     # also eager vs compiled on 4 windows of 320^2 (bf16), ~8 min

The DPS guidance back-propagates through the denoiser to its input, so a compiled UNet is usable only if that
gradient is right. The check compares, along a random direction v, g . v of eager and compiled autograd with a
central finite difference of the (compiled) forward."""
from __future__ import annotations

import argparse
import time

import torch

from dora_face.core.prior.checkpoint import load_prior


def grad_check(prior, size: int = 64) -> dict:
    g = torch.Generator().manual_seed(0)
    b = 2
    x = torch.randn(b, 7, size, size, generator=g)
    uv = torch.rand(b, 2, size, size, generator=g)
    sig = torch.full((b,), 2.0)
    w, v = torch.randn(b, 7, size, size, generator=g), torch.randn(b, 7, size, size, generator=g)

    def grad():
        xp = x.clone().requires_grad_(True)
        return torch.autograd.grad((prior(xp, sig, uv) * w).sum(), xp)[0]

    def fd(eps=1e-2):
        with torch.no_grad():
            f = lambda xx: float((prior(xx, sig, uv) * w).sum())
            return (f(x + eps * v) - f(x - eps * v)) / (2 * eps)

    eager = prior.inner
    ge, fde = grad(), fd()
    prior.inner = torch.compile(eager, dynamic=False)
    t = time.perf_counter()
    gc = grad()
    compile_s = time.perf_counter() - t
    fdc = fd()
    prior.inner = eager
    return {"eager_gv": float((ge * v).sum()), "eager_fd": fde, "compiled_gv": float((gc * v).sum()),
            "compiled_fd": fdc, "rel_grad_diff": float((gc - ge).norm() / ge.norm()), "compile_s": compile_s}


def timing(prior, repeats: int = 3) -> dict:
    g = torch.Generator().manual_seed(0)
    b, s = 4, 320
    x = torch.randn(b, 7, s, s, generator=g) * 2
    uv = torch.rand(b, 2, s, s, generator=g)
    sig = torch.full((b,), 2.0)

    def fwd():
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            prior(x, sig, uv)

    def fwd_bwd():
        xp = x.clone().requires_grad_(True)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            y = prior(xp, sig, uv)
        torch.autograd.grad(y.float().square().sum(), xp)

    eager, comp = prior.inner, torch.compile(prior.inner, dynamic=False)
    prior.inner = comp
    t = time.perf_counter(); fwd(); fwd_bwd(); warm = time.perf_counter() - t
    best: dict = {}
    for _ in range(repeats):  # interleaved, so that drift hits both alike
        for name, m in (("eager", eager), ("compiled", comp)):
            prior.inner = m
            for what, fn in (("fwd", fwd), ("fwd_bwd", fwd_bwd)):
                t = time.perf_counter(); fn(); dt = time.perf_counter() - t
                key = f"{name}_{what}_s"
                best[key] = min(best.get(key, dt), dt)
    prior.inner = eager
    return best | {"compile_s": warm}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--time", action="store_true", help="also time eager vs compiled at 320^2")
    ap.add_argument("--threads", type=int, default=None)
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    prior = load_prior(None)
    r = grad_check(prior)
    ok = abs(r["compiled_gv"] - r["compiled_fd"]) <= 0.05 * abs(r["compiled_fd"])
    print(f"input gradient along v: eager {r['eager_gv']:.4f} (finite difference {r['eager_fd']:.4f}), "
          f"compiled {r['compiled_gv']:.4f} (finite difference {r['compiled_fd']:.4f}); "
          f"|g_compiled - g_eager| / |g_eager| = {r['rel_grad_diff']:.2e}; compile {r['compile_s']:.0f} s -> "
          f"{'the compiled gradient is right' if ok else 'THE COMPILED GRADIENT IS WRONG'}")
    if a.time:
        t = timing(prior)
        print(f"4 windows of 320^2, bf16, best of 3 interleaved: forward eager {t['eager_fwd_s']:.2f} s, compiled "
              f"{t['compiled_fwd_s']:.2f} s ({t['compiled_fwd_s'] / t['eager_fwd_s']:.2f}x); forward + input "
              f"gradient eager {t['eager_fwd_bwd_s']:.2f} s, compiled {t['compiled_fwd_bwd_s']:.2f} s "
              f"({t['compiled_fwd_bwd_s'] / t['eager_fwd_bwd_s']:.2f}x); compile {t['compile_s']:.0f} s")


if __name__ == "__main__":
    main()
