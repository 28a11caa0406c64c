"""The scan dataset: loading, crops and their UV patches, mirror augmentation, clear errors."""

import numpy as np
import pytest
import torch

from dora_face.core.errors import DoraError
from dora_face.core.fileio import write_exr, write_png
from dora_face.core.maps import Maps, maps_to_model, uv_grid, write_maps
from dora_face.core.prior.config import get_config
from dora_face.training.dataset import (ScanDataset, crop_coverage, face_mask, load_subject, patch_origin,
                                          reference_uvs)
from dora_face.training.toydata import toy_subject, write_toy_dataset

N = 128


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return write_toy_dataset(tmp_path_factory.mktemp("toy"), 3, N)


@pytest.fixture(scope="module")
def symmetric(tmp_path_factory):
    return write_toy_dataset(tmp_path_factory.mktemp("sym"), 2, N, symmetric=True)


def coded_subject(n):
    """Specular encodes the column, the diffuse red channel the row: a crop says where it came from."""
    cols = torch.arange(n, dtype=torch.float32)
    s = ((cols + 0.5) / n).expand(n, n)[None].clone()
    rows = ((torch.arange(n, dtype=torch.float32) + 0.5) / n)[:, None].expand(n, n)
    d = torch.stack([rows, torch.full_like(rows, 0.5), torch.full_like(rows, 0.5)])
    nm = torch.tensor([0.3, 0.0, 1.0])[:, None, None].expand(3, n, n)
    return Maps(d, s, torch.nn.functional.normalize(nm, dim=0), torch.full_like(s, 0.4))


def test_crop_at_known_pixels_has_the_expected_uvs_and_data(tmp_path):
    write_maps(tmp_path / "a", coded_subject(N), exr=True)
    cfg = get_config("tiny", mirror=0.0)
    ds = ScanDataset(tmp_path, cfg)
    p = cfg.patch_size
    x, uv = ds.crop(0, 40, 72)
    # texel (row i, col j) has its centre at u = (j + 0.5) / N, v = 1 - (i + 0.5) / N
    assert uv[0, 0, 0].item() == pytest.approx((72 + 0.5) / N)
    assert uv[1, 0, 0].item() == pytest.approx(1 - (40 + 0.5) / N)
    assert uv[0, -1, -1].item() == pytest.approx((72 + p - 0.5) / N)
    assert uv[1, -1, -1].item() == pytest.approx(1 - (40 + p - 0.5) / N)
    assert torch.equal(uv, uv_grid(N, 40, 72, p))
    # the specular channel is the texel's u, the diffuse red (EXR, linear -> sRGB model space) its row
    spec = (x[3] + 1) / 2
    assert torch.allclose(spec, uv[0], atol=1e-3)
    ref = maps_to_model(coded_subject(N))[:, 40:40 + p, 72:72 + p]
    assert torch.allclose(x, ref, atol=2e-3)  # float16 storage


def test_random_batches_are_valid_crops_with_matching_uvs(toy):
    cfg = get_config("tiny", mirror=0.0)
    ds = ScanDataset(toy, cfg)
    cov = crop_coverage(ds.mask, cfg.patch_size)
    x, uv = ds.sample(64, torch.Generator().manual_seed(0))
    assert x.shape == (64, 7, 16, 16) and uv.shape == (64, 2, 16, 16)
    for k in range(64):
        col0 = round(uv[k, 0, 0, 0].item() * N - 0.5)
        row0 = round((1 - uv[k, 1, 0, 0].item()) * N - 0.5)
        assert torch.equal(uv[k], uv_grid(N, row0, col0, 16))
        assert cov[row0, col0] >= cfg.min_coverage
        assert any(torch.allclose(x[k], ds.crop(s, row0, col0)[0]) for s in range(len(ds)))


def test_crop_rejection_uses_the_template_uv_mask(toy):
    mask = face_mask(N)
    assert mask.float().mean() > 0.5 and not mask.all()
    cov = crop_coverage(mask, 16)
    # brute force at a few places
    for r, c in ((0, 0), (50, 60), (112, 3), (100, 100)):
        assert cov[r, c].item() == pytest.approx(mask[r:r + 16, c:c + 16].float().mean().item())
    assert (cov < 0.75).any() and (cov >= 0.75).float().mean() > 0.9
    for mirror in (0.0, 0.5):
        ds = ScanDataset(toy, get_config("tiny", mirror=mirror, min_coverage=0.75))
        allowed = torch.zeros_like(cov, dtype=torch.bool)
        allowed[ds.positions[:, 0].long(), ds.positions[:, 1].long()] = True
        expected = cov >= 0.75
        if mirror:
            expected &= expected.flip(1)  # the mirrored source location must be valid too
        assert torch.equal(allowed, expected)


def test_mirror_crop_is_the_flipped_mirrored_location_with_negated_normal_x(toy):
    cfg = get_config("tiny", mirror=0.5)
    ds = ScanDataset(toy, cfg)
    p = cfg.patch_size
    x_m, uv_m = ds.crop(1, 30, 20, mirror=True)
    x_src, _ = ds.crop(1, 30, N - p - 20)
    assert torch.equal(uv_m, uv_grid(N, 30, 20, p))  # the condition is where the mirrored crop now sits
    assert torch.equal(x_m[[0, 1, 2, 3, 5, 6]], x_src[[0, 1, 2, 3, 5, 6]].flip(-1))
    assert torch.equal(x_m[4], -x_src[4].flip(-1))
    # u of column k in the mirrored crop is 1 - u of the source texel it came from
    _, uv_src = ds.crop(1, 30, N - p - 20)
    assert torch.allclose(uv_m[0], 1 - uv_src[0].flip(-1), atol=1e-6)
    assert torch.allclose(uv_m[1], uv_src[1])


