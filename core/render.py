"""The differentiable texture-space renderer (docs/capture_format.md, "The image formation model").

Pipeline: G-buffers (core.raster, computed once) -> a `PixelSet` that stacks
the covered pixels of many views -> mipmapped texture lookups that are
precomputed as (texel index, weight) pairs, because the geometry never
changes -> the shading model -> encoded pixel values.

    l_o     = l_flash + l_amb
    l_flash = L / |x - o|^2 * f_pbr(l, v, n, c, s, r) * max(n . l, 0)     (co-located: l = v)
    l_amb   = c * softplus_beta(sum_k K_k Y_k(n))
    pixel   = transfer(clamp(l_o, 0, 1))

Array conventions
- A material map is a torch tensor `[8, H, W]`: diffuse c (3, linear), specular
  s (1), tangent-space normal t (3, need not be unit), roughness r (1); row 0 is
  the top of the map (v near 1), see core/maps.py.
- Texel-space coordinates: X = u * N, Y = (1 - v) * N at map resolution N;
  texel (i, j) covers [j, j+1) x [i, i+1).
- Pixel values are `[K, 3]` code values (after the transfer function) for the
  K pixels of a PixelSet, in its order.

Patch rendering (paper Sec. 5.2, "Efficient Implementation"): a patch
(row0, col0, size) renders exactly the pixels whose (X, Y) fall inside it,
sampling the patch tensor itself through the affine map X' = X - col0,
Y' = Y - row0. It equals full-map rendering wherever the trilinear footprint
stays inside the patch (at mip level l, about 2^(l-1) texels from the border);
nearer the border the patch's own edge texels are repeated (clamp-to-edge), as
at the border of the full map. The mip level is computed from the full map's
resolution and clamped to the levels the patch can build, so interior pixels
agree exactly.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from .fileio import linear_to_srgb

MATERIAL_CHANNELS = 8  # diffuse 3, specular 1, normal 3, roughness 1

# Real SH basis up to degree 2, order k = l^2 + l + m (docs/capture_format.md).
SH_C0 = 0.282095
SH_C1 = 0.488603
SH_C2 = 1.092548
SH_C3 = 0.315392
SH_C4 = 0.546274


def sh_basis(n: torch.Tensor) -> torch.Tensor:
    """[K, 9] real spherical harmonics Y_0..Y_8 of unit world-space normals n [K, 3]."""
    x, y, z = n.unbind(-1)
    return torch.stack([
        torch.full_like(x, SH_C0),
        SH_C1 * y,
        SH_C1 * z,
        SH_C1 * x,
        SH_C2 * x * y,
        SH_C2 * y * z,
        SH_C3 * (3 * z * z - 1),
        SH_C2 * x * z,
        SH_C4 * (x * x - y * y),
    ], dim=-1)


def softplus_beta(t: torch.Tensor, beta: float) -> torch.Tensor:
    """log(1 + exp(beta t)) / beta."""
    return F.softplus(t, beta=beta, threshold=30.0)


def disney_brdf(n_dot_l, n_dot_v, n_dot_h, l_dot_h, c, s, r):
    """f_pbr: Burley diffuse + GGX specular (Smith G, Schlick F, F0 = 0.08 s, alpha = r^2).

    Cosines are [K, 1] (clamped here to avoid the 1/(n.l n.v) pole), c [K, 3], s and r [K, 1].
    Returns [K, 3] (1/sr).
    """
    eps = 1e-4
    ndl = n_dot_l.clamp(eps, 1.0)
    ndv = n_dot_v.clamp(eps, 1.0)
    ndh = n_dot_h.clamp(0.0, 1.0)
    ldh = torch.as_tensor(l_dot_h, dtype=c.dtype, device=c.device).clamp(0.0, 1.0)
    fd90 = 0.5 + 2.0 * r * ldh * ldh
    diffuse = c / math.pi * (1 + (fd90 - 1) * (1 - ndl) ** 5) * (1 + (fd90 - 1) * (1 - ndv) ** 5)
    alpha = r * r
    a2 = alpha * alpha
    d = a2 / (math.pi * (ndh * ndh * (a2 - 1) + 1) ** 2)

    def g1(ndw):
        return 2.0 / (1.0 + torch.sqrt(1.0 + a2 * (1.0 / (ndw * ndw) - 1.0)))

    f0 = 0.08 * s
    fres = f0 + (1 - f0) * (1 - ldh) ** 5
    spec = d * g1(ndl) * g1(ndv) * fres / (4 * ndl * ndv)
    return diffuse + spec


def encode(x: torch.Tensor, transfer: str | float) -> torch.Tensor:
    """transfer(clamp(x, 0, 1)): "srgb" (IEC 61966-2-1) or a display gamma g (x^(1/g))."""
    if transfer == "srgb":
        return linear_to_srgb(x)
    return x.clamp(1e-8, 1.0) ** (1.0 / float(transfer))


def decode(x: torch.Tensor, transfer: str | float) -> torch.Tensor:
    from .fileio import srgb_to_linear

    if transfer == "srgb":
        return srgb_to_linear(x)
    return x.clamp(0.0, 1.0) ** float(transfer)


# ============================================================================ lights


@dataclass
class Lights:
    """Lighting as tensors (differentiable for lighting estimation)."""

    flash: torch.Tensor  # [3]
    sh: torch.Tensor  # [9, 3]
    beta: float = 10.0
    transfer: str | float = "srgb"

    @staticmethod
    def from_lighting(lt, device="cpu", dtype=torch.float32) -> "Lights":
        """From a `core.capture.Lighting` (whose flash and sh must be set)."""
        if lt.flash_intensity is None or lt.sh is None:
            raise ValueError("lighting is incomplete: estimate flash_intensity and sh first")
        return Lights(torch.as_tensor(np.asarray(lt.flash_intensity), dtype=dtype, device=device),
                      torch.as_tensor(np.asarray(lt.sh), dtype=dtype, device=device),
                      float(lt.softplus_beta), lt.transfer)


# ============================================================================ pixels


@dataclass
class PixelSet:
    """The covered pixels of several views, stacked (K rows), as torch tensors.

    view int64 [K] which view; pix int64 [K] pixel index in that view; X, Y [K]
    texel-space coordinates at resolution 1 (i.e. u and 1 - v; multiply by N);
    rho [K] mip footprint at resolution 1 (texels per pixel = rho * N);
    normal, tangent [K, 3], sign [K], to_cam [K, 3] unit, inv_d2 [K] = 1/|x-o|^2;
    target [K, 3] or None: the frame's code values; mask [K] bool: pixels the loss uses.
    """

    view: torch.Tensor
    pix: torch.Tensor
    X: torch.Tensor
    Y: torch.Tensor
    rho: torch.Tensor
    normal: torch.Tensor
    tangent: torch.Tensor
    sign: torch.Tensor
    to_cam: torch.Tensor
    inv_d2: torch.Tensor
    target: torch.Tensor | None
    mask: torch.Tensor
    sizes: list[tuple[int, int]]  # (height, width) per view

    def __len__(self) -> int:
        return len(self.pix)

    def frame(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The MikkTSpace frame (T, B = sign N x T, N), [K, 3] each; B is computed once (geometry is fixed)."""
        b = self.__dict__.get("_bitangent")
        if b is None:
            b = self.sign[:, None] * torch.cross(self.normal, self.tangent, dim=-1)
            self.__dict__["_bitangent"] = b
        return self.tangent, b, self.normal

    @staticmethod
    def from_gbuffers(gbuffers, images: list[np.ndarray] | None = None, masks: list[np.ndarray | None] | None = None,
                      device="cpu", dtype=torch.float32) -> "PixelSet":
        """Stack G-buffers; images ([H, W, 3] code values) give targets, masks restrict the loss."""
        cols: dict[str, list] = {k: [] for k in ("view", "pix", "uv", "rho", "normal", "tangent", "sign", "view_dir",
                                                 "dist", "target", "mask")}
        for i, gb in enumerate(gbuffers):
            k = len(gb)
            cols["view"].append(np.full(k, i, dtype=np.int64))
            cols["pix"].append(gb.pix)
            cols["uv"].append(gb.uv.astype(np.float64))
            rx = np.linalg.norm(gb.duv_dx.astype(np.float64), axis=1)
            ry = np.linalg.norm(gb.duv_dy.astype(np.float64), axis=1)
            cols["rho"].append(np.maximum(rx, ry))
            cols["normal"].append(gb.normal)
            cols["tangent"].append(gb.tangent)
            cols["sign"].append(gb.sign)
            cols["view_dir"].append(gb.view)
            cols["dist"].append(gb.dist.astype(np.float64))
            m = np.ones(k, dtype=bool)
            if masks is not None and masks[i] is not None:
                m &= masks[i].reshape(-1)[gb.pix]
            cols["mask"].append(m)
            if images is not None:
                cols["target"].append(images[i].reshape(-1, 3)[gb.pix])
        cat = {k: np.concatenate(v) for k, v in cols.items() if v}
        t = lambda a, dt=dtype: torch.as_tensor(np.ascontiguousarray(a), dtype=dt, device=device)
        uv = cat["uv"]
        return PixelSet(
            view=t(cat["view"], torch.int64), pix=t(cat["pix"], torch.int64),
            X=t(uv[:, 0], torch.float64), Y=t(1.0 - uv[:, 1], torch.float64), rho=t(cat["rho"], torch.float64),
            normal=t(cat["normal"]), tangent=t(cat["tangent"]), sign=t(cat["sign"]), to_cam=t(cat["view_dir"]),
            inv_d2=t(1.0 / cat["dist"] ** 2),
            target=t(cat["target"]) if "target" in cat else None, mask=t(cat["mask"], torch.bool),
            sizes=[(gb.height, gb.width) for gb in gbuffers],
        )

    def subset(self, idx: torch.Tensor) -> "PixelSet":
        pick = lambda a: None if a is None else a[idx]
        return PixelSet(view=self.view[idx], pix=self.pix[idx], X=self.X[idx], Y=self.Y[idx], rho=self.rho[idx],
                        normal=self.normal[idx], tangent=self.tangent[idx], sign=self.sign[idx],
                        to_cam=self.to_cam[idx], inv_d2=self.inv_d2[idx], target=pick(self.target),
                        mask=self.mask[idx], sizes=self.sizes)

    def to_images(self, values: torch.Tensor, background: float = 0.0) -> list[np.ndarray]:
        """Scatter [K, C] values back to per-view images [H, W, C] (numpy)."""
        v = values.detach().float().cpu().numpy()
        view = self.view.cpu().numpy()
        pix = self.pix.cpu().numpy()
        out = []
        for i, (h, w) in enumerate(self.sizes):
            img = np.full((h * w, v.shape[1]), background, dtype=np.float32)
            sel = view == i
            img[pix[sel]] = v[sel]
            out.append(img.reshape(h, w, -1))
        return out


