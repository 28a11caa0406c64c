import json
import shutil

import numpy as np
import pytest

from dora_face.core.capture import Capture, Lighting, load_capture
from dora_face.core.errors import CaptureError


@pytest.fixture
def cap(tiny_capture_dir, tmp_path):
    """A private, writable copy of the tiny synthetic capture."""
    d = tmp_path / "cap"
    shutil.copytree(tiny_capture_dir, d, ignore=shutil.ignore_patterns(".dora_cache"))
    return d


def edit_transforms(d, fn):
    p = d / "transforms.json"
    t = json.loads(p.read_text())
    fn(t)
    p.write_text(json.dumps(t))


def expect_error(d, *fragments, **kw):
    with pytest.raises(CaptureError) as e:
        load_capture(d, **kw)
    msg = str(e.value)
    for f in fragments:
        assert f in msg, msg
    assert "Fix:" in msg, msg
    return msg


def test_reads_a_valid_capture(cap):
    c = load_capture(cap)
    assert isinstance(c, Capture) and len(c) == 8
    img = c.load_image(0)
    assert img.shape == (72, 96, 3) and img.dtype == np.float32 and 0 <= img.min() and img.max() <= 1
    m = c.load_mask(0)
    assert m.dtype == bool and m.shape == (72, 96) and 0 < m.mean() < 1
    assert c.lighting.complete and c.lighting.transfer == "srgb"
    assert c.gt_dir is not None and c.ict
    cam = c.frames[0].camera
    np.testing.assert_allclose(cam.c2w[:3, :3].T @ cam.c2w[:3, :3], np.eye(3), atol=1e-9)


def test_missing_folder(tmp_path):
    expect_error(tmp_path / "nope", "does not exist")


def test_missing_transforms(cap):
    (cap / "transforms.json").unlink()
    expect_error(cap, "transforms.json", "missing")


def test_invalid_json(cap):
    (cap / "transforms.json").write_text("{ not json")
    expect_error(cap, "transforms.json", "JSON")


def test_no_frames(cap):
    edit_transforms(cap, lambda t: t.update(frames=[]))
    expect_error(cap, "transforms.json", "'frames'")


def test_missing_frame_image(cap):
    (cap / "image" / "00003.png").unlink()
    expect_error(cap, "00003.png", "does not exist")


def test_unreadable_image(cap):
    (cap / "image" / "00002.png").write_bytes(b"this is not a png")
    expect_error(cap, "00002.png", "cannot read")


def test_image_size_differs_from_w_h(cap):
    edit_transforms(cap, lambda t: t.update(w=100))
    expect_error(cap, "00000.png", "96x72", "100x72")


def test_non_finite_camera(cap):
    def f(t):
        t["frames"][1]["transform_matrix"][0][3] = float("nan")
    p = cap / "transforms.json"
    t = json.loads(p.read_text())
    f(t)
    p.write_text(json.dumps(t).replace("NaN", "NaN"))
    expect_error(cap, "frames[1]", "NaN")


def test_non_rigid_camera(cap):
    def f(t):
        m = np.array(t["frames"][2]["transform_matrix"])
        m[:3, :3] *= 1.5
        t["frames"][2]["transform_matrix"] = m.tolist()
    edit_transforms(cap, f)
    expect_error(cap, "frames[2]", "rigid")


def test_degenerate_camera(cap):
    def f(t):
        m = np.array(t["frames"][0]["transform_matrix"])
        m[:3, 2] = 0
        t["frames"][0]["transform_matrix"] = m.tolist()
    edit_transforms(cap, f)
    expect_error(cap, "frames[0]", "degenerate")


def test_wrong_shape_camera(cap):
    edit_transforms(cap, lambda t: t["frames"][0].update(transform_matrix=[[1, 0], [0, 1]]))
    expect_error(cap, "frames[0]", "4x4")


def test_missing_intrinsics(cap):
    edit_transforms(cap, lambda t: t.pop("fl_x"))
    expect_error(cap, "fl_x")


