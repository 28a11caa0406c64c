"""The procedural skin generator (core/skin, datasets in training/procedural.py): determinism, ranges, regional
content at the template's landmarks, the normal's sign convention, datasets and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from dora_face.core import cli
from dora_face.core.errors import SettingsError
from dora_face.core.fileio import read_image
from dora_face.core.maps import read_maps
from dora_face.core.mesh import load_template
from dora_face.training import procedural as P

RES = 256
SEEDS = range(6)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    # the generator is many small ops: on a loaded 2-core machine, OpenMP threads only fight
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def template():
    return load_template()


@pytest.fixture(scope="module")
def subjects(template):
    return {s: P.generate(s, RES, template) for s in SEEDS}


def _at(img: torch.Tensor, uv, radius: int = 2) -> torch.Tensor:
    """Mean of a [C, N, N] map over a (2r+1)^2 window around UV point uv (row 0 = top = v near 1)."""
    n = img.shape[-1]
    i = int((1.0 - uv[1]) * n)
    j = int(uv[0] * n)
    return img[:, i - radius:i + radius + 1, j - radius:j + radius + 1].mean(dim=(1, 2))


def _lum(c: torch.Tensor) -> float:
    return float(0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2])


def _spots(template):
    lm = np.asarray(template.landmark_uvs)
    return {
        "forehead": np.array([lm[27, 0], lm[17:27, 1].mean() + 0.07]),  # mid forehead, above the glabella
        "nose": 0.5 * (lm[29] + lm[30]),
        "cheek": (lm[2] + lm[31]) / 2 + [0.04, 0.02],
        "upper_lip": 0.5 * (lm[51] + lm[62]),
        "lower_lip": 0.5 * (lm[57] + lm[66]),
        "brows": (lm[19], lm[24]),
    }


# ----------------------------------------------------------------------------- determinism and ranges


def test_same_seed_gives_identical_maps(template):
    a = P.generate_subject(3, 128, template)
    b = P.generate_subject(3, 128, template)
    for x, y in zip((a.diffuse, a.specular, a.normal, a.roughness), (b.diffuse, b.specular, b.normal, b.roughness)):
        assert torch.equal(x, y)


def test_different_seeds_give_different_subjects(subjects):
    a, b = subjects[0].maps, subjects[1].maps
    assert (a.diffuse - b.diffuse).abs().mean() > 0.01
    assert (a.specular - b.specular).abs().mean() > 0.005
    assert (a.normal - b.normal).abs().mean() > 0.001
    assert subjects[0].params != subjects[1].params


def test_maps_have_contract_shapes_and_ranges(subjects):
    for s in subjects.values():
        m = s.maps
        assert m.diffuse.shape == (3, RES, RES) and m.specular.shape == (1, RES, RES)
        assert m.normal.shape == (3, RES, RES) and m.roughness.shape == (1, RES, RES)
        for t in (m.diffuse, m.specular, m.normal):
            assert t.dtype == torch.float32 and torch.isfinite(t).all()
        assert m.diffuse.min() >= 0 and m.diffuse.max() <= 1
        assert m.specular.min() > 0 and m.specular.max() <= 1
        # realistic skin: s around 0.2 .. 0.6 (F0 = 0.08 s) over most of the face
        q = torch.quantile(m.specular.flatten()[::7], torch.tensor([0.05, 0.5, 0.95]))
        assert 0.1 < q[0] and 0.2 < q[1] < 0.6 and q[2] < 0.8, q
        assert torch.allclose(m.normal.norm(dim=0), torch.ones(RES, RES), atol=1e-5)
        assert (m.normal[2] > 0.5).all()  # tangent-space detail, never flipped
        assert torch.all(m.roughness == 0.4)


def test_a_low_resolution_subject_is_the_high_resolution_one_downsampled(template):
    lo = P.generate_subject(7, 128, template)
    hi = P.generate_subject(7, 512, template)
    down = F.interpolate(hi.diffuse[None], size=(128, 128), mode="area")[0]
    assert (down - lo.diffuse).abs().mean() < 0.01
    s_down = F.interpolate(hi.specular[None], size=(128, 128), mode="area")[0]
    assert (s_down - lo.specular).abs().mean() < 0.03
    # and not merely "similar statistics": another seed is much further away
    other = P.generate_subject(8, 128, template)
    assert (down - other.diffuse).abs().mean() > 3 * (down - lo.diffuse).abs().mean()


# ----------------------------------------------------------------------------- regional content


def test_lips_are_redder_and_less_specular_than_the_forehead(subjects, template):
    sp = _spots(template)
    for s in subjects.values():
        m = s.maps
        fore_d, fore_s = _at(m.diffuse, sp["forehead"]), _at(m.specular, sp["forehead"])[0]
        for lip in ("upper_lip", "lower_lip"):
            d, spec = _at(m.diffuse, sp[lip]), _at(m.specular, sp[lip])[0]
            assert d[0] / d[1] > 1.1 * fore_d[0] / fore_d[1], (s.params.seed, lip)
            assert spec < 0.85 * fore_s, (s.params.seed, lip)


def test_brows_are_darker_and_less_specular_than_the_forehead(subjects, template):
    sp = _spots(template)
    for s in subjects.values():
        m = s.maps
        fore = _lum(_at(m.diffuse, sp["forehead"]))
        fore_s = float(_at(m.specular, sp["forehead"])[0])
        for b in sp["brows"]:
            assert _lum(_at(m.diffuse, b, 3)) < 0.85 * fore, s.params.seed
            assert float(_at(m.specular, b, 3)[0]) < 0.85 * fore_s, s.params.seed


def test_specular_is_higher_in_the_t_zone_than_on_the_cheeks(subjects, template):
    sp = _spots(template)
    for s in subjects.values():
        cheek = float(_at(s.maps.specular, sp["cheek"], 6)[0])
        assert float(_at(s.maps.specular, sp["nose"], 6)[0]) > cheek, s.params.seed
        assert float(_at(s.maps.specular, sp["forehead"], 6)[0]) > cheek, s.params.seed


def test_skin_tones_span_light_to_dark(template):
    sp = _spots(template)
    lums = []
    for seed in range(40):
        m = P.generate_subject(seed, 64, template)
        lums.append(_lum(_at(m.diffuse, sp["forehead"], 1)))
    lums = np.array(lums)
    assert lums.min() < 0.04 and lums.max() > 0.3, lums
    assert lums.max() / lums.min() > 8
    # not two clusters only: some medium tones too
    assert ((lums > 0.08) & (lums < 0.25)).sum() >= 4, lums


def test_params_record_the_sampled_features(subjects):
    ps = [P.sample_params(s) for s in range(60)]
    assert any(p.has_stubble for p in ps) and not all(p.has_stubble for p in ps)
    assert any(p.freckles > 0 for p in ps) and not all(p.freckles > 0 for p in ps)
    ages = [p.age for p in ps]
    assert min(ages) < 30 and max(ages) > 60
    json.dumps(subjects[0].params.to_json())  # serializable
    assert P.sample_params(5) == P.sample_params(5)


def test_stubble_darkens_the_beard_area_only_when_present(template):
    lm = np.asarray(template.landmark_uvs)
    chin = lm[8] + [0.0, 0.04]
    p = P.sample_params(11)
    with_beard = P.generate(11, RES, template, params=p).maps
    p.has_stubble, p.stubble_density = False, 0.0
    without = P.generate(11, RES, template, params=p).maps
    assert _lum(_at(with_beard.diffuse, chin, 4)) < 0.95 * _lum(_at(without.diffuse, chin, 4))
    fore = lm[27] + [0.0, 0.13]
    assert torch.allclose(_at(with_beard.diffuse, fore, 4), _at(without.diffuse, fore, 4))


def test_wrinkles_deepen_with_age(template):
    lm = np.asarray(template.landmark_uvs)
    p = P.sample_params(2)
    young = P.generate(2, RES, template, params=P.SubjectParams(**{**p.to_json(), "wrinkles": 0.0})).height
    old = P.generate(2, RES, template, params=P.SubjectParams(**{**p.to_json(), "wrinkles": 1.0})).height
    n = RES
    u0, u1 = int(0.35 * n), int(0.65 * n)
    v_lo, v_hi = lm[19, 1] + 0.04, 0.93
    rows = slice(int((1 - v_hi) * n), int((1 - v_lo) * n))
    # horizontal forehead lines are coherent along u: the row means of the high-passed height keep
    # them and average the pores away
    def lines(h):
        hp = h - F.avg_pool2d(h[None, None], 5, 1, 2, count_include_pad=False)[0, 0]
        return hp[rows, u0:u1].mean(1).std()
    assert lines(old) > 2.0 * lines(young)


# ----------------------------------------------------------------------------- normals


def test_height_to_normal_sign_convention_on_a_bump():
    n = 64
    uv = torch.stack(torch.meshgrid((torch.arange(n) + 0.5) / n, (torch.arange(n) + 0.5) / n, indexing="xy"))
    u, v = uv[0], 1.0 - uv[1]  # row 0 is the top: v near 1
    i, j = n // 2, n // 2
    u0, v0 = (j + 0.5) / n, 1.0 - (i + 0.5) / n  # the bump sits on texel (i, j)
    h = 0.01 * torch.exp(-((u - u0) ** 2 + (v - v0) ** 2) / (2 * 0.08 ** 2))
    nrm = P.height_to_normal(h)
    d = 6
    # +u side of a bump: the surface falls towards +u, so the normal leans to +u (n.x > 0)
    assert nrm[0, i, j + d] > 0.05 and nrm[0, i, j - d] < -0.05
    # +v side is the row above (smaller row index): the normal leans to +v (n.y > 0)
    assert nrm[1, i - d, j] > 0.05 and nrm[1, i + d, j] < -0.05
    assert abs(float(nrm[1, i, j + d])) < 1e-3 and abs(float(nrm[0, i - d, j])) < 1e-3
    assert torch.allclose(nrm.norm(dim=0), torch.ones(n, n), atol=1e-6)


def test_subject_normals_are_the_gradient_of_its_height_field(subjects):
    s = subjects[2]
    h, nrm, n = s.height, s.maps.normal, RES
    dhdu = (h[1:-1, 2:] - h[1:-1, :-2]) * n / 2
    dhdv = (h[:-2, 1:-1] - h[2:, 1:-1]) * n / 2
    nx, ny = nrm[0, 1:-1, 1:-1], nrm[1, 1:-1, 1:-1]
    corr = lambda a, b: float(torch.corrcoef(torch.stack([a.flatten(), b.flatten()]))[0, 1])  # noqa: E731
    assert corr(nx, -dhdu) > 0.95
    assert corr(ny, -dhdv) > 0.95


def test_fine_relief_is_pits_and_creases_not_bumps(subjects):
    # pores, furrows and wrinkles are depressions: the high-passed height is strongly negatively skewed
    # (a sign flip anywhere in the height -> normal chain would make skin look pimpled)
    for s in subjects.values():
        h = s.height
        hp = h - F.avg_pool2d(h[None, None], 7, 1, 3, count_include_pad=False)[0, 0]
        x = hp[40:200, 40:216].flatten()
        x = x - x.mean()
        assert float((x ** 3).mean() / (x ** 2).mean() ** 1.5) < -1.0, s.params.seed


# ----------------------------------------------------------------------------- datasets and pictures


def test_write_dataset_writes_subject_folders_and_refuses_to_overwrite(tmp_path, template):
    out = tmp_path / "ds"
    folders = P.write_dataset(out, 2, resolution=32, seed=5, template=template, progress=False)
    assert [f.name for f in folders] == ["subject_000", "subject_001"]
    for f in folders:
        names = sorted(p.name for p in f.iterdir())
        assert names == ["diffuse_albedo.png", "normal.png", "params.json", "roughness.png", "specular_albedo.png"]
        assert read_image(f / "diffuse_albedo.png").shape == (32, 32, 3)
    assert sorted(p.name for p in out.iterdir()) == ["dataset.json", "subject_000", "subject_001"]
    assert json.loads((folders[1] / "params.json").read_text())["seed"] == 6
    assert json.loads((out / "dataset.json").read_text())["subjects"] == 2
    back = read_maps(folders[0])
    ref = P.generate_subject(5, 32, template)
    assert (back.diffuse - ref.diffuse).abs().max() < 1e-3
    assert (back.specular - ref.specular).abs().max() < 1e-4
    assert (back.normal - ref.normal).abs().max() < 1e-3

    with pytest.raises(SettingsError, match="not empty.*--force"):
        P.write_dataset(out, 1, resolution=32, template=template, progress=False)
    # force replaces the subjects (no stale subject_001 left behind)
    P.write_dataset(out, 1, resolution=32, seed=9, template=template, progress=False, force=True)
    assert sorted(p.name for p in out.iterdir()) == ["dataset.json", "subject_000"]
    assert json.loads((out / "subject_000" / "params.json").read_text())["seed"] == 9


def test_write_dataset_rejects_bad_arguments(tmp_path):
    with pytest.raises(SettingsError, match="--procedural"):
        P.write_dataset(tmp_path / "a", 0, resolution=32, progress=False)
    with pytest.raises(SettingsError, match="--resolution"):
        P.write_dataset(tmp_path / "b", 1, resolution=8, progress=False)
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(SettingsError, match="not a folder"):
        P.write_dataset(f, 1, resolution=32, progress=False)


def test_contact_sheet_and_closeups_have_the_expected_layout(tmp_path, subjects, template):
    ms = [subjects[s].maps for s in (0, 1, 2)]
    path = P.contact_sheet(ms, tmp_path / "sheet.png", tile=32, columns=2, gap=4)
    img = read_image(path)
    assert img.shape == (2 * (32 + 4) + 4, 2 * (3 * 32 + 4) + 4, 3)
    # the first cell's diffuse is the subject's diffuse, sRGB encoded
    cell = img[4:36, 4:36]
    assert abs(cell.mean() - float(P.linear_to_srgb(F.interpolate(ms[0].diffuse[None], size=32,
                                                                    mode="area")[0]).mean())) < 0.01
    path = P.closeups(ms[:2], tmp_path / "close.png", size=24, template=template, gap=2)
    img = read_image(path)
    assert img.shape[1] == 6 * 24 + 5 * 2
    assert img.shape[0] == 6 * 24 + 5 * 2 + 2 * 2
    with pytest.raises(SettingsError):
        P.contact_sheet([], tmp_path / "empty.png")


# ----------------------------------------------------------------------------- CLI


def test_cli_make_dataset_writes_subjects_and_a_contact_sheet(tmp_path):
    out, sheet = tmp_path / "data", tmp_path / "sheet.png"
    rc = cli.main(["make-dataset", "--procedural", "2", str(out), "--resolution", "32", "--seed", "3",
                   "--contact-sheet", str(sheet)])
    assert rc == 0
    assert (out / "subject_001" / "normal.png").is_file() and sheet.is_file()
    assert json.loads((out / "subject_000" / "params.json").read_text())["seed"] == 3


@pytest.mark.parametrize("argv, needle", [
    (["--procedural", "0", "{out}"], "--procedural 0"),
    (["--procedural", "2", "{out}", "--resolution", "8"], "--resolution 8"),
    (["--procedural", "2", "{out}", "--contact-sheet", "{tmp}/sheet.txt"], "--contact-sheet"),
    (["--procedural", "2"], "no output folder"),
    (["{out}"], "--procedural N"),
])
def test_cli_make_dataset_bad_input_is_a_one_line_error(tmp_path, capsys, argv, needle):
    argv = [a.format(out=tmp_path / "o", tmp=tmp_path) for a in argv]
    assert cli.main(["make-dataset", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("dora: error:") and needle in err and "Fix:" in err, err
    assert err.count("\n") == 1
    assert not (tmp_path / "o").exists()


def test_cli_make_dataset_refuses_a_non_empty_folder_without_force(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert cli.main(["make-dataset", "--procedural", "1", str(out), "--resolution", "32"]) == 2
    assert "--force" in capsys.readouterr().err
    assert cli.main(["make-dataset", "--procedural", "1", str(out), "--resolution", "32", "--force"]) == 0
    assert (out / "notes.txt").read_text() == "mine"  # --force replaces subjects, nothing else
    assert (out / "subject_000" / "diffuse_albedo.png").is_file()
