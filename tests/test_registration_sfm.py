"""Cameras by SfM (`dora cameras calibrate --method sfm|auto`, core/registration/sfm.py), with the real pycolmap
on small synthetic sweeps: on a textured backdrop the cameras meet issue 11's target after a similarity to the
truth; on a bare face SfM registers too few frames and `auto` falls back to the landmarks (landmarks given as
a file: table points of the true mesh, so no MediaPipe); without pycolmap the messages say how to get it;
cancel stops between (and inside) the stages; SIMPLE_RADIAL undistorts to the contract's pinhole.

Sizes are small on purpose (320x240): measured at 960x720 in docs/capture.md."""

from __future__ import annotations

import json
import shutil
import sys
import threading

import numpy as np
import pytest
import torch

from dora_face.core.capture import load_capture
from dora_face.core.cli import main as dora
from dora_face.core.registration.calibrate import CalibrateConfig, calibrate, camera_errors
from dora_face.core.synth import SynthConfig, make_synthetic_capture

torch.set_num_threads(1)
needs_pycolmap = pytest.mark.skipif(__import__("importlib").util.find_spec("pycolmap") is None,
                                    reason="pycolmap is in the capture extra (pip install -e '.[capture]')")


@pytest.fixture(scope="module")
def backdrop_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sfm") / "backdrop"
    make_synthetic_capture(out, SynthConfig(seed=21, views=24, width=320, height=240, map_resolution=64,
                                            backdrop=True))
    return out


@pytest.fixture(scope="module")
def bare_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sfm") / "bare"
    make_synthetic_capture(out, SynthConfig(seed=21, views=12, width=320, height=240, map_resolution=64))
    return out


def frames_only(src, dst, every: int = 1):
    """A capture folder holding only the frames (every `every`-th) of `src`: what `dora cameras frames` leaves."""
    (dst / "image").mkdir(parents=True)
    for k, p in enumerate(sorted((src / "image").iterdir())):
        if k % every == 0:
            shutil.copy(p, dst / "image" / p.name)
    return dst


def errors_vs_truth(cap_dir, truth_dir):
    cap, truth = load_capture(cap_dir, with_mesh=False), load_capture(truth_dir, with_mesh=False)
    true = {f.file_path: f.camera for f in truth.frames}
    e = camera_errors([f.camera.c2w for f in cap.frames], [true[f.file_path].c2w for f in cap.frames])
    f_err = cap.frames[0].camera.fl_x / truth.frames[0].camera.fl_x - 1
    return cap, e["rotation_deg"], 10 * e["centre"], f_err  # degrees, mm


@needs_pycolmap
def test_sfm_cameras_on_a_backdrop_sweep_meet_the_target(backdrop_sweep, tmp_path, capsys):
    d = frames_only(backdrop_sweep, tmp_path / "cap")
    # one extraction thread: with all cores their order moves a few features and the result from run to run (it
    # failed 1 run in 5); with one every run repeats to the bit (matching and mapping run on one already)
    assert dora(["cameras", "calibrate", str(d), "--method", "sfm", "--threads", "1"]) == 0
    out = capsys.readouterr().out
    assert "24/24 frames posed by SfM" in out and f"next: `dora register {d}`" in out
    cap, rot, ctr, f_err = errors_vs_truth(d, backdrop_sweep)
    rep = json.loads((d / "calibration.json").read_text())
    print(f"{len(cap.frames)} frames: rotation median {np.median(rot):.3f} deg (max {rot.max():.3f}), centre median "
          f"{np.median(ctr):.2f} mm (max {ctr.max():.2f}), focal {100 * f_err:+.2f} %, residual "
          f"{rep['residual_px']['median']:.2f} px, {rep['timings']}")
    assert rep["method"] == "sfm" and rep["sfm_run"]["registered"] == len(cap.frames) == 24
    # measured (seed 21, 320x240, 24 frames): rotation median 0.13 deg (max 0.19), centre median 0.5 mm (max 1.8),
    # focal +0.1 %, 0.1 px. A wrong axis convention gives errors of 180 deg, a wrong focal or pixel centre a few
    # degrees; issue 11's target is 0.3 deg and 2 mm
    assert np.median(rot) < 0.3 and rot.max() < 0.5 and np.median(ctr) < 2.0 and abs(f_err) < 0.01
    assert rep["residual_px"]["median"] < 0.5
    # the nominal world: the face at the origin, cameras upright on +Z, at arm's length
    pos = np.stack([f.camera.position for f in cap.frames])
    assert abs(np.median(np.linalg.norm(pos, axis=1)) - 40.0) < 2.0 and pos[:, 2].mean() > 20
    assert np.mean([f.camera.c2w[1, 1] for f in cap.frames]) > 0.8


