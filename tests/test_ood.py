"""The out-of-distribution benchmark's parts: the independent skin model, its subjects, the noise estimator and
the chi^2 of maps (benchmarks/, core/evaluate.py)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from dora_face.benchmarks.ood_skin import (NORMAL_DEG_RANGE, SPECULAR_RANGE, face_layout, lab_to_linear_rgb,
                                           ood_maps, ood_subject, sample_params)
from dora_face.benchmarks.subjects import BENCH_SEEDS, BENCH_SUBJECTS, DEV_SEEDS, make_ood_capture

REPO = Path(__file__).resolve().parents[1]


def luminance(m) -> torch.Tensor:
    w = torch.tensor([0.2126, 0.7152, 0.0722]).view(3, 1, 1)
    return (m.diffuse * w).sum(0)


@pytest.fixture(scope="module")
def face_mask(template):
    lay = face_layout(template, 128, 0)
    return (lay.skin > 0.5).numpy()


def test_the_generator_is_deterministic_per_seed(template):
    a = ood_maps(11, 64, template)
    b = ood_maps(11, 64, template)
    c = ood_maps(12, 64, template)
    for x, y in ((a.diffuse, b.diffuse), (a.specular, b.specular), (a.normal, b.normal)):
        assert torch.equal(x, y)
    assert (a.diffuse - c.diffuse).abs().mean() > 1e-3
    assert sample_params(11) == sample_params(11)


def test_maps_are_valid_and_cover_light_to_very_dark_skin(template, face_mask):
    light = ood_maps(1, 128, template, tone=0.0)
    dark = ood_maps(1, 128, template, tone=1.0)
    for m in (light, dark):
        assert m.diffuse.min() >= 0 and m.diffuse.max() <= 1
        assert torch.allclose(m.normal.norm(dim=0), torch.ones(128, 128), atol=1e-4)
        assert (m.normal[2] > 0).all()
    y_light = float(luminance(light).numpy()[face_mask].mean())
    y_dark = float(luminance(dark).numpy()[face_mask].mean())
    assert y_light > 0.3, y_light
    assert y_dark < 0.04, y_dark
    # skin-coloured: red above green above blue on the face
    for m in (light, dark):
        r, g, b = (float(m.diffuse[k].numpy()[face_mask].mean()) for k in range(3))
        assert r > g > b


def test_specular_spans_0_15_to_0_9_and_normal_detail_hits_its_target(template, face_mask):
    specs = []
    for seed, deg in ((21, 0.5), (22, 4.0), (23, 1.7)):
        m, p = ood_subject(seed, 128, template, params=sample_params(seed, normal_deg=deg))
        s = m.specular[0].numpy()
        assert s.min() >= SPECULAR_RANGE[0] - 1e-6 and s.max() <= SPECULAR_RANGE[1] + 1e-6
        specs.append(s[face_mask])
        ang = np.degrees(np.arccos(np.clip(m.normal[2].numpy(), -1, 1)))
        lay = face_layout(template, 128, seed)
        got = float(ang[(lay.skin > 0.5).numpy()].mean())
        assert abs(got - deg) < 0.05 * deg, (got, deg)
    s = np.concatenate(specs)
    assert np.percentile(s, 0.5) < 0.2 and np.percentile(s, 99.5) > 0.7, np.percentile(s, [0.5, 99.5])
    assert NORMAL_DEG_RANGE == (0.5, 4.0)


def test_statistics_differ_from_the_priors_procedural_skin(template, face_mask):
    from dora_face.core.skin import generate_subject

    proc = [generate_subject(1_000_000 + s, 128, template) for s in range(3)]
    ood = [ood_maps(30 + s, 128, template) for s in range(3)]
    p_spec = np.concatenate([m.specular[0].numpy()[face_mask] for m in proc])
    o_spec = np.concatenate([m.specular[0].numpy()[face_mask] for m in ood])
    # wider and higher-reaching specular than the prior's skin
    assert o_spec.std() > 1.5 * p_spec.std(), (o_spec.std(), p_spec.std())
    assert np.percentile(o_spec, 95) > np.percentile(p_spec, 95) + 0.1
    # the normal detail's range reaches far beyond the procedural skin's (about 0.8 deg)
    strong = ood_subject(40, 128, template, params=sample_params(40, normal_deg=4.0))[0]
    ang = lambda m: float(np.degrees(np.arccos(np.clip(m.normal[2].numpy(), -1, 1)))[face_mask].mean())
    assert ang(strong) > 3 * max(ang(m) for m in proc)


def test_features_sit_where_the_landmarks_put_them(template):
    p = sample_params(50, tone=0.3)
    p.makeup = "none"
    m, _ = ood_subject(50, 256, template, params=p)
    lay = face_layout(template, 256, 50)
    lips = (lay.lips > 0.8).numpy()
    brows = (lay.brows > 0.8).numpy()
    cheeks = (lay.cheeks > 0.8).numpy() & ~lips
    d = m.diffuse.numpy()
    redness = lambda sel: float((d[0][sel] / d[1][sel]).mean())
    assert redness(lips) > redness(cheeks) * 1.1  # lips are redder than the cheeks
    assert float(luminance(m).numpy()[brows].mean()) < 0.7 * float(luminance(m).numpy()[cheeks].mean())


def test_lab_conversion_white_and_black():
    lab = torch.tensor([[100.0, 0.0], [0.0, 0.0], [0.0, 0.0]], dtype=torch.float64)
    rgb = lab_to_linear_rgb(lab)
    assert torch.allclose(rgb[:, 0], torch.ones(3, dtype=torch.float64), atol=2e-3)
    assert torch.allclose(rgb[:, 1], torch.zeros(3, dtype=torch.float64), atol=1e-6)


def test_seed_tables():
    assert len(BENCH_SUBJECTS) >= 3 and not set(BENCH_SEEDS) & set(DEV_SEEDS)
    tones = sorted(v[1] for v in BENCH_SUBJECTS.values())
    assert tones[0] < 0.15 and tones[-1] > 0.85
    assert any(v[3] == "cycles" for v in BENCH_SUBJECTS.values())


# ============================================================================ subjects, noise, chi^2


@pytest.fixture(scope="module")
def ood_capture(tmp_path_factory, template):
    out = tmp_path_factory.mktemp("ood") / "capture"
    return make_ood_capture(out, DEV_SEEDS[0], views=6, width=96, height=72, map_resolution=64, template=template)


def test_a_tiny_subject_is_a_valid_capture(ood_capture):
    from dora_face.core.capture import load_capture
    from dora_face.core.maps import read_maps

    cap = load_capture(ood_capture)
    assert len(cap) == 6 and cap.lighting.complete
    assert cap.load_image(0).shape == (72, 96, 3) and cap.load_mask(0).any()
    meta = cap.meta["dora_synthetic"]
    assert meta["noise_model"] == "gaussian" and meta["noise"] == 0.01 and meta["texture"] == "benchmarks/ood_skin.py"
    gt = read_maps(cap.gt_dir)
    assert gt.resolution == 64
    assert (cap.gt_dir / "ood_params.json").is_file()


def smooth_frame(h=120, w=160):
    y, x = np.mgrid[0:h, 0:w] / np.array([h, w]).reshape(2, 1, 1)
    base = 0.4 + 0.2 * x + 0.1 * np.sin(3 * y) + 0.05 * np.cos(5 * x * y)
    return np.stack([base, 0.8 * base, 0.6 * base], -1)


@pytest.mark.parametrize("sigma", [0.01, 0.03])
def test_the_noise_estimator_recovers_a_known_sigma(sigma):
    rng = np.random.default_rng(4)
    frames, masks = [], []
    for k in range(3):
        f = smooth_frame()
        f = np.round(np.clip(f + sigma * rng.standard_normal(f.shape), 0, 1) * 255) / 255  # 8-bit, as in a PNG
        m = np.zeros(f.shape[:2], bool)
        m[10:100, 20 + k:140] = True
        f[~m] = 0.0  # a black background outside the mask must not matter
        frames.append(f)
        masks.append(m)
    from dora_face.core.evaluate import estimate_noise_sigma

    want = math.sqrt(sigma**2 + (1 / 255) ** 2 / 12)
    got = estimate_noise_sigma(frames, masks)
    assert abs(got - want) < 0.08 * want, (got, want)
    assert estimate_noise_sigma([smooth_frame()], None) < 0.1 * sigma  # no noise: about nothing


def test_chi2_is_one_for_the_true_maps_and_larger_for_wrong_ones(ood_capture):
    from dora_face.core.capture import load_capture
    from dora_face.core.evaluate import chi2_of_maps, estimate_noise_sigma, known_noise_sigma
    from dora_face.core.maps import Maps, read_maps

    cap = load_capture(ood_capture)
    gt = read_maps(cap.gt_dir)
    frames = list(range(len(cap)))
    assert known_noise_sigma(cap) == pytest.approx(math.sqrt(0.01**2 + (1 / 255) ** 2 / 12))
    r = chi2_of_maps(cap, gt, cap.lighting, frames)
    assert r["sigma_source"].startswith("known")
    assert 0.93 < r["chi2"] < 1.07, r
    wrong = Maps(gt.diffuse * 0.9, gt.specular, gt.normal, gt.roughness)
    assert chi2_of_maps(cap, wrong, cap.lighting, frames)["chi2"] > 2.0
    flat = Maps.constant(64, diffuse=tuple(float(v) for v in gt.diffuse.mean((1, 2))))
    assert chi2_of_maps(cap, flat, cap.lighting, frames)["chi2"] > 5.0
    # the estimate from the frames is near the known noise (texture pushes it up a little)
    est = estimate_noise_sigma([cap.load_image(i) for i in frames], [cap.load_mask(i) for i in frames])
    assert 0.8 * r["sigma"] < est < 1.6 * r["sigma"], (est, r["sigma"])


def test_chi2_with_the_shot_noise_model_of_the_demo_subjects(tiny_capture_dir):
    from dora_face.core.capture import load_capture
    from dora_face.core.evaluate import chi2_of_maps
    from dora_face.core.maps import read_maps

    cap = load_capture(tiny_capture_dir)
    r = chi2_of_maps(cap, read_maps(cap.gt_dir), cap.lighting, list(range(len(cap))))
    assert r["sigma_source"].startswith("known")
    assert 0.9 < r["chi2"] < 1.1, r


def test_the_extension_zip_leaves_the_benchmarks_out():
    import importlib.util

    spec = importlib.util.spec_from_file_location("build_extension", REPO / "scripts" / "build_extension.py")
    be = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(be)
    patterns = be.read_manifest(REPO)["build"]["paths_exclude_pattern"]
    names = [rel for _, rel in be.list_files(REPO, patterns)]
    assert "core/evaluate.py" in names
    assert not any(n.startswith("benchmarks/") for n in names)


# ============================================================================ dora bench fidelity


def test_bench_fidelity_refuses_an_unknown_subject_with_one_line(tmp_path, capsys):
    from dora_face.core.cli import main

    code = main(["bench", "fidelity", "--work", str(tmp_path), "--subjects", "demo,nobody"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "nobody" in err[0] and "ood-light" in err[0]
    assert not (tmp_path / "subjects").exists()  # refused before any work


def test_bench_without_the_benchmarks_says_in_one_line_that_they_need_a_checkout(monkeypatch, capsys):
    """The extension zip and a wheel without benchmarks/ have no `dora_face.commands` entry point for bench."""
    import importlib.metadata

    from dora_face.core.cli import main

    monkeypatch.setattr(importlib.metadata, "entry_points", lambda **kw: [])
    assert main(["bench", "fidelity"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "benchmarks need a source checkout" in err[0] and "pip install -e ." in err[0]


def test_bench_comes_from_the_benchmarks_entry_point_not_from_core():
    """`dora bench` is benchmarks/bench.py's, found through the installed entry point (pip install -e .)."""
    import importlib.metadata

    from dora_face.benchmarks import bench
    from dora_face.core.cli import PLUGIN_GROUP, build_parser

    (ep,) = [e for e in importlib.metadata.entry_points(group=PLUGIN_GROUP) if e.name == "bench"]
    assert ep.load() is bench.add_commands
    parser = build_parser()
    assert "bench" not in parser.missing
    assert parser.parse_args(["bench", "render"]).func is bench._cmd_bench
    assert not (REPO / "core" / "bench.py").exists() and not (REPO / "core" / "prior" / "import_benchmark.py").exists()


