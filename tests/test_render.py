import math

import numpy as np
import pytest
import torch

from dora_face.core import raster as R
from dora_face.core import render as RD
from dora_face.core.capture import Camera
from dora_face.core.fileio import linear_to_srgb, srgb_to_linear
from dora_face.core.synth import look_at
from scenes import frontal_camera, quad_mesh


def reference_pixel(c, s, r, n, p, o, L, sh, beta, transfer="srgb"):
    """An independent numpy transcription of CAPTURE_FORMAT.md for one shading point."""
    v = (o - p) / np.linalg.norm(o - p)
    l = v
    h = (l + v) / np.linalg.norm(l + v)
    nl, nv, nh, lh = n @ l, n @ v, n @ h, l @ h
    fd90 = 0.5 + 2 * r * lh**2
    diffuse = c / math.pi * (1 + (fd90 - 1) * (1 - nl) ** 5) * (1 + (fd90 - 1) * (1 - nv) ** 5)
    a = r**2
    D = a**2 / (math.pi * (nh**2 * (a**2 - 1) + 1) ** 2)
    G1 = lambda w: 2 / (1 + math.sqrt(1 + a**2 * (1 / w**2 - 1)))
    F0 = 0.08 * s
    Fr = F0 + (1 - F0) * (1 - lh) ** 5
    spec = D * G1(nl) * G1(nv) * Fr / (4 * nl * nv)
    flash = L / np.sum((p - o) ** 2) * (diffuse + spec) * max(nl, 0)
    x, y, z = n
    Y = np.array([0.282095, 0.488603 * y, 0.488603 * z, 0.488603 * x, 1.092548 * x * y, 1.092548 * y * z,
                  0.315392 * (3 * z * z - 1), 1.092548 * x * z, 0.546274 * (x * x - y * y)])
    amb = c * np.log1p(np.exp(beta * (Y @ sh))) / beta
    lo = np.clip(flash + amb, 0, 1)
    if transfer == "srgb":
        return np.where(lo <= 0.0031308, 12.92 * lo, 1.055 * lo ** (1 / 2.4) - 0.055)
    return lo ** (1 / transfer)


def scene(mesh, cam):
    gb = R.rasterize_view(mesh, cam)
    return gb, RD.PixelSet.from_gbuffers([gb], dtype=torch.float64)


def world_points(cam, gb):
    # the plane z = 0 hit by each pixel's ray
    x = gb.pix % cam.w + 0.5
    y = gb.pix // cam.w + 0.5
    d = np.stack([(x - cam.cx) / cam.fl_x, -(y - cam.cy) / cam.fl_y, -np.ones_like(x, float)], 1) @ cam.c2w[:3, :3].T
    o = cam.position
    t = -o[2] / d[:, 2]
    return o + t[:, None] * d


LIGHT = dict(L=np.array([900.0, 800.0, 700.0]), beta=10.0)


def sh_coeffs(seed=0):
    return np.random.default_rng(seed).normal(0, 0.1, (9, 3)) + np.array([[-0.2, -0.2, -0.2]] + [[0, 0, 0]] * 8)


@pytest.mark.parametrize("transfer", ["srgb", 2.2])
def test_flat_quad_with_constant_maps_matches_the_closed_form(transfer):
    cam = Camera(w=40, h=30, fl_x=45, fl_y=45, cx=20, cy=15, c2w=look_at(np.array([4.0, -3.0, 25.0]), np.zeros(3)))
    gb, px = scene(quad_mesh(16.0), cam)
    c = np.array([0.6, 0.4, 0.3])
    s, r = 0.5, 0.4
    sh = sh_coeffs()
    maps = RD_maps(16, c, s, (0, 0, 1), r)
    lights = RD.Lights(torch.tensor(LIGHT["L"]), torch.tensor(sh), LIGHT["beta"], transfer)
    out = RD.MapRenderer(px, 16).render(maps, lights).numpy()
    P = world_points(cam, gb)
    ref = np.stack([reference_pixel(c, s, r, np.array([0, 0, 1.0]), p, cam.position, LIGHT["L"], sh, 10.0, transfer)
                    for p in P])
    np.testing.assert_allclose(out, ref, atol=2e-5)
    assert 0.05 < out.mean() < 0.95  # a meaningful exposure, not clamped


