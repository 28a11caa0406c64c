"""`dora ict-prepare`: the ICT template from an ICT-FaceKit download, tested on a small fake download laid out
exactly like the official one (FaceXModel/generic_neutral_mesh.obj with the whole head, identity000..099.obj,
vertex_indices.json, LICENSE), built from the template the tests use. The ICT search path lists each folder once."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dora_face.core import ict_prepare as P
from dora_face.core import mesh as M
from dora_face.core.errors import TemplateError



def make_fake_facekit(dst: Path, ict: Path | None = None) -> Path:
    """An ICT-FaceKit-shaped folder from a prepared template: the face region comes first, as in the official
    file, followed by extra 'head' vertices, UVs and polygons of another material that the command must drop."""
    ict = Path(ict or M.ict_dir())
    lines = (ict / "face.obj").read_text().splitlines()
    v = [ln for ln in lines if ln.startswith("v ")]
    vt = [ln for ln in lines if ln.startswith("vt ")]
    f = [ln for ln in lines if ln.startswith("f ")]
    neutral = np.array([ln.split()[1:4] for ln in v], dtype=np.float64)
    n = len(v)
    extra_v = [f"v {i} {-i} 3" for i in range(1, 5)]
    extra_vt = ["vt 0.9 0.9", "vt 0.95 0.9", "vt 0.95 0.95"]
    extra_f = [f"f {n + 1}/{len(vt) + 1} {n + 2}/{len(vt) + 2} {n + 3}/{len(vt) + 3}",
               f"f {n + 2}/{len(vt) + 1} {n + 3}/{len(vt) + 2} {n + 4}/{len(vt) + 3}"]
    model = dst / "FaceXModel"
    model.mkdir(parents=True)
    header = ["# ICT FaceKit (fake, for tests)", "mtllib ICTFaceModelMaterial.mtl"]

    def write(name, verts):
        body = [f"v {x:g} {y:g} {z:g}" for x, y, z in verts] + extra_v + vt + extra_vt
        (model / name).write_text("\n".join(header + body + ["usemtl M_Face"] + f + ["usemtl M_BackHead"] + extra_f)
                                  + "\n")

    write(P.NEUTRAL, neutral)
    deltas = np.load(ict / "identities.npz")["deltas"].astype(np.float64)
    for k in range(P.N_IDENTITIES):
        write(f"identity{k:03d}.obj", neutral + deltas[k])
    lm = json.loads((ict / "landmarks.json").read_text())["multi_pie_68"]
    (model / "vertex_indices.json").write_text(json.dumps({"expressions": [], "idx_to_landmark_verts": lm,
                                                           "idx_to_rigid_landmark_idx": [0, 36]}))
    (dst / "LICENSE").write_text("MIT License (fake ICT-FaceKit for tests)\n")
    return dst


@pytest.fixture(scope="module")
def fake_facekit(tmp_path_factory):
    return make_fake_facekit(tmp_path_factory.mktemp("facekit") / "ICT-FaceKit-master")


def test_prepare_builds_the_template_the_core_loads(fake_facekit, tmp_path, template):
    steps = []
    out = P.prepare(fake_facekit, tmp_path / "ict", progress=lambda i, n, m: steps.append((i, n)))
    assert sorted(p.name for p in out.iterdir()) == ["LICENSE", "README.md", "SHA256SUMS", "face.obj", "identities.npz",
                                                     "landmarks.json"]
    assert steps[0] == (0, 101) and steps[-1] == (101, 101)
    t = M.load_template(out)
    assert len(t.mesh.vertices) == M.ICT_FACE_VERTICES and t.mesh.n_polygons == M.ICT_FACE_POLYGONS
    np.testing.assert_allclose(t.mesh.vertices, template.mesh.vertices, atol=1e-6)
    assert np.array_equal(t.mesh.corner_v, template.mesh.corner_v)
    np.testing.assert_array_equal(t.mesh.corner_uv_coords, template.mesh.corner_uv_coords)
    assert np.array_equal(t.landmarks, template.landmarks)
    assert t.identities.shape == (100, M.ICT_FACE_VERTICES, 3)
    np.testing.assert_allclose(t.identities, template.identities, atol=2e-3)
    # The head vertices and the other materials' polygons are gone.
    lines = (out / "face.obj").read_text().splitlines()
    assert sum(ln.startswith("v ") for ln in lines) == M.ICT_FACE_VERTICES
    assert sum(ln.startswith("f ") for ln in lines) == M.ICT_FACE_POLYGONS
    assert "vt 0.95 0.95" not in lines and not any(ln.startswith(("usemtl", "mtllib")) for ln in lines)


def test_the_facexmodel_folder_itself_is_accepted_and_force_replaces(fake_facekit, tmp_path):
    out = P.prepare(fake_facekit / "FaceXModel", tmp_path / "ict")
    with pytest.raises(TemplateError, match="already holds an ICT template.*--force"):
        P.prepare(fake_facekit, out)
    (out / "stale.txt").write_text("x")
    P.prepare(fake_facekit, out, force=True)
    assert not (out / "stale.txt").exists() and (out / "face.obj").is_file()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "no staging folder left"


def test_bad_downloads_name_the_file_and_the_fix(fake_facekit, tmp_path):
    with pytest.raises(TemplateError, match=r"not a folder.*ICT-FaceKit"):
        P.prepare(tmp_path / "nowhere", tmp_path / "o1")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(TemplateError, match=r"no FaceXModel/generic_neutral_mesh.obj.*Download ZIP"):
        P.prepare(empty, tmp_path / "o2")
    broken = tmp_path / "broken" / "FaceXModel"
    broken.mkdir(parents=True)
    (broken / P.NEUTRAL).write_text((fake_facekit / "FaceXModel" / P.NEUTRAL).read_text())
    with pytest.raises(TemplateError, match=r"100 identity files missing \(first: identity000.obj\)"):
        P.prepare(broken.parent, tmp_path / "o3")
    assert not (tmp_path / "o3").exists()


def test_cli_writes_to_the_user_folder_where_the_core_then_finds_it(fake_facekit, tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "DORA_ICT_DIR"}
    env["XDG_DATA_HOME"] = str(tmp_path / "data")
    cmd = [sys.executable, "-m", "dora_face.core.cli", "ict-prepare"]
    r = subprocess.run(cmd + [str(fake_facekit)], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == str(tmp_path / "data" / "dora_face" / "ict")
    code = "from dora_face.core.mesh import ict_dir; print(ict_dir())"
    r2 = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert r2.stdout.strip() == str(tmp_path / "data" / "dora_face" / "ict"), r2.stderr
    r3 = subprocess.run(cmd + [str(tmp_path / "missing")], capture_output=True, text=True, env=env)
    assert r3.returncode == 2 and r3.stderr.count("\n") == 1 and "missing: not a folder" in r3.stderr


def test_missing_template_message_lists_each_folder_once(tmp_path, monkeypatch):
    """Without an override: the user folder, then the shipped copy; each named once in the message."""
    monkeypatch.delenv("DORA_ICT_DIR", raising=False)
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "data"))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(M, "__file__", str(tmp_path / "ext" / "dora_face" / "core" / "mesh.py"))  # no shipped copy
    with pytest.raises(TemplateError) as e:
        M.ict_dir()
    msg = str(e.value)
    looked = msg[msg.index("(looked in ") + 11:msg.index(")")].split(", ")
    assert looked == [str(tmp_path / "data" / "dora_face" / "ict"), str(tmp_path / "ext/dora_face/core/data/ict")]
    assert "dora ict-prepare" in msg and "Prepare ICT Template" in msg and "shared" not in msg
    # The same folder reached twice (the shipped path a symlink to the user folder) is listed once.
    (tmp_path / "data" / "dora_face" / "ict").mkdir(parents=True)
    (tmp_path / "ext" / "dora_face" / "core" / "data").mkdir(parents=True)
    (tmp_path / "ext" / "dora_face" / "core" / "data" / "ict").symlink_to(tmp_path / "data" / "dora_face" / "ict")
    with pytest.raises(TemplateError) as e:
        M.ict_dir()
    msg = str(e.value)
    assert msg[msg.index("(looked in ") + 11:msg.index(")")].split(", ") == [str(tmp_path / "data/dora_face/ict")]


def test_lookup_order_override_env_user_then_shipped(tmp_path, monkeypatch, fake_facekit):
    """--ict-dir, then $DORA_ICT_DIR, then the user folder, then the shipped copy; a named folder without the
    template is an error, never a silent fallback to the shipped one."""
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "data"))
    monkeypatch.delenv("DORA_ICT_DIR", raising=False)
    assert M.ict_dir() == M.shipped_ict_dir()
    user = P.prepare(fake_facekit)  # the default output: the user folder
    assert user == M.user_ict_dir() and M.ict_dir() == user
    other = P.prepare(fake_facekit, tmp_path / "other")
    monkeypatch.setenv("DORA_ICT_DIR", str(other))
    assert M.ict_dir() == other
    assert M.ict_dir(M.shipped_ict_dir()) == M.shipped_ict_dir()
    monkeypatch.setenv("DORA_ICT_DIR", str(tmp_path / "nowhere"))
    with pytest.raises(TemplateError, match="nowhere"):
        M.ict_dir()
    with pytest.raises(TemplateError, match="elsewhere"):
        M.ict_dir(tmp_path / "elsewhere")


def test_shipped_template_matches_the_checksums_ict_prepare_wrote():
    """core/data/ict is ict-prepare's output, unchanged: every file against SHA256SUMS, with ICT-FaceKit's LICENSE."""
    d = M.shipped_ict_dir()
    sums = P.read_checksums(d)
    assert sorted(sums) == sorted(P.OUTPUT_FILES)
    for name, digest in sums.items():
        assert P.sha256(d / name) == digest, f"{d / name} differs from {P.CHECKSUMS}"
    lic = (d / "LICENSE").read_text()
    assert "MIT License" in lic and "USC Institute for Creative Technologies" in lic
    t = M.load_template(d)
    assert len(t.mesh.vertices) == M.ICT_FACE_VERTICES and t.mesh.n_polygons == M.ICT_FACE_POLYGONS
    assert t.identities.shape == (P.N_IDENTITIES, M.ICT_FACE_VERTICES, 3) and len(t.landmarks) == P.N_LANDMARKS


def test_prepare_is_reproducible_and_writes_checksums(tmp_path, fake_facekit):
    """Two runs give the same bytes (the npz has a fixed timestamp), and SHA256SUMS matches what was written: so
    anyone can rebuild the shipped copy from ICT-FaceKit and compare."""
    a = P.prepare(fake_facekit, tmp_path / "a")
    b = P.prepare(fake_facekit, tmp_path / "b")
    assert (a / P.CHECKSUMS).read_text() == (b / P.CHECKSUMS).read_text()
    for name, digest in P.read_checksums(a).items():
        assert P.sha256(a / name) == digest == P.sha256(b / name)
    # the fake kit is built from the shipped template (its OBJs print 6 significant digits, so a delta can move by
    # one float16 step), so the outputs hold the same arrays and indices
    np.testing.assert_allclose(np.load(a / "identities.npz")["deltas"].astype(np.float64),
                               np.load(M.shipped_ict_dir() / "identities.npz")["deltas"].astype(np.float64), atol=1e-5)
    assert (a / "landmarks.json").read_text() == (M.shipped_ict_dir() / "landmarks.json").read_text()
