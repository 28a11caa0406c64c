"""The EDM wrapper, the UNet and the UV condition (tiny and demo configs, CPU, seconds)."""

import math

import pytest
import torch

from dora_face.core.maps import uv_grid
from dora_face.core.prior.condition import cond_channels, encode_uv
from dora_face.core.prior.config import PriorConfig, get_config
from dora_face.core.prior.edm import Prior


def randomized(cfg: PriorConfig, seed: int = 0) -> Prior:
    """A prior whose zero-initialised layers (output, attention out, AdaGN) are random, so F != 0."""
    torch.manual_seed(seed)
    p = Prior(cfg)
    with torch.no_grad():
        for name, t in p.named_parameters():
            if "proj_out" in name or ".out." in name or "mapper" in name:
                t.normal_(0, 0.05)
    return p.eval()


def batch(cfg, b=2, hw=None, seed=0):
    hw = hw or cfg.patch_size
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(b, 7, hw, hw, generator=g) * 2 - 1
    uv = torch.stack([uv_grid(cfg.map_resolution, 10 * i, 7 * i, hw) for i in range(b)])
    return x, uv


def test_scalings_match_the_edm_formulas():
    p = Prior(get_config("tiny", sigma_data=0.37))
    sigma = torch.tensor([0.002, 0.1, 0.37, 1.0, 80.0], dtype=torch.float64)
    c_skip, c_out, c_in = p.get_scalings(sigma)
    sd = 0.37
    for k, s in enumerate(sigma.tolist()):
        assert c_skip[k].item() == pytest.approx(sd**2 / (s**2 + sd**2), rel=1e-12)
        assert c_out[k].item() == pytest.approx(s * sd / math.sqrt(s**2 + sd**2), rel=1e-12)
        assert c_in[k].item() == pytest.approx(1 / math.sqrt(s**2 + sd**2), rel=1e-12)
    # unit variance of the network's input and of its training target (EDM's design goal)
    assert torch.allclose(c_in**2 * (sd**2 + sigma**2), torch.ones_like(sigma))
    assert torch.allclose(c_skip**2 * sigma**2 + (1 - c_skip) ** 2 * sd**2, c_out**2)


def test_network_sees_c_noise_as_log_sigma_over_4():
    cfg = get_config("tiny")
    p = randomized(cfg)
    seen = {}
    p.inner.register_forward_pre_hook(lambda m, args: seen.__setitem__("c", args[1].clone()))
    x, uv = batch(cfg)
    sigma = torch.tensor([0.5, 3.0])
    p(x, sigma, uv)
    assert torch.allclose(seen["c"], sigma.log() / 4)


def test_loss_is_the_weighted_denoising_error():
    cfg = get_config("tiny")
    p = randomized(cfg, 1)
    x0, uv = batch(cfg, b=3)
    sigma = torch.tensor([0.05, 0.6, 7.0])
    noise = torch.randn(x0.shape, generator=torch.Generator().manual_seed(3))
    sd = cfg.sigma_data
    lam = (sigma**2 + sd**2) / (sigma * sd) ** 2
    d = p(x0 + noise * sigma[:, None, None, None], sigma, uv)
    expected = (lam[:, None, None, None] * (d - x0) ** 2).mean()
    got = p.loss(x0, uv, sigma=sigma, noise=noise)
    assert got.item() == pytest.approx(expected.item(), rel=1e-4)


def test_loss_draws_log_normal_sigmas_then_noise_from_the_generator():
    cfg = get_config("tiny")
    p = randomized(cfg, 2)
    x0, uv = batch(cfg, b=3)
    g = torch.Generator().manual_seed(5)
    ln_sigma = torch.randn(3, generator=g) * cfg.p_std + cfg.p_mean  # ln(sigma) ~ N(P_mean, P_std^2)
    noise = torch.randn(x0.shape, generator=g)
    drawn = p.loss(x0, uv, generator=torch.Generator().manual_seed(5))
    assert drawn.item() == pytest.approx(p.loss(x0, uv, sigma=ln_sigma.exp(), noise=noise).item(), rel=1e-6)


def test_denoiser_at_tiny_sigma_returns_its_input():
    cfg = get_config("tiny")
    p = randomized(cfg)
    x, uv = batch(cfg)
    for s, tol in ((1e-2, 5e-2), (1e-4, 5e-4), (1e-6, 5e-6)):
        out = p(x, torch.full((2,), s), uv)
        assert (out - x).abs().max().item() < tol
    # at large sigma it is not the identity (the network matters)
    assert (p(x, torch.full((2,), 5.0), uv) - x).abs().max().item() > 0.1