@needs_pycolmap
def test_auto_falls_back_to_landmarks_on_a_bare_face(bare_sweep, tmp_path, capsys, template, monkeypatch):
    from dora_face.core.registration.correspondence import load_table

    truth = load_capture(bare_sweep)
    P = load_table().points(truth.mesh.vertices)
    rng = np.random.default_rng(5)
    lms = {"frames": {f.file_path: (f.camera.project(P)[0] + rng.normal(0, 0.5, (len(P), 2))).tolist()
                      for f in truth.frames}}
    (tmp_path / "lm.json").write_text(json.dumps(lms))
    d = frames_only(bare_sweep, tmp_path / "cap")
    assert dora(["cameras", "calibrate", str(d), "--landmarks", str(tmp_path / "lm.json")]) == 0
    out = capsys.readouterr().out
    rep = json.loads((d / "calibration.json").read_text())
    k = rep["sfm_run"]["registered"]
    print(out.splitlines()[0], rep["sfm"])
    assert k < 6 and f"SfM registered {k} of 12 frames (need 6" in out and "falling back to the face landmarks" in out
    assert rep["method"] == "landmarks" and "fell back" in rep["sfm"] and "from the face landmarks" in out
    cap, rot, ctr, _ = errors_vs_truth(d, bare_sweep)
    assert json.loads((d / "transforms.json").read_text())["dora_calibration"]["method"] == "landmarks"
    # 6 of 12 posed: the other six turn the face past 45 deg (the landmark path leaves those out)
    assert len(cap.frames) >= 5 and np.median(rot) < 1.5  # the landmark path's own bound on exact landmarks

    # explicitly SfM: one line that names the folder and the way out
    assert dora(["cameras", "calibrate", str(d), "--method", "sfm"]) == 2
    err = [ln for ln in capsys.readouterr().err.replace("\r", "\n").splitlines() if "error" in ln]  # not the bars
    assert len(err) == 1 and err[0].startswith(f"dora: error: {d / 'image'}: SfM registered")
    assert "--method landmarks" in err[0]
    assert json.loads((d / "transforms.json").read_text())["dora_calibration"]["method"] == "landmarks"  # kept

    # without pycolmap, auto says so and uses the landmarks
    monkeypatch.setitem(sys.modules, "pycolmap", None)  # import pycolmap now fails
    rep = calibrate(CalibrateConfig(capture=d, landmarks=tmp_path / "lm.json"), log=lambda m: None)
    assert rep["method"] == "landmarks" and rep["sfm"] == "pycolmap not installed: no SfM tried"


def test_method_sfm_without_pycolmap_says_how_to_get_it(tmp_path, capsys, monkeypatch):
    from dora_face.core.fileio import write_image_8bit

    monkeypatch.setitem(sys.modules, "pycolmap", None)
    write_image_8bit(tmp_path / "image" / "00000.png", np.zeros((48, 64, 3), np.float32))
    assert dora(["cameras", "calibrate", str(tmp_path), "--method", "sfm"]) == 2
    err = capsys.readouterr().err
    assert "pycolmap is not installed" in err and "pip install pycolmap" in err and "--method landmarks" in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "transforms.json").exists()


@needs_pycolmap
def test_cancel_stops_sfm_between_and_inside_stages(backdrop_sweep, tmp_path):
    from dora_face.core.errors import Cancelled

    d = frames_only(backdrop_sweep, tmp_path / "cap", every=2)
    ev = threading.Event()
    ev.set()
    with pytest.raises(Cancelled):
        calibrate(CalibrateConfig(capture=d, method="sfm"), cancel=ev, log=lambda m: None)
    ev.clear()
    seen = []

    def progress(stage, i, n):  # cancel once matching starts: the run stops there, nothing is written
        seen.append(stage)
        if stage == "SfM matching":
            ev.set()

    with pytest.raises(Cancelled):
        calibrate(CalibrateConfig(capture=d, method="sfm"), cancel=ev, progress=progress, log=lambda m: None)
    assert "SfM features" in seen and "SfM mapping" not in seen
    assert not (d / "transforms.json").exists() and not (d / "calibration.json").exists()


@needs_pycolmap
def test_simple_radial_undistorts_to_the_contract_pinhole(backdrop_sweep, tmp_path):
    """SIMPLE_RADIAL with the undistortion forced (any k1): the frames in image/ become pinhole frames that
    COLMAP's undistorter made (their size is the camera's), the originals move to image_distorted/ untouched."""
    from dora_face.core.registration import sfm

    d = frames_only(backdrop_sweep, tmp_path / "cap", every=2)
    before = sorted(p.name for p in (d / "image").iterdir())
    orig = (d / "image" / before[0]).read_bytes()
    names = [f"image/{n}" for n in before]
    res = sfm.run_sfm(d, names, 320, 240, sfm.SfmSettings(camera_model="SIMPLE_RADIAL", max_distortion_px=0.0),
                      log=lambda m: None)
    assert res.undistorted and len(res.frames) == 12 and "k1" in res.distortion
    assert sorted(p.name for p in (d / "image_distorted").iterdir()) == before
    assert (d / "image_distorted" / before[0]).read_bytes() == orig
    assert sorted(p.name for p in (d / "image").iterdir()) == before
    from dora_face.core.capture import _image_size

    assert _image_size(d / "image" / before[0]) == (res.camera["w"], res.camera["h"])
    truth = {f.file_path: f.camera.c2w for f in load_capture(backdrop_sweep, with_mesh=False).frames}
    e = camera_errors([np.asarray(f["transform_matrix"]) for f in res.frames],
                      [truth[f["file_path"]] for f in res.frames])
    print(f"undistorted {res.camera}, k1 {res.distortion['k1']:.4f}: rotation median "
          f"{np.median(e['rotation_deg']):.3f} deg, centre median {10 * np.median(e['centre']):.2f} mm")
    # measured: 0.35 deg, 1.7 mm (12 frames 320x240): a free k1 trades against the focal length on these frames
    # (undistorted already), which is why SIMPLE_PINHOLE is the default; the bound is for the path, not the model
    assert np.median(e["rotation_deg"]) < 1.0 and 10 * np.median(e["centre"]) < 5.0
    # and through calibrate, which refuses to undistort over an earlier image_distorted/
    with pytest.raises(Exception, match="image_distorted"):
        calibrate(CalibrateConfig(capture=d, method="sfm", camera_model="SIMPLE_RADIAL"), log=lambda m: None)
