"""`dora capture VIDEO OUT`: a synthetic sweep encoded as a video (PyAV) goes through frames, landmark
calibration, registration and lighting.json; the folder loads as a capture and its cameras and mesh are
within the bounds measured for the landmark path. OUT is never half written: a non-empty OUT is refused
without --force, and a run that fails leaves nothing behind."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest
import torch

from dora_face.core.cli import main as dora

torch.set_num_threads(1)
needs_capture_extra = pytest.mark.skipif(
    importlib.util.find_spec("av") is None or importlib.util.find_spec("mediapipe") is None,
    reason="PyAV and MediaPipe are in the capture extra (pip install -e '.[capture]')")


def encode_video(frames: list[np.ndarray], path, fps: int = 8) -> None:
    import av

    h, w = frames[0].shape[:2]
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        s.options = {"crf": "16"}
        for f in frames:
            img = (np.clip(f, 0, 1) * 255 + 0.5).astype(np.uint8)
            for pkt in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)


def test_capture_refuses_a_non_empty_out_without_force(tmp_path, capsys):
    out = tmp_path / "cap"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert dora(["capture", str(tmp_path / "missing.mp4"), str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{out} is not empty" in err and "--force" in err
    assert (out / "notes.txt").read_text() == "mine"


def test_capture_without_the_extra_says_how_to_install_it(tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "mediapipe", None)  # import mediapipe now fails
    if importlib.util.find_spec("av") is not None:
        assert dora(["capture", str(tmp_path / "v.mp4"), str(tmp_path / "cap")]) == 2
        err = capsys.readouterr().err
        assert "MediaPipe" in err and "dora-face[capture]" in err and not (tmp_path / "cap").exists()
    monkeypatch.setitem(sys.modules, "av", None)
    assert dora(["capture", str(tmp_path / "v.mp4"), str(tmp_path / "cap")]) == 2
    err = capsys.readouterr().err
    assert "PyAV" in err and "dora-face[capture]" in err and not (tmp_path / "cap").exists()


def test_publishing_replaces_a_forced_out_as_a_whole(tmp_path):
    from dora_face.core.registration.pipeline import _publish

    out, stage = tmp_path / "cap", tmp_path / ".cap.dora_staging_1"
    for d, name in ((out, "old.txt"), (stage, "transforms.json")):
        d.mkdir()
        (d / name).write_text(name)
    _publish(stage, out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cap"]
    assert sorted(p.name for p in out.iterdir()) == ["transforms.json"]


@needs_capture_extra
def test_capture_that_fails_leaves_no_folder(tmp_path, capsys):
    rng = np.random.default_rng(0)
    encode_video([rng.random((120, 160, 3)) for _ in range(8)], tmp_path / "noise.mp4")
    out = tmp_path / "cap"
    assert dora(["capture", str(tmp_path / "noise.mp4"), str(out), "--count", "6"]) == 2
    err = capsys.readouterr().err
    assert "a face was found in only 0 of" in err and f"nothing was written to {out}" in err
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["noise.mp4"]


@needs_capture_extra
def test_capture_from_a_synthetic_video(tmp_path, capsys):
    from dora_face.core.capture import load_capture
    from dora_face.core.registration.calibrate import camera_errors
    from dora_face.core.registration.fit import umeyama
    from dora_face.core.synth import SynthConfig, make_synthetic_capture

    src = tmp_path / "synth"
    make_synthetic_capture(src, SynthConfig(seed=21, views=24, width=320, height=240, map_resolution=64))
    truth = load_capture(src)
    encode_video([truth.load_image(i) for i in range(len(truth))], tmp_path / "sweep.mp4")
    out = tmp_path / "cap"
    out.mkdir()  # an empty OUT is fine
    assert dora(["capture", str(tmp_path / "sweep.mp4"), str(out)]) == 0
    printed = capsys.readouterr().out
    assert "timings: frames" in printed and "total" in printed
    cap = load_capture(out)  # the contract's loader: transforms.json, image/, mask/, mesh.obj, lighting.json
    assert cap.lighting.flash_intensity is None and cap.lighting.sh is None  # estimated by dora reconstruct
    assert all(f.mask_path is not None for f in cap.frames)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging folder left
    assert not [n for n in ("calibration.json", "registration.json", "frames.json", "capture.json")
                if "dora_staging" in (out / n).read_text()]  # records name OUT, not the staging folder
    rec = json.loads((out / "capture.json").read_text())
    assert rec["frames_kept"] == 24 and rec["frames_posed"] == len(cap.frames) >= 10
    # a bare face: `--method auto` tries SfM, which registers too few frames, and the landmarks pose them
    assert rec["cameras"] == "landmarks" and "posed from the face landmarks" in printed
    if importlib.util.find_spec("pycolmap") is not None:
        assert rec["sfm_registered"] < 12 and "fell back to the face landmarks" in rec["sfm"]

    # the video's frames are the synthetic frames in order: frames.json maps them back
    src_of = dict(zip(json.loads((out / "frames.json").read_text())["frames"],
                      json.loads((out / "frames.json").read_text())["source_frames"]))
    true_cams = [truth.frames[src_of[f.file_path]].camera for f in cap.frames]
    e = camera_errors([f.camera.c2w for f in cap.frames], [c.c2w for c in true_cams])
    # the mesh against its own cameras: skin masks rendered from them overlap the true masks
    iou = [(cap.load_mask(i) & truth.load_mask(src_of[f.file_path])).sum()
           / (cap.load_mask(i) | truth.load_mask(src_of[f.file_path])).sum() for i, f in enumerate(cap.frames)]
    s2, R2, t2 = umeyama(cap.mesh.vertices, truth.mesh.vertices)
    shape = 10 * np.linalg.norm(s2 * cap.mesh.vertices @ R2.T + t2 - truth.mesh.vertices, axis=1)
    rot, ctr = e["rotation_deg"], 10 * e["centre"]
    f_err = cap.frames[0].camera.fl_x / truth.frames[0].camera.fl_x - 1
    print(f"{len(cap.frames)} frames: rotation median {np.median(rot):.2f} deg (max {rot.max():.2f}), centre median "
          f"{np.median(ctr):.1f} mm (max {ctr.max():.1f}), focal {100 * f_err:+.1f} %; mask IoU min "
          f"{min(iou):.2f} median {np.median(iou):.2f}; shape (own similarity) {shape.mean():.1f} mm mean (p95 "
          f"{np.percentile(shape, 95):.1f}); timings {rec['timings']}")
    # measured (seed 21, 320x240, 14-16 of 24 frames posed; MediaPipe varies a little from run to run): rotation
    # median 5.0-5.2 deg (max 8.3), centre median 11-14 mm, focal -20 % (the landmarks' bias: the world comes out
    # about 20 % too close, consistently, so the mesh is compared by its shape and by its masks in its own
    # cameras), IoU min 0.86, shape 4.7 mm mean
    assert np.median(rot) < 7.0 and np.median(ctr) < 30.0 and abs(f_err) < 0.35
    assert shape.mean() < 8.0 and min(iou) > 0.7


@needs_capture_extra
@pytest.mark.skipif(importlib.util.find_spec("pycolmap") is None, reason="pycolmap is in the capture extra")
def test_capture_of_a_sweep_with_a_backdrop_uses_sfm_and_the_template_scale(tmp_path, capsys):
    """The same sweep in front of a textured wall: `--method auto` poses every frame by SfM, whose world has no
    scale; `dora register` then fixes it from the template, so cameras and mesh come out at about true size."""
    from dora_face.core.capture import load_capture
    from dora_face.core.registration.calibrate import camera_errors
    from dora_face.core.synth import SynthConfig, make_synthetic_capture

    src = tmp_path / "synth"
    make_synthetic_capture(src, SynthConfig(seed=21, views=24, width=320, height=240, map_resolution=64,
                                            backdrop=True))
    truth = load_capture(src)
    encode_video([truth.load_image(i) for i in range(len(truth))], tmp_path / "sweep.mp4")
    out = tmp_path / "cap"
    assert dora(["capture", str(tmp_path / "sweep.mp4"), str(out)]) == 0
    printed = capsys.readouterr().out
    assert "24 posed by SfM" in printed and "scale from the template" in printed
    cap = load_capture(out)
    rec = json.loads((out / "capture.json").read_text())
    assert rec["cameras"] == "sfm" and rec["sfm_registered"] == rec["frames_posed"] == len(cap.frames) == 24
    src_of = dict(zip(*(json.loads((out / "frames.json").read_text())[k] for k in ("frames", "source_frames"))))
    e = camera_errors([f.camera.c2w for f in cap.frames], [truth.frames[src_of[f.file_path]].camera.c2w
                                                           for f in cap.frames])
    iou = [(cap.load_mask(i) & truth.load_mask(src_of[f.file_path])).sum()
           / (cap.load_mask(i) | truth.load_mask(src_of[f.file_path])).sum() for i, f in enumerate(cap.frames)]
    rot, ctr = e["rotation_deg"], 10 * e["centre"]
    print(f"rotation median {np.median(rot):.3f} deg, centre median {np.median(ctr):.2f} mm, world scale "
          f"x{e['scale']:.4f} from the truth, mask IoU min {min(iou):.2f}; timings {rec['timings']}")
    # measured (320x240 through H.264): 0.12 deg, 0.93 mm, scale 0.6 % off, IoU min 0.89, 23 s; at 640x480 (docs):
    # 0.044 deg, 0.28 mm, IoU min 0.90
    assert np.median(rot) < 0.3 and np.median(ctr) < 2.0
    assert abs(e["scale"] - 1) < 0.06  # the identity at the template's size: a few % from this subject's
    assert min(iou) > 0.75