def test_mirror_of_a_symmetric_face_is_a_no_op(symmetric):
    # for a left-right symmetric face the mirrored crop at a UV position must equal the plain crop there:
    # data and condition stay consistent under the augmentation
    ds = ScanDataset(symmetric, get_config("tiny", mirror=0.5))
    for s, r, c in ((0, 30, 20), (1, 60, 90), (0, 80, 57)):
        a, uva = ds.crop(s, r, c)
        b, uvb = ds.crop(s, r, c, mirror=True)
        assert torch.equal(uva, uvb)
        assert (a - b).abs().max().item() < 2e-3


def test_maps_of_any_resolution_and_format_are_resampled(tmp_path):
    m = toy_subject(256, 0)
    write_maps(tmp_path / "big", m, exr=False)
    small = toy_subject(64, 1)
    write_maps(tmp_path / "small", small, exr=True)
    # an 8-bit PNG subject
    d = tmp_path / "eight"
    d.mkdir()
    hwc = lambda t: t.numpy().transpose(1, 2, 0)
    from dora_face.core.fileio import linear_to_srgb
    write_png(d / "diffuse_albedo.png", hwc(linear_to_srgb(small.diffuse)), bits=8)
    write_png(d / "specular_albedo.png", hwc(small.specular), bits=8)
    write_png(d / "normal.png", hwc((small.normal + 1) / 2), bits=8)
    ds = ScanDataset(tmp_path, get_config("tiny"))
    assert len(ds) == 3 and all(ds.subject(i).shape == (7, N, N) for i in range(3))
    # the 256 -> 128 area average of the diffuse (model space is sRGB-encoded: compare after decoding)
    ref = maps_to_model(m)
    assert torch.allclose(ds.subject(0)[3], torch.nn.functional.avg_pool2d(ref[3:4][None], 2)[0, 0], atol=2e-3)
    assert (ds.subject(1)[0:3] - ds.subject(2)[0:3]).abs().mean() < 0.01  # 8-bit PNG vs EXR of the same maps
    nrm = ds.subject(0)[4:7].norm(dim=0)
    assert torch.allclose(nrm, torch.ones_like(nrm), atol=2e-3)


def test_uint8_storage_is_close_to_float16(toy):
    a = ScanDataset(toy, get_config("tiny"))
    b = ScanDataset(toy, get_config("tiny", data_storage="uint8"))
    assert b._data[0].dtype == torch.uint8
    assert (a.subject(0) - b.subject(0)).abs().max() <= 1 / 127.5 + 1e-3


def test_bad_dataset_folders_give_clear_errors(tmp_path):
    cfg = get_config("tiny")
    with pytest.raises(DoraError, match="dataset folder not found"):
        ScanDataset(tmp_path / "nope", cfg)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DoraError, match="no subject folders"):
        ScanDataset(tmp_path / "empty", cfg)
    write_maps(tmp_path / "single", toy_subject(32, 0), exr=False)
    with pytest.raises(DoraError, match="one subject's folder.*parent"):
        ScanDataset(tmp_path / "single", cfg)

    root = tmp_path / "missing"
    write_maps(root / "s0", toy_subject(32, 0), exr=False)
    (root / "s0" / "normal.png").unlink()
    with pytest.raises(DoraError, match=r"s0: missing map\(s\) normal"):
        ScanDataset(root, cfg)

    root = tmp_path / "sizes"
    write_maps(root / "s0", toy_subject(32, 0), exr=False)
    write_png(root / "s0" / "specular_albedo.png", np.full((64, 64), 0.5))
    with pytest.raises(DoraError, match=r"different sizes.*specular_albedo 64x64"):
        ScanDataset(root, cfg)

    root = tmp_path / "grey_normal"
    write_maps(root / "s0", toy_subject(32, 0), exr=False)
    write_png(root / "s0" / "normal.png", np.full((32, 32), 0.5))
    with pytest.raises(DoraError, match="normal map needs 3 channels"):
        ScanDataset(root, cfg)

    root = tmp_path / "nan"
    write_maps(root / "s0", toy_subject(32, 0), exr=False)
    bad = np.full((32, 32, 3), 0.5, dtype=np.float32)
    bad[3, 4] = np.nan
    write_exr(root / "s0" / "diffuse_albedo.exr", bad)  # EXR is read before PNG
    with pytest.raises(DoraError, match="diffuse_albedo.exr.*NaN"):
        ScanDataset(root, cfg)

    root = tmp_path / "notsquare"
    write_maps(root / "s0", toy_subject(32, 0), exr=False)
    write_png(root / "s0" / "specular_albedo.png", np.full((32, 48), 0.5))
    with pytest.raises(DoraError, match="square"):
        ScanDataset(root, cfg)


def test_reference_positions_lie_on_the_face_and_differ():
    uvs = reference_uvs()
    assert set(uvs) == {"eyebrow", "nose", "lip", "forehead", "cheek"}
    mask = face_mask(1024)
    for name, (u, v) in uvs.items():
        r, c = patch_origin((u, v), 1024, 64)
        assert crop_coverage(mask[r:r + 64, c:c + 64], 64).item() > 0.9, name
    assert uvs["forehead"][1] > uvs["eyebrow"][1] > uvs["nose"][1] > uvs["lip"][1]
    assert uvs["lip"][1] < uvs["cheek"][1] < uvs["eyebrow"][1]