def test_fidelity_table_has_every_figure():
    from dora_face.benchmarks.fidelity import format_table

    row = {"subject": "ood-light", "method": "dps", "heldout_psnr": 37.3, "heldout_ssim": 0.953,
           "truth_half_heldout_psnr": 45.6, "diffuse_psnr_srgb": 29.5, "diffuse_psnr_linear": 25.9,
           "specular_psnr": 15.9, "normal_angle_deg": 3.15, "flat_normal_angle_deg": 2.02, "chi2": 2.3,
           "chi2_true_maps": 1.0, "wall_s": 480.0, "peak_rss_gb": 4.2, "specular_psnr_level_only": 20.7,
           "normal_angle_truth_band_limited": 1.21}
    t = format_table([row])
    for s in ("37.30 dB / 0.953", "45.60 dB", "29.50 dB", "25.90 dB", "15.90 dB (20.70)", "3.15 deg (2.02; 1.21)",
              "2.30 (1.00)", "8.0 min", "4.20 GB"):
        assert s in t, s


def test_map_references_give_the_level_only_specular_and_the_band_limited_truth():
    """The two scales printed beside each row: a constant specular at the truth's mean (its PSNR is the
    truth's own spread), and the true normals through the run's band limit (zero without one)."""
    import torch.nn.functional as F

    from dora_face.benchmarks.fidelity import map_references
    from dora_face.core.maps import Maps

    n = 64
    g = torch.Generator().manual_seed(0)
    spec = (0.4 + 0.1 * torch.randn(1, n, n, generator=g)).clamp(0, 1)
    normal = F.normalize(torch.cat([0.05 * torch.randn(2, n, n, generator=g), torch.ones(1, n, n)]), dim=0)
    gt = Maps(diffuse=torch.full((3, n, n), 0.3), specular=spec, normal=normal, roughness=torch.full((1, n, n), 0.4))
    obs = np.ones((n, n), bool)
    obs[:8] = False
    ref = map_references(gt, obs, {"normal_band": 0.5, "pixel_footprint_texels": 2.0})
    s = spec[0].numpy()[obs]
    assert abs(ref["specular_psnr_level_only"] - (-10 * np.log10(s.astype(np.float64).var()))) < 1e-4
    assert 19.0 < ref["specular_psnr_level_only"] < 21.0  # std 0.1: about 20 dB
    flat = float(torch.rad2deg(torch.acos(normal[2].clamp(max=1))).numpy()[obs].mean())
    assert 0.2 * flat < ref["normal_angle_truth_band_limited"] < flat  # white detail: mostly lost, not all
    none = map_references(gt, obs, {"normal_band": 0.0, "pixel_footprint_texels": 2.0})
    assert none["normal_angle_truth_band_limited"] < 1e-2


