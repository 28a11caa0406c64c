"""The proximal guidance (core/guidance.py, `--guidance prox`): its maths on closed forms, its tie to `x0` guidance
and to plain DDIM, and that the denoiser runs forward only."""

import dataclasses
import math
import threading

import pytest
import torch

from dora_face.core import guidance as G
from dora_face.core import posterior as P
from dora_face.core.capture import load_capture
from dora_face.core.errors import Cancelled, SettingsError
from dora_face.core.maps import maps_to_model, read_maps
from dora_face.core.raster import rasterize_views
from dora_face.core.render import Lights, PixelSet
from dora_face.core.sampling import RHO, SIGMA_MIN, initial_noise, karras_sigmas, sample_ddim


class GaussianDenoiser(torch.nn.Module):
    """The exact denoiser of data ~ N(mu, s^2 I) (as in test_posterior.py), texel by texel."""

    def __init__(self, mu: torch.Tensor, s: float = 0.5):
        super().__init__()
        self.mu, self.s = mu, s
        self.calls = []

    def forward(self, x, sigma, uv):
        self.calls.append(torch.is_grad_enabled())
        sig = torch.as_tensor(sigma, dtype=x.dtype).reshape(-1, 1, 1, 1)
        return self.mu + self.s**2 / (sig**2 + self.s**2) * (x - self.mu)


@pytest.fixture(scope="module")
def tiny(tiny_capture_dir):
    c = load_capture(tiny_capture_dir)
    gbs = rasterize_views(c.mesh, [f.camera for f in c.frames])
    px = PixelSet.from_gbuffers(gbs, [c.load_image(i) for i in range(len(c))], [c.load_mask(i) for i in range(len(c))])
    mu = maps_to_model(read_maps(c.gt_dir)).mean(dim=(1, 2), keepdim=True)
    ctx = P.build_context(px, Lights.from_lighting(c.lighting), 64, 32, 8, batch=4, bf16=False)
    return ctx, mu