# ============================================================================ shading


def observed_texels(px: PixelSet, resolution: int) -> np.ndarray:
    """bool [N, N]: texels that some masked pixel of `px` samples (at its footprint centre). The one definition,
    used by the reconstruction's report and by `dora evaluate`'s map metrics, so the two cannot disagree."""
    m = px.mask
    X = (px.X[m] * resolution).long().clamp(0, resolution - 1)
    Y = (px.Y[m] * resolution).long().clamp(0, resolution - 1)
    out = torch.zeros(resolution * resolution, dtype=torch.bool)
    out[(Y * resolution + X).cpu()] = True
    return out.reshape(resolution, resolution).numpy()


def shade(material: torch.Tensor, px: PixelSet, lights: Lights, flash_only: bool = False) -> torch.Tensor:
    """Encoded pixel values [K, 3] for per-pixel material [K, 8] (c3, s1, t3, r1).

    The co-located flash makes l = v = h, so n.l = n.v = n.h and l.h = 1:
    F_D90 = 0.5 + 2 r, both Burley factors are equal, and Schlick's F = F0.
    `disney_brdf` is the general form; a test checks that both agree.
    """
    # split, not four slices: one cat in backward instead of a zero-filled [K, 8] gradient per slice
    c, s, t, r = material.split([3, 1, 3, 1], dim=1)
    T, B, N = px.frame()
    t0, t1, t2 = t.split(1, dim=1)
    n = t0 * T + t1 * B + t2 * N
    n = n * torch.rsqrt((n * n).sum(-1, keepdim=True).clamp_min(1e-24))
    n_dot_v = (n * px.to_cam).sum(-1, keepdim=True)
    ndv = n_dot_v.clamp(1e-4, 1.0)
    om = 1 - ndv
    om2 = om * om
    fd = 1 + (2 * r - 0.5) * (om2 * om2 * om)  # products, not pow: cheaper forward and backward
    diffuse = fd * fd * (1 / math.pi)  # times c
    r2 = r * r
    a2 = r2 * r2
    ndv2 = ndv * ndv
    q = ndv2 * (a2 - 1) + 1
    d = a2 / (math.pi * (q * q))
    g1 = 2.0 / (1.0 + torch.sqrt(1.0 + a2 * (1.0 / ndv2 - 1.0)))
    spec = d * g1 * g1 * (0.08 * s) / (4 * ndv2)
    k = lights.flash * (px.inv_d2[:, None] * n_dot_v.clamp_min(0.0))  # [K, 3]
    radiance = k * (c * diffuse + spec)
    if not flash_only:
        radiance = radiance + c * softplus_beta(sh_basis(n) @ lights.sh, lights.beta)
    return encode(radiance, lights.transfer)