def RD_maps(n, c, s, t, r, dtype=torch.float64):
    m = torch.zeros(8, n, n, dtype=dtype)
    m[0:3] = torch.tensor(c, dtype=dtype).view(3, 1, 1)
    m[3] = s
    m[4:7] = torch.tensor(t, dtype=dtype).view(3, 1, 1)
    m[7] = r
    return m


def test_tangent_space_normal_tilts_toward_increasing_u():
    cam = frontal_camera(25.0, w=32, h=24, f=30.0)
    gb, px = scene(quad_mesh(16.0), cam)
    a = math.radians(30)
    t = (math.sin(a), 0.0, math.cos(a))  # +X of tangent space = increasing u = world +X on this quad
    c = np.array([0.5, 0.5, 0.5])
    sh = sh_coeffs(1)
    lights = RD.Lights(torch.tensor(LIGHT["L"]), torch.tensor(sh), 10.0)
    out = RD.MapRenderer(px, 8).render(RD_maps(8, c, 0.4, t, 0.4), lights).numpy()
    P = world_points(cam, gb)
    n = np.array([math.sin(a), 0, math.cos(a)])
    ref = np.stack([reference_pixel(c, 0.4, 0.4, n, p, cam.position, LIGHT["L"], sh, 10.0) for p in P])
    np.testing.assert_allclose(out, ref, atol=2e-5)
    # +Y of tangent space = increasing v = world +Y
    out_y = RD.MapRenderer(px, 8).render(RD_maps(8, c, 0.4, (0, math.sin(a), math.cos(a)), 0.4), lights).numpy()
    n_y = np.array([0, math.sin(a), math.cos(a)])
    ref_y = np.stack([reference_pixel(c, 0.4, 0.4, n_y, p, cam.position, LIGHT["L"], sh, 10.0) for p in P])
    np.testing.assert_allclose(out_y, ref_y, atol=2e-5)


def test_sh_basis_values():
    n = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.6, 0.0, 0.8]], dtype=torch.float64)
    Y = RD.sh_basis(n).numpy()
    np.testing.assert_allclose(Y[0], [0.282095, 0, 0.488603, 0, 0, 0, 0.315392 * 2, 0, 0])
    np.testing.assert_allclose(Y[1], [0.282095, 0, 0, 0.488603, 0, 0, -0.315392, 0, 0.546274])
    np.testing.assert_allclose(Y[2], [0.282095, 0.488603, 0, 0, 0, 0, -0.315392, 0, -0.546274])
    np.testing.assert_allclose(Y[3, 7], 1.092548 * 0.48)
    # orthonormality over the sphere (Monte Carlo)
    g = torch.Generator().manual_seed(0)
    d = torch.nn.functional.normalize(torch.randn(200000, 3, generator=g, dtype=torch.float64), dim=1)
    Yd = RD.sh_basis(d)
    gram = (Yd.T @ Yd / len(d) * 4 * math.pi).numpy()
    np.testing.assert_allclose(gram, np.eye(9), atol=0.03)


def test_srgb_round_trip_and_reference_values():
    x = torch.linspace(0, 1, 1001, dtype=torch.float64)
    np.testing.assert_allclose(srgb_to_linear(linear_to_srgb(x)).numpy(), x.numpy(), atol=1e-12)
    assert float(linear_to_srgb(torch.tensor(0.5, dtype=torch.float64))) == pytest.approx(0.735356983, abs=1e-8)
    assert float(srgb_to_linear(torch.tensor(0.04045, dtype=torch.float64))) == pytest.approx(0.04045 / 12.92)
    a = np.linspace(0, 1, 11)
    np.testing.assert_allclose(srgb_to_linear(linear_to_srgb(a)), a, atol=1e-12)