def test_a_tiny_cycles_subject_has_unknown_ambient_and_looks_like_the_model_render(tmp_path, template):
    """Real bpy (a child process): the frames come from Cycles with an HDRI ambient, lighting.json has no sh."""
    from dora_face.core.capture import load_capture
    from dora_face.core.evaluate import psnr
    from dora_face.core.fileio import read_json
    from dora_face.core.maps import read_maps
    from dora_face.core.reconstruct import render_views

    out = make_ood_capture(tmp_path / "cyc", DEV_SEEDS[1], views=2, width=96, height=72, map_resolution=64,
                           renderer="cycles", template=template, cycles_samples=16)
    cap = load_capture(out)
    assert cap.lighting.flash_intensity is not None and cap.lighting.sh is None and not cap.lighting.complete
    assert not (out / ".incomplete").exists()
    assert cap.meta["dora_synthetic"]["cycles"]["hdri"] == "interior"
    gt_light = read_json(out / "gt" / "lighting.json")
    assert "sh" in gt_light and "ambient_truth" in gt_light
    from dora_face.core.capture import Lighting

    model = render_views(read_maps(cap.gt_dir), cap, [0, 1], Lighting.from_json(gt_light))
    for i in (0, 1):
        img, m = cap.load_image(i), cap.load_mask(i)
        p = psnr(model[i], img, m)
        assert 18.0 < p < 45.0, p  # the same face under the same flash, but another ambient and renderer


