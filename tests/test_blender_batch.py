"""batch.py end to end under the bpy module (and under `blender -b` where a Blender binary exists)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import blender_support as bs  # noqa: E402
from test_blender_scene import make_capture  # noqa: E402

from dora_face.core.settings import DEFAULT_POSTERIOR_SAMPLES  # noqa: E402

BATCH = bs.REPO / "batch.py"


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return make_capture(tmp_path_factory.mktemp("cap") / "capture")


@pytest.fixture(scope="module")
def prior(tmp_path_factory):
    return bs.make_tiny_prior(tmp_path_factory.mktemp("prior") / "tiny_prior.safetensors")


def run_batch(tmp: Path, *args, exe: list[str] | None = None, timeout: float = 300):
    cmd = (exe or [sys.executable, str(BATCH)]) + [str(a) for a in args]
    return subprocess.run(cmd, env=bs.child_env(tmp), cwd=str(tmp), capture_output=True, text=True, timeout=timeout)


def child_open_blend(blend: str) -> dict:
    import bpy

    bpy.ops.wm.open_mainfile(filepath=blend)
    face = next(o for o in bpy.data.objects if o.get("dora_role") == "face")
    mat = face.data.materials[0]
    imgs = {n.name: bpy.path.abspath(n.image.filepath) for n in mat.node_tree.nodes if n.type == "TEX_IMAGE"}
    world = bpy.context.scene.world
    return {"face": face.name, "material": mat.name, "images": imgs, "cameras":
            sum(1 for o in bpy.data.objects if o.get("dora_role") == "camera"),
            "world": world.name if world else None, "scene_camera": bpy.context.scene.camera.name}


def test_batch_reconstructs_builds_saves_and_renders(capture, prior, tmp_path):
    out = tmp_path / "out"
    r = run_batch(tmp_path, "--capture", capture, "--out", out, "--prior", prior, "--steps", 2, "--views", 3,
                  "--render", out / "render.png", "--turntable", out / "turntable.png", "--percentage", 50,
                  "--samples", 4, "--hdri", "city")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    k = 2 * DEFAULT_POSTERIOR_SAMPLES  # 2 steps for each of the default posterior samples
    assert "dora batch: done" in r.stdout and f"sample {k}/{k}" in r.stdout
    for f in ("diffuse_albedo.png", "specular_albedo.png", "normal.png", "roughness.png", "face.blend",
              "render.png", "turntable.png"):
        assert (out / f).is_file(), f
    from dora_face.core.fileio import read_image

    render, sheet = read_image(out / "render.png"), read_image(out / "turntable.png")
    assert render.shape[:2] == (36, 48) and sheet.shape[:2] == (72, 96)  # 50 % of 96x72; 2x2 tiles
    assert render.std() > 0.01  # an image, not a blank
    b = bs.run_child(__file__, "child_open_blend", tmp_path, blend=str(out / "face.blend"))
    assert b["material"] == f"DoRA {b['face']}" and b["cameras"] == 3 and b["world"] == "DoRA HDRI"
    for name, path in b["images"].items():
        assert Path(path).resolve().parent == out.resolve(), (name, path)
    # Again without --force: refused, nothing touched.
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    r2 = run_batch(tmp_path, "--capture", capture, "--out", out, "--prior", prior, "--steps", 2, "--views", 3)
    assert r2.returncode == 2 and "--force" in r2.stderr
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before


def test_batch_builds_from_existing_maps_without_torch_work(capture, tmp_path):
    out = tmp_path / "out"
    r = run_batch(tmp_path, "--capture", capture, "--out", out, "--maps", capture / "gt", "--method", "optimize")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert (out / "face.blend").is_file() and not (out / "diffuse_albedo.png").exists()


@pytest.mark.parametrize("case", ["missing_capture", "missing_prior", "bad_hdri"])
def test_batch_bad_input_exits_2_with_one_line_and_writes_nothing(capture, tmp_path, case):
    out = tmp_path / "out"
    args = {"missing_capture": ["--capture", tmp_path / "nope", "--out", out],
            "missing_prior": ["--capture", capture, "--out", out, "--prior", tmp_path / "none.safetensors"],
            "bad_hdri": ["--capture", capture, "--out", out, "--hdri", tmp_path / "none.exr"]}[case]
    r = run_batch(tmp_path, *args)
    assert r.returncode == 2, r.stdout[-2000:] + r.stderr[-2000:]
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("dora batch: "), r.stderr
    assert not out.exists() or not any(out.rglob("*"))


@pytest.mark.skipif(shutil.which("blender") is None, reason="no Blender binary on PATH (the bpy module runs above)")
def test_batch_under_blender_binary(capture, tmp_path):
    out = tmp_path / "out"
    r = run_batch(tmp_path, "--capture", capture, "--out", out, "--maps", capture / "gt", "--method", "optimize",
                  exe=["blender", "-b", "--factory-startup", "--python", str(BATCH), "--"])
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert (out / "face.blend").is_file()
