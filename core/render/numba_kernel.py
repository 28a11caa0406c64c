"""The fused shading as one compiled, vectorised loop (numba): the CPU kernel behind `render.shade_fused` and
`render.shade_sse` when numba is installed.

The model and its backward are `render.fused._shade_block`'s, term for term, written per pixel: the torch block
makes some 180 passes over its [C, 8192] rows, each an op dispatched from Python under the GIL; this is one
loop that LLVM vectorises (8 pixels per AVX-512 instruction), in float64 whatever the input's dtype. exp and
log are written out below (a libm call would keep the loop scalar: 7x slower per call, measured) and are
accurate to a few ulp of float64, so float64 gradients still match autograd's. numba is a wheel from the
package index (LLVM inside, no compiler on the user's machine) and optional: without it `render` uses the
torch block. `render` runs blocks of pixels over its thread pool; the kernel releases the GIL, and every block
writes its own rows and its own row of partial sums, so the result does not depend on the thread count.
Compiled once per dtype, cached on disk by numba (beside this file, or in the user's cache when read-only).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba.core import types
from numba.extending import intrinsic

BLOCK = 8192  # pixels per block (render.fused.SHADE_BLOCK_CPU): the row stride of every array, known to LLVM
INV_PI = 1.0 / math.pi
SPEC_K = 0.08 / math.pi

_JIT = dict(nogil=True, cache=True, error_model="numpy", boundscheck=False, fastmath={"contract", "reassoc"})
# the helpers, inlined into the kernels: with the kernels' error model (python's adds a zero test to every
# division, which keeps the loop scalar)
_INLINE = dict(inline="always", error_model="numpy", boundscheck=False, fastmath={"contract", "reassoc"})


# ---------------------------------------------------------------------------- exp and log, vectorisable

@intrinsic
def _bits(typingctx, x):
    """The int64 bit pattern of a float64."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], context.get_value_type(types.int64))
    return types.int64(types.float64), codegen


@intrinsic
def _from_bits(typingctx, b):
    """The float64 with bit pattern b."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], context.get_value_type(types.float64))
    return types.float64(types.int64), codegen


_LOG2E = 1.4426950408889634
_LN2_HI = 6.93147180369123816490e-01  # ln 2 split (Cody-Waite): k * _LN2_HI is exact for |k| < 2^11
_LN2_LO = 1.90821492927058770002e-10
_LN2 = 0.6931471805599453
_SQRT2 = 1.4142135623730951


# Horner coefficients, highest power first: exp's Taylor series 1/k!, k = 13..0, and atanh(s)/s in s^2,
# 1/(2k+1), k = 9..0
_EXP_TAYLOR = tuple(1.0 / math.factorial(k) for k in range(13, -1, -1))
_ATANH_SERIES = tuple(1.0 / (2 * k + 1) for k in range(9, -1, -1))


@numba.njit(**_INLINE)
def _horner(coeffs, x):
    p = coeffs[0]
    for k in range(1, len(coeffs)):
        p = p * x + coeffs[k]
    return p


@numba.njit(**_INLINE)
def vexp(x):
    """exp(x) to ~1 ulp: 2^k exp(r), |r| <= ln2 / 2, exp(r) by its Taylor series to r^13 (remainder < 2e-16).
    Clamped to [-708, 709] (the float64 range; nothing here comes near it)."""
    x = min(max(x, -708.0), 709.0)
    k = np.floor(x * _LOG2E + 0.5)
    r = (x - k * _LN2_HI) - k * _LN2_LO
    return _horner(_EXP_TAYLOR, r) * _from_bits((np.int64(k) + 1023) << 52)


@numba.njit(**_INLINE)
def vlog(x):
    """log(x) for positive normal x, to ~1 ulp: x = 2^e m, m in [sqrt(1/2), sqrt(2)), log m = 2 atanh(s),
    s = (m - 1) / (m + 1), |s| < 0.172, by its series to s^19 (remainder < 1e-16)."""
    b = _bits(x)
    m = _from_bits((b & 0xFFFFFFFFFFFFF) | (1023 << 52))
    big = m > _SQRT2
    m = m * 0.5 if big else m
    e = np.float64((b >> 52) - 1023) + (1.0 if big else 0.0)
    s = (m - 1.0) / (m + 1.0)
    return e * _LN2 + 2.0 * s * _horner(_ATANH_SERIES, s * s)


@numba.njit(**_INLINE)
def vlog1p(x):
    """log(1 + x) for x >= 0 without losing small x: log(u) x / (u - 1), u = 1 + x rounded (Goldberg)."""
    u = 1.0 + x
    d = u - 1.0
    return x if d == 0.0 else vlog(u) * (x / d)


# ---------------------------------------------------------------------------- the shading, per pixel

@numba.njit(**_INLINE)
def _sh_z(q, lin, k0, j, nx, ny, nz):
    """Colour j's SH irradiance form n^T Q n + l . n + k0 (render.fused._BlockLights)."""
    return (k0[j] + lin[3 * j + 0] * nx + lin[3 * j + 1] * ny + lin[3 * j + 2] * nz
            + nx * (q[9 * j + 0] * nx + q[9 * j + 1] * ny + q[9 * j + 2] * nz)
            + ny * (q[9 * j + 3] * nx + q[9 * j + 4] * ny + q[9 * j + 5] * nz)
            + nz * (q[9 * j + 6] * nx + q[9 * j + 7] * ny + q[9 * j + 8] * nz))