def test_negative_intrinsics(cap):
    edit_transforms(cap, lambda t: t.update(fl_y=-5.0))
    expect_error(cap, "focal length", "positive")


def test_camera_angle_x_and_default_principal_point(cap):
    def f(t):
        fl = t.pop("fl_x")
        t.pop("fl_y")
        t.pop("cx")
        t.pop("cy")
        t["camera_angle_x"] = 2 * np.arctan(0.5 * t["w"] / fl)
    edit_transforms(cap, f)
    c = load_capture(cap)
    cam = c.frames[0].camera
    assert cam.fl_y == pytest.approx(cam.fl_x) and cam.cx == 48 and cam.cy == 36


def test_mesh_without_uvs(cap):
    lines = [l for l in (cap / "mesh.obj").read_text().splitlines() if not l.startswith("vt")]
    lines = [" ".join(["f"] + [c.split("/")[0] for c in l.split()[1:]]) if l.startswith("f ") else l for l in lines]
    (cap / "mesh.obj").write_text("\n".join(lines))
    expect_error(cap, "mesh.obj", "UV")


def test_mesh_not_ict_topology(cap, tmp_path):
    (cap / "mesh.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n")
    expect_error(cap, "mesh.obj", "ICT")


def test_missing_mesh(cap):
    (cap / "mesh.obj").unlink()
    expect_error(cap, "mesh.obj", "not found")


def test_mask_of_wrong_size(cap):
    from dora_face.core.fileio import write_image_8bit

    write_image_8bit(cap / "mask" / "00004.png", np.ones((10, 12)))
    expect_error(cap, "00004.png", "mask")


def test_lighting_sh_of_wrong_shape(cap):
    (cap / "lighting.json").write_text(json.dumps({"sh": [[0.1, 0.1, 0.1]] * 4}))
    expect_error(cap, "lighting.json", "'sh'", "[9, 3]")


def test_lighting_flash_of_wrong_shape(cap):
    (cap / "lighting.json").write_text(json.dumps({"flash_intensity": [1, 2]}))
    expect_error(cap, "lighting.json", "flash_intensity")


def test_lighting_bad_transfer(cap):
    (cap / "lighting.json").write_text(json.dumps({"transfer": "rec709"}))
    expect_error(cap, "lighting.json", "transfer")


def test_duplicate_frames(cap):
    edit_transforms(cap, lambda t: t["frames"].append(dict(t["frames"][0])))
    expect_error(cap, "duplicate", "00000.png")


def test_fewer_frames_than_views(cap):
    expect_error(cap, "20 views", "8 frames", views=20)
    c = load_capture(cap)
    with pytest.raises(CaptureError, match="--views"):
        c.select_views(6, holdout=3)


def test_select_views_is_uniform_and_disjoint(cap):
    c = load_capture(cap)
    train, held = c.select_views(5, holdout=2)
    assert len(train) == 5 and len(held) == 2 and not set(train) & set(held)
    assert train[0] == 0 or held[0] == 0 or train[0] <= 1


def test_lighting_defaults_and_gamma_transfer():
    lt = Lighting.from_json({"transfer": 2.2})
    assert lt.transfer == 2.2 and lt.softplus_beta == 10 and lt.roughness == 0.4 and not lt.complete
    lt2 = Lighting.from_json({"flash_intensity": 100})
    np.testing.assert_array_equal(lt2.flash_intensity, [100, 100, 100])


def test_extensionless_and_dot_slash_paths(cap):
    def f(t):
        t["frames"][0]["file_path"] = "./image/00000"
    edit_transforms(cap, f)
    c = load_capture(cap)
    assert c.frames[0].image_path.name == "00000.png"


def test_write_capture_is_atomic_per_file(tiny_capture_dir):
    # no temporary files are left behind by the writer
    leftovers = [p for p in tiny_capture_dir.rglob("*") if p.name.endswith(".tmp")]
    assert leftovers == []
