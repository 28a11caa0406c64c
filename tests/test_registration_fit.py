"""The registration: geometry helpers, the robust identity fit against synthetic truth, and `dora register`
end to end (landmarks projected from the true mesh, so no detector is needed)."""

from __future__ import annotations

import dataclasses
import json
import sys

import numpy as np
import pytest

from dora_face.core.capture import load_capture
from dora_face.core.cli import main as dora
from dora_face.core.mesh import load_template, read_obj
from dora_face.core.registration.correspondence import closest_points_on_triangles, load_table
from dora_face.core.registration.fit import FitSettings, RegistrationError, fit_identity, triangulate, umeyama
from dora_face.core.registration.landmarks import write_landmarks
from dora_face.core.registration.register import eye_centres
from dora_face.core.synth import SynthConfig, face_centre, make_synthetic_capture, phone_sweep


@pytest.fixture(scope="module")
def template():
    return load_template()


@pytest.fixture(scope="module")
def table():
    return load_table()


def test_table_is_complete_and_on_the_surface(template, table):
    assert table.valid.sum() >= 460
    assert (table.vertex[table.valid] < len(template.mesh.vertices)).all()
    np.testing.assert_allclose(table.bary[table.valid].sum(1), 1, atol=1e-5)
    assert (table.bary[table.valid] >= -1e-6).all()
    # well-defined features (eye corners, mouth corners) wander less than the face oval (cheek contour)
    assert max(table.sigma[[133, 362, 61, 291]]) < min(table.sigma[[234, 454]])
    # mirror symmetry of the template: left and right outer eye corners (MediaPipe 33 / 263) mirror in x
    p = table.points(template.mesh.vertices)
    assert abs(p[33, 0] + p[263, 0]) < 0.3 and abs(p[33, 1] - p[263, 1]) < 0.3


def test_closest_point_on_triangle_matches_brute_force():
    rng = np.random.default_rng(0)
    a, b, c = (rng.normal(size=(200, 3)) for _ in range(3))
    p = rng.normal(size=(200, 3)) * 2
    q, bary = closest_points_on_triangles(p, a, b, c)
    np.testing.assert_allclose(q, bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:] * c, atol=1e-9)
    assert (bary >= -1e-9).all()
    u, v = np.meshgrid(np.linspace(0, 1, 201), np.linspace(0, 1, 201))
    keep = u + v <= 1
    u, v = u[keep], v[keep]
    for i in range(0, 200, 20):
        s = a[i] + u[:, None] * (b[i] - a[i]) + v[:, None] * (c[i] - a[i])
        best = np.linalg.norm(s - p[i], axis=1).min()
        assert np.linalg.norm(q[i] - p[i]) <= best + 1e-9
        assert np.linalg.norm(q[i] - p[i]) >= best - 0.02


def test_umeyama_and_triangulation(template):
    rng = np.random.default_rng(1)
    src = rng.normal(size=(50, 3))
    from dora_face.core.registration.importers import qvec_to_rotmat

    R = qvec_to_rotmat(rng.normal(size=4))
    s, R2, t = umeyama(src, 1.7 * src @ R.T + [1, 2, 3])
    assert s == pytest.approx(1.7) and np.allclose(R2, R) and np.allclose(t, [1, 2, 3])
    cams = phone_sweep(6, np.zeros(3), rng, 320, 240)
    X = rng.normal(0, 3, (20, 3))
    obs = np.stack([c.project(X)[0] for c in cams])
    obs[2, 5] += 20  # one wrong observation (a quarter of a 320 px frame confuses the linear start: not tested)
    Y, ok = triangulate(cams, obs, np.ones((6, 20), bool))
    assert ok.all()
    assert np.abs(Y - X).max() < 1e-3


def synthetic_landmarks(table, mesh, cams, rng, noise_px=1.0, outliers=0.05):
    """What a good detector gives: the table points of the true mesh projected (hidden ones too, as MediaPipe
    guesses them), with pixel noise and a fraction of gross outliers."""
    P = table.points(mesh.vertices)
    obs = np.zeros((len(cams), 478, 2))
    obs[:, :468] = np.stack([c.project(P)[0] for c in cams]) + rng.normal(0, noise_px, (len(cams), 468, 2))
    bad = rng.random((len(cams), 468)) < outliers
    obs[:, :468][bad] += rng.uniform(-40, 40, (bad.sum(), 2))
    mask = np.zeros((len(cams), 478), bool)
    mask[:, :468] = True
    return obs, mask