@numba.njit(**_INLINE)
def _sh_dz(q, lin, j, a, nx, ny, nz):
    """d/dn_a of colour j's form: (2 Q n + l)_a."""
    return lin[3 * j + a] + 2.0 * (q[9 * j + 3 * a] * nx + q[9 * j + 3 * a + 1] * ny + q[9 * j + 3 * a + 2] * nz)


@numba.njit(**_INLINE)
def _softplus(z, beta):
    """(softplus_beta(z) = (max(bz, 0) + log1p(exp(-|bz|))) / beta, its derivative sigmoid(bz)), bz = beta z."""
    bz = beta * z
    ex = vexp(-abs(bz))
    sig = 1.0 / (1.0 + ex) if bz >= 0.0 else ex / (1.0 + ex)
    return (vlog1p(ex) + max(bz, 0.0)) / beta, sig


@numba.njit(**_INLINE)
def _encode(rad, tf):
    """(encoded value, its derivative in rad, 0 where encode's clamp holds) of one colour. tf (`transfer`):
    both transfers as one branch-free formula, val = lin x below thr_low, else scale x_c^power - offset."""
    lo, thr_c, thr_low, lin, scale, offset, power = tf
    x = min(max(rad, lo), 1.0)
    xc = max(x, thr_c)
    hi = vexp(vlog(xc) * power)
    low = x <= thr_low
    val = lin * x if low else scale * hi - offset
    d = lin if low else scale * power * hi / xc
    return val, (d if x == rad else 0.0)


def transfer(srgb: bool, lo: float, power: float) -> tuple:
    """`_encode`'s constants: sRGB (IEC 61966-2-1) or x^power clamped below at lo (a display gamma)."""
    if srgb:
        return (lo, 0.0031308, 0.0031308, 12.92, 1.055, 0.055, power)
    return (lo, lo, -1.0, 0.0, 1.0, 0.0, power)