def test_colocated_shading_equals_the_general_disney_brdf():
    g = torch.Generator().manual_seed(0)
    k = 500
    ndv = torch.rand(k, 1, generator=g, dtype=torch.float64) * 0.95 + 0.05
    c = torch.rand(k, 3, generator=g, dtype=torch.float64)
    s = torch.rand(k, 1, generator=g, dtype=torch.float64)
    r = torch.rand(k, 1, generator=g, dtype=torch.float64) * 0.8 + 0.1
    general = RD.disney_brdf(ndv, ndv, ndv, 1.0, c, s, r) * ndv
    # shade() on a synthetic PixelSet whose view direction gives these cosines
    n = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand(k, 3)
    sin = torch.sqrt(1 - ndv**2)
    to_cam = torch.cat([sin, torch.zeros_like(sin), ndv], 1)
    px = RD.PixelSet(view=torch.zeros(k, dtype=torch.long), pix=torch.arange(k), X=torch.zeros(k), Y=torch.zeros(k),
                     rho=torch.ones(k), normal=n, tangent=torch.tensor([[1.0, 0, 0]], dtype=torch.float64).expand(k, 3),
                     sign=torch.ones(k, dtype=torch.float64), to_cam=to_cam, inv_d2=torch.ones(k, dtype=torch.float64),
                     target=None, mask=torch.ones(k, dtype=torch.bool), sizes=[(1, k)])
    mat = torch.cat([c, s, torch.tensor([[0.0, 0, 1]], dtype=torch.float64).expand(k, 3), r], 1)
    lights = RD.Lights(torch.ones(3, dtype=torch.float64) * 0.2, torch.full((9, 3), -5.0, dtype=torch.float64),
                       10.0, 1.0)
    out = RD.shade(mat, px, lights, flash_only=True)
    np.testing.assert_allclose(out.numpy(), (0.2 * general).clamp(0, 1).numpy(), rtol=1e-10, atol=1e-12)


def small_scene(n_map=8):
    cam = Camera(w=12, h=10, fl_x=14, fl_y=14, cx=6, cy=5, c2w=look_at(np.array([3.0, 2.0, 22.0]), np.zeros(3)))
    gb = R.rasterize_view(quad_mesh(16.0), cam)
    return RD.PixelSet.from_gbuffers([gb], dtype=torch.float64)


