import json

import numpy as np
import torch

from dora_face.core.capture import load_capture
from dora_face.core.maps import read_maps
from dora_face.core.raster import rasterize_views
from dora_face.core.render import Lights, MapRenderer, PixelSet
from dora_face.core.synth import SynthConfig, make_synthetic_capture


def test_synthetic_capture_is_a_valid_capture_with_truth(tiny_capture_dir):
    c = load_capture(tiny_capture_dir)
    assert len(c) == 8 and c.lighting.complete and c.gt_dir is not None
    gt = read_maps(c.gt_dir)
    assert gt.resolution == 64
    assert (tiny_capture_dir / "contact_sheet.png").is_file()
    # cameras: 35-45 cm from the face, facing it, yaw spanning both sides
    from dora_face.core.synth import face_centre
    from dora_face.core.mesh import load_template

    centre = face_centre(load_template(), c.mesh)
    pos = np.stack([f.camera.position for f in c.frames])
    d = np.linalg.norm(pos - centre, axis=1)
    assert (d > 34).all() and (d < 46).all()
    fwd = -np.stack([f.camera.c2w[:3, 2] for f in c.frames])
    to_face = (centre - pos) / d[:, None]
    assert ((fwd * to_face).sum(1) > 0.99).all()
    yaw = np.degrees(np.arctan2(pos[:, 0] - centre[0], pos[:, 2] - centre[2]))
    assert yaw.min() < -55 and yaw.max() > 55


def test_synth_is_deterministic_for_a_seed(tmp_path):
    cfg = SynthConfig(seed=11, views=3, width=48, height=36, map_resolution=32)
    a = make_synthetic_capture(tmp_path / "a", cfg)
    b = make_synthetic_capture(tmp_path / "b", cfg)
    c = make_synthetic_capture(tmp_path / "c", SynthConfig(seed=12, views=3, width=48, height=36, map_resolution=32))
    ja, jb, jc = (json.loads((p / "transforms.json").read_text()) for p in (a, b, c))
    assert ja == jb and ja != jc
    for k in range(3):
        assert (a / "image" / f"{k:05d}.png").read_bytes() == (b / "image" / f"{k:05d}.png").read_bytes()
    assert (a / "mesh.obj").read_text() == (b / "mesh.obj").read_text()


def test_frames_re_render_from_the_truth(tmp_path):
    """Without noise, re-rendering gt/ with the stored lighting reproduces the 8-bit frames."""
    out = make_synthetic_capture(tmp_path / "s", SynthConfig(seed=2, views=4, width=80, height=60,
                                                             map_resolution=64, noise=0.0))
    c = load_capture(out)
    gt = read_maps(c.gt_dir)
    gbs = rasterize_views(c.mesh, [f.camera for f in c.frames])
    images = [c.load_image(i) for i in range(len(c))]
    px = PixelSet.from_gbuffers(gbs, images)
    mat = torch.cat([gt.diffuse, gt.specular, gt.normal, gt.roughness])
    with torch.no_grad():
        v = MapRenderer(px, 64).render(mat, Lights.from_lighting(c.lighting))
    err = (v - px.target).abs()
    # 16-bit map quantization + 8-bit frames: within about one code value
    assert float(err.max()) < 2.5 / 255 and float(err.mean()) < 0.6 / 255


def test_masks_cover_skin_not_eyes_or_background(tiny_capture_dir):
    c = load_capture(tiny_capture_dir)
    m = c.load_mask(4)
    img = c.load_image(4)
    assert m.any()
    assert img[m].mean() > 0.1  # masked pixels are lit face
    assert (img[~m].mean(axis=-1) < 0.02).mean() > 0.5  # most unmasked pixels are the dark background


def test_read_maps_reports_maps_of_different_sizes(tmp_path):
    import pytest

    from dora_face.core.errors import DoraError
    from dora_face.core.maps import Maps, write_maps

    write_maps(tmp_path, Maps.constant(32), exr=False)
    write_maps(tmp_path / "small", Maps.constant(16), exr=False)
    (tmp_path / "small" / "normal.png").replace(tmp_path / "normal.png")
    with pytest.raises(DoraError, match="different sizes"):
        read_maps(tmp_path)
    assert read_maps(tmp_path, resolution=32).normal.shape == (3, 32, 32)  # resampled on request


def test_backdrop_leaves_the_face_pixels_masks_and_truth_unchanged(tmp_path):
    """--backdrop --torso paints only pixels the mesh does not cover: the face's pixels (noise included), the
    masks, mesh, cameras and lighting are those of the same seed without it; the rest is the textured room."""
    from dora_face.core.fileio import read_image

    cfg = dict(seed=5, views=3, width=96, height=72, map_resolution=32)
    a = make_synthetic_capture(tmp_path / "bare", SynthConfig(**cfg))
    b = make_synthetic_capture(tmp_path / "room", SynthConfig(**cfg, backdrop=True, torso=True))
    ta, tb = (json.loads((p / "transforms.json").read_text()) for p in (a, b))
    room = tb["dora_synthetic"].pop("backdrop")
    assert ta == tb and room["wall"] and "torso" in room and "backdrop" not in ta["dora_synthetic"]
    for f in ("mesh.obj", "lighting.json", "gt/lighting.json", "gt/diffuse_albedo.png"):
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    c = load_capture(a)
    gbs = rasterize_views(c.mesh, [f.camera for f in c.frames])
    for k, gb in enumerate(gbs):
        name = f"{k:05d}.png"
        assert (a / "mask" / name).read_bytes() == (b / "mask" / name).read_bytes()
        ia, ib = read_image(a / "image" / name).reshape(-1, 3), read_image(b / "image" / name).reshape(-1, 3)
        face = np.zeros(len(ia), bool)
        face[gb.pix] = True
        assert np.array_equal(ia[face], ib[face])
        assert (ia[~face] == 0).all() and (ib[~face].mean(1) > 0.03).mean() > 0.95  # black -> lit wall
        assert ib[~face].std() > 0.03  # textured, not a flat colour


def test_backdrop_texture_is_the_same_surface_in_every_view():
    """The wall's albedo is a function of the surface point only (one level of detail per capture), so two
    views that see the same point see the same albedo: what SfM's matching relies on."""
    from dora_face.core.backdrop import albedo, finest_cell

    rng = np.random.default_rng(0)
    p = rng.uniform(-50, 50, (2000, 2))
    assert np.array_equal(albedo(p, finest_cell(1104.0), 3), albedo(p.copy(), finest_cell(1104.0), 3))
    assert not np.allclose(albedo(p, 0.7, 3), albedo(p, 0.7, 4))  # another seed, another texture
    a = albedo(p, 0.7, 3)
    assert 0.03 < a.min() and a.max() < 0.9 and a.std() > 0.05
    assert finest_cell(1104.0) == 0.7 and finest_cell(368.0) > 0.7  # coarser for a 320-wide capture