@numba.njit(**_JIT)
def shade_block(m, geo, tgt, n, flash, q, lin, k0, beta, amb, tf, ut, out):
    """One block of BLOCK pixels, its first n used: dL/dm into out, and L returned. ut 1.0: L = sum (values -
    tgt)^2; ut 0.0: dL/dvalues = tgt given (L = 0). (The values alone and the lights' gradients, needed
    outside the sampler's and the refinement's loops, are the torch block's.)

    Each array is one block, channel-major and flat: m [8 BLOCK] (c 3, s, t 3, r), geo [13 BLOCK] (T, B, N,
    to_cam, inv_d2), tgt [3 BLOCK], out [8 BLOCK]; channel c of pixel i at c BLOCK + i. The lights as tuples:
    flash 3, q 27 (per colour the SH quadratic form, entry 9 j + 3 a + b), lin 9 (3 j + a), k0 3; amb 1.0, or
    0.0 for the flash alone; tf = transfer(...).

    Written so that LLVM vectorises the loop (8 pixels per AVX-512 instruction), each point measured: the
    channel stride a compile-time constant (LLVM then needs one overlap test per array, not one per row; with
    a runtime stride it gave up, "too many memory checks"), flags as numbers rather than branches, one flat
    loop body (a helper function for the forward, inlined by numba, kept it scalar) and an unsigned index (no
    negative-index wraparound test)."""
    loss = 0.0
    for i in range(np.uint64(n)):
        c0, c1, c2, s, t0, t1, t2, r = (np.float64(m[i]), np.float64(m[1 * BLOCK + i]), np.float64(m[2 * BLOCK + i]), np.float64(m[3 * BLOCK + i]),
                                            np.float64(m[4 * BLOCK + i]), np.float64(m[5 * BLOCK + i]), np.float64(m[6 * BLOCK + i]), np.float64(m[7 * BLOCK + i]))
        rx = geo[i] * t0 + geo[3 * BLOCK + i] * t1 + geo[6 * BLOCK + i] * t2
        ry = geo[1 * BLOCK + i] * t0 + geo[4 * BLOCK + i] * t1 + geo[7 * BLOCK + i] * t2
        rz = geo[2 * BLOCK + i] * t0 + geo[5 * BLOCK + i] * t1 + geo[8 * BLOCK + i] * t2
        len2 = rx * rx + ry * ry + rz * rz
        inv = 1.0 / np.sqrt(max(len2, 1e-24))
        nx, ny, nz = rx * inv, ry * inv, rz * inv
        ndv_raw = nx * geo[9 * BLOCK + i] + ny * geo[10 * BLOCK + i] + nz * geo[11 * BLOCK + i]
        ndv = min(max(ndv_raw, 1e-4), 1.0)
        # Burley diffuse with l = v: fd = 1 + (F_D90 - 1)(1 - n.v)^5, diffuse = c fd^2 / pi
        om = 1.0 - ndv
        om4 = om * om
        om4 = om4 * om4
        om5 = om4 * om
        rr = 2.0 * r - 0.5
        fd = 1.0 + rr * om5
        dif = fd * fd * INV_PI
        # GGX D * Smith G1^2 * F0 / (4 n.v^2) = s A, A = 0.08 / pi * a2 / (q (n.v + u))^2, u = sqrt(n.v^2 (1 - a2)
        # + a2), q = 1 - n.v^2 (1 - a2) written without cancellation near n.v = 1 (render.fused._shade_block)
        r2 = r * r
        a2 = r2 * r2
        ndv2 = ndv * ndv
        oma = 1.0 - a2
        qq = om * (ndv + 1.0) + ndv2 * a2
        u = np.sqrt(max(ndv2 * oma + a2, 0.0))  # >= 0 already; the max lets LLVM drop libm's errno call
        w = ndv + u
        p = qq * w
        b0 = SPEC_K / (p * p)
        A = a2 * b0
        wgt = max(ndv_raw, 0.0) * geo[12 * BLOCK + i]  # the flash's irradiance per unit intensity
        h0, h1, h2 = c0 * dif + s * A, c1 * dif + s * A, c2 * dif + s * A
        rad0, rad1, rad2 = flash[0] * wgt * h0, flash[1] * wgt * h1, flash[2] * wgt * h2
        # the ambient's softplus, times amb (0: the flash alone; the loop stays branch-free to vectorise)
        sp0, sg0 = _softplus(_sh_z(q, lin, k0, 0, nx, ny, nz), beta)
        sp1, sg1 = _softplus(_sh_z(q, lin, k0, 1, nx, ny, nz), beta)
        sp2, sg2 = _softplus(_sh_z(q, lin, k0, 2, nx, ny, nz), beta)
        sp0, sp1, sp2, sg0, sg1, sg2 = amb * sp0, amb * sp1, amb * sp2, amb * sg0, amb * sg1, amb * sg2
        rad0 += c0 * sp0
        rad1 += c1 * sp1
        rad2 += c2 * sp2
        val0, d0 = _encode(rad0, tf)
        val1, d1 = _encode(rad1, tf)
        val2, d2 = _encode(rad2, tf)
        y0, y1, y2 = np.float64(tgt[i]), np.float64(tgt[1 * BLOCK + i]), np.float64(tgt[2 * BLOCK + i])
        e0, e1, e2 = ut * (val0 - y0), ut * (val1 - y1), ut * (val2 - y2)
        loss += e0 * e0 + e1 * e1 + e2 * e2
        nt = 1.0 - ut
        go0, go1, go2 = 2.0 * e0 + nt * y0, 2.0 * e1 + nt * y1, 2.0 * e2 + nt * y2
        g0, g1, g2 = d0 * go0, d1 * go1, d2 * go2  # dL/drad
        gf0, gf1, gf2 = g0 * flash[0], g1 * flash[1], g2 * flash[2]
        kw = wgt * dif
        out[i] = g0 * (flash[0] * kw + sp0)
        out[1 * BLOCK + i] = g1 * (flash[1] * kw + sp1)
        out[2 * BLOCK + i] = g2 * (flash[2] * kw + sp2)
        g_dif = (gf0 * c0 + gf1 * c1 + gf2 * c2) * wgt
        g_sa = (gf0 + gf1 + gf2) * wgt
        out[3 * BLOCK + i] = g_sa * A
        g_a = g_sa * s
        g_ndv_raw = 0.0 if ndv_raw < 0.0 else (gf0 * h0 + gf1 * h1 + gf2 * h2) * geo[12 * BLOCK + i]
        fd2 = fd * (2.0 * INV_PI)
        d_dif_r = 2.0 * fd2 * om5
        d_dif_ndv = -5.0 * fd2 * rr * om4
        # dA/da2 = A / a2 - A (2 ndv2 / q + (1 - ndv2) / (u w)),  dA/dndv = A (4 ndv oma / q - 2 (1 + ndv oma / u) / w)
        iq = 1.0 / qq
        dA_a2 = b0 - (2.0 * ndv2 * iq + (1.0 - ndv2) / (u * w)) * A
        nom = ndv * oma
        dA_ndv = (4.0 * nom * iq - 2.0 * (nom / u + 1.0) / w) * A
        g_ndv = g_dif * d_dif_ndv + g_a * dA_ndv
        g_ndv_raw += g_ndv if ndv == ndv_raw else 0.0  # the n.v clamp
        out[7 * BLOCK + i] = g_dif * d_dif_r + g_a * dA_a2 * 4.0 * r2 * r
        gx, gy, gz = geo[9 * BLOCK + i] * g_ndv_raw, geo[10 * BLOCK + i] * g_ndv_raw, geo[11 * BLOCK + i] * g_ndv_raw
        gz0, gz1, gz2 = g0 * c0 * sg0, g1 * c1 * sg1, g2 * c2 * sg2  # dL/dz, z = Y(n) . sh per colour (sg has amb)
        gx += (gz0 * _sh_dz(q, lin, 0, 0, nx, ny, nz) + gz1 * _sh_dz(q, lin, 1, 0, nx, ny, nz)
               + gz2 * _sh_dz(q, lin, 2, 0, nx, ny, nz))
        gy += (gz0 * _sh_dz(q, lin, 0, 1, nx, ny, nz) + gz1 * _sh_dz(q, lin, 1, 1, nx, ny, nz)
               + gz2 * _sh_dz(q, lin, 2, 1, nx, ny, nz))
        gz += (gz0 * _sh_dz(q, lin, 0, 2, nx, ny, nz) + gz1 * _sh_dz(q, lin, 1, 2, nx, ny, nz)
               + gz2 * _sh_dz(q, lin, 2, 2, nx, ny, nz))
        # n = n_raw / |n_raw|: the radial part projected out (not where the clamp of |n_raw|^2 holds)
        nd = 0.0 if len2 < 1e-24 else nx * gx + ny * gy + nz * gz
        gx, gy, gz = (gx - nx * nd) * inv, (gy - ny * nd) * inv, (gz - nz * nd) * inv
        out[4 * BLOCK + i] = geo[i] * gx + geo[1 * BLOCK + i] * gy + geo[2 * BLOCK + i] * gz  # t enters as t0 T + t1 B + t2 N
        out[5 * BLOCK + i] = geo[3 * BLOCK + i] * gx + geo[4 * BLOCK + i] * gy + geo[5 * BLOCK + i] * gz
        out[6 * BLOCK + i] = geo[6 * BLOCK + i] * gx + geo[7 * BLOCK + i] * gy + geo[8 * BLOCK + i] * gz
    return loss


