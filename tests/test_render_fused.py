"""The fused shading (render.shade_fused, render.shade_sse) against the eager reference render.shade."""

import numpy as np
import pytest
import torch

from dora_face.core import posterior as P
from dora_face.core import consistency as C
from dora_face.core import render as RD
from dora_face.core.render import fused as RDF  # the fused path's settings live there


def random_pixels(k: int, dtype=torch.float64, seed: int = 0, facing: float = 0.5) -> RD.PixelSet:
    """k pixels with random unit frames and view directions near the normal (facing: the spread)."""
    g = torch.Generator().manual_seed(seed)
    rn = lambda *s: torch.randn(*s, generator=g, dtype=dtype)
    n = torch.nn.functional.normalize(rn(k, 3), dim=1)
    v = torch.nn.functional.normalize(n + facing * rn(k, 3), dim=1)
    tan = torch.nn.functional.normalize(torch.cross(n, rn(k, 3), dim=1), dim=1)
    sign = torch.where(torch.rand(k, generator=g) > 0.5, 1.0, -1.0).to(dtype)
    z = torch.zeros(k, dtype=dtype)
    return RD.PixelSet(view=z.long(), pix=z.long(), X=z, Y=z, rho=z, normal=n, tangent=tan, sign=sign, to_cam=v,
                       inv_d2=1e-4 + 1e-3 * torch.rand(k, generator=g, dtype=dtype),
                       target=torch.rand(k, 3, generator=g, dtype=dtype), mask=torch.ones(k, dtype=torch.bool),
                       sizes=[])


def random_material(k: int, dtype=torch.float64, seed: int = 1) -> torch.Tensor:
    """Skin-like materials: c, s in [0, 1], tilted tangent-space normals, roughness 0.3-0.7."""
    g = torch.Generator().manual_seed(seed)
    m = torch.rand(k, 8, generator=g, dtype=dtype)
    m[:, 4:6] = 0.6 * m[:, 4:6] - 0.3
    m[:, 6] = 1.0
    m[:, 7] = 0.3 + 0.4 * m[:, 7]
    return m


def lights(dtype=torch.float64, transfer="srgb", flash=400.0, seed: int = 2) -> RD.Lights:
    g = torch.Generator().manual_seed(seed)
    return RD.Lights(torch.tensor([1.0, 0.95, 0.9], dtype=dtype) * flash,
                     0.3 * torch.randn(9, 3, generator=g, dtype=dtype), 10.0, transfer)


def grads(fn, material, lt, *args):
    """(value, d sum(value * w)/d (material, flash, sh)) with fixed random weights w."""
    m = material.clone().requires_grad_(True)
    fl = lt.flash.clone().requires_grad_(True)
    sh = lt.sh.clone().requires_grad_(True)
    out = fn(m, RD.Lights(fl, sh, lt.beta, lt.transfer), *args)
    w = torch.randn(out.shape, generator=torch.Generator().manual_seed(3), dtype=out.dtype)
    gs = torch.autograd.grad((out * w).sum(), (m, fl, sh), allow_unused=True)
    return out.detach(), [torch.zeros_like(t) if gr is None else gr for gr, t in zip(gs, (m, fl, sh))]


CASES = [("srgb", False), ("srgb", True), (2.2, False), (1.0, True)]


@pytest.mark.parametrize("transfer,flash_only", CASES)
def test_fused_backward_passes_gradcheck_and_equals_eager_autograd_in_float64(transfer, flash_only):
    px = random_pixels(40)
    mat = random_material(40)
    lt = lights(transfer=transfer)
    # gradcheck of the hand-written backward (material, flash and SH together)
    f = lambda m, fl, sh: RD.shade_fused(m, px, RD.Lights(fl, sh, lt.beta, transfer), flash_only)
    inputs = (mat.clone().requires_grad_(True), lt.flash.clone().requires_grad_(True),
              lt.sh.clone().requires_grad_(True))
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-7, rtol=1e-5)
    # and the same numbers as autograd through the eager reference, on more pixels
    px, mat = random_pixels(3000), random_material(3000)
    v_e, g_e = grads(lambda m, lt_, fo: RD.shade(m, px, lt_, fo), mat, lt, flash_only)
    v_f, g_f = grads(lambda m, lt_, fo: RD.shade_fused(m, px, lt_, fo), mat, lt, flash_only)
    torch.testing.assert_close(v_f, v_e, rtol=0, atol=1e-12)
    for a, b in zip(g_f, g_e):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9 * float(b.abs().max()))


