"""Cameras from face landmarks (`dora cameras calibrate`): the DLT start, the bundle adjustment on exact
landmarks (the solver itself), and the command end to end with MediaPipe on a small synthetic capture
(skipped where the capture extra is absent). Camera errors are measured after the similarity that best
maps the estimated cameras onto the true ones (calibrate.camera_errors)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from dora_face.core.mesh import load_template
from dora_face.core.registration.calibrate import bundle_adjust, camera_errors, dlt_pose, sweep_outliers
from dora_face.core.registration.correspondence import load_table
from dora_face.core.synth import face_centre, phone_sweep

torch.set_num_threads(1)


def test_dlt_pose_recovers_an_exact_pose():
    rng = np.random.default_rng(3)
    X = rng.normal(0, 5, (60, 3))
    cam = phone_sweep(5, np.zeros(3), rng, 640, 480)[1]
    uv, _ = cam.project(X)
    R, t = dlt_pose(X, uv, cam.fl_x, cam.cx, cam.cy)
    assert np.allclose(R, cam.w2c[:3, :3], atol=1e-6) and np.allclose(t, cam.w2c[:3, 3], atol=1e-5)


def test_sweep_outliers_finds_the_one_pose_off_the_path():
    rng = np.random.default_rng(4)
    cams = [c.c2w for c in phone_sweep(14, np.zeros(3), rng, 640, 480)]
    assert sweep_outliers(cams, 15.0) == []
    for k in (0, 6, 13):  # an end, the middle, the other end
        bad = [c.copy() for c in cams]
        a = np.radians(25)
        bad[k][:3, :3] = bad[k][:3, :3] @ np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
        found = sweep_outliers(bad, 15.0)
        assert [i for i, _ in found] == [k], (k, found)


def test_bundle_adjustment_on_exact_landmarks_recovers_cameras_and_focal():
    """Table points of a random identity, projected by a sweep's cameras with 0.5 px noise: what is left is
    the identity prior's pull (the shape and the focal length trade against each other)."""
    t, table = load_template(), load_table()
    rng = np.random.default_rng(7)
    mesh = t.random_identity(rng)
    cams = phone_sweep(16, face_centre(t, mesh), rng, 640, 480)
    P = table.points(mesh.vertices)
    obs = np.stack([c.project(P)[0] for c in cams]) + rng.normal(0, 0.5, (len(cams), len(P), 2))
    cal = bundle_adjust(t, table, obs, np.ones(obs.shape[:2], bool), 640, 480)
    e = camera_errors([cal.c2w(i) for i in range(len(cams))], [c.c2w for c in cams])
    f_err = abs(cal.focal / cams[0].fl_x - 1)
    print(f"rotation {e['rotation_deg'].mean():.2f} deg (max {e['rotation_deg'].max():.2f}), centre "
          f"{10 * e['centre'].mean():.2f} mm, focal {100 * f_err:.1f} %, residual {np.median(cal.residual_px):.2f} px")
    assert e["rotation_deg"].max() < 1.5 and 10 * e["centre"].mean() < 4.0 and f_err < 0.06
    assert np.median(cal.residual_px) < 1.5


def test_calibrate_keeps_cameras_from_elsewhere_unless_forced(tmp_path, capsys):
    from dora_face.core.cli import main as dora
    from dora_face.core.fileio import write_image_8bit

    write_image_8bit(tmp_path / "image" / "00000.png", np.zeros((48, 64, 3), np.float32))
    (tmp_path / "transforms.json").write_text('{"frames": []}')
    assert dora(["cameras", "calibrate", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "already holds cameras" in err and "--force" in err
    assert (tmp_path / "transforms.json").read_text() == '{"frames": []}'


def test_calibrate_empty_capture_names_the_folder(tmp_path, capsys):
    from dora_face.core.cli import main as dora

    assert dora(["cameras", "calibrate", str(tmp_path)]) == 2
    assert f"{tmp_path / 'image'}: there are no frames" in capsys.readouterr().err


@pytest.mark.skipif(__import__("importlib").util.find_spec("mediapipe") is None,
                    reason="MediaPipe is in the capture extra (pip install -e '.[capture]')")
def test_calibrate_with_mediapipe_on_a_synthetic_sweep(tmp_path, capsys):
    """The whole command on rendered frames: a frame without a face is dropped and named; the cameras of the
    others, after a similarity to the truth, are within the bounds measured for this fallback."""
    from dora_face.core.capture import load_capture
    from dora_face.core.cli import main as dora
    from dora_face.core.fileio import write_image_8bit
    from dora_face.core.synth import SynthConfig, make_synthetic_capture

    src = tmp_path / "synth"
    make_synthetic_capture(src, SynthConfig(seed=21, views=12, width=640, height=480, map_resolution=64))
    truth = load_capture(src, with_mesh=False)
    d = tmp_path / "cap"
    shutil.copytree(src / "image", d / "image")
    shutil.copy(src / "transforms.json", d / "transforms.json")  # the true cameras: replaced with --force
    write_image_8bit(d / "image" / "00099.png", np.zeros((480, 640, 3), np.float32))
    assert dora(["cameras", "calibrate", str(d), "--force"]) == 0
    out = capsys.readouterr().out
    assert f"no face found in {d / 'image' / '00099.png'}" in out
    cap = load_capture(d, with_mesh=False)  # transforms.json follows the contract
    rep = json.loads((d / "calibration.json").read_text())
    assert "image/00099.png" not in [f.file_path for f in cap.frames]
    assert len(cap.frames) == rep["frames_posed"] >= 6
    # a bare face: SfM (where pycolmap is installed) registers too few frames, and the landmarks take over
    assert rep["method"] == "landmarks" and ("fell back" in rep["sfm"] or "pycolmap not installed" in rep["sfm"])
    assert f"{rep['frames_posed']}/13 frames posed from the face landmarks" in out
    true = {f.file_path: f.camera for f in truth.frames}
    e = camera_errors([f.camera.c2w for f in cap.frames], [true[f.file_path].c2w for f in cap.frames])
    f_err = cap.frames[0].camera.fl_x / truth.frames[0].camera.fl_x - 1
    rot, ctr = e["rotation_deg"], 10 * e["centre"]
    print(f"{len(cap.frames)} frames: rotation median {np.median(rot):.2f} deg (mean {rot.mean():.2f}, max "
          f"{rot.max():.2f}), centre median {np.median(ctr):.1f} mm (mean {ctr.mean():.1f}, max {ctr.max():.1f}), "
          f"focal {100 * f_err:+.1f} %, residual {rep['residual_px']['median']:.2f} px")
    # measured (seed 21, 8 of 13 frames): rotation median 4.6 deg, mean 7.3 (one frame 26 deg off: frames of an
    # image folder have no order, so the sweep check of video frames does not apply), centre median 17 mm, focal
    # -19 %: MediaPipe's landmarks pull the focal length short and the pitch flat (docs/capture.md)
    assert rep["residual_px"]["median"] < 4.0
    assert np.median(rot) < 7.0 and np.median(ctr) < 30.0 and abs(f_err) < 0.35
