import dataclasses
import math
import threading

import numpy as np
import pytest
import torch

from dora_face.core import posterior as P
from dora_face.core import consistency as C
from dora_face.core.capture import load_capture
from dora_face.core.errors import Cancelled, SettingsError
from dora_face.core.maps import maps_to_model, read_maps
from dora_face.core.raster import rasterize_views
from dora_face.core.render import Lights, MapRenderer, PixelSet
from dora_face.core.sampling import RHO, SIGMA_MIN, initial_noise, karras_sigmas, sample_ddim


class GaussianDenoiser(torch.nn.Module):
    """The exact denoiser of data ~ N(mu, s^2 I): D(x, sigma) = mu + s^2 / (sigma^2 + s^2) (x - mu).
    Optionally mixes neighbouring texels (blur) so that patches can leak into each other."""

    def __init__(self, mu: torch.Tensor, s: float = 0.5, blur: bool = False):
        super().__init__()
        self.mu = mu  # [7, 1, 1]
        self.s = s
        self.blur = blur

    def forward(self, x, sigma, uv):
        sig = torch.as_tensor(sigma, dtype=x.dtype).reshape(-1, 1, 1, 1)
        y = x
        if self.blur:
            y = torch.nn.functional.avg_pool2d(x, 3, stride=1, padding=1, count_include_pad=False)
        return self.mu + self.s**2 / (sig**2 + self.s**2) * (y - self.mu)


@pytest.mark.parametrize("n,p,pad", [(64, 16, 4), (64, 24, 8), (50, 16, 3), (32, 32, 0), (32, 64, 8), (96, 40, 12)])
def test_blend_of_split_is_identity(n, p, pad):
    x = torch.randn(3, n, n, generator=torch.Generator().manual_seed(n + p))
    patches = P.patch_grid(n, p, pad)
    sizes = {q.size for q in patches}
    assert len(sizes) == 1  # one patch size: batchable
    for q in patches:
        assert 0 <= q.row0 and q.row0 + q.size <= n and 0 <= q.col0 and q.col0 + q.size <= n
    torch.testing.assert_close(P.blend_patches(P.split_patches(x, patches), patches, n), x)


