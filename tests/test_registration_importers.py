"""Camera importers: write a known camera set in each format (by that format's own conventions), import it,
and compare poses and, independently, the pixel each camera sees a 3D point at."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest

from dora_face.core.capture import Camera, load_capture
from dora_face.core.cli import main as dora
from dora_face.core.errors import CaptureError
from dora_face.core.fileio import write_image_8bit
from dora_face.core.registration import importers as imp
from dora_face.core.synth import look_at

W, H = 64, 48
CV = np.diag([1.0, -1.0, -1.0, 1.0])


def known_cameras(n=5, seed=0) -> list[Camera]:
    rng = np.random.default_rng(seed)
    cams = []
    for k in range(n):
        yaw = math.radians(-60 + 30 * k)
        pos = 40 * np.array([math.sin(yaw), rng.uniform(-0.3, 0.3), math.cos(yaw)])
        c2w = look_at(pos, rng.normal(0, 1, 3), roll_deg=rng.uniform(-5, 5))
        f = 70 + 3 * k
        cams.append(Camera(w=W, h=H, fl_x=f, fl_y=f * 1.01, cx=W / 2 + 1.5, cy=H / 2 - 0.75, c2w=c2w))
    return cams


POINTS = np.random.default_rng(1).normal(0, 4, (30, 3))


def cv_project(K, R, t, X):
    """OpenCV / COLMAP pinhole projection: x = K (R X + t), pixel centres at +0.5."""
    pc = X @ R.T + t
    return np.stack([K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2], K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]], 1)


def cv_w2c(cam: Camera):
    w2c = np.linalg.inv(cam.c2w @ CV)
    return w2c[:3, :3], w2c[:3, 3]


def write_images(folder: Path, names):
    folder.mkdir(parents=True, exist_ok=True)
    for n in names:
        write_image_8bit(folder / n, np.full((H, W, 3), 0.5, np.float32))


def check(result: imp.ImportedCameras, truth: list[Camera], Ks, Rs, ts, tol=1e-6):
    assert len(result.cameras) == len(truth)
    for cam, gt, K, R, t in zip(result.cameras, truth, Ks, Rs, ts):
        np.testing.assert_allclose(cam.c2w, gt.c2w, atol=1e-6)
        xy, depth = cam.project(POINTS)
        assert (depth > 0).all()
        np.testing.assert_allclose(xy, cv_project(K, R, t, POINTS), atol=tol)


def K_of(c: Camera):
    return np.array([[c.fl_x, 0, c.cx], [0, c.fl_y, c.cy], [0, 0, 1]])


# ============================================================================ COLMAP


def write_colmap_text(folder: Path, cams: list[Camera], model="PINHOLE", extra=()):
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["# Camera list with one line of data per camera:"]
    for i, c in enumerate(cams, 1):
        params = {"PINHOLE": [c.fl_x, c.fl_y, c.cx, c.cy], "SIMPLE_PINHOLE": [c.fl_x, c.cx, c.cy],
                  "OPENCV": [c.fl_x, c.fl_y, c.cx, c.cy, *extra]}[model]
        lines.append(f"{i} {model} {c.w} {c.h} " + " ".join(repr(float(p)) for p in params))
    (folder / "cameras.txt").write_text("\n".join(lines) + "\n")
    lines = ["# Image list with two lines of data per image:"]
    for i, c in enumerate(cams, 1):
        R, t = cv_w2c(c)
        q = imp.rotmat_to_qvec(R)
        lines.append(f"{i} " + " ".join(repr(float(v)) for v in [*q, *t]) + f" {i} frame_{i:02d}.jpg")
        lines.append("12.5 20.25 -1 30.0 10.0 7")  # 2D points: ignored
    (folder / "images.txt").write_text("\n".join(lines) + "\n")


def write_colmap_bin(folder: Path, cams: list[Camera], model_id=1):
    folder.mkdir(parents=True, exist_ok=True)
    b = struct.pack("<Q", len(cams))
    for i, c in enumerate(cams, 1):
        params = [c.fl_x, c.fl_y, c.cx, c.cy] if model_id == 1 else [c.fl_x, c.cx, c.cy]
        b += struct.pack("<iiQQ", i, model_id, c.w, c.h) + struct.pack(f"<{len(params)}d", *params)
    (folder / "cameras.bin").write_bytes(b)
    b = struct.pack("<Q", len(cams))
    for i, c in enumerate(cams, 1):
        R, t = cv_w2c(c)
        b += struct.pack("<i7di", i, *imp.rotmat_to_qvec(R), *t, i) + f"frame_{i:02d}.jpg".encode() + b"\0"
        b += struct.pack("<Q", 2) + struct.pack("<ddq", 1.0, 2.0, -1) + struct.pack("<ddq", 3.0, 4.0, 5)
    (folder / "images.bin").write_bytes(b)


def test_quaternion_round_trip():
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        np.testing.assert_allclose(imp.rotmat_to_qvec(imp.qvec_to_rotmat(q)), q, atol=1e-9)


@pytest.mark.parametrize("fmt", ["text", "bin"])
def test_colmap_round_trip(tmp_path, fmt):
    cams = known_cameras()
    model = tmp_path / "sparse" / "0"
    (write_colmap_text if fmt == "text" else write_colmap_bin)(model, cams)
    write_images(tmp_path / "images", [f"frame_{i:02d}.jpg" for i in range(1, 6)])
    res = imp.import_cameras(tmp_path)  # finds sparse/0 and ../../images itself
    assert res.format == f"colmap-{fmt}"
    assert all(p is not None for p in res.images)
    Rs, ts = zip(*(cv_w2c(c) for c in cams))
    check(res, cams, [K_of(c) for c in cams], Rs, ts)


def test_colmap_simple_pinhole_and_zero_distortion(tmp_path):
    cams = known_cameras()
    for c in cams:
        c.fl_y = c.fl_x
    write_colmap_bin(tmp_path / "a", cams, model_id=0)
    Rs, ts = zip(*(cv_w2c(c) for c in cams))
    check(imp.import_colmap(tmp_path / "a"), cams, [K_of(c) for c in cams], Rs, ts)
    write_colmap_text(tmp_path / "b", cams, "OPENCV", extra=(0, 0, 0, 0))
    check(imp.import_colmap(tmp_path / "b"), cams, [K_of(c) for c in cams], Rs, ts)


def test_colmap_distorted_model_is_refused(tmp_path):
    write_colmap_text(tmp_path, known_cameras(), "OPENCV", extra=(-0.05, 0.01, 0, 0))
    with pytest.raises(CaptureError, match="distortion.*image_undistorter"):
        imp.import_colmap(tmp_path)


def test_colmap_truncated_binary(tmp_path):
    write_colmap_bin(tmp_path, known_cameras())
    data = (tmp_path / "images.bin").read_bytes()
    (tmp_path / "images.bin").write_bytes(data[:50])
    with pytest.raises(CaptureError, match="images.bin: the file is truncated"):
        imp.import_colmap(tmp_path)


# ============================================================================ Metashape


def similarity(rot_axis_angle, t, s):
    a = np.asarray(rot_axis_angle, dtype=np.float64)
    th = np.linalg.norm(a)
    k = a / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    R = np.eye(3) + math.sin(th) * Kx + (1 - math.cos(th)) * Kx @ Kx
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = s * R, t
    return m, R


def write_metashape(path: Path, cams: list[Camera], chunk, comp, b1=0.0, extra_sensor=""):
    """Metashape's conventions: camera <transform> = camera (OpenCV axes) to component/chunk-local, rigid in
    local units; world = chunk @ component @ local; <cx>/<cy> are offsets from the image centre; fx = f + b1."""
    (chunk_m, chunk_R), (comp_m, comp_R) = chunk, comp
    s_total = np.cbrt(np.linalg.det(chunk_m[:3, :3] @ comp_m[:3, :3]))
    sensors, cams_xml = [], []
    for i, c in enumerate(cams):
        local = np.linalg.inv(chunk_m @ comp_m) @ (c.c2w @ CV)
        local[:3, :3] *= s_total  # rigid in local units
        sensors.append(f"""<sensor id="{i}" label="phone" type="frame"><resolution width="{c.w}" height="{c.h}"/>
          <calibration type="frame" class="adjusted"><resolution width="{c.w}" height="{c.h}"/>
          <f>{c.fl_y!r}</f><cx>{c.cx - c.w / 2!r}</cx><cy>{c.cy - c.h / 2!r}</cy><b1>{b1!r}</b1>{extra_sensor}
          </calibration></sensor>""")
        cams_xml.append(f'<camera id="{i}" sensor_id="{i}" component_id="0" label="IMG_{i:04d}">'
                        f'<transform>{" ".join(repr(float(v)) for v in local.reshape(-1))}</transform></camera>')
    cams_xml.append('<camera id="99" sensor_id="0" component_id="0" label="IMG_unaligned"/>')
    fmt = lambda a: " ".join(repr(float(v)) for v in np.asarray(a).reshape(-1))  # noqa: E731
    s_chunk = np.cbrt(np.linalg.det(chunk_m[:3, :3]))
    s_comp = np.cbrt(np.linalg.det(comp_m[:3, :3]))
    path.write_text(f"""<?xml version="1.0" encoding="UTF-8"?>