def exact_settings(**kw):
    """The noise model of `synthetic_landmarks`: exact correspondences (no spread over the surface), 1 px noise
    in every view, so the identity prior at weight 1 is the Bayesian one."""
    return FitSettings(sigma_px=1.0, identity_weight=1.0, angle_scale_deg=1e9, max_view_angle=90.0, **kw)


def test_fit_reaches_the_targets_on_synthetic_truth(template, table):
    """Issue 11's target from the true cameras: mean vertex error <= 1.0 mm, p95 <= 2.5 mm over the face
    region (all 9409 vertices), with landmarks at exactly known surface points + 1 px noise + 5 % outliers of
    up to 40 px. (With MediaPipe's landmarks the error is about 3 mm: docs/capture.md.)"""
    rng = np.random.default_rng(7)
    mesh = template.random_identity(rng)
    cams = phone_sweep(16, face_centre(template, mesh), rng, 960, 720)
    obs, mask = synthetic_landmarks(table, mesh, cams, rng)
    exact = dataclasses.replace(table, sigma=np.where(table.valid, 0.0, np.inf))
    res = fit_identity(template, exact, cams, obs, mask, exact_settings(fix_scale=True))
    e = 10 * np.linalg.norm(res.vertices - mesh.vertices, axis=1)
    print(f"vertex error mean {e.mean():.3f} mm, p95 {np.percentile(e, 95):.3f} mm")
    assert e.mean() <= 1.0
    assert np.percentile(e, 95) <= 2.5
    # the mean template in the true pose is far worse: the identity fit is what gets there
    e0 = 10 * np.linalg.norm(template.mesh.vertices - mesh.vertices, axis=1)
    assert e.mean() < 0.3 * e0.mean()
    # a free scale (SfM cameras) finds the true one, the cameras being metric here
    res2 = fit_identity(template, exact, cams, obs, mask, exact_settings(fix_scale=False))
    assert res2.scale == pytest.approx(1.0, abs=0.01)


def test_fit_with_wrong_cameras_diverges_with_a_message(template, table):
    rng = np.random.default_rng(3)
    mesh = template.random_identity(rng)
    cams = phone_sweep(8, face_centre(template, mesh), rng, 640, 480)
    obs, mask = synthetic_landmarks(table, mesh, cams, rng, outliers=0)
    with pytest.raises(RegistrationError, match="diverged.*above the bound.*same order"):
        fit_identity(template, table, cams[::-1], obs, mask)


@pytest.fixture(scope="module")
def small_capture(tmp_path_factory, table):
    d = tmp_path_factory.mktemp("reg") / "cap"
    make_synthetic_capture(d, SynthConfig(seed=4, views=10, width=480, height=360, map_resolution=64, noise=0.0))
    cap = load_capture(d)
    truth = cap.mesh.vertices.copy()
    rng = np.random.default_rng(0)
    obs, _ = synthetic_landmarks(table, cap.mesh, [f.camera for f in cap.frames], rng, noise_px=0.5, outliers=0.02)
    true_masks = [cap.load_mask(i) for i in range(len(cap))]
    lm = {f.file_path: obs[i] for i, f in enumerate(cap.frames)}
    lm[cap.frames[3].file_path] = None  # a frame where the detector found no face
    write_landmarks(d / "lm.json", lm)
    return d, truth, true_masks


def _fresh(src, tmp_path):
    import shutil

    dst = tmp_path / "cap"
    shutil.copytree(src, dst)
    return dst