@pytest.mark.parametrize("transfer,flash_only", CASES)
def test_fused_loss_and_its_gradient_equal_the_eager_sum_of_squares(transfer, flash_only):
    px, mat = random_pixels(3000), random_material(3000)
    lt = lights(transfer=transfer)
    sse_e = lambda m, lt_: ((RD.shade(m, px, lt_, flash_only) - px.target) ** 2).sum()
    sse_f = lambda m, lt_: RD.shade_sse(m, px, lt_, px.target, flash_only)
    v_e, g_e = grads(sse_e, mat, lt)
    v_f, g_f = grads(sse_f, mat, lt)
    torch.testing.assert_close(v_f, v_e, rtol=1e-12, atol=0)
    for a, b in zip(g_f, g_e):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9 * float(b.abs().max()))
    # a scale from outside (the DPS sum of patch losses, a mean) reaches the saved gradient
    m = mat.clone().requires_grad_(True)
    (3.0 * RD.shade_sse(m, px, lt, px.target, flash_only)).backward()
    m2 = mat.clone().requires_grad_(True)
    (3.0 * sse_e(m2, lt)).backward()
    torch.testing.assert_close(m.grad, m2.grad, rtol=1e-9, atol=1e-9 * float(m2.grad.abs().max()))


def test_values_and_gradients_agree_at_the_clamps():
    """Back-facing pixels (n.v < 0: no flash), grazing ones (n.v under the 1e-4 clamp), saturated (> 1) and
    dark (sRGB's linear segment) values, a zero tangent-space normal (its length clamp): the fused path takes
    the same branches, values and one-sided derivatives as autograd through `shade`."""
    k = 4000
    px = random_pixels(k, facing=3.0, seed=5)  # view directions all around: many back-facing and grazing
    mat = random_material(k, seed=6)
    mat[:200, 4:7] = 0.0  # |t| = 0
    mat[200:400, 4:6] = torch.tensor([4.0, -3.0], dtype=mat.dtype)  # strongly tilted
    for transfer, flash in (("srgb", 40000.0), ("srgb", 0.5), (2.2, 40000.0), (2.2, 0.5)):
        lt = lights(transfer=transfer, flash=flash)
        lt.sh[0] = -2.0 if flash < 10 else lt.sh[0]  # dark: many values in sRGB's linear part and at 0
        v_e, g_e = grads(lambda m, l_: RD.shade(m, px, l_), mat, lt)
        v_f, g_f = grads(lambda m, l_: RD.shade_fused(m, px, l_), mat, lt)
        hits = {"saturated": float((v_e >= 1 - 1e-12).double().mean()), "dark": float((v_e <= 0.04).double().mean())}
        assert hits["saturated" if flash > 10 else "dark"] > 0.02, hits
        torch.testing.assert_close(v_f, v_e, rtol=0, atol=1e-12)
        for a, b in zip(g_f, g_e):  # per pixel: |t| = 0 has gradients ~1e12 (the length clamp's 1/sqrt(1e-24))
            scale = b.abs().amax(-1, keepdim=True) if b.dim() == 2 and b.shape[1] == 8 else b.abs().max()
            assert bool(((a - b).abs() <= 1e-8 * scale + 1e-8 * (b.abs())).all())
    n = (mat[:, 4:5] * px.tangent + mat[:, 5:6] * px.frame()[1] + mat[:, 6:7] * px.normal)
    ndv = (torch.nn.functional.normalize(n, dim=1) * px.to_cam).sum(1)
    assert float((ndv < 0).double().mean()) > 0.1 and int(((ndv > 0) & (ndv < 1e-4)).sum()) + int(
        (ndv.abs() < 0.05).sum()) > 10


