"""The refinement beyond the identity model (core/registration/refine.py and the outline, photo and offset field
modules it fits with) on a small synthetic sweep with the
true cameras: frames rendered by the project's renderer (a flash-lit face on black), landmarks biased as a
whole (those of a different face), so the identity fit starts millimetres off, as with MediaPipe."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from dora_face.core.errors import Cancelled
from dora_face.core.registration.correspondence import load_table
from dora_face.core.registration.fit import FitResult, FitSettings, _rodrigues, fit_identity
from dora_face.core.registration.offset_field import flipped_faces, interior_edges, offset_basis, surface_distances
from dora_face.core.registration.refine import BrightBackground, RefineSettings, refine_mesh
from dora_face.core.synth import face_centre, ground_truth_maps, phone_sweep, random_lighting, render_capture_images

FAST = RefineSettings()
MAX_STRAIN = 0.1  # |offset difference| / edge length along any edge; measured 0.072


@pytest.fixture(scope="module")
def table():
    return load_table()


@pytest.fixture(scope="module")
def tris(template):
    return template.mesh.corner_v[template.mesh.triangle_corners]


@pytest.fixture(scope="module")
def sweep(template, table):
    """10 views 400x300 of a random identity, and the identity fit to landmarks biased as a whole, as
    MediaPipe's are: the true surface points turned by 3 deg, shrunk by 4 % and moved 2.5 mm back, about the
    face's centre, then projected with 1 px noise."""
    rng = np.random.default_rng(7)
    D = template.identities
    w_true = rng.standard_normal(len(D))
    truth = template.mesh.vertices + np.tensordot(w_true, D, axes=1)
    mesh = template.mesh.with_vertices(truth)
    cams = phone_sweep(10, face_centre(template, mesh), rng, 400, 300)
    images, _ = render_capture_images(mesh, cams, ground_truth_maps(template, 64, 7), random_lighting(rng))
    P = table.points(truth)
    c = P[table.valid].mean(0)
    Rb = _rodrigues(torch.tensor([0.05, 0.0, 0.0], dtype=torch.float64)).numpy()
    P = 0.96 * (P - c) @ Rb.T + c + np.array([0.0, 0.1, -0.25])
    obs = np.zeros((len(cams), 478, 2))
    obs[:, :468] = np.stack([c.project(P)[0] for c in cams]) + rng.normal(0, 1.0, (len(cams), 468, 2))
    mask = np.zeros((len(cams), 478), bool)
    mask[:, :468] = True
    fit = fit_identity(template, table, cams, obs, mask, FitSettings(fix_scale=True))
    return truth, cams, images, obs, fit


def _err_mm(a, b):
    e = 10 * np.linalg.norm(a - b, axis=1)
    return e.mean(), np.percentile(e, 95)


def test_refinement_recovers_the_shape_that_biased_landmarks_miss(template, table, tris, sweep):
    truth, cams, images, obs, fit = sweep
    m0, p0 = _err_mm(fit.vertices, truth)
    res = refine_mesh(template, cams, images, fit, obs, FAST, table=table)
    m1, p1 = _err_mm(res.vertices, truth)
    print(f"identity fit {m0:.2f} mm mean (p95 {p0:.2f}) -> refined {m1:.2f} (p95 {p1:.2f}); outline "
          f"{res.silhouette_px}; {res.timings}; flipped against the truth {flipped_faces(tris, truth, res.vertices)} "
          f"(the fit: {flipped_faces(tris, truth, fit.vertices)})")
    # measured: 4.47 mm mean (p95 8.32) -> 1.31 (p95 3.07), a factor 3.4 (the outline alone: 1.51); the outline
    # 3.7 -> 0.22 px median
    assert m1 < 0.5 * m0 and m1 < 2.0 and p1 < 0.65 * p0
    assert res.silhouette_px["after_median"] < 0.4 and res.silhouette_px["before_median"] > 2.5
    # valid: the identity model itself turns a few of its tiniest triangles over (a random identity turns 2
    # against the mean template); measured: 2 of 18460 against the truth, as many as the identity fit
    assert flipped_faces(tris, truth, res.vertices) <= flipped_faces(tris, truth, fit.vertices) + 4
    assert not res.offsets_cm.any()  # the default: no offset field