def test_register_command_end_to_end(small_capture, tmp_path, capsys, template):
    src, truth, true_masks = small_capture
    cap_dir = _fresh(src, tmp_path)
    rc = dora(["register", str(cap_dir), "--landmarks", str(cap_dir / "lm.json"), "--keep-scale"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "9/10 frames with a face" in out and "timings:" in out
    cap = load_capture(cap_dir)  # mesh.obj passes the ICT topology and UV checks
    e = 10 * np.linalg.norm(cap.mesh.vertices - truth, axis=1)
    e0 = 10 * np.linalg.norm(template.mesh.vertices - truth, axis=1)  # the mean template, in the true pose
    assert e.mean() < 0.6 * e0.mean(), (e.mean(), e0.mean())
    # masks: the same skin pixels as the synthetic truth's masks, up to the registration error
    for i in (0, 5, 9):
        m, t = cap.load_mask(i), true_masks[i]
        iou = (m & t).sum() / (m | t).sum()
        assert iou > 0.9, (i, iou)
    rep = json.loads((cap_dir / "registration.json").read_text())
    assert rep["frames_without_face"] == [cap.frames[3].file_path]
    used = rep["landmarks_used_per_frame"]
    assert used[3] == 0 and min(used[4:7]) > 100  # near-frontal frames carry the fit
    assert rep["frames_used"] == sum(u > 0 for u in used) >= 4


def test_register_metric_scale_from_ipd_and_from_template(small_capture, tmp_path, capsys, template):
    src, truth, _ = small_capture
    cap_dir = _fresh(src, tmp_path)
    before = json.loads((cap_dir / "transforms.json").read_text())
    assert dora(["register", str(cap_dir), "--landmarks", str(cap_dir / "lm.json"), "--ipd", "58", "--no-masks"]) == 0
    cap = load_capture(cap_dir)
    a, b = eye_centres(template, cap.mesh.vertices)
    assert 10 * np.linalg.norm(a - b) == pytest.approx(58.0, abs=0.01)
    after = json.loads((cap_dir / "transforms.json").read_text())
    k = after["dora_registration_scale"]
    p0 = np.array([f["transform_matrix"] for f in before["frames"]])[:, :3, 3]
    p1 = np.array([f["transform_matrix"] for f in after["frames"]])[:, :3, 3]
    np.testing.assert_allclose(p1, k * p0, rtol=1e-9)
    # the cameras still see the mesh where they saw the true one: reprojection of the eye centres agrees
    a0, _ = eye_centres(template, truth)
    xy_true, _ = cap.frames[0].camera.project(a0[None] * k)
    xy_reg, _ = cap.frames[0].camera.project(a[None])
    assert np.linalg.norm(xy_true - xy_reg) < 3.0
    # without --ipd: the world is scaled so the face has the template's (ICT) scale; the subject is ICT-sized
    cap2 = _fresh(src, tmp_path / "b")
    assert dora(["register", str(cap2), "--landmarks", str(cap2 / "lm.json"), "--no-masks"]) == 0
    k2 = json.loads((cap2 / "transforms.json").read_text())["dora_registration_scale"]
    assert k2 == pytest.approx(1.0, abs=0.03)


def test_register_errors_are_one_line(small_capture, tmp_path, capsys, monkeypatch):
    src, _, _ = small_capture
    cap_dir = _fresh(src, tmp_path)
    lm = json.loads((cap_dir / "lm.json").read_text())
    lm["frames"] = {k: None for k in lm["frames"]}
    (cap_dir / "none.json").write_text(json.dumps(lm))
    assert dora(["register", str(cap_dir), "--landmarks", str(cap_dir / "none.json")]) == 2
    err = capsys.readouterr().err
    assert "a face was found in only 0 of 10 frames" in err and err.strip().count("\n") == 0
    assert dora(["register", str(cap_dir), "--landmarks", str(cap_dir / "lm.json"), "--ipd", "6.3"]) == 2
    assert "in millimetres" in capsys.readouterr().err
    assert dora(["register", str(tmp_path / "nowhere")]) == 2
    assert "transforms.json is missing" in capsys.readouterr().err
    # without MediaPipe and without --landmarks: how to install it
    monkeypatch.setitem(sys.modules, "mediapipe", None)
    (cap_dir / "landmarks.json").unlink(missing_ok=True)
    assert dora(["register", str(cap_dir)]) == 2
    assert "mediapipe==0.10.14" in capsys.readouterr().err
    assert read_obj(cap_dir / "mesh.obj").vertices.shape == (9409, 3)  # the old mesh is untouched