def test_float32_values_and_gradients_agree_with_eager_to_rounding():
    px = random_pixels(20000, dtype=torch.float32)
    mat = random_material(20000, dtype=torch.float32)
    lt = lights(dtype=torch.float32)
    v_e, g_e = grads(lambda m, l_: RD.shade(m, px, l_), mat, lt)
    v_f, g_f = grads(lambda m, l_: RD.shade_fused(m, px, l_), mat, lt)
    torch.testing.assert_close(v_f, v_e, rtol=0, atol=2e-5)
    for a, b in zip(g_f, g_e):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=5e-5 * float(b.abs().max()))
    # and the fused values are no further from the float64 truth than eager's
    px64 = random_pixels(20000)
    truth = RD.shade(mat.double(), px64, RD.Lights(lt.flash.double(), lt.sh.double(), lt.beta, lt.transfer))
    err = lambda v: float((v.double() - truth).abs().max())
    assert err(v_f) <= 2 * err(v_e) + 1e-6


def test_blocks_do_not_change_the_result(monkeypatch):
    px, mat = random_pixels(1000), random_material(1000)
    lt = lights()
    whole = grads(lambda m, l_: RD.shade_sse(m, px, l_, px.target), mat, lt)
    monkeypatch.setattr(RDF, "SHADE_BLOCK_CPU", 97)  # 11 blocks, the last one short
    blocked = grads(lambda m, l_: RD.shade_sse(m, px, l_, px.target), mat, lt)
    torch.testing.assert_close(blocked[0], whole[0], rtol=1e-12, atol=0)
    for a, b in zip(blocked[1], whole[1]):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14)


def test_no_pixels_give_zero_loss_and_zero_gradient():
    px, mat = random_pixels(0), random_material(0)
    m = mat.requires_grad_(True)
    loss = RD.shade_sse(m, px, lights(), px.target)
    loss.backward()
    assert float(loss.detach()) == 0.0 and m.grad.shape == (0, 8)
    assert RD.shade_fused(mat.detach(), px, lights()).shape == (0, 3)


# ---------------------------------------------------------------------------- the compiled kernel (numba)
#
# The sampler's and the refinement's hot path: L and dL/dmaterial with the lights fixed (core.render.numba_kernel).
# The tests above mostly ask for the lights' gradients too, which the torch block computes; these force the
# compiled kernel and hold it to eager autograd through `shade`.


def material_grad(fn, material):
    """(value, d value / d material) with the lights fixed."""
    m = material.clone().requires_grad_(True)
    out = fn(m)
    if out.dim():  # values: a fixed random projection
        out = (out * torch.randn(out.shape, generator=torch.Generator().manual_seed(3), dtype=out.dtype)).sum()
    (g,) = torch.autograd.grad(out, m)
    return out.detach(), g


@pytest.fixture
def compiled(monkeypatch):
    monkeypatch.setattr(RDF, "SHADE_KERNEL", "numba")  # fails, not falls back, without numba
    return RD.compiled_kernel()


@pytest.mark.parametrize("transfer,flash_only", CASES)
def test_compiled_kernel_equals_eager_autograd_in_float64(compiled, transfer, flash_only):
    px, mat = random_pixels(3000), random_material(3000)
    lt = lights(transfer=transfer)
    eager_sse = lambda m: ((RD.shade(m, px, lt, flash_only) - px.target) ** 2).sum()
    v_e, g_e = material_grad(eager_sse, mat)
    v_k, g_k = material_grad(lambda m: RD.shade_sse(m, px, lt, px.target, flash_only), mat)
    torch.testing.assert_close(v_k, v_e, rtol=1e-12, atol=0)
    torch.testing.assert_close(g_k, g_e, rtol=1e-9, atol=1e-9 * float(g_e.abs().max()))
    # the backward of the values (dL/dvalues given) through the same kernel
    v_e, g_e = material_grad(lambda m: RD.shade(m, px, lt, flash_only), mat)
    v_k, g_k = material_grad(lambda m: RD.shade_fused(m, px, lt, flash_only), mat)
    torch.testing.assert_close(g_k, g_e, rtol=1e-9, atol=1e-9 * float(g_e.abs().max()))
    # and gradcheck of its derivative against its own finite differences
    few, m0 = random_pixels(30), random_material(30)
    f = lambda m: RD.shade_sse(m, few, lt, few.target, flash_only)
    assert torch.autograd.gradcheck(f, (m0.clone().requires_grad_(True),), eps=1e-6, atol=1e-7, rtol=1e-5)