# ============================================================================ fused shading
#
# The same model as `shade`, written out by hand with its own backward: eager autograd makes some 40 passes
# over the pixels forward and as many backward, each a round trip through memory. Here the pixels go through
# in blocks small enough to stay in cache (CPU), channel-major ([C, block], every row contiguous), the blocks
# spread over a few threads that each run torch single-threaded, and the backward recomputes the few forward
# terms it needs instead of saving them. `shade_sse` also fuses the loss: the guidance needs only
# L = sum (render - target)^2 and dL/dmaterial, so it computes both in one pass and backward only scales the
# saved gradient. On a GPU the whole pixel set is one block (plain torch ops, nothing CPU-only).
# On CPU, the gradient with the lights fixed (the sampler's and the refinement's loops) goes to a compiled,
# vectorised kernel instead (core/render_numba.py, numba): 3x faster than this torch block at 1K.
# `shade` stays the reference (tests/test_render_fused.py).

SHADE_BLOCK_CPU = 8192  # pixels per block on CPU: [3, block] stays under torch's intra-op grain, and in L2
# (the compiled kernel has its own, render_numba.BLOCK)
SHADE_THREADS: int | None = None  # threads over the blocks (None: torch.get_num_threads())
# The renderers' default: True, shade_fused / shade_sse (hand-written backward); False: the eager reference `shade`.
# Seeded repeats at 1K on the demo match eager quality (maps within 0.1 dB, held-out +0.3 dB); whole runs paired
# with eager in turn (1K, 10 steps + 6 refinement iterations) take 0.91x the CPU time, 0.96x the wall time and
# 0.93x the peak memory; docs/reconstruction.md, "The fused renderer".
FUSED = True
# The fused path's CPU kernel: "auto" the compiled one (core.render_numba) when numba is installed, else the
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
    """The compiled shading module (core.render_numba), or None where SHADE_KERNEL is "torch" or numba is not
    installed (then the torch block runs; the same model to rounding)."""
    if SHADE_KERNEL == "torch":
        return None
    if "numba" not in _KERNEL:
        try:
            from . import render_numba
        except ImportError:
            if SHADE_KERNEL == "numba":
                raise
            render_numba = None
        _KERNEL["numba"] = render_numba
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
    """(L, dL/dmaterial [K, 8]) from the compiled kernel (core.render_numba), geo the channel-major [13, K] of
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


# ============================================================================ textures


def mip_levels_possible(h: int, w: int) -> int:
    """Number of times [h, w] halves exactly (the coarsest mip level index)."""
    n = 0
    while h % 2 == 0 and w % 2 == 0 and h > 1 and w > 1:
        h //= 2
        w //= 2
        n += 1
    return n


def mip_table(tex: torch.Tensor, max_level: int) -> torch.Tensor:
    """[T, C] channels-last concatenation of mip levels 0..max_level of tex [C, H, W] (2x2 box filter)."""
    return _MipTableFn.apply(tex, max_level)


class _MipTableFn(torch.autograd.Function):
    """The pyramid built in place in its channels-last table (each level the mean of the 2x2 texels below it),
    and its backward by hand, coarse to fine (each level's gradient plus a quarter of the next coarser one's,
    repeated 2x2): about two passes over level 0 each way, where avg_pool2d per level, the permutes, cat and
    their autograd backward (zero-filled per level) made about a dozen."""

    @staticmethod
    def forward(ctx, tex, max_level):
        c, h, w = tex.shape
        sizes = [(h >> lv, w >> lv) for lv in range(max_level + 1)]
        out = tex.new_empty(sum(a * b for a, b in sizes), c)
        off, prev = 0, None
        for hl, wl in sizes:
            dst = out[off:off + hl * wl].view(hl, wl, c)
            if prev is None:
                dst.copy_(tex.permute(1, 2, 0))
            else:
                q = prev.view(hl, 2, wl, 2, c)
                torch.add(q[:, 0, :, 0], q[:, 1, :, 0], out=dst)
                dst.add_(q[:, 0, :, 1]).add_(q[:, 1, :, 1]).mul_(0.25)
            prev, off = dst, off + hl * wl
        ctx.sizes = sizes
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        grad = grad.contiguous()
        c = grad.shape[1]
        offs = [0]
        for hl, wl in ctx.sizes:
            offs.append(offs[-1] + hl * wl)
        acc = None
        for lv in range(len(ctx.sizes) - 1, -1, -1):
            hl, wl = ctx.sizes[lv]
            g = grad[offs[lv]:offs[lv + 1]].view(hl, wl, c)
            if acc is None:
                acc = g
                continue
            g = g.clone()
            g.view(hl // 2, 2, wl // 2, 2, c).add_(acc[:, None, :, None, :], alpha=0.25)
            acc = g
        return acc.permute(2, 0, 1), None


class MipSampler:
    """Precomputed trilinear lookups: each pixel reads 8 texels (2 levels x 2x2) with fixed weights.

    X, Y: float64 [K] texel coordinates at level 0 of a texture of size (h, w);
    lod:  float64 [K] mip level (log2 of the footprint in level-0 texels).
    Border texels repeat (clamp to edge). `sample(table)` is one embedding_bag:
    fast forward and backward on CPU and CUDA, with gradients to the table.
    """

    def __init__(self, X: torch.Tensor, Y: torch.Tensor, lod: torch.Tensor, h: int, w: int, max_level: int):
        self.h, self.w, self.max_level = h, w, max_level
        lod = lod.clamp(0.0, float(max_level))
        l0 = torch.floor(lod).long().clamp(max=max_level)
        frac = lod - l0
        l1 = (l0 + 1).clamp(max=max_level)
        offsets = [0]
        for lv in range(max_level):
            offsets.append(offsets[-1] + (h >> lv) * (w >> lv))
        offsets = torch.as_tensor(offsets, dtype=torch.int64, device=X.device)
        idx, wts = [], []
        for lv, lw in ((l0, 1.0 - frac), (l1, frac)):
            scale = torch.pow(2.0, lv.double())
            hl = (h >> lv)
            wl = (w >> lv)
            x = X / scale - 0.5
            y = Y / scale - 0.5
            x0 = torch.floor(x)
            y0 = torch.floor(y)
            fx = x - x0
            fy = y - y0
            x0 = x0.long()
            y0 = y0.long()
            for dy, wy in ((0, 1 - fy), (1, fy)):
                for dx, wx in ((0, 1 - fx), (1, fx)):
                    xi = torch.minimum(torch.clamp(x0 + dx, min=0), wl - 1)
                    yi = torch.minimum(torch.clamp(y0 + dy, min=0), hl - 1)
                    idx.append(offsets[lv] + yi * wl + xi)
                    wts.append(lw * wy * wx)
        index = torch.stack(idx, 1)
        self.n_texels = int(offsets[-1] + (h >> max_level) * (w >> max_level))
        small = self.n_texels < 2**31 - 1
        self.index = index.to(torch.int32 if small else torch.int64).contiguous()
        self.weight = torch.stack(wts, 1)
        self._wt: torch.Tensor | None = None

    def to(self, dtype) -> "MipSampler":
        self.weight = self.weight.to(dtype)
        self._wt = None
        return self

    def transpose_csr(self, dtype) -> torch.Tensor:
        """W^T as a CSR matrix [T, K] (texel x pixel), built once: the backward pass is one sparse matmul."""
        if self._wt is None or self._wt.dtype != dtype:
            k = self.index.shape[0]
            flat = self.index.reshape(-1).long()
            order = torch.argsort(flat, stable=True)
            cols = torch.arange(k, device=flat.device).repeat_interleave(self.index.shape[1])[order]
            counts = torch.bincount(flat, minlength=self.n_texels)
            crow = torch.zeros(self.n_texels + 1, dtype=torch.int64, device=flat.device)
            crow[1:] = torch.cumsum(counts, 0)
            itype = self.index.dtype
            with warnings.catch_warnings():  # "sparse CSR support is in beta": we use only CSR @ dense
                warnings.simplefilter("ignore", UserWarning)
                self._wt = torch.sparse_csr_tensor(crow.to(itype), cols.to(itype),
                                                   self.weight.reshape(-1)[order].to(dtype),
                                                   size=(self.n_texels, k), check_invariants=False)
        return self._wt

    def sample(self, table: torch.Tensor) -> torch.Tensor:
        """[K, C] filtered values from a mip table [T, C] (see mip_table)."""
        return _SampleFn.apply(table, self)


class _SampleFn(torch.autograd.Function):
    """Forward: embedding_bag (a weighted gather). Backward: W^T @ grad as a CSR matmul, which is
    ~20x faster on CPU than embedding_bag's own sort-based backward."""

    @staticmethod
    def forward(ctx, table, sampler):
        ctx.sampler = sampler
        w = sampler.weight if sampler.weight.dtype == table.dtype else sampler.weight.to(table.dtype)
        return F.embedding_bag(sampler.index, table, per_sample_weights=w, mode="sum")

    @staticmethod
    def backward(ctx, grad):
        if not ctx.needs_input_grad[0]:
            return None, None
        wt = ctx.sampler.transpose_csr(grad.dtype)
        return wt @ grad.contiguous(), None


