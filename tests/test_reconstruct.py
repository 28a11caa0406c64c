import json
from dora_face.core import resources
import threading

import numpy as np
import pytest
import torch

from dora_face.core import api
from dora_face.core.cli import main as cli_main
from dora_face.core.errors import Cancelled, CaptureError, SettingsError
from dora_face.core.evaluate import evaluate
from dora_face.core.maps import read_maps
from dora_face.core.reconstruct import OUTPUT_FILES


@pytest.fixture(scope="module")
def tiny_prior(tmp_path_factory):
    """An untrained tiny prior for 64^2 maps: enough to exercise the DPS plumbing in seconds."""
    from dora_face.core.prior.checkpoint import save_prior
    from dora_face.core.prior.config import get_config
    from dora_face.core.prior.edm import Prior

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("prior") / "tiny.safetensors"
    save_prior(Prior(get_config("tiny", map_resolution=64)), path)
    return path


def cfg(capture, out, prior, **kw):
    # one posterior sample unless a test asks for more (the default, 2, doubles every loss curve)
    base = dict(capture=capture, out=out, prior=prior, views=5, holdout=2, steps=3, patch=32, pad=8,
                posterior_samples=1)
    base.update(kw)
    return api.ReconstructConfig(**base)


def test_dps_writes_exactly_the_contract_files(tiny_capture_dir, tiny_prior, tmp_path):
    events = []
    res = api.reconstruct(cfg(tiny_capture_dir, tmp_path / "out", tiny_prior, preview_every=1), events.append)
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert names == sorted(OUTPUT_FILES)
    maps = read_maps(tmp_path / "out")
    assert maps.resolution == 64  # the prior's map resolution by default
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert len(rep["loss_curve"]) == 3 and rep["settings"]["p"] == 32 and rep["views"]["holdout"]
    assert set(rep["views"]["train"]).isdisjoint(rep["views"]["holdout"])
    # the report's peak is this process's (the run is in-process): torch's own size at least, and no more than
    # the peak now; the stages are disjoint parts of the run (warm start and refinement are parts of sampling)
    now_gb = resources.peak_rss_bytes() / 1024.0**3
    assert 0.1 < rep["peak_rss_gb"] <= now_gb, (rep["peak_rss_gb"], now_gb)
    t = rep["timings_s"]
    stages = ("load", "raster", "lighting", "sample", "write")
    assert set(t) <= {*stages, "warm_start", "refine", "total"} and {"load", "sample", "write"} <= set(t), t
    assert 0 < sum(t[k] for k in stages if k in t) <= t["total"] and t.get("refine", 0.0) <= t["sample"], t
    stages = [e.stage for e in events]
    assert stages[0] == "load" and stages[-1] == "done" and stages.count("sample") == 3
    assert any(e.preview is not None and e.preview.dtype == np.uint8 for e in events)
    assert res.files["diffuse_albedo.png"].is_file()


