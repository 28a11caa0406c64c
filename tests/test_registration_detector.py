"""MediaPipe on synthetic renders, where the `capture` extra is installed (the detector is an optional
dependency; without it these tests skip and say why). What is checked: the detector finds the face in a
near-frontal render, its landmarks land near the correspondence table's points on the true mesh, and an
empty frame gives no face."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("mediapipe", reason="MediaPipe is in the capture extra (pip install -e '.[capture]')")

from dora_face.core.mesh import load_template  # noqa: E402
from dora_face.core.registration.correspondence import load_table  # noqa: E402
from dora_face.core.registration.landmarks import Detector  # noqa: E402
from dora_face.core.synth import (face_centre, ground_truth_maps, look_at, random_lighting,  # noqa: E402
                                  render_capture_images)
from dora_face.core.capture import Camera  # noqa: E402


def test_detector_agrees_with_the_table_on_a_held_out_identity():
    t, table = load_template(), load_table()
    rng = np.random.default_rng(123)  # not a table-building seed (those are 1000+)
    mesh = t.random_identity(rng)
    c = face_centre(t, mesh)
    cams = [Camera(w=640, h=480, fl_x=736, fl_y=736, cx=320, cy=240,
                   c2w=look_at(c + 40 * np.array([np.sin(a), 0.05, np.cos(a)]), c)) for a in (-0.3, 0.0, 0.35)]
    images, _ = render_capture_images(mesh, cams, ground_truth_maps(t, 128, 123), random_lighting(rng))
    P = table.points(mesh.vertices)
    with Detector() as det:
        for cam, img in zip(cams, images):
            lm = det(img)
            assert lm is not None and lm.shape == (478, 2)
            err = np.linalg.norm(lm[:468] - cam.project(P)[0], axis=1)[table.valid[:468]]
            # about 4-6 px median at this size (the face is ~200 px wide); 12 px would mean a broken table
            assert np.median(err) < 12, np.median(err)
        assert det(np.zeros((480, 640, 3), np.float32)) is None


def test_register_with_the_detector_end_to_end(tmp_path, capsys):
    """`dora register` detecting the landmarks itself, on a small synthetic capture from the true cameras."""
    from dora_face.core.capture import load_capture
    from dora_face.core.cli import main as dora
    from dora_face.core.synth import SynthConfig, make_synthetic_capture

    d = tmp_path / "cap"
    make_synthetic_capture(d, SynthConfig(seed=11, views=10, width=640, height=480, map_resolution=128))
    truth = load_capture(d)
    true_v = truth.mesh.vertices.copy()
    true_masks = [truth.load_mask(i) for i in range(len(truth))]
    assert dora(["register", str(d), "--keep-scale"]) == 0
    out = capsys.readouterr().out
    assert "10/10 frames with a face" in out
    assert (d / "landmarks.json").is_file()
    cap = load_capture(d)
    e = 10 * np.linalg.norm(cap.mesh.vertices - true_v, axis=1)
    print(out, f"vertex error mean {e.mean():.2f} mm p95 {np.percentile(e, 95):.2f} mm")
    assert e.mean() < 6.0  # the landmark-only fit with MediaPipe: about 3-4 mm (docs/capture.md)
    ious = [((cap.load_mask(i) & t).sum() / (cap.load_mask(i) | t).sum()) for i, t in enumerate(true_masks)]
    assert min(ious[3:7]) > 0.8, ious