def lod_of(px: PixelSet, resolution: int) -> torch.Tensor:
    return torch.log2((px.rho * resolution).clamp_min(1e-12))


class MapRenderer:
    """Render a full N x N material map into every pixel of a PixelSet. fused: shade_fused / shade_sse
    (None: the module's FUSED), else the eager reference `shade`."""

    def __init__(self, px: PixelSet, resolution: int, max_level: int | None = None, dtype=torch.float32,
                 fused: bool | None = None):
        self.px = px
        self.fused = FUSED if fused is None else fused
        self.resolution = resolution
        self.max_level = mip_levels_possible(resolution, resolution) if max_level is None else max_level
        n = resolution
        self.sampler = MipSampler(px.X * n, px.Y * n, lod_of(px, n), n, n, self.max_level).to(dtype)

    def material(self, maps: torch.Tensor) -> torch.Tensor:
        """[K, 8] per-pixel material from maps [8, N, N]."""
        return self.sampler.sample(mip_table(maps, self.max_level))

    def render(self, maps: torch.Tensor, lights: Lights, flash_only: bool = False) -> torch.Tensor:
        """[K, 3] encoded pixel values."""
        return (shade_fused if self.fused else shade)(self.material(maps), self.px, lights, flash_only)

    def sse(self, maps: torch.Tensor, lights: Lights, flash_only: bool = False) -> torch.Tensor:
        """sum over the pixels of (render - px.target)^2, a scalar (fused: value and gradient in one pass)."""
        return squared_error(self.material(maps), self.px, lights, self.px.target, flash_only, self.fused)


