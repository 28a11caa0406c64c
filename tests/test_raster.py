import numpy as np
import pytest

from dora_face.core import raster as R
from dora_face.core.mesh import Mesh
from dora_face.core.synth import look_at
from dora_face.core.capture import Camera
from scenes import frontal_camera, pixel_rays, quad_mesh, ray_triangle


def merge(*meshes):
    v, ps, cv, uv, cuv = [], [0], [], [], []
    nv = nuv = 0
    for m in meshes:
        v.append(m.vertices)
        uv.append(m.uvs)
        cv.append(m.corner_v + nv)
        cuv.append(m.corner_uv + nuv)
        ps += (m.poly_start[1:] + ps[-1]).tolist()
        nv += len(m.vertices)
        nuv += len(m.uvs)
    return Mesh(np.vstack(v), np.array(ps), np.concatenate(cv), np.vstack(uv), np.concatenate(cuv))


@pytest.mark.parametrize("near_first", [True, False])
def test_depth_test_keeps_the_nearest_surface_whatever_the_order(near_first):
    near = quad_mesh(4.0, z=2.0)
    far = quad_mesh(8.0, z=0.0)
    m = merge(near, far) if near_first else merge(far, near)
    cam = frontal_camera(20.0)
    gb = R.rasterize_view(m, cam)
    near_face = 0 if near_first else 1
    centre = (cam.h // 2) * cam.w + cam.w // 2
    k = np.searchsorted(gb.pix, centre)
    assert gb.pix[k] == centre and gb.face[k] == near_face
    assert gb.dist[k] == pytest.approx(np.hypot(18.0, np.hypot(0.5, 0.5) * 18.0 / 60.0), rel=1e-4)


def test_projection_follows_the_contract():
    cam = frontal_camera(10.0, w=80, h=60, f=50.0)
    p = np.array([[1.0, 2.0, 0.0]])
    xy, z = cam.project(p)
    # camera space (1, 2, -10): x = cx + f X / -Z, y = cy - f Y / -Z
    np.testing.assert_allclose(xy[0], [40 + 50 * 0.1, 30 - 50 * 0.2])
    assert z[0] == pytest.approx(10.0)


def test_gbuffer_matches_brute_force_ray_casting_on_the_face(template):
    m = template.mesh
    target = m.vertices[template.landmarks].mean(0)
    # a 3/4 view: the nose occludes part of the far cheek
    pos = target + 38.0 * np.array([np.sin(np.radians(50)), 0.1, np.cos(np.radians(50))])
    cam = Camera(w=120, h=90, fl_x=140, fl_y=140, cx=60, cy=45, c2w=look_at(pos, target))
    gb = R.rasterize_view(m, cam)
    rng = np.random.default_rng(0)
    sample = rng.choice(len(gb), 60, replace=False)
    o, d = pixel_rays(cam, gb.pix[sample])
    tri_pos = m.vertices[m.corner_v[m.triangle_corners]]
    t, tid = ray_triangle(o, d, tri_pos)
    assert (tid >= 0).all()
    np.testing.assert_allclose(gb.dist[sample], t, rtol=1e-4)
    assert (m.triangle_polygon[tid] == gb.face[sample]).mean() > 0.95  # edges may go either way
    # and pixels the ray misses are not covered
    cover = gb.coverage().reshape(-1)
    empty = rng.choice(np.nonzero(~cover)[0], 40, replace=False)
    o2, d2 = pixel_rays(cam, empty)
    t2, _ = ray_triangle(o2, d2, tri_pos)
    assert np.isinf(t2).mean() > 0.9


def test_uv_derivatives_match_finite_differences():
    m = quad_mesh(10.0)
    cam = Camera(w=64, h=48, fl_x=60, fl_y=60, cx=32, cy=24, c2w=look_at(np.array([6.0, 3.0, 18.0]), np.zeros(3)))
    gb = R.rasterize_view(m, cam)
    uv_img = np.full((cam.h * cam.w, 2), np.nan)
    uv_img[gb.pix] = gb.uv
    right = gb.pix + 1
    ok = (gb.pix % cam.w < cam.w - 1) & np.isfinite(uv_img[np.minimum(right, len(uv_img) - 1), 0])
    fd = uv_img[right[ok]] - gb.uv[ok]
    np.testing.assert_allclose(gb.duv_dx[ok], fd, atol=2e-5)


def test_interpolated_frame_on_a_plane():
    gb = R.rasterize_view(quad_mesh(10.0), frontal_camera(20.0))
    np.testing.assert_allclose(gb.normal, np.tile([0, 0, 1.0], (len(gb), 1)), atol=1e-6)
    np.testing.assert_allclose(gb.tangent, np.tile([1.0, 0, 0], (len(gb), 1)), atol=1e-6)
    assert (gb.sign == 1).all() and gb.front.all()


def test_uv_coverage_of_a_half_tile_triangle():
    m = Mesh(vertices=np.zeros((3, 3)), poly_start=np.array([0, 3]), corner_v=np.arange(3),
             uvs=np.array([[0, 0], [1, 0], [0, 1.0]]), corner_uv=np.arange(3))
    cov = R.uv_coverage(m, 64)
    assert abs(cov.mean() - 0.5) < 0.02
    assert cov[-1, 0] and not cov[0, -1]  # bottom-left (v = 0 at the bottom) is inside


def test_gbuffers_are_cached_on_disk(template, tmp_path, monkeypatch):
    cam = frontal_camera(40.0, w=48, h=36, f=50.0, target=template.mesh.vertices.mean(0))
    a = R.rasterize_views(template.mesh, [cam], cache_dir=tmp_path)
    assert len(list(tmp_path.glob("gbuffer_*.npz"))) == 1

    def fail(*_a, **_k):
        raise AssertionError("rasterized again")

    monkeypatch.setattr(R, "rasterize_view", fail)
    b = R.rasterize_views(template.mesh, [cam], cache_dir=tmp_path)
    np.testing.assert_array_equal(a[0].pix, b[0].pix)
    np.testing.assert_array_equal(a[0].uv, b[0].uv)
    # a moved camera is a different key
    cam2 = frontal_camera(41.0, w=48, h=36, f=50.0, target=template.mesh.vertices.mean(0))
    with pytest.raises(AssertionError, match="rasterized again"):
        R.rasterize_views(template.mesh, [cam2], cache_dir=tmp_path)
