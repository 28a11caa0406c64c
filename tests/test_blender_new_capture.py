"""New Capture from Video in real bpy 4.5 headless: the operator runs `dora capture` on the worker thread
(frames from a synthetic video, cameras from MediaPipe landmarks, the registered face), then the new capture
becomes the panel's Capture and is imported; a non-empty folder is refused before any work, and a cancelled
run leaves no folder behind. Needs the capture extra (PyAV, MediaPipe) and the ICT template."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import blender_support as bs  # noqa: E402

pytestmark = [
    pytest.mark.skipif(importlib.util.find_spec("av") is None or importlib.util.find_spec("mediapipe") is None,
                       reason="PyAV and MediaPipe are in the capture extra (pip install -e '.[capture]')"),
]


def child_new_capture(video: str, out: str, busy: str, cancelled: str) -> dict:
    import threading

    import bpy

    import dora_face
    from dora_face.core.registration import pipeline
    from dora_face.dora_addon import jobs

    threads = []
    orig = pipeline.capture_from_video

    def spy(*a, **k):
        threads.append(threading.get_ident())
        return orig(*a, **k)

    pipeline.capture_from_video = spy
    dora_face.register()
    r = {}
    try:
        s = bpy.context.scene.dora
        r["busy_error"] = bs.op_error(bpy.ops.dora.new_capture, video=video, output_dir=busy)
        r["busy_started"] = bool(threads)
        # Cancel: the job stops at its next progress report and removes its staging folder
        r["cancel_result"] = sorted(bpy.ops.dora.new_capture(video=video, output_dir=cancelled, wait=False))
        job = jobs.current()
        job.cancel()
        r["cancel_state"] = job.wait(timeout=300)
        r["cancelled_exists"] = Path(cancelled).exists()
        r["cancelled_left"] = sorted(p.name for p in Path(cancelled).parent.iterdir() if p.name.startswith("."))
        r["result"] = sorted(bpy.ops.dora.new_capture(video=video, output_dir=out, count=24))
        r["message"] = jobs.current().message
        r["capture_dir"] = s.capture_dir
        r["vertices"] = len(s.target.data.vertices) if s.target else 0
        r["cameras"] = sum(1 for o in bpy.data.objects if o.get("dora_role") == "camera")
        r["on_worker"] = bool(threads) and threads[-1] != threading.get_ident()
    finally:
        dora_face.unregister()
    return r


def test_new_capture_from_video_operator(tmp_path):
    import json

    from test_registration_capture import encode_video

    from dora_face.core.capture import load_capture
    from dora_face.core.synth import SynthConfig, make_synthetic_capture

    src = tmp_path / "synth"
    make_synthetic_capture(src, SynthConfig(seed=21, views=24, width=320, height=240, map_resolution=64))
    truth = load_capture(src)
    encode_video([truth.load_image(i) for i in range(len(truth))], tmp_path / "sweep.mp4")
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "mine.txt").write_text("keep")
    work = tmp_path / "work"
    work.mkdir()
    r = bs.run_child(__file__, "child_new_capture", tmp_path, timeout=600, video=str(tmp_path / "sweep.mp4"),
                     out=str(work / "cap"), busy=str(busy), cancelled=str(work / "cancelled"))
    assert r["busy_error"] and "is not empty" in r["busy_error"] and "'Overwrite'" in r["busy_error"], r
    assert not r["busy_started"] and (busy / "mine.txt").read_text() == "keep"
    assert r["cancel_result"] == ["FINISHED"] and r["cancel_state"] == "cancelled", r
    assert not r["cancelled_exists"] and r["cancelled_left"] == [], r
    assert r["result"] == ["FINISHED"], r
    assert r["on_worker"], "the capture must be made on the worker thread"
    assert Path(r["capture_dir"]).resolve() == (work / "cap").resolve()
    rec = json.loads((work / "cap" / "capture.json").read_text())
    assert r["vertices"] == 9409 and r["cameras"] == rec["frames_posed"] >= 10
    assert "frames posed" in r["message"]
