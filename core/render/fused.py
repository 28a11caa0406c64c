"""The fused shading: the image formation model of render/model.py with a hand-written backward.

The same model as `shade`, written out by hand with its own backward: eager autograd makes some 40 passes
over the pixels forward and as many backward, each a round trip through memory. Here the pixels go through
in blocks small enough to stay in cache (CPU), channel-major ([C, block], every row contiguous), the blocks
spread over a few threads that each run torch single-threaded, and the backward recomputes the few forward
terms it needs instead of saving them. `shade_sse` also fuses the loss: the guidance needs only
L = sum (render - target)^2 and dL/dmaterial, so it computes both in one pass and backward only scales the
saved gradient. On a GPU the whole pixel set is one block (plain torch ops, nothing CPU-only).
On CPU, the gradient with the lights fixed (the sampler's and the refinement's loops) goes to a compiled,
vectorised kernel instead (render/numba_kernel.py, numba): 3x faster than this torch block at 1K.
`shade` stays the reference (tests/test_render_fused.py).

The knobs below are module state: set them here (`render.fused.FUSED = False`), not on the package.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .model import MATERIAL_CHANNELS, SH_C0, SH_C1, SH_C2, SH_C3, SH_C4, Lights, shade
from .pixels import PixelSet

SHADE_BLOCK_CPU = 8192  # pixels per block on CPU: [3, block] stays under torch's intra-op grain, and in L2
# (the compiled kernel has its own, numba_kernel.BLOCK)
SHADE_THREADS: int | None = None  # threads over the blocks (None: torch.get_num_threads())
# The renderers' default: True, shade_fused / shade_sse (hand-written backward); False: the eager reference `shade`.
# Seeded repeats at 1K on the demo match eager quality (maps within 0.1 dB, held-out +0.3 dB); whole runs paired
# with eager in turn (1K, 10 steps + 6 refinement iterations) take 0.91x the CPU time, 0.96x the wall time and
# 0.93x the peak memory; docs/reconstruction.md, "The fused renderer".
FUSED = True
# The fused path's CPU kernel: "auto" the compiled one (render.numba_kernel) when numba is installed, else the
# torch block; "numba" or "torch" force one (tests, benchmarks).
SHADE_KERNEL = "auto"
_KERNEL: dict = {}


def shading_geometry(px: PixelSet) -> torch.Tensor:
    """[13, K] channel-major (T 3, B 3, N 3, to_cam 3, inv_d2 1), built once per PixelSet (geometry is fixed)."""
    g = px.__dict__.get("_geometry")
    if g is None:
        T, B, N = px.frame()
        g = torch.cat([T, B, N, px.to_cam, px.inv_d2[:, None].to(T.dtype)], 1).t().contiguous()
        px.__dict__["_geometry"] = g
    return g


def _shade_block(m, geo, lt, grad_out=None, target=None, light_grads=False):
    """One block of pixels. m [8, C] and geo [13, C] channel-major; lt: `_BlockLights`.

    Value mode (grad_out and target None): returns the encoded values [3, C].
    Gradient mode: grad_out [3, C] = dL/dvalues, or target [3, C] for L = sum (values - target)^2.
    Returns (L or None, dL/dm [8, C], dL/dflash [3] or None, dL/dsh [9, 3] or None).
    Masks are applied with masked_fill_ (the comparisons of each clamp's backward, inclusive bounds):
    multiplying by a bool tensor costs a type conversion per use.
    """
    c, s, t, r = m[0:3], m[3], m[4:7], m[7]
    v, inv_d2 = geo[9:12], geo[12]
    n = geo[0:3] * t[0]
    n.addcmul_(geo[3:6], t[1]).addcmul_(geo[6:9], t[2])
    len2 = _dot3(n, n)
    inv = len2.clamp_min(1e-24).rsqrt_()
    n.mul_(inv)
    ndv_raw = _dot3(n, v)
    ndv = ndv_raw.clamp(1e-4, 1.0)
    # Burley diffuse with l = v: fd = 1 + (F_D90 - 1)(1 - n.v)^5, diffuse = c fd^2 / pi
    om = 1.0 - ndv
    om4 = om * om
    om4.mul_(om4)
    om5 = om4 * om
    rr = 2.0 * r - 0.5
    fd = rr * om5
    fd.add_(1.0)
    dif = fd * fd
    dif.mul_(1.0 / math.pi)
    # GGX D * Smith G1^2 * F0 / (4 n.v^2), alpha = r^2, a2 = alpha^2, written without the 1/n.v^2 pole:
    # G1 = 2 n.v / (n.v + u), u = sqrt(n.v^2 (1 - a2) + a2), q = 1 - n.v^2 (1 - a2) (D's denominator), so
    # spec = s A, A = 0.08 / pi * a2 / (q (n.v + u))^2
    r2 = r * r
    a2 = r2 * r2
    ndv2 = ndv * ndv
    oma = 1.0 - a2
    q = ndv + 1.0
    q.mul_(om).addcmul_(ndv2, a2)  # (1 - n.v)(1 + n.v) + n.v^2 a2: no cancellation near n.v = 1, unlike 1 - e
    u = ndv2 * oma
    u.add_(a2).sqrt_()
    w = ndv + u
    p = q * w
    b0 = p.mul_(p).reciprocal_().mul_(0.08 / math.pi)  # A / a2
    A = a2 * b0
    h = c * dif  # f_pbr per colour: c dif + s A
    h.add_(s * A)
    wgt = ndv_raw.clamp_min(0.0).mul_(inv_d2)  # the flash's irradiance per unit intensity
    k = lt.flash * wgt  # [3, C]
    rad = k * h
    if not lt.flash_only:
        # sum_k sh_k Y_k(n) per colour is a quadratic form, n^T Q n + l . n + k0 (see _BlockLights)
        outer = (n[:, None] * n[None]).view(9, -1)  # n_i n_j
        bz = torch.addmm(lt.sh_k0, lt.sh_q, outer).addmm_(lt.sh_l, n).mul_(lt.beta)  # beta * (Y @ sh), [3, C]
        # softplus_beta = (max(bz, 0) + log1p(exp(-|bz|))) / beta: F.softplus's value (its threshold 30 is
        # below float32 resolution of this form), without its slow path
        ex = bz.abs().neg_().exp_()
        sp = ex.log1p().add_(bz.clamp_min(0.0)).mul_(1.0 / lt.beta)
        rad.addcmul_(c, sp)
    x = rad.clamp(lt.lo, 1.0)
    hi = x.clamp_min(0.0031308) if lt.srgb else x
    hi = hi.log().mul_(lt.power).exp_()  # x^(1/2.4) or x^(1/g): exp-log, several times faster than pow
    if lt.srgb:
        low = x <= 0.0031308
        val = torch.where(low, 12.92 * x, 1.055 * hi - 0.055)
    else:
        val = hi
    if grad_out is None and target is None:
        return val
    loss = None
    if target is not None:
        res = val - target
        loss = (res * res).sum()
        grad_out = res.mul_(2.0)
    # ---- backward
    if lt.srgb:
        d = hi.div_(x.clamp_min(0.0031308)).mul_(1.055 / 2.4).masked_fill_(low, 12.92)
    else:
        d = hi.div_(x).mul_(lt.power)
    g_rad = d.mul_(grad_out).masked_fill_(x != rad, 0.0)  # encode's clamp
    g_m = torch.empty_like(m)
    gf = g_rad * lt.flash
    gk = gf * wgt  # dL/d(k h), per colour
    kd = k.mul_(dif)
    if not lt.flash_only:
        kd.add_(sp)
    torch.mul(g_rad, kd, out=g_m[0:3])
    g_dif = _dot3(gk, c)
    g_sa = _sum3(gk)
    torch.mul(g_sa, A, out=g_m[3])
    g_a = g_sa.mul_(s)
    g_flash = (g_rad * h) @ wgt if light_grads else None
    g_ndv_raw = _dot3(gf, h).mul_(inv_d2).masked_fill_(ndv_raw < 0.0, 0.0)
    f2 = fd.mul_(2.0 / math.pi)
    d_dif_r = f2 * om5
    d_dif_r.mul_(2.0)
    d_dif_ndv = f2.mul_(rr).mul_(om4).mul_(-5.0)
    # dA/da2 = A / a2 - A (2 ndv2 / q + (1 - ndv2) / (u w)),  dA/dndv = A (4 ndv oma / q - 2 (1 + ndv oma / u) / w)
    iq = q.reciprocal_()
    t1 = ndv2 * iq
    t1.mul_(2.0).add_((1.0 - ndv2).div_(u * w))
    dA_a2 = b0.sub_(t1.mul_(A))
    nom = ndv * oma
    t2 = nom / u
    t2.add_(1.0).div_(w).mul_(-2.0)
    dA_ndv = nom.mul_(iq).mul_(4.0).add_(t2).mul_(A)
    g_ndv = g_dif * d_dif_ndv
    g_ndv.addcmul_(g_a, dA_ndv).masked_fill_(ndv != ndv_raw, 0.0)  # the n.v clamp
    g_ndv_raw.add_(g_ndv)
    g_r = g_m[7]
    torch.mul(g_dif, d_dif_r, out=g_r)
    g_r.addcmul_(g_a, dA_a2.mul_(r2).mul_(r).mul_(4.0))
    g_n = v * g_ndv_raw
    g_sh = None
    if not lt.flash_only:
        g_z = g_rad.mul_(c).mul_(bz.sigmoid_())  # softplus' derivative
        if light_grads:
            g_sh = _sh_rows(n) @ g_z.t()
        # d/dn (n^T Q n + l . n) = 2 Q n + l, summed over the colours with weights g_z
        qg = torch.mm(lt.sh_q_t, g_z).view(3, 3, -1)
        g_n.add_((qg * n[None]).sum(1), alpha=2.0).addmm_(lt.sh_l_t, g_z)
    # n = n_raw / |n_raw|: project out the radial part (not where the clamp of |n_raw|^2 at 1e-24 holds)
    nd = _dot3(n, g_n).masked_fill_(len2 < 1e-24, 0.0)
    g_n.sub_(n * nd).mul_(inv)
    for i in range(3):  # t enters as t0 T + t1 B + t2 N
        _dot3(geo[3 * i:3 * i + 3], g_n, out=g_m[4 + i])
    return loss, g_m, g_flash, g_sh


def _dot3(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """sum over the 3 rows of a * b, [C]: two addcmuls, faster than a reduction over the leading dim."""
    o = torch.mul(a[0], b[0], out=out)
    return o.addcmul_(a[1], b[1]).addcmul_(a[2], b[2])


def _sum3(a: torch.Tensor) -> torch.Tensor:
    return (a[0] + a[1]).add_(a[2])


@dataclass
class _BlockLights:
    """What every block needs of the lights, prepared once per call."""

    flash: torch.Tensor  # [3, 1]
    sh_q: torch.Tensor  # [3, 9]: per colour the symmetric Q of the SH quadratic form, flattened (row i, col j)
    sh_l: torch.Tensor  # [3, 3]: its linear part
    sh_k0: torch.Tensor  # [3, 1]: its constant
    sh_q_t: torch.Tensor  # [9, 3] and [3, 3]: the transposes, for backward
    sh_l_t: torch.Tensor
    beta: float
    flash_only: bool
    srgb: bool
    lo: float  # encode's lower clamp
    power: float  # 1/2.4 (srgb) or 1/g

    @staticmethod
    def of(flash, sh, beta, transfer, flash_only, dtype) -> "_BlockLights":
        srgb = transfer == "srgb"
        sh = sh.detach().to(dtype)
        # sh_basis: Y1..3 = C1 (y, z, x); Y4, Y5, Y7 = C2 (xy, yz, xz); Y6 = C3 (3 z^2 - 1); Y8 = C4 (x^2 - y^2)
        xy, yz, xz = 0.5 * SH_C2 * sh[4], 0.5 * SH_C2 * sh[5], 0.5 * SH_C2 * sh[7]
        q = torch.stack([SH_C4 * sh[8], xy, xz, xy, -SH_C4 * sh[8], yz, xz, yz, 3 * SH_C3 * sh[6]], 1)
        lin = SH_C1 * torch.stack([sh[3], sh[1], sh[2]], 1)
        k0 = (SH_C0 * sh[0] - SH_C3 * sh[6])[:, None]
        return _BlockLights(flash.detach().to(dtype).reshape(3, 1), q.contiguous(), lin.contiguous(), k0,
                            q.t().contiguous(), lin.t().contiguous(), float(beta), flash_only, srgb,
                            0.0 if srgb else 1e-8, 1 / 2.4 if srgb else 1.0 / float(transfer))


def _sh_rows(n: torch.Tensor) -> torch.Tensor:
    """[9, C] SH basis (sh_basis's, channel-major) of unit normals n [3, C]."""
    x, y, z = n
    Y = torch.empty((9,) + x.shape, dtype=n.dtype, device=n.device)
    Y[0] = SH_C0
    torch.mul(y, SH_C1, out=Y[1])
    torch.mul(z, SH_C1, out=Y[2])
    torch.mul(x, SH_C1, out=Y[3])
    torch.mul(x * y, SH_C2, out=Y[4])
    torch.mul(y * z, SH_C2, out=Y[5])
    torch.mul(z * z, 3 * SH_C3, out=Y[6]).sub_(SH_C3)
    torch.mul(x * z, SH_C2, out=Y[7])
    torch.mul((x - y) * (x + y), SH_C4, out=Y[8])
    return Y


def _blocks(k: int, device: torch.device) -> list[tuple[int, int]]:
    step = SHADE_BLOCK_CPU if device.type == "cpu" else max(k, 1)  # on a GPU one block: kernels are launch-bound
    return [(i, min(i + step, k)) for i in range(0, k, step)]


_POOL: dict = {}  # the thread pool and its size, made on first use


def _run_parallel(fn, jobs: list, device: torch.device) -> list:
    """fn over groups of jobs, one group per thread: on CPU SHADE_THREADS or torch.get_num_threads() threads,
    each without torch's intra-op threads. A block's ops are small, and on a loaded machine the per-op thread
    synchronisation of intra-op parallelism cost more than the work; whole blocks in parallel need none (the
    kernels release the GIL)."""
    if not jobs:
        return []
    n = torch.get_num_threads()
    workers = min(SHADE_THREADS or n, len(jobs)) if device.type == "cpu" else 1
    if workers <= 1 and (n == 1 or device.type != "cpu"):
        return [fn(jobs)]
    if _POOL.get("size") != workers:
        from concurrent.futures import ThreadPoolExecutor

        if "pool" in _POOL:
            _POOL["pool"].shutdown()
        _POOL.update(pool=ThreadPoolExecutor(workers, "dora-shade", initializer=_single_threaded), size=workers)
    try:
        return list(_POOL["pool"].map(fn, [jobs[w::workers] for w in range(workers)]))
    finally:
        torch.set_num_threads(n)  # a new pool thread set the process-wide count to 1 (see _single_threaded)


def _single_threaded() -> None:
    """Runs once in each pool thread: torch's intra-op thread count off for this thread. OpenMP keeps the
    count per thread; torch.set_num_threads also writes the process-wide value, which _run_parallel puts
    back. get_num_threads first: it does torch's per-thread lazy initialisation, which would otherwise
    overwrite the 1 at this thread's first parallel op."""
    torch.get_num_threads()
    torch.set_num_threads(1)


def compiled_kernel():
    """The compiled shading module (render.numba_kernel), or None where SHADE_KERNEL is "torch" or numba is not
    installed (then the torch block runs; the same model to rounding)."""
    if SHADE_KERNEL == "torch":
        return None
    if "numba" not in _KERNEL:
        try:
            from . import numba_kernel
        except ImportError:
            if SHADE_KERNEL == "numba":
                raise
            numba_kernel = None
        _KERNEL["numba"] = numba_kernel
    return _KERNEL["numba"]


def _shade_all(material, geo, flash, sh, beta, transfer, flash_only, grad_out=None, target=None,
               light_grads=False):
    """`_shade_block` over all pixels: values [K, 3], or (L, dL/dmaterial [K, 8], dL/dflash, dL/dsh).
    The gradients without the lights' go to the compiled kernel where there is one."""
    kpx = material.shape[0]
    dev, dt = material.device, material.dtype
    value_mode = grad_out is None and target is None
    lt = _BlockLights.of(flash, sh, beta, transfer, flash_only, dt)
    kernel = compiled_kernel() if dev.type == "cpu" and not value_mode and not light_grads else None
    if kernel is not None:
        return _shade_all_compiled(kernel, material, geo, lt, grad_out, target)
    out = torch.empty(kpx, 3 if value_mode else MATERIAL_CHANNELS, dtype=dt, device=dev)

    def run(blocks):  # a group of blocks; each writes its own rows of `out`, the sums are returned
        sums = [None, None, None]
        with torch.no_grad():  # grad mode is per thread
            for i, j in blocks:
                m = material[i:j].t().contiguous()
                go = None if grad_out is None else grad_out[i:j].t()
                tg = None if target is None else target[i:j].t()
                r = _shade_block(m, geo[:, i:j], lt, go, tg, light_grads)
                if value_mode:
                    out[i:j] = r.t()
                    continue
                out[i:j] = r[1].t()
                for q, part in enumerate((r[0], r[2], r[3])):
                    if part is not None:
                        sums[q] = part if sums[q] is None else sums[q] + part
        return sums

    parts = _run_parallel(run, _blocks(kpx, dev), dev)
    if value_mode:
        return out
    total = lambda q, shape: sum((p[q] for p in parts if p[q] is not None),
                                 torch.zeros(shape, dtype=dt, device=dev))
    loss = total(0, ())
    g_flash = total(1, (3,)) if light_grads else None
    g_sh = total(2, (9, 3)) if light_grads else None
    return loss, out, g_flash, g_sh


def _shade_all_compiled(kernel, material, geo, lt, grad_out, target):
    """(L, dL/dmaterial [K, 8]) from the compiled kernel (render.numba_kernel), geo the channel-major [13, K] of
    shading_geometry: blocks over the thread pool, each its own partial loss, summed in block order, so the
    result does not depend on the thread count."""
    dt, k = material.dtype, material.shape[0]
    bs = kernel.BLOCK
    nb = -(-k // bs)
    m = material.detach().contiguous().numpy()
    tg = (target if target is not None else grad_out).detach().to(dt).contiguous().numpy()
    geo = geo.detach().to(dt).contiguous().numpy()
    tup = lambda t: tuple(float(v) for v in t.detach().double().reshape(-1))
    consts = (tup(lt.flash), tup(lt.sh_q), tup(lt.sh_l), tup(lt.sh_k0), lt.beta, 0.0 if lt.flash_only else 1.0,
              kernel.transfer(lt.srgb, lt.lo, lt.power), 1.0 if target is not None else 0.0)
    gm = torch.empty(k, MATERIAL_CHANNELS, dtype=dt)
    g = gm.numpy()
    partial = np.zeros(nb)

    def run(blocks):
        for b in blocks:
            partial[b] = kernel.shade_rows(m, tg, geo, b * bs, min(bs, k - b * bs), *consts, g)

    _run_parallel(run, list(range(nb)), material.device)
    return torch.as_tensor(partial.sum(), dtype=dt), gm, None, None


class _ShadeFn(torch.autograd.Function):
    """Values [K, 3]; backward recomputes the block's forward terms (nothing per pixel is saved but the input)."""

    @staticmethod
    def forward(ctx, material, flash, sh, geo, beta, transfer, flash_only):
        ctx.save_for_backward(material, flash, sh, geo)
        ctx.meta = (beta, transfer, flash_only)
        return _shade_all(material, geo, flash, sh, beta, transfer, flash_only)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        material, flash, sh, geo = ctx.saved_tensors
        lights = ctx.needs_input_grad[1] or ctx.needs_input_grad[2]
        _, gm, gf, gs = _shade_all(material, geo, flash, sh, *ctx.meta, grad_out=grad.contiguous(),
                                   light_grads=lights)
        return gm, _cast(gf, flash), _cast(gs, sh), None, None, None, None


class _ShadeSSEFn(torch.autograd.Function):
    """L = sum (values - target)^2 [scalar]; the gradients are computed in forward (when asked for) and saved."""

    @staticmethod
    def forward(ctx, material, flash, sh, geo, target, beta, transfer, flash_only):
        want = ctx.needs_input_grad[:3]
        if not any(want):
            with torch.no_grad():
                val = _shade_all(material, geo, flash, sh, beta, transfer, flash_only)
            return ((val - target) ** 2).sum()
        loss, gm, gf, gs = _shade_all(material, geo, flash, sh, beta, transfer, flash_only, target=target,
                                      light_grads=want[1] or want[2])
        ctx.save_for_backward(gm, _cast(gf, flash), _cast(gs, sh))
        return loss

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        gm, gf, gs = ctx.saved_tensors
        scale = lambda g: None if g is None else g * grad
        return scale(gm), scale(gf), scale(gs), None, None, None, None, None


def _cast(g, like):
    return None if g is None else g.to(like.dtype)


def shade_fused(material: torch.Tensor, px: PixelSet, lights: Lights, flash_only: bool = False) -> torch.Tensor:
    """`shade` as one autograd Function (values and gradients agree with it to rounding, clamps included)."""
    return _ShadeFn.apply(material, lights.flash, lights.sh, shading_geometry(px), float(lights.beta),
                          lights.transfer, flash_only)


def shade_sse(material: torch.Tensor, px: PixelSet, lights: Lights, target: torch.Tensor,
              flash_only: bool = False) -> torch.Tensor:
    """sum over px's pixels of (shade(material) - target)^2, value and gradient in one pass. target [K, 3]."""
    return _ShadeSSEFn.apply(material, lights.flash, lights.sh, shading_geometry(px), target.to(material.dtype),
                             float(lights.beta), lights.transfer, flash_only)


def squared_error(material: torch.Tensor, px: PixelSet, lights: Lights, target: torch.Tensor,
                  flash_only: bool = False, fused: bool = True) -> torch.Tensor:
    """sum (shade(material) - target)^2: shade_sse, or the eager reference."""
    if fused:
        return shade_sse(material, px, lights, target, flash_only)
    return ((shade(material, px, lights, flash_only) - target) ** 2).sum()