def test_compiled_kernel_takes_the_clamps_as_eager_does(compiled):
    """The clamps test above, for the kernel (lights fixed): back-facing, grazing, saturated and dark pixels,
    a zero tangent-space normal."""
    k = 4000
    px = random_pixels(k, facing=3.0, seed=5)
    mat = random_material(k, seed=6)
    mat[:200, 4:7] = 0.0
    mat[200:400, 4:6] = torch.tensor([4.0, -3.0], dtype=mat.dtype)
    for transfer, flash in (("srgb", 40000.0), ("srgb", 0.5), (2.2, 40000.0), (2.2, 0.5)):
        lt = lights(transfer=transfer, flash=flash)
        lt.sh[0] = -2.0 if flash < 10 else lt.sh[0]
        v_e, g_e = material_grad(lambda m: ((RD.shade(m, px, lt) - px.target) ** 2).sum(), mat)
        v_k, g_k = material_grad(lambda m: RD.shade_sse(m, px, lt, px.target), mat)
        torch.testing.assert_close(v_k, v_e, rtol=1e-12, atol=0)
        scale = g_e.abs().amax(-1, keepdim=True)  # per pixel: |t| = 0 has gradients ~1e12
        assert bool(((g_k - g_e).abs() <= 1e-8 * scale + 1e-8 * g_e.abs()).all())


def test_compiled_kernel_in_float32_agrees_with_the_torch_block(compiled, monkeypatch):
    px, mat = random_pixels(20000, dtype=torch.float32), random_material(20000, dtype=torch.float32)
    lt = lights(dtype=torch.float32)
    v_k, g_k = material_grad(lambda m: RD.shade_sse(m, px, lt, px.target), mat)
    monkeypatch.setattr(RDF, "SHADE_KERNEL", "torch")
    v_t, g_t = material_grad(lambda m: RD.shade_sse(m, px, lt, px.target), mat)
    torch.testing.assert_close(v_k, v_t, rtol=1e-5, atol=0)
    torch.testing.assert_close(g_k, g_t, rtol=1e-4, atol=5e-5 * float(g_t.abs().max()))


def test_compiled_kernel_result_does_not_depend_on_blocks_or_threads(compiled, monkeypatch):
    k = 2 * compiled.BLOCK + 123  # three blocks, the last one short
    px, mat = random_pixels(k), random_material(k)
    lt = lights()
    runs = []
    for threads in (1, 2):
        monkeypatch.setattr(RDF, "SHADE_THREADS", threads)
        runs.append(material_grad(lambda m: RD.shade_sse(m, px, lt, px.target), mat))
    assert torch.equal(runs[0][0], runs[1][0]) and torch.equal(runs[0][1], runs[1][1])
    v_e, g_e = material_grad(lambda m: ((RD.shade(m, px, lt) - px.target) ** 2).sum(), mat)
    torch.testing.assert_close(runs[0][0], v_e, rtol=1e-12, atol=0)
    torch.testing.assert_close(runs[0][1], g_e, rtol=1e-9, atol=1e-9 * float(g_e.abs().max()))


def test_compiled_exp_and_log_are_accurate_to_a_few_ulp(compiled):
    import numba

    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-700, 700, 20000), rng.uniform(-1, 1, 20000), [0.0, -1e-300, 1e-300]])
    y = np.exp(rng.uniform(-700, 700, 20000))
    z = np.concatenate([rng.uniform(0, 1, 20000), 10.0 ** rng.uniform(-300, 0, 2000), [0.0]])
    f = numba.njit(lambda a: np.array([compiled.vexp(v) for v in a]))
    g = numba.njit(lambda a: np.array([compiled.vlog(v) for v in a]))
    h = numba.njit(lambda a: np.array([compiled.vlog1p(v) for v in a]))
    ulp = np.finfo(np.float64).eps
    assert np.max(np.abs(f(x) / np.exp(x) - 1)) < 4 * ulp
    assert np.max(np.abs(g(y) - np.log(y)) / np.maximum(np.abs(np.log(y)), 1.0)) < 4 * ulp
    assert np.max(np.abs(h(z) - np.log1p(z)) / np.maximum(np.log1p(z), 1e-300)) < 4 * ulp


# ---------------------------------------------------------------------------- end to end, on the tiny capture


@pytest.fixture(scope="module")
def tiny(tiny_capture_dir):
    from dora_face.core.capture import load_capture
    from dora_face.core.maps import maps_to_model, read_maps
    from dora_face.core.raster import rasterize_views

    c = load_capture(tiny_capture_dir)
    gbs = rasterize_views(c.mesh, [f.camera for f in c.frames])
    px = RD.PixelSet.from_gbuffers(gbs, [c.load_image(i) for i in range(len(c))],
                                   [c.load_mask(i) for i in range(len(c))])
    gt = read_maps(c.gt_dir)
    return px, RD.Lights.from_lighting(c.lighting), gt, maps_to_model(gt)