def test_same_seed_gives_the_same_maps(tiny_capture_dir, tiny_prior, tmp_path):
    api.reconstruct(cfg(tiny_capture_dir, tmp_path / "a", tiny_prior, seed=1))
    api.reconstruct(cfg(tiny_capture_dir, tmp_path / "b", tiny_prior, seed=1))
    for f in ("diffuse_albedo.png", "specular_albedo.png", "normal.png"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes()


def test_cancel_mid_run_leaves_no_final_files(tiny_capture_dir, tiny_prior, tmp_path):
    ev = threading.Event()

    def progress(p):
        if p.stage == "sample" and p.step == 1:
            ev.set()

    out = tmp_path / "out"
    with pytest.raises(Cancelled):
        api.reconstruct(cfg(tiny_capture_dir, out, tiny_prior), progress, ev)
    assert not out.exists() or list(out.iterdir()) == []


def test_existing_results_are_kept_unless_forced(tiny_capture_dir, tiny_prior, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.txt").write_text("user data")
    with pytest.raises(SettingsError, match="--force"):
        api.reconstruct(cfg(tiny_capture_dir, out, tiny_prior))
    assert (out / "mine.txt").read_text() == "user data"
    api.reconstruct(cfg(tiny_capture_dir, out, tiny_prior, force=True))
    assert (out / "mine.txt").read_text() == "user data" and (out / "normal.exr").is_file()


def test_optimize_baseline_fits_the_frames(tiny_capture_dir, tmp_path):
    c = cfg(tiny_capture_dir, tmp_path / "opt", None, method="optimize", steps=60, resolution=64)
    res = api.reconstruct(c)
    curve = res.report["loss_curve"]
    assert curve[-1] < 0.5 * curve[0]
    m = evaluate(tiny_capture_dir, tmp_path / "opt")
    assert m["psnr"] > 20 and m["diffuse_psnr"] > 15


def test_missing_lighting_is_estimated_and_written(tiny_capture_dir, tmp_path):
    import shutil

    cap = tmp_path / "cap"
    shutil.copytree(tiny_capture_dir, cap, ignore=shutil.ignore_patterns(".dora_cache"))
    truth = json.loads((cap / "lighting.json").read_text())
    (cap / "lighting.json").write_text(json.dumps({"flash_intensity": truth["flash_intensity"]}))
    res = api.reconstruct(cfg(cap, tmp_path / "out", None, method="optimize", steps=5, resolution=64))
    lt = json.loads((tmp_path / "out" / "lighting.json").read_text())
    assert res.report["lighting"]["source"] == "estimated" and "sh" in res.report["lighting"]["estimated"]
    sh, sh_true = np.array(lt["sh"]), np.array(truth["sh"])
    # the dominant terms (constant and the one-sided x term) are recovered
    assert abs(sh[0] - sh_true[0]).max() < 0.1
    assert np.sign(sh[3, 0]) == np.sign(sh_true[3, 0])


@pytest.mark.parametrize("argv,fragment", [
    (["--pad", "40", "--patch", "32"], "--pad"),
    (["--views", "30"], "30 views"),
    (["--method", "dps", "--zeta", "-1"], "--zeta"),
    (["--resolution", "100"], "power of two"),
])
def test_cli_bad_settings_are_one_line_errors(tiny_capture_dir, tiny_prior, tmp_path, capsys, argv, fragment):
    rc = cli_main(["reconstruct", str(tiny_capture_dir), "--out", str(tmp_path / "o"), "--prior", str(tiny_prior),
                   "--steps", "1"] + argv)
    err = capsys.readouterr().err
    assert rc == 2 and fragment in err and "Traceback" not in err and err.count("\n") == 1


def test_cli_prior_for_another_layout_is_refused(tiny_capture_dir, tmp_path, capsys):
    from dora_face.core.prior.checkpoint import save_prior
    from dora_face.core.prior.config import get_config
    from dora_face.core.prior.edm import Prior

    bad = tmp_path / "other.safetensors"
    save_prior(Prior(get_config("tiny", map_resolution=64, layout="rgb-only-v0")), bad)
    rc = cli_main(["reconstruct", str(tiny_capture_dir), "--out", str(tmp_path / "o"), "--prior", str(bad),
                   "--views", "4"])
    assert rc == 2 and "channel layout" in capsys.readouterr().err


def test_cli_missing_capture(tmp_path, capsys):
    rc = cli_main(["reconstruct", str(tmp_path / "none"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "does not exist" in err


def test_evaluate_reports_held_out_and_map_metrics(tiny_capture_dir, tiny_prior, tmp_path):
    api.reconstruct(cfg(tiny_capture_dir, tmp_path / "r", tiny_prior))
    m = evaluate(tiny_capture_dir, tmp_path / "r")
    assert m["image_metrics_on"] == "held-out views" and len(m["per_view"]) == 2
    for k in ("psnr", "ssim", "diffuse_psnr", "specular_psnr", "normal_angle_deg", "seam_score_diffuse"):
        assert np.isfinite(m[k]), k


def test_seam_score_sees_a_step_at_a_patch_border_and_not_in_smooth_noise():
    from dora_face.core.evaluate import patch_borders, seam_score

    n = 256
    report = {"settings": {"p": 64, "p_pad": 8}}
    borders = patch_borders(n, report)
    assert {120, 128, 136} <= set(borders)  # an inner tile boundary and the window edges around it
    g = torch.Generator().manual_seed(0)
    smooth = torch.nn.functional.avg_pool2d(torch.rand(3, n + 6, n + 6, generator=g)[None], 7, 1)[0]
    mask = np.ones((n, n), bool)
    s0 = seam_score(smooth, borders, mask)
    assert 0.8 < s0 < 1.2
    # independent patches: every 64x64 tile carries its own small offset
    tiles = 0.05 * torch.randn(3, n // 64, n // 64, generator=g)
    stepped = smooth + tiles.repeat_interleave(64, 1).repeat_interleave(64, 2)
    assert seam_score(stepped, borders, mask) > 1.3  # the 10% target would flag it
    # unobserved texels do not count
    mask[:, :] = False
    mask[4:60, 4:60] = True
    assert seam_score(stepped, borders, mask) == pytest.approx(seam_score(smooth, borders, mask), rel=1e-6)


# ---------------------------------------------------------------------------- fidelity: chi^2, refinement, confidence


def test_confidence_map_chi2_and_preview_are_written(tiny_capture_dir, tiny_prior, tmp_path):
    from dora_face.core.fileio import read_image

    res = api.reconstruct(cfg(tiny_capture_dir, tmp_path / "out", tiny_prior))
    conf = read_image(tmp_path / "out" / "confidence.png")
    assert conf.shape[:2] == (64, 64) and float(conf.min()) < 0.25 and float(conf.max()) > 0.5
    assert len(np.unique(conf)) > 256  # 16-bit, not 8
    fit = res.report["fit"]
    assert fit["noise_source"].startswith("known") and 0 < fit["noise_sigma"] < 0.05
    assert np.isfinite(fit["chi2"]) and fit["chi2"] > 0 and fit["n_values"] > 0
    prev = read_image(tmp_path / "out" / "preview.png")
    assert prev.shape[1] == 4 * prev.shape[0] // 2  # diffuse, specular, normal, confidence


def test_refinement_brings_chi2_down(tiny_capture_dir, tiny_prior, tmp_path):
    res = api.reconstruct(cfg(tiny_capture_dir, tmp_path / "r", tiny_prior, refine=40))
    fit = res.report["fit"]
    assert fit["chi2"] < 0.6 * fit["chi2_dps"]  # measured 307 vs 608 with the untrained tiny prior
    assert res.report["settings"]["refine"] == 40 and len(res.report["loss_curve"]) == 3


def test_posterior_mean_is_the_consensus_of_the_samples(tiny_capture_dir, tiny_prior, tmp_path):
    from dora_face.core import consistency as C
    from dora_face.core.fileio import linear_to_srgb
    from dora_face.core.maps import maps_to_model, model_to_maps

    plain = dict(refine=0, fill_below=0.0)  # the combination itself, before the (nonlinear) refinement
    a = api.reconstruct(cfg(tiny_capture_dir, tmp_path / "a", tiny_prior, seed=1, **plain))
    b = api.reconstruct(cfg(tiny_capture_dir, tmp_path / "b", tiny_prior, seed=2, **plain))
    m = api.reconstruct(cfg(tiny_capture_dir, tmp_path / "m", tiny_prior, seed=1, posterior_samples=2, **plain))
    d = lambda r: linear_to_srgb(read_maps(r.out_dir).diffuse)
    da, db, dm = d(a), d(b), d(m)
    # the diffuse channels' consensus depends on the diffuse channels only (the band limit touches the normals)
    xs = torch.stack([maps_to_model(read_maps(r.out_dir)) for r in (a, b)])
    dc = linear_to_srgb(model_to_maps(C.consensus_mean(xs)).diffuse)
    inside = ((da > 0.01) & (da < 0.99) & (db > 0.01) & (db < 0.99))  # no clamping at the ends
    torch.testing.assert_close(dm[inside], dc[inside], rtol=0, atol=2e-3)
    assert float((dm - (da + db) / 2)[inside].abs().max()) > 0.02  # not the plain mean: detail was shrunk
    assert m.report["fit"]["sample_spread"] > 0 and len(m.report["loss_curve"]) == 6


def test_warm_start_samples_from_its_sigma(tiny_capture_dir, tiny_prior, tmp_path):
    res = api.reconstruct(cfg(tiny_capture_dir, tmp_path / "w", tiny_prior, warm_start=1.5, steps=4))
    assert res.report["settings"]["sigma_max"] == pytest.approx(1.5)
    assert len(res.report["loss_curve"]) == 4 and "warm_start" in res.report["timings_s"]


def test_bad_fidelity_settings_are_one_line_errors(tiny_capture_dir, tiny_prior, tmp_path, capsys):
    rc = cli_main(["reconstruct", str(tiny_capture_dir), "--out", str(tmp_path / "o"), "--prior", str(tiny_prior),
                   "--posterior-samples", "0"])
    err = capsys.readouterr().err
    assert rc == 2 and "--posterior-samples" in err and err.count("\n") == 1