def test_renderer_gradcheck_maps_and_lighting():
    px = small_scene()
    g = torch.Generator().manual_seed(0)
    maps = RD_maps(8, (0.4, 0.3, 0.2), 0.5, (0, 0, 1), 0.45)
    maps = maps + 0.05 * torch.rand(maps.shape, generator=g, dtype=torch.float64)
    maps.requires_grad_(True)
    flash = torch.tensor([400.0, 380.0, 350.0], dtype=torch.float64, requires_grad=True)
    sh = torch.tensor(sh_coeffs(2), requires_grad=True)
    mr = RD.MapRenderer(px, 8)

    def f(m, fl, s):
        return mr.render(m, RD.Lights(fl, s, 10.0, "srgb"))

    out = f(maps, flash, sh).detach()
    assert 0.05 < float(out.min()) and float(out.max()) < 0.95  # away from the clamps
    assert torch.autograd.gradcheck(f, (maps, flash, sh), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_patch_rendering_equals_full_map_rendering(template):
    from dora_face.core.synth import face_centre

    n = 128
    target = face_centre(template)
    cams = [Camera(w=200, h=150, fl_x=230, fl_y=230, cx=100, cy=75,
                   c2w=look_at(target + 40 * np.array([np.sin(a), 0.1, np.cos(a)]), target)) for a in (-0.5, 0.4)]
    gbs = R.rasterize_views(template.mesh, cams)
    px = RD.PixelSet.from_gbuffers(gbs)
    g = torch.Generator().manual_seed(1)
    maps = torch.nn.functional.interpolate(torch.rand(1, 8, 16, 16, generator=g), size=(n, n), mode="bilinear")[0]
    maps[4:7] = maps[4:7] * 0.4 - 0.2
    maps[6] += 1
    lights = RD.Lights(torch.tensor([2500.0] * 3), torch.tensor(sh_coeffs(3), dtype=torch.float32))
    full = RD.MapRenderer(px, n).render(maps, lights)
    patches = [RD.Patch(32, 64, 32), RD.Patch(0, 0, 64), RD.Patch(64, 32, 64)]
    pr = RD.PatchRenderer(px, n, patches)
    X, Y = px.X * n, px.Y * n
    lod = RD.lod_of(px, n)
    for k, p in enumerate(patches):
        idx = pr.pixels(k)
        assert len(idx) > 50
        out = pr.render(k, maps[:, p.row0:p.row0 + p.size, p.col0:p.col0 + p.size], lights)
        # interior: the trilinear footprint (2^ceil(lod) texels at most) stays inside the patch
        reach = 2.0 ** torch.ceil(lod[idx].clamp(0, pr.levels[k])) + 1
        xl, yl = X[idx] - p.col0, Y[idx] - p.row0
        inside = (xl > reach) & (xl < p.size - reach) & (yl > reach) & (yl < p.size - reach)
        assert inside.float().mean() > 0.5
        diff = (out - full[idx]).abs()
        assert float(diff[inside].max()) < 1e-5
        # on the border ring the patch repeats its edge texels: small but not necessarily zero
        assert float(diff.max()) < 0.2


def test_minified_checkerboard_is_filtered_by_mipmaps():
    cam = frontal_camera(400.0, w=16, h=16, f=40.0)  # the 10-unit quad covers ~1 pixel per 32 texels
    gb = R.rasterize_view(quad_mesh(10.0), cam)
    px = RD.PixelSet.from_gbuffers([gb], dtype=torch.float64)
    n = 64
    ij = torch.arange(n)
    checker = ((ij[:, None] + ij[None, :]) % 2).double()
    maps = RD_maps(n, (0, 0, 0), 0.0, (0, 0, 1), 0.5)
    maps[0:3] = checker
    mr = RD.MapRenderer(px, n)
    mat = mr.material(maps)
    assert float(RD.lod_of(px, n).min()) > 4
    np.testing.assert_allclose(mat[:, 0].numpy(), 0.5, atol=1e-6)


def test_interior_only_patch_pixels_render_exactly_as_the_full_map(template):
    from dora_face.core.synth import face_centre

    n = 128
    target = face_centre(template)
    cam = Camera(w=200, h=150, fl_x=230, fl_y=230, cx=100, cy=75,
                 c2w=look_at(target + 40 * np.array([0.3, 0.1, 0.95]), target))
    px = RD.PixelSet.from_gbuffers(R.rasterize_views(template.mesh, [cam]))
    g = torch.Generator().manual_seed(2)
    maps = torch.nn.functional.interpolate(torch.rand(1, 8, 32, 32, generator=g), size=(n, n), mode="bilinear")[0]
    maps[6] += 1
    lights = RD.Lights(torch.tensor([2500.0] * 3), torch.tensor(sh_coeffs(4), dtype=torch.float32))
    full = RD.MapRenderer(px, n).render(maps, lights)
    patches = [RD.Patch(32, 32, 64), RD.Patch(0, 64, 64)]
    everything = RD.PatchRenderer(px, n, patches)
    inner = RD.PatchRenderer(px, n, patches, interior_only=True)
    for k, p in enumerate(patches):
        sub = maps[:, p.row0:p.row0 + p.size, p.col0:p.col0 + p.size]
        out = inner.render(k, sub, lights)
        assert 0.6 * len(everything.pixels(k)) < len(inner.pixels(k)) <= len(everything.pixels(k))
        ex = inner.exact[k]
        assert ex.float().mean() > 0.6
        assert float((out - full[inner.pixels(k)])[ex].abs().max()) < 1e-5