def test_offset_field_stays_smooth_bounded_and_valid(template, table, tris, sweep):
    """With the offset field beyond the identity model (RefineSettings.offsets): it still improves on the fit,
    turns no triangle over, and stays within its bound."""
    truth, cams, images, obs, fit = sweep
    st = RefineSettings(offsets=True)
    res = refine_mesh(template, cams, images, fit, obs, st, table=table)
    m0, _ = _err_mm(fit.vertices, truth)
    m1, _ = _err_mm(res.vertices, truth)
    d = np.linalg.norm(res.offsets_cm, axis=1)
    # the same pose and identity without the offsets: what the field alone changes
    bare = res.scale * (template.mesh.vertices + np.tensordot(res.weights, template.identities, axes=1)) \
        @ res.rotation.T + res.translation
    e = np.unique(np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), 1), axis=0)
    strain = (np.linalg.norm(res.offsets_cm[e[:, 0]] - res.offsets_cm[e[:, 1]], axis=1)
              / np.linalg.norm(template.mesh.vertices[e[:, 0]] - template.mesh.vertices[e[:, 1]], axis=1))
    print(f"with offsets: {m0:.2f} -> {m1:.2f} mm mean; largest offset {10 * d.max():.2f} mm, largest strain "
          f"{strain.max():.3f}; flipped by the field {flipped_faces(tris, bare, res.vertices)}")
    # measured: 4.47 -> 1.35 mm mean, largest offset 0.91 mm, strain 0.072
    assert m1 < 0.5 * m0
    assert flipped_faces(tris, bare, res.vertices) == 0
    assert 0 < d.max() <= st.max_offset_cm * np.sqrt(3) + 1e-9
    assert strain.max() < MAX_STRAIN


def test_without_landmarks_the_outline_alone_still_helps(template, tris, sweep):
    """From the mean template in a pose 1.7 deg and 2.7 mm off, the frames' outlines alone."""
    truth, cams, images, _, _ = sweep
    R = _rodrigues(torch.tensor([0.02, -0.02, 0.01], dtype=torch.float64)).numpy()
    start = FitResult(weights=np.zeros(len(template.identities)), rotation=R, translation=np.array([0.2, -0.15, 0.1]),
                      scale=1.0, vertices=template.mesh.vertices @ R.T + np.array([0.2, -0.15, 0.1]))
    m0, _ = _err_mm(start.vertices, truth)
    res = refine_mesh(template, cams, images, start, None, FAST)
    m1, _ = _err_mm(res.vertices, truth)
    print(f"mean template {m0:.2f} mm -> refined {m1:.2f}")
    assert m1 < 0.6 * m0  # measured: 4.23 -> 1.50 mm mean, a factor 2.8
    assert flipped_faces(tris, start.vertices, res.vertices) <= 10


def test_offset_field_follows_the_surface(template, tris):
    V = template.mesh.vertices
    d = surface_distances(V, tris, np.array([0]), 1e9)[0]
    # along edges: never shorter than the straight line, exact on a neighbour
    assert np.all(d >= np.linalg.norm(V - V[0], axis=1) - 1e-9)
    nb = tris[np.any(tris == 0, axis=1)].reshape(-1)
    nb = nb[nb != 0]
    np.testing.assert_allclose(d[nb], np.linalg.norm(V[nb] - V[0], axis=1), rtol=1e-12)
    W = offset_basis(V, tris, 1.5)
    np.testing.assert_allclose(W.sum(1), 1.0, rtol=1e-9)  # a constant offset is representable
    e, f = interior_edges(tris, len(V), 2)
    assert len(e) == len(f) and np.all(f[:, 0] != f[:, 1])


def test_bad_input_gets_one_line_messages(template, table, sweep):
    truth, cams, images, obs, fit = sweep
    with pytest.raises(ValueError, match="9 images for 10 cameras"):
        refine_mesh(template, cams, images[:9], fit, obs, FAST, table=table)
    with pytest.raises(ValueError, match="frame 0 is 200x150, its camera 400x300"):
        refine_mesh(template, cams, [im[::2, ::2] for im in images], fit, obs, FAST, table=table)
    bright = [np.full_like(im, 0.8) for im in images]  # a bright background: no outline to see
    with pytest.raises(BrightBackground, match="not dark.*--no-refine") as e:
        refine_mesh(template, cams, bright, fit, obs, RefineSettings(edge="threshold"), table=table)
    assert "\n" not in str(e.value)
    with pytest.raises(BrightBackground, match="only 0 points.*gradient edges.*--no-refine") as e:
        refine_mesh(template, cams, bright, fit, obs, FAST, table=table)  # auto: no step to find either
    assert "\n" not in str(e.value)


def test_in_front_of_a_lit_backdrop_the_outline_is_found_by_its_step(template, table, sweep):
    """The same sweep with `dora synth`'s textured wall painted behind the face: the threshold cannot see the
    outline; the gradient edges can, and take about half the identity fit's error away (on black: 2/3)."""
    from dora_face.core.synth import SynthConfig, add_backdrop
    from dora_face.core.registration.fit import FitSettings

    truth, cams, images, obs, fit = sweep
    rng = np.random.default_rng(7)  # the fixture's scene again, for the frames' G-buffers
    mesh = template.mesh.with_vertices(truth)
    from dora_face.core.synth import rasterize_views

    walled = [im.copy() for im in images]
    add_backdrop(walled, rasterize_views(mesh, cams), cams, mesh, template, random_lighting(rng),
                 SynthConfig(seed=7, views=10, width=400, height=300, noise=0.01, backdrop=True))
    with pytest.raises(BrightBackground, match="not dark"):
        refine_mesh(template, cams, walled, fit, obs, RefineSettings(edge="threshold"), table=table)
    lines = []
    ref = refine_mesh(template, cams, walled, fit, obs, FAST, table=table, log=lines.append)
    assert any("background around the face is lit" in m for m in lines)
    before, after = _err_mm(fit.vertices, truth)[0], _err_mm(ref.vertices, truth)[0]
    print(f"identity fit {before:.2f} mm, refined in front of the wall {after:.2f} mm")
    assert after < 0.7 * before, (before, after)  # measured 4.47 -> 2.50 mm (on black: 1.31; the outline alone:
    # 2.1, so at 400x300 with a 64^2 skin the plane sweep costs here what it gains at 960x720, docs/capture.md)
    assert ref.silhouette_px["after_median"] < 0.5 * ref.silhouette_px["before_median"]