def test_condition_changes_the_output_and_none_ignores_it():
    for cond in ("posenc", "raw_uv", "none"):
        cfg = get_config("tiny", cond=cond)
        p = randomized(cfg)
        x, _ = batch(cfg, b=1)
        uv_a = uv_grid(cfg.map_resolution, 0, 0, cfg.patch_size)[None]
        uv_b = uv_grid(cfg.map_resolution, 90, 100, cfg.patch_size)[None]
        d = (p(x, 1.0, uv_a) - p(x, 1.0, uv_b)).abs().max().item()
        if cond == "none":
            assert d == 0.0
        else:
            assert d > 1e-3, cond


def test_positional_encoding_channels():
    uv = uv_grid(64, 3, 5, 8)[None]
    e = encode_uv(uv, "posenc", 3)
    assert e.shape == (1, cond_channels("posenc", 3), 8, 8) == (1, 14, 8, 8)
    assert torch.allclose(e[:, :2], uv * 2 - 1)
    # sin(2^k pi u) for k = 0, 1, 2 then the same for v, then the cosines
    k = torch.tensor([1.0, 2.0, 4.0]) * math.pi
    assert torch.allclose(e[0, 2:5], torch.sin(k[:, None, None] * uv[0, 0]), atol=1e-6)
    assert torch.allclose(e[0, 5:8], torch.sin(k[:, None, None] * uv[0, 1]), atol=1e-6)
    assert torch.allclose(e[0, 8:11], torch.cos(k[:, None, None] * uv[0, 0]), atol=1e-6)
    assert encode_uv(uv, "raw_uv", 3).shape[1] == 2 and encode_uv(uv, "none", 3).shape[1] == 0


def test_fully_convolutional_64_to_320_and_576():
    cfg = get_config("demo")
    p = randomized(cfg)
    for hw in (64, 320, 576):
        x, uv = batch(cfg, b=1, hw=hw)
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            out = p(x, torch.tensor([0.8]), uv)
        assert out.shape == x.shape and out.dtype == torch.float32 and torch.isfinite(out).all()
    with pytest.raises(ValueError, match="multiples of 8"):
        p(x[..., :60, :60], 1.0, uv[..., :60, :60])


def test_bf16_autocast_forward_is_close_to_float32():
    cfg = get_config("tiny")
    p = randomized(cfg)
    x, uv = batch(cfg, b=4)
    sigma = torch.tensor([0.1, 0.5, 2.0, 20.0])
    with torch.no_grad():
        ref = p(x, sigma, uv)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = p(x, sigma, uv)
    assert out.dtype == torch.float32
    # compare the network part c_out * F, which is what bf16 perturbs
    c_skip, c_out, _ = p.get_scalings(sigma)
    f_ref = (ref - c_skip[:, None, None, None] * x) / c_out[:, None, None, None]
    f_bf = (out - c_skip[:, None, None, None] * x) / c_out[:, None, None, None]
    rel = (f_bf - f_ref).norm() / f_ref.norm()
    assert f_ref.norm() > 0 and rel < 0.03, rel.item()
    # and bf16 training runs backward into float32 weights
    p.train()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss = p.loss(x, uv, generator=torch.Generator().manual_seed(0))
    loss.backward()
    assert all(t.grad is None or t.grad.dtype == torch.float32 for t in p.parameters())
    assert loss.dtype == torch.float32 and torch.isfinite(loss)


def test_config_round_trips_and_rejects_bad_values():
    cfg = get_config("demo", cond="raw_uv")
    assert PriorConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="cond"):
        get_config("tiny", cond="xyz")
    with pytest.raises(ValueError, match="unknown prior preset"):
        get_config("huge")


def test_the_unet_in_either_memory_format_gives_the_same_denoiser():
    cfg = get_config("tiny")
    p = randomized(cfg)
    x, uv = batch(cfg, b=2)
    sigma = torch.tensor([0.3, 4.0])
    with torch.no_grad():
        last = p(x, sigma, uv)
        w4 = [t for t in p.parameters() if t.ndim == 4 and t.shape[-1] > 1]  # the 3x3 convolutions
        assert w4 and all(t.is_contiguous(memory_format=torch.channels_last) for t in w4)  # the default
        p.set_memory_format(torch.contiguous_format)
        assert all(t.is_contiguous() for t in w4)
        contiguous = p(x, sigma, uv)
    assert p.memory_format == torch.contiguous_format
    torch.testing.assert_close(contiguous, last, rtol=1e-5, atol=1e-5)