class Blurry(torch.nn.Module):
    """A smooth denoiser (mean and a 3x3 blur) so that guidance decides where the map goes."""

    def __init__(self, mu):
        super().__init__()
        self.mu = mu

    def forward(self, x, sigma, uv):
        sig = torch.as_tensor(sigma, dtype=x.dtype).reshape(-1, 1, 1, 1)
        y = torch.nn.functional.avg_pool2d(x, 3, stride=1, padding=1, count_include_pad=False)
        return self.mu + 0.25 / (sig**2 + 0.25) * (y - self.mu)


def test_dps_steps_and_refinement_are_the_same_fused_and_eager(tiny, monkeypatch):
    from dora_face.core.sampling import RHO, SIGMA_MIN, initial_noise, karras_sigmas

    px, lt, gt, truth = tiny
    den = Blurry(truth.mean(dim=(1, 2), keepdim=True))
    sigmas = karras_sigmas(5, SIGMA_MIN, 5.0, RHO)
    results = {}
    for fused in (False, True):
        monkeypatch.setattr(RDF, "FUSED", fused)
        ctx = P.build_context(px, lt, 64, 32, 8, batch=4, bf16=False)
        x = P.sample_dps(den, initial_noise((7, 64, 64), float(sigmas[0]), 0), sigmas, ctx=ctx, guide=P.Guide())
        rough = float(gt.roughness.mean())
        nv = C.residual_stats(truth, px, lt, rough)["residual_ms"]
        conf = C.confidence_map(px, 64)
        # texel by texel (no coarse field): the maps themselves must agree
        ref = C.refine_maps(x, px, lt, rough, C.Refine(iters=8, lr=0.01, coarse=0, coarse_specular=0), nv, conf)
        # with the coarse field (the default): Adam turns a cell's near-zero gradient into a full step of either
        # sign, so float rounding moves such cells by up to the field's step; the fit must still agree
        ref_c = C.refine_maps(x, px, lt, rough, C.Refine(iters=8, lr=0.01), nv, conf)
        chi = lambda t: C.residual_stats(t, px, lt, rough)["residual_ms"] / nv
        results[fused] = (x, ref, chi(ref), chi(ref_c))
    (x_e, r_e, chi_e, chic_e), (x_f, r_f, chi_f, chic_f) = results[False], results[True]
    assert float((x_e - x_f).abs().max()) < 1e-3
    assert float((r_e - r_f).abs().max()) < 1e-3
    assert chi_f == pytest.approx(chi_e, rel=1e-3)
    assert chic_f == pytest.approx(chic_e, rel=1e-3)


def test_a_short_reconstruction_fused_is_within_a_tenth_of_a_db_of_eager(tiny_capture_dir, tmp_path, monkeypatch):
    """The quality gate for the fused default: the same seed, the maps within 0.1 dB (vs the truth) of eager's."""
    from dora_face.core import api
    from dora_face.core.evaluate import evaluate
    from dora_face.core.prior.checkpoint import save_prior
    from dora_face.core.prior.config import get_config
    from dora_face.core.prior.edm import Prior

    torch.manual_seed(0)
    prior = tmp_path / "tiny.safetensors"
    save_prior(Prior(get_config("tiny", map_resolution=64)), prior)
    metrics = {}
    for fused in (False, True):
        monkeypatch.setattr(RDF, "FUSED", fused)
        out = tmp_path / f"fused_{fused}"
        api.reconstruct(api.ReconstructConfig(capture=tiny_capture_dir, out=out, prior=prior, views=5, holdout=2,
                                              steps=4, patch=32, pad=8, refine=10, seed=0))
        metrics[fused] = evaluate(tiny_capture_dir, out)
    for key in ("diffuse_psnr", "specular_psnr", "psnr"):
        assert abs(metrics[True][key] - metrics[False][key]) < 0.1, (key, metrics)
    assert abs(metrics[True]["normal_angle_deg"] - metrics[False]["normal_angle_deg"]) < 0.05
    assert np.isfinite(metrics[True]["diffuse_psnr"])
