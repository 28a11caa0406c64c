"""The OOD benchmark's round 2 (issue 30): the biophysical and measured skin families, their registry and
captures (noise-free frames), and the round-2 figures (benchmarks/ood_metrics.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dora_face.benchmarks import families as FM
from dora_face.benchmarks import skin_biophysical as BIO
from dora_face.benchmarks import skin_measured as MEA

N = 96


def luminance(diffuse: torch.Tensor) -> torch.Tensor:
    return (diffuse * torch.tensor([0.2126, 0.7152, 0.0722]).view(3, 1, 1)).sum(0)


@pytest.fixture(scope="module")
def skin(template):
    from dora_face.core.synth import skin_uv_mask

    return skin_uv_mask(template, N)


@pytest.mark.parametrize("family", ["biophysical", "measured"])
def test_each_family_is_valid_and_deterministic_per_seed(family, template):
    fam = FM.FAMILIES[family]
    a, pa = fam.maps(fam.dev_seeds[0], N, template)
    b, pb = fam.maps(fam.dev_seeds[0], N, template)
    c, _ = fam.maps(fam.dev_seeds[1], N, template)
    assert pa == pb
    for x, y in ((a.diffuse, b.diffuse), (a.specular, b.specular), (a.normal, b.normal)):
        assert torch.equal(x, y)
    assert (a.diffuse - c.diffuse).abs().mean() > 1e-3 or (a.specular - c.specular).abs().mean() > 1e-3
    for m in (a, c):
        assert m.diffuse.min() > 0 and m.diffuse.max() <= 1
        assert m.specular.min() >= 0 and m.specular.max() <= 1
        assert torch.allclose(m.normal.norm(dim=0), torch.ones(N, N), atol=1e-4) and (m.normal[2] > 0).all()
        assert torch.isfinite(m.diffuse).all() and torch.all(m.roughness == 0.4)


def test_the_spectral_pipeline_is_white_balanced_and_follows_the_chromophores():
    # a perfect reflector is white; a flat 0.5 reflectance is grey
    assert np.allclose(BIO.SPECTRUM_TO_RGB.sum(1), 1.0)
    # the colour-matching fit peaks where CIE 1931's functions do (y-bar near 555 nm, z-bar near 445 nm)
    lam = np.arange(380.0, 781.0)
    cmf = BIO.cie_cmf(lam)
    assert abs(lam[cmf[1].argmax()] - 556) < 6 and abs(lam[cmf[2].argmax()] - 446) < 8
    one = lambda x: np.array(x, np.float64)
    rgb = lambda cm, ch=0.02, g=0.75, beta=0.7: BIO.reflectance_rgb(one(cm), one(beta), one(ch), one(g), one(0.09))
    Y = lambda c: float(0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2])
    ys = [Y(rgb(cm)) for cm in (0.01, 0.03, 0.08, 0.15, 0.3, 0.45)]
    assert all(a > b for a, b in zip(ys, ys[1:])), ys  # more melanin, darker
    assert ys[0] > 0.35 and ys[-1] < 0.06, ys  # fair to very dark
    for cm in (0.01, 0.1, 0.4):
        r, g, b = rgb(cm)
        assert r > g > b  # skin-coloured at every tone
    # more blood: redder (green falls faster than red); deoxygenated blood: bluer than oxygenated
    lo, hi = rgb(0.02, ch=0.005), rgb(0.02, ch=0.08)
    assert hi[0] / hi[1] > 1.1 * lo[0] / lo[1]
    oxy, deoxy = rgb(0.02, ch=0.08, g=0.95), rgb(0.02, ch=0.08, g=0.3)
    assert deoxy[2] / deoxy[0] > oxy[2] / oxy[0]
    # Kubelka-Munk: no absorption in either layer reflects everything; more absorption reflects less
    assert BIO.km_two_layer(1e-9, 1e-9, 2.0, 0.1) > 0.99
    assert BIO.km_two_layer(1.0, 0.1, 2.0, 0.1) < BIO.km_two_layer(0.1, 0.1, 2.0, 0.1)


def test_biophysical_maps_follow_melanin_oiliness_and_relief(template, skin):
    sub = lambda **ov: BIO.subject(600, N, template, BIO.sample_params(600, **ov))[0]
    fair, dark = sub(melanin=0.015), sub(melanin=0.4)
    yf, yd = float(luminance(fair.diffuse).numpy()[skin].mean()), float(luminance(dark.diffuse).numpy()[skin].mean())
    assert yf > 4 * yd, (yf, yd)
    matte, oily = sub(oiliness=0.05, dryness=0.8), sub(oiliness=1.5, dryness=0.0)
    sm, so = (float(m.specular[0].numpy()[skin].mean()) for m in (matte, oily))
    assert so > 1.5 * sm, (sm, so)
    reg = BIO.regions(template.landmark_uvs, N)
    fore, cheek = reg.forehead > 0.8, (reg.cheeks > 0.8) & (reg.forehead < 0.1)
    assert oily.specular[0].numpy()[fore].mean() > oily.specular[0].numpy()[cheek].mean()  # sebum follows glands
    ang = lambda m: float(torch.rad2deg(torch.acos(m.normal[2].clamp(max=1))).numpy()[skin].mean())
    assert ang(sub(relief_um=60.0, pore_um=80.0, age=1.0)) > 3 * ang(sub(relief_um=2.0, pore_um=5.0, age=0.0))


def test_measured_regions_partition_the_face_and_rank_the_specular_as_weyrich(template):
    w = MEA.region_weights(template.landmark_uvs, N)
    assert w.shape == (len(MEA.REGION_NAMES), N, N) and np.allclose(w.sum(0), 1.0)
    p = MEA.sample_params(700, oil=1.3, spec_texture=0.05, beard=0.0)
    m, _ = MEA.subject(700, N, template, p)
    s = m.specular[0].numpy()
    k = {name: i for i, name in enumerate(MEA.REGION_NAMES)}
    mean_in = lambda name: float(s[w[k[name]] > 0.7].mean())
    assert mean_in("nose") > mean_in("cheeks") and mean_in("forehead") > mean_in("cheeks")
    assert mean_in("cheeks") > mean_in("eyebrows") and mean_in("cheeks") > mean_in("jaw")
    # ITA: a higher angle is lighter skin
    light = MEA.subject(700, N, template, MEA.sample_params(700, ita_deg=55.0))[0]
    dark = MEA.subject(700, N, template, MEA.sample_params(700, ita_deg=-45.0))[0]
    face = w[k["cheeks"]] > 0.7
    assert luminance(light.diffuse).numpy()[face].mean() > 3 * luminance(dark.diffuse).numpy()[face].mean()
    assert MEA.lightness(MEA.sample_params(1, ita_deg=0.0)) == pytest.approx(50.0)


def test_the_families_differ_in_the_statistics_they_claim(template, skin):
    """Biophysical: the colour's chromaticity follows melanin (darker skin is also more saturated in r/b);
    measured: the specular is piecewise by region (its between-region variance dominates); colorimetric: its
    specular is continuous with no region steps of that size."""
    bio = [BIO.subject(600, N, template, BIO.sample_params(600, melanin=cm))[0] for cm in (0.02, 0.3)]
    rb = [float((m.diffuse[0] / m.diffuse[2]).numpy()[skin].mean()) for m in bio]
    assert rb[1] > rb[0]  # melanin absorbs blue more than red: r/b rises with melanin
    w = MEA.region_weights(template.landmark_uvs, N)
    mea = MEA.subject(701, N, template, MEA.sample_params(701, spec_texture=0.1))[0]
    s = mea.specular[0].numpy()
    hard = w.max(0) > 0.8
    label = w.argmax(0)
    means = np.array([s[hard & (label == k)].mean() if (hard & (label == k)).any() else np.nan
                      for k in range(len(w))])
    between = np.nanvar(means)
    within = np.nanmean([s[hard & (label == k)].var() for k in range(len(w)) if (hard & (label == k)).any()])
    assert between > 2 * within, (between, within)


def test_seed_tables_and_the_leave_one_family_out_protocol():
    seeds = [s for f in FM.FAMILIES.values() for s in list(f.dev_seeds) + [v[0] for v in f.bench.values()]]
    assert len(seeds) == len(set(seeds))  # dev and bench, within and across families, never shared
    assert len(FM.FAMILIES) >= 3 and all(len(f.bench) >= 1 and len(f.dev_seeds) >= 5 for f in FM.FAMILIES.values())
    from dora_face.benchmarks.subjects import BENCH_SUBJECTS

    for name, (seed, ov) in FM.FAMILIES["colorimetric"].bench.items():  # the round-1 subjects, unchanged
        assert BENCH_SUBJECTS[name][:3] == (seed, ov["tone"], ov["normal_deg"])
    prot = FM.protocol()
    assert [p["report"] for p in prot] == list(FM.FAMILIES)
    for p in prot:
        assert p["report"] not in p["choose_on"] and len(p["choose_on"]) == len(FM.FAMILIES) - 1
    assert FM.find_subject("bio-fair")[0] == "biophysical" and FM.find_subject("measured-dev703") == ("measured", 703, {})
    from dora_face.core.errors import SettingsError

    with pytest.raises(SettingsError, match="unknown OOD subject"):
        FM.find_subject("biophysical-dev9201")  # a bench seed is not a dev subject


# ============================================================================ captures and figures


@pytest.fixture(scope="module")
def bio_capture(tmp_path_factory, template):
    out = tmp_path_factory.mktemp("bio") / "capture"
    return FM.make_family_capture(out, "biophysical", 601, views=4, width=96, height=72, map_resolution=64,
                                  template=template)


def test_a_family_capture_keeps_noise_free_frames_the_reconstruction_never_reads(bio_capture):
    from dora_face.core.capture import load_capture
    from dora_face.core.fileio import read_json

    cap = load_capture(bio_capture)
    assert cap.meta["dora_synthetic"]["family"] == "biophysical" and cap.meta["dora_synthetic"]["noise"] == 0.01
    assert read_json(cap.gt_dir / "ood_params.json")["seed"] == 601
    for i in range(len(cap)):
        clean, noisy, m = FM.clean_frame(cap, i), cap.load_image(i), cap.load_mask(i)
        d = (noisy - clean)[m]
        assert abs(d.std() - math.sqrt(0.01**2 + (1 / 255) ** 2 / 12)) < 0.0015, d.std()  # the noise, only
        assert abs(d.mean()) < 1e-3
    assert all(cap.gt_dir.resolve() not in f.image_path.resolve().parents for f in cap.frames)  # frames are not gt/


def test_relight_at_the_camera_is_the_flash_term_and_a_side_light_differs(bio_capture):
    from dora_face.benchmarks.ood_metrics import relight
    from dora_face.core.capture import load_capture
    from dora_face.core.maps import read_maps
    from dora_face.core.raster import rasterize_views
    from dora_face.core.render import Lights, MapRenderer, PixelSet

    cap = load_capture(bio_capture)
    gt = read_maps(cap.gt_dir)
    px = PixelSet.from_gbuffers(rasterize_views(cap.mesh, [cap.frames[0].camera]))
    mat = torch.cat([gt.diffuse, gt.specular, gt.normal, gt.roughness], 0)
    flash = Lights.from_lighting(cap.lighting)
    want = px.to_images(MapRenderer(px, 64, fused=False).render(mat, flash, flash_only=True))[0]
    got = relight(gt, cap, 0, cap.lighting.flash_intensity, offset_cm=(0.0, 0.0))
    m = cap.load_mask(0)
    assert np.abs(got - want)[m].max() < 2e-3  # the general BRDF at l = v is the contract's co-located one
    side = relight(gt, cap, 0, cap.lighting.flash_intensity)
    assert np.abs(side - want)[m].mean() > 0.02


def test_round2_figures_on_known_inputs(bio_capture):
    from dora_face.benchmarks import ood_metrics as OM
    from dora_face.core.capture import Lighting, load_capture
    from dora_face.core.evaluate import observed_texels
    from dora_face.core.fileio import read_json
    from dora_face.core.maps import Maps, read_maps

    cap = load_capture(bio_capture)
    gt = read_maps(cap.gt_dir)
    lt = Lighting.from_json(read_json(cap.gt_dir / "lighting.json"))
    train, held = [0, 1, 2], [3]
    obs = observed_texels(cap, train, 64)
    r = OM.round2_row(cap, gt, lt, gt, lt, train, held, obs)
    # the truth itself: noise-free held-out far above the noisy one, relit exact, chi^2 at the noise floor
    assert r["heldout"]["clean"] > r["heldout"]["noisy"] + 5 and r["heldout"]["clean"] > 50
    assert 35 < r["heldout"]["noisy"] < 42
    assert math.isinf(r["relit"]["result"])
    assert 0.85 < r["chi2_train"] < 1.15 and 0.8 < r["chi2_heldout"] < 1.2
    assert math.isinf(r["maps"]["specular"]) and r["maps"]["normal_deg"] < 1e-2
    assert r["specular_stats"] == r["specular_stats_truth"]
    # the references rank as they must: half resolution and block means beat a constant
    ref = r["references"]
    assert ref["specular_block16"] > ref["specular_constant_at_true_mean"]
    assert ref["truth_half"]["specular"] > ref["specular_block16"]
    assert r["relit"]["truth_half"] > r["relit"]["truth_constant_specular"] - 10
    # a wrong specular level is seen by the relit view and by the held-out views
    worse = Maps(gt.diffuse, gt.specular * 0.5, gt.normal, gt.roughness)
    w = OM.round2_row(cap, worse, lt, gt, lt, train, held, obs)
    assert w["relit"]["result"] < 60 and w["heldout"]["clean"] < r["heldout"]["clean"] - 3
    assert w["chi2_heldout"] > r["chi2_heldout"]
    table = OM.format_round2([{"family": "biophysical", "subject": "t", "method": "dps", "flat_normal_angle_deg": 0.5,
                               "round2": w}])
    for s in (f"{w['heldout']['clean']:.2f} dB", f"{w['chi2_heldout']:.2f}", f"{w['relit']['result']:.2f} dB",
              f"{ref['specular_block16']:.2f}"):
        assert s in table, s


def test_block_mean_and_specular_stats():
    from dora_face.benchmarks.ood_metrics import block_mean, specular_stats

    x = torch.arange(64.0).reshape(1, 8, 8)
    b = block_mean(x, 4)
    assert torch.allclose(b[0, :4, :4], x[0, :4, :4].mean().expand(4, 4)) and b.shape == x.shape
    st = specular_stats(torch.linspace(0, 1, 101).reshape(1, 1, 101), np.ones((1, 101), bool))
    assert st["mean"] == pytest.approx(0.5) and st["p5"] == pytest.approx(0.05) and st["p95"] == pytest.approx(0.95)


def test_bench_fidelity_knows_every_familys_subjects():
    from dora_face.benchmarks.fidelity import family_of
    from dora_face.benchmarks.subjects import ALL_SUBJECT_NAMES, SUBJECT_NAMES

    for name, (family, _, _) in FM.bench_subjects().items():
        assert name in ALL_SUBJECT_NAMES and family_of(name) == family
    assert set(SUBJECT_NAMES) <= set(ALL_SUBJECT_NAMES) and len(set(ALL_SUBJECT_NAMES)) == len(ALL_SUBJECT_NAMES)
    assert "subsurface" in family_of("bio-sss") and family_of("ood-cycles") == "colorimetric (Cycles)"
    assert family_of("demo") == "in-distribution"


def test_a_tiny_subsurface_cycles_render_differs_from_the_opaque_one(tmp_path, template):
    """Real bpy (a child process): the SSS subject's material scatters under the surface; gt/clean holds the
    renders before the noise."""
    from dora_face.benchmarks.subjects import SSS_CYCLES, rerender_with_cycles
    from dora_face.core.capture import load_capture

    frames = {}
    for tag, sss in (("opaque", None), ("sss", SSS_CYCLES)):
        out = FM.make_family_capture(tmp_path / tag, "biophysical", 9204, FM.SSS_SUBJECT["bio-sss"][2], views=1,
                                     width=64, height=48, map_resolution=64, template=template, clean=False)
        rerender_with_cycles(out, 0.01, 9204, samples=4, subsurface=sss)
        cap = load_capture(out)
        frames[tag] = FM.clean_frame(cap, 0)
        assert frames[tag] is not None and cap.lighting.sh is None
    assert cap.meta["dora_synthetic"]["cycles"]["subsurface"] == SSS_CYCLES
    m = cap.load_mask(0)
    assert np.abs(frames["sss"] - frames["opaque"])[m].mean() > 0.01