def test_refinement_is_cancellable_and_reports_progress(template, table, sweep):
    truth, cams, images, obs, fit = sweep
    ev = threading.Event()
    seen = []

    def progress(i, n):
        seen.append((i, n))
        ev.set()

    with pytest.raises(Cancelled):
        refine_mesh(template, cams, images, fit, obs, FAST, table=table, progress=progress, cancel=ev)
    assert seen == [(1, FAST.rounds)]


def test_photo_sweep_finds_the_surface_along_the_normal(template, tris, sweep):
    """The plane sweep (RefineSettings.photo, on by default): vertices of a mesh pushed 1.2 mm out along its
    normals are placed back near the true surface by where nearby views' patches agree."""
    from dora_face.core.registration.photo import photo_matches

    truth, cams, images, _, _ = sweep
    nrm = np.zeros_like(truth)
    nrm[template.mesh.corner_v] = template.mesh.with_vertices(truth).corner_normals
    out = truth + 0.12 * nrm
    gray = np.stack([im.mean(-1) for im in images])
    ids, n, target = photo_matches(out, nrm, tris, cams, gray, RefineSettings(photo=True, photo_stride=1))
    moved = ((target - out[ids]) * n).sum(1)
    print(f"{len(ids)} vertices placed; their move along the normal: median {10 * np.median(moved):.2f} mm, "
          f"within 0.6 mm of -1.2 mm: {np.mean(np.abs(moved + 0.12) < 0.06):.2f}")
    # measured: 855 vertices, median move -1.06 mm, half of them within 0.6 mm of -1.2 mm
    assert len(ids) > 500
    assert abs(np.median(moved) + 0.12) < 0.04


def test_register_refines_in_front_of_a_backdrop_and_skips_in_one_line_where_it_cannot(tmp_path, table):
    """`dora register` on a sweep in front of a textured wall (`dora synth --backdrop`): the refinement finds the
    outline by its step; where it cannot (here: a threshold edge forced on the lit wall) it is skipped with one
    line and the identity fit is written, as --no-refine writes it."""
    from pathlib import Path

    from dora_face.core.capture import load_capture
    from dora_face.core.registration.landmarks import write_landmarks
    from dora_face.core.registration.register import RegisterConfig, register
    from dora_face.core.synth import SynthConfig, make_synthetic_capture

    d = Path(tmp_path) / "cap"
    make_synthetic_capture(d, SynthConfig(seed=3, views=8, width=320, height=240, map_resolution=32, backdrop=True))
    cap = load_capture(d)
    P = table.points(cap.mesh.vertices)
    write_landmarks(d / "lm.json", {f.file_path: f.camera.project(P)[0] for f in cap.frames})
    truth = cap.mesh.vertices
    lines = []
    rep = register(RegisterConfig(capture=d, landmarks=d / "lm.json", keep_scale=True, masks=False), log=lines.append)
    assert rep["refine"] is not None and rep["refine_skipped"] is None
    assert sum("background around the face is lit" in m for m in lines) == 1
    refined = load_capture(d).mesh.vertices
    register(RegisterConfig(capture=d, landmarks=d / "lm.json", keep_scale=True, masks=False, refine=False),
             log=lines.append)
    fitted = load_capture(d).mesh.vertices
    e_fit, e_ref = (np.linalg.norm(v - truth, axis=1).mean() for v in (fitted, refined))
    print(f"identity fit {10 * e_fit:.2f} mm, refined in front of the wall {10 * e_ref:.2f} mm")
    assert np.abs(refined - fitted).max() > 1e-3 and e_ref < 0.85 * e_fit  # measured 3.24 -> 2.42 mm (the outline alone: 2.28)
    # frames where nothing stands out (a uniform bright picture): skipped in one line, the identity fit written
    from dora_face.core.fileio import write_image_8bit

    for f in cap.frames:
        write_image_8bit(f.image_path, np.full((240, 320, 3), 0.8, np.float32))
    lines.clear()
    rep = register(RegisterConfig(capture=d, landmarks=d / "lm.json", keep_scale=True, masks=False), log=lines.append)
    assert rep["refine"] is None and "points of the face's outline" in rep["refine_skipped"]
    assert sum("refinement skipped" in m for m in lines) == 1
    np.testing.assert_allclose(fitted, load_capture(d).mesh.vertices, atol=1e-6)  # what --no-refine writes