@pytest.mark.parametrize("n,p,pad", [(64, 16, 4), (96, 40, 12), (128, 32, 8)])
def test_feather_weights_blend_to_identity_and_ramp_at_inner_edges(n, p, pad):
    patches = P.patch_grid(n, p, pad)
    w = [P.feather_weights(q, n, pad) for q in patches]
    x = torch.randn(2, n, n, generator=torch.Generator().manual_seed(1))
    b = P.Blender(2, n)
    b.add(P.split_patches(x, patches), patches, w)
    torch.testing.assert_close(b.result(), x)
    total = torch.zeros(1, n, n)
    for q, t in zip(patches, w):
        total[:, q.row0:q.row0 + q.size, q.col0:q.col0 + q.size] += t
    assert float(total.min()) > 0  # every texel keeps some weight
    # the weight ramps down toward inner window edges only
    q = patches[len(patches) // 2]
    t = w[len(patches) // 2][0]
    assert float(t[q.size // 2, q.size // 2]) == 1.0 and float(t[0, q.size // 2]) == 0.0


def test_patches_overlap_by_the_padding():
    patches = P.patch_grid(128, 32, 8)
    assert patches[0].size == 48
    starts = sorted({q.row0 for q in patches})
    assert starts == [0, 24, 56, 80]  # tiles at 0, 32, 64, 96, enlarged by 8 and shifted inside
    assert P.patch_grid(128, 32, 0)[1].col0 == 32


def test_bad_tiling_settings_are_clear():
    with pytest.raises(SettingsError, match="p_pad"):
        P.patch_grid(256, 32, 32)
    with pytest.raises(SettingsError):
        P.patch_grid(256, 0, 0)


def test_ddim_with_the_exact_gaussian_denoiser_converges_to_the_ode_solution():
    """For Gaussian data the probability-flow ODE has the closed form
    x(sigma) = mu + sqrt(sigma^2 + s^2) / sqrt(sigma_max^2 + s^2) (x_T - mu); DDIM (Euler) approaches
    it at first order in the number of steps."""
    mu = torch.tensor([0.3, -0.2]).view(2, 1, 1).double()
    d = GaussianDenoiser(mu, 0.5)
    g = torch.Generator().manual_seed(0)
    xT = torch.randn(1, 2, 4, 4, generator=g, dtype=torch.float64) * 80
    expect = mu + 0.5 / math.sqrt(80**2 + 0.25) * (xT - mu)
    errs = []
    for n in (100, 800):
        out = sample_ddim(lambda x, s: d(x, s, None), xT, karras_sigmas(n).double())
        errs.append(float(((out - mu) / (expect - mu) - 1).abs().max()))
    assert errs[1] < 0.01
    assert errs[1] < errs[0] / 5  # first order: 8x the steps, ~8x smaller error


@pytest.fixture(scope="module")
def tiny(tiny_capture_dir):
    c = load_capture(tiny_capture_dir)
    gbs = rasterize_views(c.mesh, [f.camera for f in c.frames])
    px = PixelSet.from_gbuffers(gbs, [c.load_image(i) for i in range(len(c))], [c.load_mask(i) for i in range(len(c))])
    gt = read_maps(c.gt_dir)
    mu = maps_to_model(gt).mean(dim=(1, 2), keepdim=True)
    return c, px, Lights.from_lighting(c.lighting), gt, mu


class Setup:
    """A patch context, guidance and schedule for the tiny capture (what `dora reconstruct` builds)."""

    def __init__(self, den, px, lights, n, steps=6, p=32, p_pad=8, batch=4, zeta=P.DEFAULT_ZETA, guidance="dps",
                 no_overlap=False, seed=0, sigma_max=10.0, patches=None, taper_sigma=0.0):
        self.den = den
        self.ctx = P.build_context(px, lights, n, p, p_pad, no_overlap=no_overlap, batch=batch, bf16=False,
                                   patches=patches)
        self.guide = P.Guide(zeta=zeta, mode=guidance, taper_sigma=taper_sigma)
        self.sigmas = karras_sigmas(steps, SIGMA_MIN, sigma_max, RHO)
        self.seed = seed
        self.n = n
        self.patches = self.ctx.patches
        self.pixel_coverage = self.ctx.pixel_coverage
        self.uv_patches = self.ctx.uv_patches

    def initial(self):
        return initial_noise((7, self.n, self.n), float(self.sigmas[0]), self.seed)

    def step(self, x, i, cancel=None):
        r = P.dps_step(self.den, x, float(self.sigmas[i]), float(self.sigmas[i + 1]), self.ctx, self.guide,
                       cancel=cancel)
        return r["x"], r

    def patch_losses(self, x0p, ids):
        return self.ctx.patch_losses(x0p, ids)

    def run(self, callback=None, cancel=None):
        return P.sample_dps(self.den, self.initial(), self.sigmas, callback=callback, ctx=self.ctx,
                            guide=self.guide, cancel=cancel)


def test_one_dps_step_lowers_the_photometric_loss(tiny):
    c, px, lights, gt, mu = tiny
    den = GaussianDenoiser(mu)
    dps = Setup(den, px, lights, 64, zeta=1.0)
    free = Setup(den, px, lights, 64, zeta=0.0)
    i = 3
    x = dps.initial()
    x = x / float(dps.sigmas[0]) * float(dps.sigmas[i]) + mu  # a sample at noise level sigma_i
    x_g, info = dps.step(x, i)
    x_f, _ = free.step(x, i)
    ids = list(range(len(dps.patches)))
    sig_next = float(dps.sigmas[i + 1])

    def loss_at(xx):
        x0 = den(P.split_patches(xx, dps.patches), torch.full((len(ids),), sig_next), None)
        return float(dps.patch_losses(x0, ids).sum())

    assert loss_at(x_g) < 0.9 * loss_at(x_f)
    assert info["loss"] > 0


def test_every_masked_pixel_guides_some_patch(tiny):
    c, px, lights, gt, mu = tiny
    for kw in (dict(p=32, p_pad=8), dict(p=16, p_pad=4), dict(p=32, no_overlap=True)):
        dps = Setup(GaussianDenoiser(mu), px, lights, 64, **kw)
        assert dps.pixel_coverage == 1.0, kw


def test_guidance_gradient_matches_finite_differences(tiny):
    c, px, lights, gt, mu = tiny
    px64 = PixelSet(**{k: (v.double() if torch.is_tensor(v) and v.is_floating_point() else v)
                       for k, v in px.__dict__.items()})
    lights64 = Lights(lights.flash.double(), lights.sh.double(), lights.beta, lights.transfer)
    torch.manual_seed(0)
    net = torch.nn.Conv2d(7 + 2, 7, 3, padding=1).double()

    def tiny_model(x, sigma, uv):
        return torch.tanh(net(torch.cat([x, uv.to(x.dtype)], 1))) * 0.9

    dps = Setup(tiny_model, px64, lights64, 64, patches=[P.Patch(24, 24, 8)])
    xp = (torch.randn(1, 7, 8, 8, dtype=torch.float64) * 0.3).requires_grad_(True)
    uv = dps.uv_patches.double()

    def f(x):
        return dps.patch_losses(tiny_model(x, None, uv), [0])

    assert float(f(xp).detach()) > 0
    assert torch.autograd.gradcheck(f, (xp,), eps=1e-6, atol=1e-5, rtol=1e-3)


def test_sampling_is_deterministic_for_a_seed(tiny):
    c, px, lights, gt, mu = tiny
    den = GaussianDenoiser(mu, blur=True)
    a = Setup(den, px, lights, 64, seed=4).run()
    b = Setup(den, px, lights, 64, seed=4).run()
    d = Setup(den, px, lights, 64, seed=5).run()
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert (a - d).abs().max() > 1e-3


def test_no_overlap_equals_sampling_each_patch_independently(tiny):
    c, px, lights, gt, mu = tiny
    den = GaussianDenoiser(mu, blur=True)  # mixes neighbours, so any leak would show
    s = dict(no_overlap=True, p=32)
    full = Setup(den, px, lights, 64, **s)
    assert len(full.patches) == 4 and all(q.size == 32 for q in full.patches)
    x_full = full.run()
    x_T = full.initial()
    for q in full.patches:
        alone = Setup(den, px, lights, 64, **s, patches=[q])
        x = x_T.clone()
        for i in range(len(alone.sigmas) - 1):
            x, _ = alone.step(x, i)
        sl = (slice(None), slice(q.row0, q.row0 + q.size), slice(q.col0, q.col0 + q.size))
        torch.testing.assert_close(x[sl], x_full[sl], rtol=0, atol=1e-6)
    # with overlap, neighbouring patches do talk to each other
    x_ov = Setup(den, px, lights, 64, p=32, p_pad=8).run()
    assert (x_ov - x_full).abs().max() > 1e-3


def test_cancel_stops_within_a_step(tiny):
    c, px, lights, gt, mu = tiny
    ev = threading.Event()
    seen = []

    def cb(d):
        seen.append(d["i"])
        if d["i"] == 1:
            ev.set()

    with pytest.raises(Cancelled):
        Setup(GaussianDenoiser(mu), px, lights, 64).run(callback=cb, cancel=ev)
    assert seen == [0, 1]


def test_x0_guidance_needs_no_denoiser_backward(tiny):
    c, px, lights, gt, mu = tiny

    class NoGrad(GaussianDenoiser):
        def forward(self, x, sigma, uv):
            assert not torch.is_grad_enabled()
            return super().forward(x, sigma, uv)

    dps = Setup(NoGrad(mu), px, lights, 64, guidance="x0", zeta=1.0)
    x, info = dps.step(dps.initial(), 0)
    assert torch.isfinite(x).all() and info["loss"] > 0


# ---------------------------------------------------------------------------- the fidelity pieces


def test_zeta_taper_is_linear_below_its_sigma_and_off_above():
    g = P.Guide(zeta=3.0, taper_sigma=0.5)
    assert g.zeta_at(10.0) == 3.0 and g.zeta_at(0.5) == 3.0
    assert g.zeta_at(0.25) == pytest.approx(1.5) and g.zeta_at(0.0) == 0.0
    assert P.Guide(zeta=3.0).zeta_at(0.001) == 3.0  # no taper: the paper's fixed-length step
    with pytest.raises(SettingsError, match="guidance"):
        P.Guide(mode="x1")


def test_zeta_taper_lowers_the_last_steps_guidance(tiny):
    """With the taper the final step moves x by less than without it (same start, same sigmas)."""
    c, px, lights, gt, mu = tiny
    den = GaussianDenoiser(mu)
    plain = Setup(den, px, lights, 64, zeta=3.0)
    taper = Setup(den, px, lights, 64, zeta=3.0, taper_sigma=1.0)
    free = Setup(den, px, lights, 64, zeta=0.0)
    i = len(plain.sigmas) - 3
    x = mu + float(plain.sigmas[i]) * torch.randn(7, 64, 64, generator=torch.Generator().manual_seed(2))
    step_plain = (plain.step(x, i)[0] - free.step(x, i)[0]).norm()
    step_taper = (taper.step(x, i)[0] - free.step(x, i)[0]).norm()
    ratio = float(plain.sigmas[i]) / 1.0
    assert float(step_taper) == pytest.approx(ratio * float(step_plain), rel=1e-4)


NO_FIELDS = {"coarse": 0, "coarse_specular": 0, "tilt": 0.0}  # every texel anchored: no free fields, no tilt prior


def test_refinement_fits_the_frames_and_leaves_unseen_texels_to_the_anchor(tiny):
    c, px, lights, gt, mu = tiny
    truth = maps_to_model(gt)
    g = torch.Generator().manual_seed(0)
    start = truth + 0.3 * torch.nn.functional.avg_pool2d(torch.randn(1, 7, 64, 64, generator=g), 5, 1, 2)[0]
    rough = float(gt.roughness.mean())
    nv = C.residual_stats(truth, px, lights, rough)["residual_ms"]
    chi_start = C.residual_stats(start, px, lights, rough)["residual_ms"] / nv
    conf = C.confidence_map(px, 64)
    out = C.refine_maps(start, px, lights, rough, C.Refine(iters=60, lr=0.01, smooth=0.0, **NO_FIELDS), nv, conf)
    chi_end = C.residual_stats(out, px, lights, rough)["residual_ms"] / nv
    assert chi_start > 5 and chi_end < 0.5 * chi_start
    # the diffuse channels moved towards the truth where the frames see them
    seen = conf > 0.5
    err = lambda t: float((t[0:3] - truth[0:3]).abs()[:, seen].mean())
    assert err(out) < 0.7 * err(start)
    # texels far from any pixel's lookups get no data gradient: Adam leaves them exactly at the anchor (the tiny
    # capture sees every texel a little, so keep only the pixels on the left 40 % of the UV tile); without the
    # coarse field, whose cells reach across the tile
    left = px.subset(torch.nonzero(px.X < 0.4).reshape(-1))
    out_l = C.refine_maps(start, left, lights, rough, C.Refine(iters=10, lr=0.01, smooth=0.0, **NO_FIELDS), nv)
    assert float((out_l[:, :, :20] - start[:, :, :20]).abs().max()) > 1e-3  # the seen part moved
    torch.testing.assert_close(out_l[:, :, 36:], start[:, :, 36:], rtol=0, atol=0)


def test_coarse_field_recovers_a_specular_level_the_texel_anchor_holds(tiny):
    """The prior's specular off by a constant level (as on faces unlike its training data): with the anchor
    alone the phase barely moves it; the free coarse field takes it most of the way back, region by region,
    and the fit to the frames is better for it."""
    c, px, lights, gt, mu = tiny
    truth = maps_to_model(gt)
    start = truth.clone()
    start[3] -= 0.3  # specular albedo 0.15 below the truth everywhere
    rough = float(gt.roughness.mean())
    nv = C.residual_stats(truth, px, lights, rough)["residual_ms"]
    conf = C.confidence_map(px, 64)
    seen = conf > 0.5
    level = lambda t: float((t[3] - truth[3])[seen].mean())
    anchored = C.refine_maps(start, px, lights, rough, C.Refine(iters=30, **NO_FIELDS), nv, conf)
    free = C.refine_maps(start, px, lights, rough, C.Refine(iters=30, coarse=0, coarse_specular=4), nv, conf)
    assert level(anchored) < -0.25  # the anchor (tau 0.02) keeps the wrong level (measured -0.29, free -0.08)
    assert abs(level(free)) < 0.5 * abs(level(anchored))
    chi2 = lambda t: C.residual_stats(t, px, lights, rough)["residual_ms"] / nv
    assert chi2(free) < chi2(anchored)
    # the diffuse, right from the start, stays right (its own field has nothing to correct)
    assert float((free[:3] - start[:3]).abs().mean()) < 0.05


def _with_ramp(t: torch.Tensor, deg: float) -> torch.Tensor:
    """Model maps t with a smooth tilt added: the normal's x component ramps by +-deg across the 64^2 tile."""
    out = t.clone()
    out[4] += math.radians(deg) * torch.linspace(-1, 1, 64).view(1, 64).expand(64, 64)
    return out


def _mean_angle_deg(t: torch.Tensor, ref: torch.Tensor, where: torch.Tensor) -> float:
    """Mean angle (deg) between the normals of model maps t and ref, over the texels `where`."""
    unit = lambda m: m[4:7] / m[4:7].norm(dim=0, keepdim=True)
    return float(torch.rad2deg(torch.acos((unit(t) * unit(ref)).sum(0).clamp(-1, 1)))[where].mean())


def test_coarse_field_removes_a_low_frequency_normal_tilt_the_texel_anchor_holds(tiny):
    """The prior's normals tilted by a smooth 4-deg ramp that the truth does not have (what the sampler left on
    faces unlike its training data): the texel anchor alone keeps most of the tilt; the free diffuse + normal
    field removes most of it, without a specular field."""
    c, px, lights, gt, mu = tiny
    truth = maps_to_model(gt)
    start = _with_ramp(truth, 4.0)  # model normals are the unit vector's components
    rough = float(gt.roughness.mean())
    nv = C.residual_stats(truth, px, lights, rough)["residual_ms"]
    conf = C.confidence_map(px, 64)
    seen = conf > 0.5
    tilt = lambda t: _mean_angle_deg(t, truth, seen)
    anchored = C.refine_maps(start, px, lights, rough, C.Refine(iters=30, **NO_FIELDS), nv, conf)
    free = C.refine_maps(start, px, lights, rough, C.Refine(iters=30, coarse=8, coarse_specular=0), nv, conf)
    assert tilt(start) > 1.5
    assert tilt(anchored) > 0.5 * tilt(start)  # measured 2.00 -> 1.24; with the field 0.44
    assert tilt(free) < 0.5 * tilt(anchored)
    chi2 = lambda t: C.residual_stats(t, px, lights, rough)["residual_ms"] / nv
    assert chi2(free) < chi2(anchored)


def test_a_normal_field_of_its_own_or_none(tiny):
    """coarse_normal: the normals' free field apart from the diffuse's (-1, the default: one field for both).
    With none (0) the texel anchor alone holds the start's tilt; with a field of its own it is removed as the
    shared field removes it; and a diffuse level off is taken out by the diffuse's field in every case."""
    c, px, lights, gt, mu = tiny
    truth = maps_to_model(gt)
    rough = float(gt.roughness.mean())
    nv = C.residual_stats(truth, px, lights, rough)["residual_ms"]
    conf = C.confidence_map(px, 64)
    seen = conf > 0.5
    tilt = lambda t: _mean_angle_deg(t, truth, seen)
    level = lambda t: float((t[0:3] - truth[0:3])[:, seen].mean())
    run = lambda start, **kw: C.refine_maps(start, px, lights, rough, C.Refine(
        iters=30, coarse=8, coarse_specular=0, tilt=0.0, **kw), nv, conf)
    ramp = _with_ramp(truth, 4.0)
    shared, none, own = run(ramp), run(ramp, coarse_normal=0), run(ramp, coarse_normal=8)
    assert tilt(none) > 0.5 * tilt(ramp)  # the anchor keeps most of the ramp
    assert tilt(own) < 0.5 * tilt(none) and tilt(shared) < 0.5 * tilt(none)
    assert tilt(own) == pytest.approx(tilt(shared), rel=0.25)
    off = truth.clone()
    off[0:3] += 0.1
    for kw in ({}, {"coarse_normal": 0}, {"coarse_normal": 8}):
        assert abs(level(run(off, **kw))) < 0.5 * abs(level(off))


def _cell_tilt(t: torch.Tensor, cell: int) -> torch.Tensor:
    """[2, N/cell, N/cell]: each cell's mean tangent (x, y) of model maps t (what Refine.tilt holds near flat)."""
    return torch.nn.functional.avg_pool2d(torch.nn.functional.normalize(t[4:7], dim=0)[None, :2], cell)[0]


def test_tilt_prior_flattens_a_tilt_no_frame_tells_and_keeps_the_detail(tiny):
    """Where no frame constrains the normals (here: only the pixels on the left 40 % of the UV tile are kept),
    the sampler's low-frequency tilt stays, under the texel anchor and the free field alike; the tilt prior takes
    each cell's mean back towards flat and leaves the texel-level detail within a cell as it was."""
    c, px, lights, gt, mu = tiny
    truth = maps_to_model(gt)
    start = _with_ramp(truth, 4.0)
    rough = float(gt.roughness.mean())
    nv = C.residual_stats(truth, px, lights, rough)["residual_ms"]
    left = px.subset(torch.nonzero(px.X < 0.4).reshape(-1))
    cell = 64 // 8
    unseen = (slice(None), slice(None), slice(5, None))  # cells from texel 40 on: no pixel's lookup reaches them
    size = lambda t: float(_cell_tilt(t, cell)[unseen].norm(dim=0).mean())
    off = C.refine_maps(start, left, lights, rough, C.Refine(iters=30, coarse=8, coarse_specular=0, tilt=0.0), nv)
    on = C.refine_maps(start, left, lights, rough, C.Refine(iters=30, coarse=8, coarse_specular=0, tilt=0.005), nv)
    assert size(start) > math.radians(2.0)
    assert size(off) > 0.9 * size(start)  # nothing else removes it
    assert size(on) < 0.3 * size(start)
    # the texel-level detail: each texel against its 3 x 3 neighbourhood (a ramp's part cancels)
    nrm = lambda t: torch.nn.functional.normalize(t[4:7], dim=0)[:2]
    detail = lambda t: (nrm(t) - torch.nn.functional.avg_pool2d(nrm(t)[None], 3, 1, 1)[0])[:, 1:-1, 40:-1]
    kept = float(torch.nn.functional.cosine_similarity(detail(on).flatten(), detail(start).flatten(), dim=0))
    assert kept > 0.9


def test_tilt_prior_gives_way_to_a_tilt_the_frames_show(tiny):
    """Frames rendered (noise-free) from maps with a 3-deg ramp, the phase started from maps without it: the free
    field recovers the ramp; with the tilt prior the frames still move each cell's tilt part of the way, less
    the tighter the prior (a Gaussian prior against the data term, not a clamp)."""
    c, px, lights, gt, mu = tiny
    truth = maps_to_model(gt)
    tilted = _with_ramp(truth, 3.0)
    rough = float(gt.roughness.mean())
    sub = px.subset(torch.nonzero(px.mask).reshape(-1))
    with torch.no_grad():
        shown = MapRenderer(sub, 64).render(P.material_from_model(tilted, rough), lights)
    sub = dataclasses.replace(sub, target=shown.reshape(sub.target.shape))
    conf = C.confidence_map(px, 64)
    cell = 64 // 8
    want = (_cell_tilt(tilted, cell) - _cell_tilt(truth, cell))[0]

    def gain(tilt: float) -> float:  # the fraction of the ramp's cell tilts the phase recovers
        out = C.refine_maps(truth, sub, lights, rough, C.Refine(iters=30, coarse=8, coarse_specular=0, tilt=tilt),
                            0.01**2, conf)
        return float(((_cell_tilt(out, cell) - _cell_tilt(truth, cell))[0] * want).sum() / (want**2).sum())

    free, prior, tight = gain(0.0), gain(0.005), gain(0.001)
    assert free > 0.8
    assert prior > 0.35  # measured 0.49 on this 8-view 96 x 72 capture
    assert tight < 0.5 * prior


def test_coarse_field_is_bilinear_and_flat_for_a_constant():
    g = torch.full((1, 4, 4), 0.2)
    f = C.coarse_field(g, 32)
    assert f.shape == (1, 32, 32)
    torch.testing.assert_close(f, torch.full((1, 32, 32), 0.2))
    g[0, 0, 0] = 1.0
    f = C.coarse_field(g, 32)
    assert float(f[0, 0, 0]) == pytest.approx(1.0) and float(f[0, 31, 31]) == pytest.approx(0.2)


def test_normal_band_limit_removes_detail_finer_than_the_pixels_and_keeps_the_rest():
    n = 64
    x = torch.zeros(7, n, n)
    x[:4] = torch.rand(4, n, n, generator=torch.Generator().manual_seed(1))
    j = torch.arange(n, dtype=torch.float32)
    fine = 0.05 * (-1.0) ** (j[:, None] + j[None, :])  # texel-scale detail, a 1-texel checkerboard
    tilt = 0.1 * torch.sin(2 * math.pi * j / 32)[None, :].expand(n, n)  # a wavelength of 32 texels
    x[4] = fine + tilt
    x[6] = 1.0
    out = C.band_limit_normals(x, footprint=2.0, factor=0.5)
    torch.testing.assert_close(out[:4], x[:4], rtol=0, atol=0)  # diffuse and specular untouched
    inner = (slice(8, -8), slice(8, -8))
    resid_fine = float((out[4][inner] - tilt[inner]).abs().max())
    assert resid_fine < 0.1 * 0.05  # the checkerboard is gone (to below a tenth)
    kept = float((out[4][inner] * tilt[inner]).sum() / (tilt[inner] ** 2).sum())
    assert kept > 0.9  # the tilt stays (a 1-texel Gaussian keeps 96 % of a 32-texel wave)
    torch.testing.assert_close(out[6], x[6])  # a constant channel is unchanged
    assert C.band_limit_normals(x, 2.0, 0.0) is x  # 0: off


def test_pixel_footprint_is_the_median_of_each_texels_finest_view(tiny):
    c, px, lights, gt, mu = tiny
    fp = C.pixel_footprint(px, 64)
    assert 0 < fp <= float((px.rho[px.mask] * 64).max())
    closer = px.subset(torch.arange(len(px)))
    closer.rho = px.rho * 0.5  # every view twice as sharp: half the footprint
    assert C.pixel_footprint(closer, 64) == pytest.approx(fp * 0.5, rel=1e-5)


def test_confidence_is_zero_where_unseen_and_grows_with_views(tiny):
    c, px, lights, gt, mu = tiny
    full = C.confidence_map(px, 64)
    assert full.shape == (64, 64) and float(full.min()) >= 0 and float(full.max()) <= 1
    few = C.confidence_map(px.subset(torch.nonzero(px.view < 3).reshape(-1)), 64)
    assert bool((few <= full + 1e-6).all()) and float(full.sum()) > 1.2 * float(few.sum())
    assert float(full.max()) > 0.9 and float(full.min()) < 0.25  # the tile's edges are barely seen


def test_smooth_unobserved_keeps_observed_texels_and_removes_speckle():
    n = 128
    g = torch.Generator().manual_seed(0)
    x = 0.3 + 0.2 * torch.randn(7, n, n, generator=g)  # speckle everywhere
    conf = torch.zeros(n, n)
    conf[:, : n // 2] = 1.0
    out = C.smooth_unobserved(x, conf)
    torch.testing.assert_close(out[:, :, : n // 2], x[:, :, : n // 2], rtol=0, atol=0)
    right = out[:, :, n // 2 + 8:]
    assert float(right.std()) < 0.35 * float(x[:, :, n // 2 + 8:].std())  # measured 0.29 (blur sigma N/128)
    assert float(right.mean()) == pytest.approx(0.3, abs=0.02)  # the fill keeps the prior's level


def _smooth_field(c: int, n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return C.gaussian_blur(torch.randn(c, n, n, generator=g), 6.0) * 10


def test_consensus_mean_keeps_what_the_samples_agree_on():
    """Identical samples: no spread, gain 1 in every band, the sample itself back (the bands sum to it)."""
    x = _smooth_field(7, 64, 0) + 0.1 * torch.randn(7, 64, 64, generator=torch.Generator().manual_seed(1))
    out = C.consensus_mean(torch.stack([x, x, x]))
    assert torch.allclose(out, x, atol=1e-5)
    assert torch.equal(C.consensus_mean(x[None]), x)  # one sample: itself


def test_consensus_mean_removes_detail_the_samples_disagree_on():
    """Samples = a shared smooth signal + independent fine detail (invention): the consensus is closer to the
    shared signal than the plain mean, by far, and keeps the shared signal's own detail where it is shared."""
    n, c = 96, 7
    shared = _smooth_field(c, n, 2)
    shared_detail = 0.3 * (torch.randn(c, n, n, generator=torch.Generator().manual_seed(3)))
    shared_detail[:, :, : n // 2] = 0  # the frames told detail on the right half only
    truth = shared + shared_detail
    g = torch.Generator().manual_seed(4)
    xs = torch.stack([truth + 0.3 * torch.randn(c, n, n, generator=g) for _ in range(2)])
    mean, cons = xs.mean(0), C.consensus_mean(xs)
    err = lambda y, sl: float((y - truth)[..., sl].square().mean())
    left, right = slice(8, n // 2 - 8), slice(n // 2 + 8, n - 8)
    assert err(cons, left) < 0.4 * err(mean, left)  # invented detail, nothing shared: mostly removed
    # where real detail is shared the gain stays high: the consensus keeps it (no worse than the mean by much,
    # and far better than dropping the detail altogether)
    dropped = float(shared_detail[..., right].square().mean())
    assert err(cons, right) < 0.5 * dropped
    assert err(cons, right) < 1.2 * err(mean, right)