<document version="2.0.0"><chunk label="Chunk 1" enabled="true">
  <sensors next_id="{len(cams)}">{''.join(sensors)}</sensors>
  <components next_id="1" active_id="0"><component id="0" label="Component 1">
    <transform><rotation locked="false">{fmt(comp_R)}</rotation><translation locked="false">{fmt(comp_m[:3, 3])}</translation>
    <scale locked="true">{s_comp!r}</scale></transform></component></components>
  <cameras next_id="100" next_group_id="0">{''.join(cams_xml)}</cameras>
  <transform><rotation locked="false">{fmt(chunk_R)}</rotation><translation locked="false">{fmt(chunk_m[:3, 3])}</translation>
  <scale locked="true">{s_chunk!r}</scale></transform>
</chunk></document>""")


def metashape_project(c: Camera, chunk_m, comp_m, b1, X):
    """Metashape's own projection of world points (independent of the importer's pose arithmetic)."""
    s_total = np.cbrt(np.linalg.det(chunk_m[:3, :3] @ comp_m[:3, :3]))
    local = np.linalg.inv(chunk_m @ comp_m) @ (c.c2w @ CV)
    local[:3, :3] *= s_total
    Xl = np.c_[X, np.ones(len(X))] @ np.linalg.inv(chunk_m @ comp_m).T
    Xc = Xl @ np.linalg.inv(local).T
    f = c.fl_y
    return np.stack([c.w / 2 + (c.cx - c.w / 2) + (f + b1) * Xc[:, 0] / Xc[:, 2],
                     c.h / 2 + (c.cy - c.h / 2) + f * Xc[:, 1] / Xc[:, 2]], 1)


def test_metashape_round_trip_with_chunk_and_component_transforms(tmp_path):
    cams = known_cameras()
    b1 = 0.7
    for c in cams:
        c.fl_x = c.fl_y + b1
    chunk = similarity([0.3, -0.5, 0.2], [120.0, -40.0, 7.0], 0.01)  # e.g. a model in cm scaled to metres
    comp = similarity([0.0, 0.4, 0.1], [1.0, 2.0, 3.0], 1.7)
    write_metashape(tmp_path / "cameras.xml", cams, chunk, comp, b1)
    write_images(tmp_path / "photos", [f"IMG_{i:04d}.JPG" for i in range(5)])
    res = imp.import_cameras(tmp_path / "cameras.xml", images_dir=tmp_path / "photos")
    assert res.format == "metashape"
    assert res.dropped == ["IMG_unaligned: not aligned (no transform)"]
    assert [p.name for p in res.images] == [f"IMG_{i:04d}.JPG" for i in range(5)]
    for cam, gt in zip(res.cameras, cams):
        np.testing.assert_allclose(cam.c2w[:3, :3], gt.c2w[:3, :3], atol=1e-9)
        np.testing.assert_allclose(cam.fl_x, gt.fl_x)
        np.testing.assert_allclose([cam.cx, cam.cy], [gt.cx, gt.cy])
    for cam, gt in zip(res.cameras, cams):
        xy, _ = cam.project(POINTS)
        np.testing.assert_allclose(xy, metashape_project(gt, chunk[0], comp[0], b1, POINTS), atol=1e-6)


def test_metashape_distortion_is_refused(tmp_path):
    ident = similarity([1e-9, 0, 0], [0, 0, 0], 1.0)
    write_metashape(tmp_path / "c.xml", known_cameras(), ident, ident, extra_sensor="<k1>-0.1</k1>")
    with pytest.raises(CaptureError, match="c.xml: sensor 0 .*distortion.*Undistort Photos"):
        imp.import_metashape(tmp_path / "c.xml")


# ============================================================================ nerfstudio / instant-ngp


def test_instant_ngp_round_trip(tmp_path):
    cams = known_cameras()
    for c in cams:
        c.fl_x = c.fl_y = 75.0
        c.cx, c.cy = W / 2, H / 2
    angle = 2 * math.atan(W / 2 / 75.0)
    # instant-ngp's colmap2nerf: camera_angle_x, no w/h (read from the images), a uniform scale may stay in R
    frames = []
    for i, c in enumerate(cams):
        m = c.c2w.copy()
        m[:3, :3] *= 1.0 if i % 2 else 2.0
        frames.append({"file_path": f"./images/f{i}.png", "sharpness": 100.0, "transform_matrix": m.tolist()})
    (tmp_path / "transforms.json").write_text(json.dumps({"camera_angle_x": angle, "aabb_scale": 16, "frames": frames}))
    write_images(tmp_path / "images", [f"f{i}.png" for i in range(5)])
    res = imp.import_cameras(tmp_path)
    Rs, ts = zip(*(cv_w2c(c) for c in cams))
    check(res, cams, [K_of(c) for c in cams], Rs, ts)


def test_nerfstudio_per_frame_intrinsics_and_nan(tmp_path):
    cams = known_cameras()
    frames = [{"file_path": f"images/f{i}.png", "fl_x": c.fl_x, "fl_y": c.fl_y, "cx": c.cx, "cy": c.cy, "w": W, "h": H,
               "transform_matrix": c.c2w.tolist()} for i, c in enumerate(cams)]
    frames.append({"file_path": "images/bad.png", "fl_x": 70.0, "w": W, "h": H,
                   "transform_matrix": [[float("nan")] * 4] * 4})
    p = tmp_path / "ns" / "transforms.json"
    p.parent.mkdir()
    p.write_text(json.dumps({"camera_model": "OPENCV", "k1": 0.0, "frames": frames}))
    with pytest.raises(CaptureError, match=r"frames\[5\] \(images/bad.png\).*NaN.*--drop-invalid"):
        imp.import_nerf(p)
    res = imp.import_nerf(p, drop_invalid=True)
    assert len(res.dropped) == 1 and "bad.png" in res.dropped[0]
    Rs, ts = zip(*(cv_w2c(c) for c in cams))
    check(res, cams, [K_of(c) for c in cams], Rs, ts)


def test_nerfstudio_distortion_and_fisheye_refused(tmp_path):
    c = known_cameras(1)[0]
    fr = [{"file_path": "a.png", "transform_matrix": c.c2w.tolist()}]
    p = tmp_path / "t.json"
    p.write_text(json.dumps({"fl_x": 70, "w": W, "h": H, "k1": 0.02, "frames": fr}))
    with pytest.raises(CaptureError, match="non-zero distortion"):
        imp.import_nerf(p)
    p.write_text(json.dumps({"fl_x": 70, "w": W, "h": H, "camera_model": "OPENCV_FISHEYE", "frames": fr}))
    with pytest.raises(CaptureError, match="only pinhole"):
        imp.import_nerf(p)


# ============================================================================ CLI and capture folder


def test_cli_import_writes_a_readable_capture(tmp_path, capsys):
    cams = known_cameras()
    write_colmap_text(tmp_path / "model", cams)
    write_images(tmp_path / "imgs", [f"frame_{i:02d}.jpg" for i in range(1, 6)])
    out = tmp_path / "capture"
    rc = dora(["cameras", "import", str(tmp_path / "model"), str(out), "--images", str(tmp_path / "imgs"),
               "--scale", "10"])
    assert rc == 0
    assert "5 frames" in capsys.readouterr().out
    (out / "mesh.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n")
    cap = load_capture(out, require_ict=False)
    assert [f.image_path.name for f in cap.frames] == [f"frame_{i:02d}.jpg" for i in range(1, 6)]
    for fr, gt in zip(cap.frames, cams):
        np.testing.assert_allclose(fr.camera.c2w[:3, :3], gt.c2w[:3, :3], atol=1e-9)
        np.testing.assert_allclose(fr.camera.c2w[:3, 3], 10 * gt.c2w[:3, 3], atol=1e-6)
        assert fr.camera.fl_x == pytest.approx(gt.fl_x)


def test_cli_import_missing_images_is_one_line_error(tmp_path, capsys):
    write_colmap_text(tmp_path / "model", known_cameras())
    rc = dora(["cameras", "import", str(tmp_path / "model"), str(tmp_path / "out")])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "not found" in err and "--images" in err
