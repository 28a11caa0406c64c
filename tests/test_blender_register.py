"""Register Face in real bpy 4.5 headless: the operator runs `dora register` on the worker thread (landmarks
from the capture's landmarks.json, so no detector is needed) and imports the registered face."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import blender_support as bs  # noqa: E402



def child_register(capture: str) -> dict:
    import threading

    import bpy

    import dora_face
    from dora_face.core.registration import register as reg

    threads = []
    orig = reg.register

    def spy(*a, **k):
        threads.append(threading.get_ident())
        return orig(*a, **k)

    reg.register = spy
    dora_face.register()
    r = {}
    try:
        s = bpy.context.scene.dora
        r["poll_without_capture"] = bpy.ops.dora.register_face.poll()
        s.capture_dir = capture
        r["poll"] = bpy.ops.dora.register_face.poll()
        r["result"] = sorted(bpy.ops.dora.register_face(keep_scale=True))
        r["target"] = s.target.name if s.target else None
        r["vertices"] = len(s.target.data.vertices) if s.target else 0
        r["cameras"] = sum(1 for o in bpy.data.objects if o.get("dora_role") == "camera")
        r["on_worker"] = bool(threads) and threads[0] != threading.get_ident()
    finally:
        dora_face.unregister()
    return r


def test_register_face_operator(tmp_path):
    from dora_face.core.capture import load_capture
    from dora_face.core.registration.correspondence import load_table
    from dora_face.core.registration.landmarks import write_landmarks
    from dora_face.core.synth import SynthConfig, make_synthetic_capture

    cap_dir = tmp_path / "cap"
    make_synthetic_capture(cap_dir, SynthConfig(seed=5, views=6, width=320, height=240, map_resolution=32))
    cap = load_capture(cap_dir)
    truth = cap.mesh.vertices.copy()
    P = load_table().points(truth)
    write_landmarks(cap_dir / "landmarks.json", {f.file_path: f.camera.project(P)[0] for f in cap.frames})
    (cap_dir / "mesh.obj").unlink()  # the operator must make it
    r = bs.run_child(__file__, "child_register", tmp_path, timeout=600, capture=str(cap_dir))
    assert r["poll_without_capture"] is False and r["poll"] is True
    assert r["result"] == ["FINISHED"], r
    assert r["on_worker"], "the fit must run on the worker thread"
    assert r["vertices"] == 9409 and r["cameras"] == 6
    rep = json.loads((cap_dir / "registration.json").read_text())
    assert rep["frames_used"] >= 3
    e = 10 * np.linalg.norm(load_capture(cap_dir).mesh.vertices - truth, axis=1)
    assert e.mean() < 3.0
