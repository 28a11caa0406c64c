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
