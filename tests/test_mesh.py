import numpy as np
import pytest

from dora_face.core import mesh as M
from dora_face.core.errors import CaptureError, TemplateError


def test_obj_reader_keeps_vertex_identity_and_uv_corners(template):
    m = template.mesh
    assert len(m.vertices) == M.ICT_FACE_VERTICES and m.n_polygons == M.ICT_FACE_POLYGONS
    # a vertex on a UV seam keeps one index but several UVs
    uv_per_vertex = {}
    for v, t in zip(m.corner_v, m.corner_uv):
        uv_per_vertex.setdefault(int(v), set()).add(int(t))
    assert len(m.uvs) > len(m.vertices)
    assert max(len(s) for s in uv_per_vertex.values()) >= 2


def test_reads_triangles_quads_and_negative_indices(tmp_path):
    p = tmp_path / "m.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 2 0 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvt 0.5 0.5\n"
                 "f 1/1 2/2 3/3 4/4\nf -4/-4 -1/-1 -3/-3\n")
    m = M.read_obj(p)
    assert m.n_polygons == 2 and m.poly_sizes.tolist() == [4, 3]
    assert m.triangle_corners.shape == (3, 3)
    # Blender's quad split (0, 1, 2), (0, 2, 3)
    assert m.triangle_corners[:2].tolist() == [[0, 1, 2], [0, 2, 3]]
    assert m.corner_v[4:].tolist() == [1, 4, 2]


def test_malformed_obj_names_file_and_line(tmp_path):
    p = tmp_path / "bad.obj"
    p.write_text("v 0 0 0\nv 1 0 zero\n")
    with pytest.raises(CaptureError, match=r"bad\.obj.*line 2"):
        M.read_obj(p)


def test_face_region_cut_of_full_ict_mesh(template):
    t = template.mesh
    extra_v = np.random.default_rng(0).normal(size=(50, 3))
    n_v = len(t.vertices)
    full = M.Mesh(
        vertices=np.vstack([t.vertices, extra_v]),
        poly_start=np.concatenate([t.poly_start, t.poly_start[-1] + np.array([3, 6])]),
        corner_v=np.concatenate([t.corner_v, [n_v, n_v + 1, n_v + 2, n_v + 3, n_v + 4, n_v + 5]]),
        uvs=t.uvs, corner_uv=np.concatenate([t.corner_uv, np.zeros(6, int)]),
    )
    cut = full.face_region()
    assert len(cut.vertices) == M.ICT_FACE_VERTICES and cut.n_polygons == M.ICT_FACE_POLYGONS
    np.testing.assert_array_equal(cut.corner_v, t.corner_v)
    assert M.check_ict_topology(full, template, "full.obj").n_polygons == M.ICT_FACE_POLYGONS


def test_vertex_normals_are_corner_angle_weighted():
    # a vertex shared by a big and a small-angle triangle: the angle weighting decides the normal
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.0, 0.1, 1.0]])
    m = M.Mesh(vertices=v, poly_start=np.array([0, 3, 6]), corner_v=np.array([0, 1, 2, 0, 2, 3]))
    n0 = m.corner_normals[0]
    fn = m.polygon_normals
    a = m.corner_angles
    expect = a[0] * fn[0] + a[3] * fn[1]
    np.testing.assert_allclose(n0, expect / np.linalg.norm(expect), atol=1e-12)
    # an unweighted mean would differ noticeably here
    plain = (fn[0] + fn[1]) / np.linalg.norm(fn[0] + fn[1])
    assert np.degrees(np.arccos(np.clip(n0 @ plain, -1, 1))) > 1


def test_obj_vn_overrides_computed_normals(tmp_path):
    p = tmp_path / "vn.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nvn 0 0.6 0.8\nf 1/1/1 2/2/1 3/3/1\n")
    m = M.read_obj(p)
    np.testing.assert_allclose(m.corner_normals, [[0, 0.6, 0.8]] * 3)