def test_bench_fidelity_reuses_a_cached_reconstruction_only_from_the_same_code(tmp_path, monkeypatch):
    """A changed default must be measured, not answered by a result the old code made."""
    from dora_face.benchmarks import fidelity as fb
    from dora_face.benchmarks import cases
    from dora_face.core.fileio import write_json

    out = tmp_path / "recon" / "s_dps_64_default_20"
    calls = []

    def fake_run_case(fn, kw):
        calls.append(kw["out"])
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "report.json", {"settings": {"method": "dps", "views": 20, "steps": 50}, "resolution": 64})

    monkeypatch.setattr(cases, "run_case", fake_run_case)
    fb.run_reconstruction(tmp_path, out, "dps", 64, None, 20, rerun=False)
    assert len(calls) == 1  # nothing cached: made
    fb.run_reconstruction(tmp_path, out, "dps", 64, None, 20, rerun=False)
    assert len(calls) == 1  # same code, same settings: reused
    (out.parent / f"{out.name}.code").write_text("another version\n")
    fb.run_reconstruction(tmp_path, out, "dps", 64, None, 20, rerun=False)
    assert len(calls) == 2  # made by other code: made again
    assert len(fb.code_fingerprint()) == 64 and fb.code_fingerprint() == fb.code_fingerprint()


def test_run_case_returns_the_result_and_a_dead_case_ends_with_its_exit_code():
    """A benchmark case runs in a fresh process: what it puts on the queue comes back; one that dies without
    a result ends the benchmark with a message, instead of waiting for ever."""
    import multiprocessing.queues
    import sys

    from dora_face.benchmarks import cases

    assert cases.run_case(multiprocessing.queues.Queue.put, {"a": 1}) == {"a": 1}
    with pytest.raises(SystemExit, match="ended without a result"):
        cases.run_case(sys.exit)  # the child exits (code 1) before it puts anything