@numba.njit(**_JIT)
def shade_rows(m, tgt, geo, i0, n, flash, q, lin, k0, beta, amb, tf, ut, gm):
    """`shade_block` on pixels i0 .. i0 + n (n <= BLOCK) of the arrays as autograd and the renderer have them:
    m [K, 8], tgt [K, 3], gm [K, 8] (written: dL/dm) row-major, geo [13, K] channel-major
    (render.fused.shading_geometry). The block's rows are copied into channel-major buffers of stride BLOCK and back
    (a pass in cache), so that the caller makes no copies and keeps no second layout of the geometry."""
    mt = np.empty(8 * BLOCK, dtype=m.dtype)
    tt = np.empty(3 * BLOCK, dtype=m.dtype)
    gt = np.empty(13 * BLOCK, dtype=m.dtype)
    ot = np.empty(8 * BLOCK, dtype=m.dtype)
    for i in range(n):
        for c in range(8):
            mt[c * BLOCK + i] = m[i0 + i, c]
        for c in range(3):
            tt[c * BLOCK + i] = tgt[i0 + i, c]
    for c in range(13):
        for i in range(n):
            gt[c * BLOCK + i] = geo[c, i0 + i]
    loss = shade_block(mt, gt, tt, n, flash, q, lin, k0, beta, amb, tf, ut, ot)
    for i in range(n):
        for c in range(8):
            gm[i0 + i, c] = ot[c * BLOCK + i]
    return loss