def _quadratic(n=6, b=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(b, 5, n, generator=g, dtype=torch.float64) * 0.05
    y = torch.randn(b, 5, generator=g, dtype=torch.float64)
    a = torch.randn(b, n, generator=g, dtype=torch.float64)
    losses = lambda x: ((torch.einsum("bkn,bn->bk", A, x) - y) ** 2).sum(-1)
    return A, y, a, losses


def test_prox_solve_lands_on_the_closed_form_minimiser_of_a_quadratic():
    A, y, a, losses = _quadratic()
    zeta, r = 0.7, 0.8
    x, l0, _ = G.prox_solve(a, losses, zeta, r, iters=400)
    torch.testing.assert_close(l0, losses(a))
    w = zeta / losses(a).sqrt()
    for k in range(3):  # grad of w |A x - y|^2 + |x - a|^2 / (2 r^2) = 0
        H = 2 * w[k] * A[k].T @ A[k] + torch.eye(6, dtype=torch.float64) / r**2
        rhs = 2 * w[k] * A[k].T @ y[k] + a[k] / r**2
        torch.testing.assert_close(x[k], torch.linalg.solve(H, rhs), rtol=1e-9, atol=1e-9)
    # few steps go part of the way: closer than the start, not there yet
    x2, _, _ = G.prox_solve(a, losses, zeta, r, iters=2)
    assert float((x2 - x).norm()) < float((a - x).norm()) and float((x2 - x).norm()) > 1e-6


def test_one_prox_step_without_anchor_is_the_normalized_gradient_step():
    A, y, a, losses = _quadratic(seed=1)
    x, _, _ = G.prox_solve(a, losses, 2.0, 0.0, iters=1)
    ag = a.clone().requires_grad_(True)
    grad, = torch.autograd.grad(losses(ag).sum(), ag)
    torch.testing.assert_close(x, a - (2.0 / losses(a).sqrt())[:, None] * grad)
    # a tight anchor keeps x0_hat: r -> 0 in r_t = r sigma_t is the low-noise end
    x_tight, _, _ = G.prox_solve(a, losses, 2.0, 1e-6, iters=3)
    torch.testing.assert_close(x_tight, a, rtol=0, atol=1e-9)


def test_zeta_zero_is_plain_ddim_over_a_whole_run(tiny):
    ctx, mu = tiny
    den = GaussianDenoiser(mu)
    sigmas = karras_sigmas(5, SIGMA_MIN, 10.0, RHO)
    x = initial_noise((7, 64, 64), float(sigmas[0]), 3)
    ref = sample_ddim(lambda z, s: den(z, s, None), x[None], sigmas)[0]
    for i in range(len(sigmas) - 1):
        x = G.prox_step(den, x, float(sigmas[i]), float(sigmas[i + 1]), ctx, 0.0, G.Prox(iters=3))["x"]
    torch.testing.assert_close(x, ref, rtol=1e-5, atol=1e-5)


def test_one_unanchored_prox_step_is_x0_guidance_scaled_by_one_minus_the_sigma_ratio(tiny):
    """DDIM from x0_tilde = x0_hat - d moves x_{t-1} by (1 - sigma'/sigma) d; `x0` guidance applies d to
    x_{t-1} itself. Same renderer, same patches, same d: the two steps differ from DDIM by exactly that factor."""
    ctx, mu = tiny
    den = GaussianDenoiser(mu)
    sigma, sigma_next = 2.0, 1.2
    x = mu + sigma * torch.randn(7, 64, 64, generator=torch.Generator().manual_seed(5))
    free = G.prox_step(den, x, sigma, sigma_next, ctx, 0.0, G.Prox())["x"]
    prox = G.prox_step(den, x, sigma, sigma_next, ctx, 1.0, G.Prox(iters=1, r=0.0))
    x0g = P.dps_step(den, x, sigma, sigma_next, ctx, P.Guide(zeta=1.0, mode="x0"))
    assert prox["loss"] == pytest.approx(x0g["loss"], rel=1e-6)
    d_prox, d_x0 = prox["x"] - free, x0g["x"] - free
    assert float(d_x0.abs().max()) > 1e-4
    torch.testing.assert_close(d_prox, (1 - sigma_next / sigma) * d_x0, rtol=1e-4, atol=1e-6)


def test_the_proximal_step_lowers_the_photometric_loss_of_x0_hat(tiny):
    ctx, mu = tiny
    den = GaussianDenoiser(mu)
    sigma = 1.0
    x = mu + sigma * torch.randn(7, 64, 64, generator=torch.Generator().manual_seed(6))
    xp = P.split_patches(x, ctx.patches)
    ids = list(range(len(ctx.patches)))
    x0 = den(xp, torch.full((len(ids),), sigma), None)
    f = lambda m: ctx.patch_losses(m, ids)
    l_hat = float(f(x0).sum())
    one = float(f(G.prox_solve(x0, f, 1.0, 1.0, 1)[0]).sum())
    three = float(f(G.prox_solve(x0, f, 1.0, 1.0, 3)[0]).sum())
    assert one < l_hat and three < one


def test_the_denoiser_runs_forward_only_once_per_window_batch(tiny):
    ctx, mu = tiny

    class Recording(GaussianDenoiser):
        def forward(self, x, sigma, uv):
            out = super().forward(x, sigma, uv)
            self.outs.append(out)
            return out

    den = Recording(mu)
    den.outs = []
    x = initial_noise((7, 64, 64), 5.0, 0)
    r = G.prox_step(den, x, 5.0, 3.0, ctx, 3.0, G.Prox(iters=2))
    n_batches = math.ceil(len(ctx.patches) / ctx.batch)
    assert den.calls == [False] * n_batches  # under no_grad, one call per batch whatever the iterations
    assert all(o.grad_fn is None and not o.requires_grad for o in den.outs)
    assert r["loss"] > 0 and r["x"].grad_fn is None and set(r["timings"]) == {"denoise", "render", "backward",
                                                                               "blend"}


def test_cancel_stops_between_window_batches(tiny):
    ctx, mu = tiny
    ev = threading.Event()

    class Cancelling(GaussianDenoiser):
        def forward(self, x, sigma, uv):
            ev.set()  # the user presses Cancel while the first batch denoises
            return super().forward(x, sigma, uv)

    den = Cancelling(mu)
    ctx2 = dataclasses.replace(ctx, batch=2)  # two batches of windows
    with pytest.raises(Cancelled):
        G.prox_step(den, initial_noise((7, 64, 64), 5.0, 0), 5.0, 3.0, ctx2, 3.0, G.Prox(), cancel=ev)
    assert len(den.calls) == 1


def test_renoise_mixes_predicted_and_fresh_noise():
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(3, 32, 32, generator=g, dtype=torch.float64)
    eps = torch.randn(3, 32, 32, generator=g, dtype=torch.float64)
    fresh = torch.randn(3, 32, 32, generator=g, dtype=torch.float64)
    x_t = x0 + 2.0 * eps
    torch.testing.assert_close(G.renoise(x_t, x0, 2.0, 0.5), x0 + 0.5 * eps)  # eta 0: DDIM
    torch.testing.assert_close(G.renoise(x_t, x0, 2.0, 0.5, 1.0, fresh), x0 + 0.5 * fresh)  # DAPS
    half = G.renoise(x_t, x0, 2.0, 0.5, 0.5, fresh)
    torch.testing.assert_close(half, x0 + 0.5 * (eps + fresh) / math.sqrt(2))
    torch.testing.assert_close(G.renoise(x_t, x0, 2.0, 0.0, 1.0, fresh), x0)  # the last step lands on x0
    with pytest.raises(ValueError, match="fresh"):
        G.renoise(x_t, x0, 2.0, 0.5, 0.5)


def test_fresh_noise_is_one_field_per_step_and_seed(tiny):
    ctx, mu = tiny
    den = GaussianDenoiser(mu)
    x = initial_noise((7, 64, 64), 5.0, 0)
    step = lambda seed, eta: G.prox_step(den, x, 5.0, 3.0, ctx, 0.0, G.Prox(eta=eta, seed=seed))["x"]
    torch.testing.assert_close(step(1, 1.0), step(1, 1.0), rtol=0, atol=0)
    assert float((step(1, 1.0) - step(2, 1.0)).abs().max()) > 0.1
    # with zeta' 0 and eta 1 the result is the blend of x0_hat + sigma' eps, eps one field for the whole map:
    # overlapping windows agree, so it is exactly that field
    eps = G.fresh_noise((7, 64, 64), 1, 5.0, "cpu", torch.float32)
    x0 = den(x[None], torch.tensor([5.0]), None)[0]
    torch.testing.assert_close(step(1, 1.0), x0 + 3.0 * eps, rtol=1e-5, atol=1e-5)


def test_bad_prox_settings_say_what_is_wrong():
    with pytest.raises(SettingsError, match="at least one"):
        G.Prox(iters=0)
    with pytest.raises(SettingsError, match="eta"):
        G.Prox(eta=1.5)


def test_the_sampler_runs_the_proximal_step_when_the_guide_says_prox(tiny):
    """sample_dps with Guide(mode="prox") is prox_step step by step (same start, same sigmas: the same map)."""
    ctx, mu = tiny
    sigmas = karras_sigmas(4, SIGMA_MIN, 2.0, RHO)
    x0 = initial_noise((7, 64, 64), float(sigmas[0]), seed=3)
    prox = G.Prox(iters=2, r=1.0)
    den = GaussianDenoiser(mu)
    got = P.sample_dps(den, x0.clone(), sigmas, ctx=ctx, guide=P.Guide(zeta=0.5, mode="prox", prox=prox))
    assert den.calls and not any(den.calls)  # forward only, every call
    x = x0.clone()
    for i in range(len(sigmas) - 1):
        x = G.prox_step(GaussianDenoiser(mu), x, float(sigmas[i]), float(sigmas[i + 1]), ctx, 0.5, prox)["x"]
    assert torch.equal(got, x)
    assert P.Guide(mode="prox").prox == G.Prox()  # its defaults
    with pytest.raises(SettingsError, match="guidance must be one of"):
        P.Guide(mode="daps")


def test_dora_reconstruct_with_the_proximal_guidance_writes_maps_and_says_so(tiny_capture_dir, tmp_path):
    import json

    from dora_face.core.cli import main as cli_main

    out = tmp_path / "out"
    assert cli_main(["reconstruct", str(tiny_capture_dir), "--out", str(out), "--resolution", "64", "--steps", "3",
                     "--views", "4", "--guidance", "prox", "--prox-iters", "1", "--refine", "0"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["settings"]["guidance"] == "prox" and rep["settings"]["prox_iters"] == 1
    assert (out / "diffuse_albedo.png").is_file()
    assert cli_main(["reconstruct", str(tiny_capture_dir), "--out", str(tmp_path / "o2"), "--guidance", "prox",
                     "--prox-eta", "2"]) == 2  # bad settings: one line, exit 2