def test_mikktspace_tangents_match_blender(template):
    bpy = pytest.importorskip("bpy")  # bpy is a dev dependency; CI installs it
    m = template.random_identity(np.random.default_rng(1))
    polys = [m.corner_v[m.poly_start[k]:m.poly_start[k + 1]].tolist() for k in range(m.n_polygons)]
    me = bpy.data.meshes.new("mikk_test")
    try:
        me.from_pydata(m.vertices.tolist(), [], polys)
        uv = me.uv_layers.new(name="UVMap")
        uv.data.foreach_set("uv", m.corner_uv_coords.reshape(-1))
        me.shade_smooth()
        me.calc_tangents(uvmap="UVMap")
        n = len(me.loops)
        bt = np.zeros(n * 3)
        me.loops.foreach_get("tangent", bt)
        bs = np.zeros(n)
        me.loops.foreach_get("bitangent_sign", bs)
        bn = np.zeros(n * 3)
        me.loops.foreach_get("normal", bn)
    finally:
        bpy.data.meshes.remove(me)
    tang, sign = m.corner_tangents
    ang = np.degrees(np.arccos(np.clip((bt.reshape(-1, 3) * tang).sum(1), -1, 1)))
    assert ang.mean() < 1.0, ang.mean()
    assert np.percentile(ang, 99) < 1.0
    assert (bs == sign).mean() > 0.999
    nang = np.degrees(np.arccos(np.clip((bn.reshape(-1, 3) * m.corner_normals).sum(1), -1, 1)))
    assert nang.mean() < 0.1


def test_tangent_follows_increasing_u_and_sign_flips_with_mirrored_uvs():
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.0]])
    base = dict(vertices=v, poly_start=np.array([0, 4]), corner_v=np.arange(4), corner_uv=np.arange(4))
    m = M.Mesh(uvs=np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]]), **base)
    t, s = m.corner_tangents
    np.testing.assert_allclose(t, [[1, 0, 0]] * 4, atol=1e-12)
    assert (s == 1).all()
    mirrored = M.Mesh(uvs=np.array([[1, 0], [0, 0], [0, 1], [1, 1.0]]), **base)
    t2, s2 = mirrored.corner_tangents
    np.testing.assert_allclose(t2, [[-1, 0, 0]] * 4, atol=1e-12)
    assert (s2 == -1).all()


def test_ict_dir_from_env_and_clear_message_when_missing(tmp_path, monkeypatch):
    monkeypatch.setenv("DORA_ICT_DIR", str(tmp_path / "nowhere"))
    with pytest.raises(TemplateError) as e:
        M.ict_dir()
    msg = str(e.value)
    assert "nowhere" in msg and "ICT-FaceKit" in msg and "DORA_ICT_DIR" in msg
    monkeypatch.delenv("DORA_ICT_DIR")
    assert (M.ict_dir() / "face.obj").is_file()


def test_random_identities_are_deterministic_and_differ(template):
    a = template.random_identity(np.random.default_rng(5))
    b = template.random_identity(np.random.default_rng(5))
    c = template.random_identity(np.random.default_rng(6))
    np.testing.assert_array_equal(a.vertices, b.vertices)
    d = np.linalg.norm(a.vertices - c.vertices, axis=1)
    assert 0.05 < d.mean() < 3.0  # centimetres: a different face, not a different object
    np.testing.assert_array_equal(a.corner_uv, template.mesh.corner_uv)


def test_landmark_uvs_are_inside_the_tile_and_ordered(template):
    uv = template.landmark_uvs
    assert uv.shape == (68, 2) and (uv > 0).all() and (uv < 1).all()
    # brows (17-26) above the mouth (48-67) in v (v = 0 is the bottom of the map)
    assert uv[17:27, 1].mean() > uv[48:68, 1].mean()


def test_not_ict_topology_is_rejected(template, tmp_path):
    m = template.mesh
    shuffled = M.Mesh(vertices=m.vertices, poly_start=m.poly_start, corner_v=m.corner_v[::-1].copy(),
                      uvs=m.uvs, corner_uv=m.corner_uv)
    with pytest.raises(CaptureError, match="ICT"):
        M.check_ict_topology(shuffled, template, tmp_path / "mesh.obj")


def test_xatlas_unwraps_a_mesh_without_uvs(template):
    m = template.mesh
    raw = M.Mesh(vertices=m.vertices, poly_start=m.poly_start, corner_v=m.corner_v)
    un = M.unwrap_xatlas(raw)
    assert un.has_uvs and len(un.vertices) == len(m.vertices)
    uv = un.corner_uv_coords
    assert (uv >= 0).all() and (uv <= 1).all()
    # every triangle keeps its vertices
    assert un.n_polygons == len(m.triangle_corners)
    t, s = un.corner_tangents
    assert np.isfinite(t).all()
