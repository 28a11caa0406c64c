"""Video to frames, on a small H.264 video made here from synthetic frames with known blurred and
duplicated frames. Needs PyAV (the capture extra); where it is not installed, the test says so by skipping."""

from __future__ import annotations

import json

import numpy as np
import pytest

av = pytest.importorskip("av", reason="PyAV is in the capture extra (pip install -e '.[capture]')")

from dora_face.core.cli import main as dora  # noqa: E402
from dora_face.core.errors import CaptureError  # noqa: E402
from dora_face.core.registration.video import choose_frames, sharpness  # noqa: E402

W, H, N = 160, 120, 60
BLURRED = {7, 8, 9, 23, 24, 41, 42, 43, 44}
DUPLICATED = set(range(30, 36))  # a stalled sweep: frame 29 repeated


def _scene(rng):
    # a "face-like" textured scene: smooth shading plus fine detail that blur removes
    big = rng.random((H, 4 * W))
    y, x = np.mgrid[0:H, 0:4 * W]
    base = 0.5 + 0.3 * np.sin(x / 23.0) * np.cos(y / 17.0)
    return np.clip(base + 0.25 * (big - 0.5), 0, 1)


def _box_blur(img, r=3):
    out = img.copy()
    for axis in (0, 1):
        acc = np.zeros_like(out)
        for d in range(-r, r + 1):
            acc += np.roll(out, d, axis=axis)
        out = acc / (2 * r + 1)
    return out


def make_video(path):
    rng = np.random.default_rng(0)
    scene = _scene(rng)
    frames = []
    for i in range(N):
        src = 29 if i in DUPLICATED else i
        x0 = int(src * (3 * W) / N)  # the camera sweeps across the scene
        f = scene[:, x0:x0 + W]
        if i in BLURRED:
            f = _box_blur(f)
        frames.append(np.repeat((f * 255).astype(np.uint8)[..., None], 3, 2))
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        s.options = {"crf": "12"}
        for f in frames:
            for pkt in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)


def test_sharpness_drops_with_blur():
    rng = np.random.default_rng(1)
    g = rng.random((64, 64)).astype(np.float32)
    assert sharpness(_box_blur(g, 2)) < 0.1 * sharpness(g)


def test_choose_frames_skips_blurred_and_duplicates_and_spreads(tmp_path):
    v = tmp_path / "sweep.mp4"
    make_video(v)
    ch = choose_frames(v, 12)
    assert ch.n_frames == N
    assert not BLURRED & set(ch.kept), ch.kept
    assert len(DUPLICATED & set(ch.kept)) <= 1  # at most one copy of the stalled frame (it equals frame 29)
    assert not ({29} | DUPLICATED) <= set(ch.kept)
    assert ch.kept == sorted(ch.kept)
    # spread: every fifth of the video contributes
    assert {k * 5 // N for k in ch.kept} == set(range(5))
    assert len(ch.kept) >= 10


def test_cli_frames_writes_images_and_record(tmp_path, capsys):
    v = tmp_path / "sweep.mp4"
    make_video(v)
    out = tmp_path / "cap"
    assert dora(["cameras", "frames", str(v), str(out), "--count", "8"]) == 0
    rec = json.loads((out / "frames.json").read_text())
    assert len(rec["frames"]) == len(rec["source_frames"]) >= 7
    assert sorted(p.name for p in (out / "image").iterdir()) == [f"{k:05d}.png" for k in range(len(rec["frames"]))]
    assert "frames" in capsys.readouterr().out


def test_not_a_video(tmp_path):
    p = tmp_path / "x.mp4"
    p.write_bytes(b"not a video at all")
    with pytest.raises(CaptureError, match="x.mp4: cannot decode the video"):
        choose_frames(p, 4)