@dataclass
class Patch:
    row0: int
    col0: int
    size: int  # square patch of size x size texels


class PatchRenderer:
    """Render patches of an N x N map directly into the pixels that see them (no padding to the full map).

    Per-patch pixel lists and lookups are built once. `render(k, patch_maps)`
    returns the encoded values of `pixels(k)` (indices into the PixelSet).
    """

    def __init__(self, px: PixelSet, resolution: int, patches: list[Patch], max_level: int | None = None,
                 dtype=torch.float32, only_masked: bool = False, interior_only: bool = False,
                 fused: bool | None = None):
        self.px = px
        self.fused = FUSED if fused is None else fused
        self.resolution = resolution
        self.patches = patches
        n = resolution
        X = px.X * n
        Y = px.Y * n
        lod = lod_of(px, n)
        self.index: list[torch.Tensor] = []
        self.samplers: list[MipSampler] = []
        self.levels: list[int] = []
        # Per patch only the pixels inside its window (their indices and margins): memory grows with the
        # pixels, not with pixels x patches (a dense [patches, pixels] table was 12 GB at 4K).
        cand, margins = [], []
        best_m = torch.full_like(X, -float("inf"), dtype=torch.float32)  # the deepest margin of a pixel so far
        best_k = torch.full(X.shape, -1, dtype=torch.long, device=X.device)
        for k, p in enumerate(patches):
            sel = (X >= p.col0) & (X < p.col0 + p.size) & (Y >= p.row0) & (Y < p.row0 + p.size)
            if only_masked:
                sel &= px.mask
            idx = torch.nonzero(sel).reshape(-1)
            # levels are aligned with the full map's only while the patch origin is a multiple of 2^l
            lv = min(mip_levels_possible(p.size, p.size), _alignment_levels(p.row0, p.col0))
            if max_level is not None:
                lv = min(lv, max_level)
            self.levels.append(lv)
            cand.append(idx)
            if interior_only:
                # distance to the nearest patch edge that is not a map edge (there the full map clamps too)
                x, y = X[idx], Y[idx]
                inf = torch.full_like(x, float("inf"))
                d = torch.stack([inf if p.col0 == 0 else x - p.col0, inf if p.row0 == 0 else y - p.row0,
                                 inf if p.col0 + p.size >= n else p.col0 + p.size - x,
                                 inf if p.row0 + p.size >= n else p.row0 + p.size - y]).amin(0)
                m = (d - footprint_reach(lod[idx], lv)).float()
                margins.append(m)
                deeper = m > best_m[idx]  # strict: ties stay with the first patch (as argmax does)
                best_m[idx[deeper]] = m[deeper]
                best_k[idx[deeper]] = k
        # Keep pixels whose texture footprint lies inside the patch: their render (and gradient) is exactly
        # the full map's. With overlapping patches the others are inside a neighbour; the rare pixel whose
        # footprint fits no patch (grazing views) goes to the patch where it is deepest inside.
        orphan = (best_m < 0) & (best_k >= 0)
        self.exact: list[torch.Tensor] = []  # per patch, over pixels(k): the render equals the full map's
        for k, p in enumerate(patches):
            idx = cand[k]
            if interior_only:
                keep = (margins[k] >= 0) | (orphan[idx] & (best_k[idx] == k))
                idx, exact = idx[keep], margins[k][keep] >= 0
            else:
                exact = torch.ones(len(idx), dtype=torch.bool)
            self.exact.append(exact)
            self.index.append(idx)
            self.samplers.append(MipSampler(X[idx] - p.col0, Y[idx] - p.row0, lod[idx], p.size, p.size,
                                            self.levels[k]).to(dtype))
        self._subsets: dict[int, PixelSet] = {}

    def pixels(self, k: int) -> torch.Tensor:
        return self.index[k]

    def render(self, k: int, patch_maps: torch.Tensor, lights: Lights, flash_only: bool = False) -> torch.Tensor:
        """[K_k, 3] encoded values for patch k's pixels from its material [8, size, size]."""
        mat = self.samplers[k].sample(mip_table(patch_maps, self.levels[k]))
        return (shade_fused if self.fused else shade)(mat, self._subset(k), lights, flash_only)

    def sse(self, k: int, patch_maps: torch.Tensor, lights: Lights, flash_only: bool = False) -> torch.Tensor:
        """sum over patch k's pixels of (render - target)^2, a scalar."""
        sub = self._subset(k)
        mat = self.samplers[k].sample(mip_table(patch_maps, self.levels[k]))
        return squared_error(mat, sub, lights, sub.target, flash_only, self.fused)

    def _subset(self, k: int) -> PixelSet:
        """Patch k's pixels, gathered once (with their bitangents) rather than at every render: the geometry
        is fixed, and re-gathering cost 0.35 s per DPS step at 1K."""
        sub = self._subsets.get(k)
        if sub is None:
            sub = self._subsets[k] = self.px.subset(self.index[k])
        return sub


def footprint_reach(lod: torch.Tensor, max_level: int) -> torch.Tensor:
    """Texels (at level 0) from a lookup's centre to the far edge of the texels it reads: at level l the 2x2
    taps span 2 texels of size 2^l around a centre at least half a texel inside, so 1.5 * 2^l; the coarser
    trilinear level l1 = floor(lod) + 1 decides."""
    l1 = (torch.floor(lod.clamp(0, max_level)) + 1).clamp(max=max_level)
    return 1.5 * torch.pow(2.0, l1.double())


def _alignment_levels(row0: int, col0: int) -> int:
    g = math.gcd(abs(row0), abs(col0))
    if g == 0:
        return 30
    return (g & -g).bit_length() - 1
