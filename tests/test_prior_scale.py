"""Issue 9.3: the prior's own per-channel model-space scale (off by default, recorded in the checkpoint, applied by
core.maps' conversions, undone by the sampler), and eval-prior's calibration check."""

from __future__ import annotations

import pytest
import torch

from dora_face.core.errors import SettingsError
from dora_face.core.maps import Maps, ModelSpace, maps_to_model, model_to_maps
from dora_face.core.posterior import material_from_model
from dora_face.core.prior.checkpoint import load_prior, read_metadata, save_prior
from dora_face.core.prior.config import PriorConfig, get_config
from dora_face.core.prior.edm import Prior
from dora_face.training.dataset import REGIONS, ScanDataset, mirror_crop, propose_channel_space
from dora_face.training.prior_eval import calibration, evaluate
from dora_face.training.toydata import write_toy_dataset
from dora_face.training.train import TrainOptions, train

SCALE = (1.0, 1.0, 1.0, 4.0, 6.0, 6.0, 2.0)
CENTER = (0.0, 0.0, 0.0, -0.4, 0.0, 0.0, 0.99)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return write_toy_dataset(tmp_path_factory.mktemp("toy"), 4, 128)


def _maps(n=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    nrm = torch.nn.functional.normalize(torch.randn(3, n, n, generator=g) * 0.1 + torch.tensor([0, 0, 1.0])[:, None, None], dim=0)
    return Maps(torch.rand(3, n, n, generator=g), 0.2 + 0.3 * torch.rand(1, n, n, generator=g), nrm,
                torch.full((1, n, n), 0.4))


def test_model_space_round_trips_and_is_absent_by_default():
    m = _maps()
    space = ModelSpace(SCALE, CENTER)
    x = maps_to_model(m, space=space)
    assert torch.allclose(x, (maps_to_model(m) - torch.tensor(CENTER)[:, None, None]) * torch.tensor(SCALE)[:, None, None])
    back = model_to_maps(x, 0.4, space=space)
    plain = model_to_maps(maps_to_model(m), 0.4)
    for a, b in zip((back.diffuse, back.specular, back.normal), (plain.diffuse, plain.specular, plain.normal)):
        assert torch.allclose(a, b, atol=1e-6)
    # batched, as the sampler's patches are
    xb = x[None].expand(2, -1, -1, -1)
    assert torch.allclose(material_from_model(xb, 0.4, space=space), material_from_model(maps_to_model(m)[None].expand(2, -1, -1, -1), 0.4), atol=1e-6)
    # a prior that does not declare it has none, and its conversions are the old ones exactly
    cfg = get_config("tiny")
    assert ModelSpace.of(cfg) is None and ModelSpace.of(Prior(cfg)) is None
    assert "channel_scale" not in cfg.to_dict() and "channel_center" not in cfg.to_dict()
    assert ModelSpace.of(cfg.replace(channel_scale=SCALE, channel_center=CENTER)) == space
    assert ModelSpace.of(cfg.replace(channel_scale=SCALE)).center == (0.0,) * 7


def test_bad_channel_scales_are_refused():
    with pytest.raises(SettingsError, match="one per channel"):
        get_config("tiny", channel_scale=(1.0, 2.0))
    with pytest.raises(SettingsError, match="finite number > 0"):
        get_config("tiny", channel_scale=(1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 1.0))
    with pytest.raises(SettingsError, match="needs channel_scale"):
        get_config("tiny", channel_center=CENTER)


def test_checkpoint_records_the_scale_and_old_configs_load_unchanged(tmp_path):
    prior = Prior(get_config("tiny", channel_scale=SCALE, channel_center=CENTER))
    save_prior(prior, tmp_path / "s.safetensors")
    loaded = load_prior(tmp_path / "s.safetensors")
    assert ModelSpace.of(loaded) == ModelSpace(SCALE, CENTER)
    # a config dict written before the fields existed (no keys) loads with the scale off
    old = get_config("tiny").to_dict()
    assert PriorConfig.from_dict(old).channel_scale is None
    save_prior(Prior(get_config("tiny")), tmp_path / "plain.safetensors")
    assert read_metadata(tmp_path / "plain.safetensors")["config"].channel_scale is None


def test_dataset_crops_come_out_in_the_priors_space_and_mirror_correctly(toy):
    plain = ScanDataset(toy, get_config("tiny"))
    scaled = ScanDataset(toy, get_config("tiny", channel_scale=SCALE, channel_center=CENTER))
    space = ModelSpace(SCALE, CENTER)
    r, c = (int(v) for v in plain.positions[len(plain.positions) // 2])
    for mirror in (False, True):
        a, uva = plain.crop(1, r, c, mirror)
        b, uvb = scaled.crop(1, r, c, mirror)
        assert torch.allclose(b, space.to_prior(a), atol=1e-6) and torch.equal(uva, uvb)
    # the mirror's sign flip of normal_x happens in LAYOUT units (a center on normal_x would break it otherwise)
    a, _ = plain.crop(1, r, c, False)
    assert torch.allclose(scaled.crop(1, r, c, True)[0], space.to_prior(plain.crop(1, r, c, True)[0]), atol=1e-6)
    assert torch.allclose(plain.crop(1, r, c, True)[0], mirror_crop(plain._unpack(
        plain._data[1][:, r:r + plain.p, plain.n - plain.p - c:plain.n - c])), atol=1e-6)
    assert torch.equal(scaled.subject(1), plain.subject(1))  # subjects stay in LAYOUT units


def test_proposed_scale_evens_out_the_channels_detail(toy):
    data = ScanDataset(toy, get_config("tiny"))
    scale, center = propose_channel_space(data, crops=128)
    assert scale[:3] == (1.0, 1.0, 1.0) and center[:3] == (0.0, 0.0, 0.0)
    assert all(1.0 <= s <= 8.0 for s in scale) and all(-1.0 <= c <= 1.0 for c in center)

    def detail(d):
        xs = torch.stack([d.crop(i, int(r), int(c))[0] for i in range(len(d)) for r, c in d.positions[::97]])
        return (xs - xs.mean(dim=(2, 3), keepdim=True)).pow(2).mean(dim=(2, 3)).sqrt().mean(0)

    before = detail(data)
    data.use_config(get_config("tiny", channel_scale=scale, channel_center=center))
    after = detail(data)
    ref = float(before[:3].mean())
    # every scaled channel's detail moves towards the diffuse detail (or hits the cap of 8)
    for k in range(3, 7):
        if scale[k] > 1.0:
            assert abs(float(after[k]) - ref) < abs(float(before[k]) - ref) or scale[k] == 8.0, k


def test_train_prior_auto_scale_smoke_run_records_it(toy, tmp_path):
    out = tmp_path / "scaled.safetensors"
    res = train(TrainOptions(data=toy, out=out, preset="tiny", steps=4, sample_every=0, val_every=0,
                             progress=False, channel_scale="auto"))
    space = ModelSpace.of(load_prior(out))
    assert space is not None and space == ModelSpace.of(res["prior"])
    assert space.scale[3] >= 1.0 and space.scale[:3] == (1.0, 1.0, 1.0)
    with pytest.raises(SettingsError, match="--channel-scale"):
        train(TrainOptions(data=toy, out=tmp_path / "bad.safetensors", preset="tiny", steps=1, progress=False,
                           channel_scale="1,2,3"))


def test_calibration_counts_samples_outside_the_truths_range():
    g = torch.Generator().manual_seed(0)
    real = torch.randn(40, 7, 8, 8, generator=g) * 0.1
    c = calibration(real, real)
    assert c["outside_mean"] == [0.0] * 7 and c["outside_std"] == [0.0] * 7
    assert c["expected"] == pytest.approx(2 / 41)
    shifted = real.clone()
    shifted[:, 3] += 5.0  # specular level off the data
    shifted[:, 5] *= 10.0  # normal_y contrast off the data
    c = calibration(shifted, real)
    assert c["outside_mean"][3] == 1.0 and c["outside_std"][5] == 1.0
    assert c["outside_mean"][0] == 0.0 and c["outside_std"][0] == 0.0
    # exchangeable draws (fresh samples of the same distribution) land outside at about 2 / (n + 1)
    many = torch.randn(4000, 7, 8, 8, generator=g) * 0.1
    rate = sum(calibration(many, real)["outside_mean"]) / 7
    assert 0.5 * 2 / 41 < rate < 2.0 * 2 / 41


def test_eval_reports_calibration_on_a_tiny_model(toy):
    torch.manual_seed(0)
    prior = Prior(get_config("tiny")).eval()
    with torch.no_grad():  # an untrained, randomised network: its samples are not skin
        for name, t in prior.named_parameters():
            if "proj_out" in name or ".out." in name or "mapper" in name:
                t.normal_(0, 0.05)
    data = ScanDataset(toy, prior.config.replace(mirror=0.0))
    res = evaluate(prior, data, n=6, steps=4, per_subject=4)
    for r in REGIONS:
        c = res["regions"][r]["calibration"]
        assert c["n_samples"] == 6 and c["n_real"] == 16 and c["expected"] == pytest.approx(2 / 17)
        assert all(0.0 <= v <= 1.0 for v in c["outside_mean"] + c["outside_std"])
    worst = max(sum(res["regions"][r]["calibration"]["outside_std"]) / 7 for r in REGIONS)
    assert worst > 2 * (2 / 17)  # junk samples leave the toy data's contrast range far more often than chance
