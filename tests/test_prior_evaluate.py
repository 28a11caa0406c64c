"""eval-prior's measurements: spectra, determinism, the paired UV-conditioning effect, the CLI."""

import math

import numpy as np
import pytest
import torch

from dora_face.core.cli import main as dora_main
from dora_face.core.prior.checkpoint import save_prior
from dora_face.core.prior.config import get_config
from dora_face.training.dataset import REGIONS
from dora_face.core.prior.edm import Prior
from dora_face.training.prior_eval import (radial_power_spectrum, redness, sample_grid, sample_regions, specular,
                                           spectrum_distance)
from dora_face.training.toydata import write_toy_dataset


def randomized(cond, seed=0):
    torch.manual_seed(seed)
    p = Prior(get_config("tiny", cond=cond))
    with torch.no_grad():
        for name, t in p.named_parameters():
            if "proj_out" in name or ".out." in name or "mapper" in name:
                t.normal_(0, 0.05)
    return p.eval()


def test_radial_power_spectrum_finds_a_sinusoid_and_white_noise_is_flat():
    p = 32
    j = torch.arange(p, dtype=torch.float64)
    wave = torch.sin(2 * math.pi * 5 * j / p)[None, :].expand(p, p)
    ps = radial_power_spectrum(wave[None, None].expand(4, 1, p, p))
    assert int(ps[0].argmax()) == 5
    noise = torch.randn(256, 1, p, p, generator=torch.Generator().manual_seed(0))
    pn = radial_power_spectrum(noise)[0, 2:14]
    assert float(pn.max() / pn.min()) < 1.6
    assert spectrum_distance(noise, noise) == 0.0
    assert spectrum_distance(noise, 3 * noise) == pytest.approx(math.log10(9), rel=1e-6)


def test_samples_are_deterministic_and_the_condition_alone_separates_regions():
    for cond in ("posenc", "none"):
        prior = randomized(cond)
        a = sample_regions(prior, 3, seed=7, steps=6)
        b = sample_regions(prior, 3, seed=7, steps=6)
        assert set(a) == set(REGIONS) and a["lip"].shape == (3, 7, 16, 16)
        assert all(torch.equal(a[r], b[r]) for r in REGIONS)
        d = (a["lip"] - a["forehead"]).abs().max().item()
        if cond == "none":
            assert d == 0.0  # same noise, no condition: identical samples at every region
        else:
            assert d > 1e-3


def test_redness_and_specular_read_model_space():
    x = torch.zeros(2, 7, 4, 4)
    x[:, 0:3] = torch.tensor([1.0, -1.0, -1.0])[:, None, None]  # pure red diffuse
    x[:, 3] = 0.0  # specular 0.5
    assert torch.allclose(redness(x), torch.ones(2))
    assert torch.allclose(specular(x), torch.full((2,), 0.5))


def test_eval_prior_cli_prints_the_evidence_and_writes_the_grid(tmp_path, capsys):
    data = write_toy_dataset(tmp_path / "held", 4, 128, seed=50)
    for cond in ("posenc", "none"):
        ckpt = tmp_path / f"{cond}.safetensors"
        save_prior(randomized(cond), ckpt)
        rc = dora_main(["eval-prior", str(ckpt), "--data", str(data), "--n", "4", "--steps", "4",
                        "--json", str(tmp_path / f"{cond}.json")])
        assert rc == 0
        out = capsys.readouterr().out
        for r in REGIONS:
            assert r in out
        assert "PSD dist" in out and "redness" in out and "specular albedo" in out
        if cond == "none":
            assert "identical (difference exactly 0)" in out
        grid = tmp_path / f"{cond}.eval-grid.png"
        from PIL import Image

        with Image.open(grid) as im:
            assert im.size[0] > 16 * 8 and im.size[1] > 16 * 3 * 5
    import json

    res = json.loads((tmp_path / "none.json").read_text())
    assert res["effect"]["redness"]["samples"][0] == 0.0
    # the floor the samples are judged against: two halves of the real patches are closer in spectrum than the
    # random-weight prior's samples are to them
    lip = res["regions"]["lip"]
    assert 0 <= lip["psd_real_vs_real"] < lip["psd_sample_vs_real"], lip


def test_sample_grid_layout():
    s = {r: torch.zeros(4, 7, 16, 16) for r in REGIONS}
    img = sample_grid(s, s, k=4, scale=1, label=False)
    # 5 rows of (3 x 16 + 4 gap); 8 cells of (16 + 4) plus the 8-wide separator and its 4 gap
    assert img.shape == (5 * (48 + 4), 8 * 20 + 8 + 4, 3)
    assert np.isfinite(img).all() and img.min() >= 0 and img.max() <= 1
