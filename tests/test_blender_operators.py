"""Each operator's poll and run in real bpy 4.5 headless (import, reconstruct and cancel are in
test_blender_jobs.py): Build Material, Preview under HDRI (Cycles preview + turntable), Install Dependencies
(a real pip run into the extension's site-packages), and the live HDRI settings."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import blender_support as bs  # noqa: E402
from test_blender_scene import make_capture  # noqa: E402



@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return make_capture(tmp_path_factory.mktemp("cap") / "capture")


def child_material_and_preview(capture: str, out: str) -> dict:
    import math

    import bpy

    import dora_face
    from dora_face.core.fileio import read_image

    dora_face.register()
    r = {}
    try:
        s = bpy.context.scene.dora
        r["build_poll_without_target"] = bpy.ops.dora.build_material.poll()
        s.capture_dir = capture
        r["import"] = sorted(bpy.ops.dora.import_capture())
        r["build_poll"] = bpy.ops.dora.build_material.poll()
        try:
            bpy.ops.dora.build_material(directory=str(Path(capture) / "image"))
        except RuntimeError as e:
            r["build_error"] = str(e)
        r["build"] = sorted(bpy.ops.dora.build_material(directory=str(Path(capture) / "gt")))
        r["material"] = s.target.data.materials[0].name
        s.output_dir = out
        s.hdri = "FILE"
        try:
            bpy.ops.dora.preview_hdri()
        except RuntimeError as e:
            r["hdri_file_error"] = str(e)
        s.hdri, s.hdri_strength, s.hdri_rotation = "studio", 0.8, math.radians(30)
        r["preview_poll"] = bpy.ops.dora.preview_hdri.poll()
        r["preview"] = sorted(bpy.ops.dora.preview_hdri(percentage=50, samples=4))
        world = bpy.context.scene.world
        nodes = world.node_tree.nodes
        r["world"] = [world.name, Path(nodes["DoRA environment"].image.filepath).name,
                      nodes["DoRA background"].inputs["Strength"].default_value]
        rot_before = list(nodes["DoRA mapping"].inputs["Rotation"].default_value)
        s.hdri_strength = 2.5  # live update callbacks
        s.hdri_rotation = math.radians(120)
        s.hdri = "night"
        r["live"] = [nodes["DoRA background"].inputs["Strength"].default_value,
                     list(nodes["DoRA mapping"].inputs["Rotation"].default_value) != rot_before,
                     Path(nodes["DoRA environment"].image.filepath).name]
        r["files"] = sorted(p.name for p in Path(out).iterdir())
        r["sizes"] = {f: list(read_image(Path(out) / f).shape[:2]) for f in ("hdri_preview.png", "hdri_turntable.png")}
        r["render_engine_restored"] = bpy.context.scene.render.engine
        r["n_worlds"] = len(bpy.data.worlds)
        bpy.ops.dora.preview_hdri(render=False)
        r["n_worlds_again"] = len(bpy.data.worlds)
    finally:
        dora_face.unregister()
    return r


def test_build_material_and_preview_under_hdri_operators(capture, tmp_path):
    out = tmp_path / "maps"
    r = bs.run_child(__file__, "child_material_and_preview", tmp_path, capture=str(capture), out=str(out))
    assert r["build_poll_without_target"] is False and r["build_poll"] is True
    assert r["import"] == ["FINISHED"] and r["build"] == ["FINISHED"]
    assert "diffuse_albedo.png" in r["build_error"] and "Fix:" in r["build_error"]
    assert r["material"].startswith("DoRA ")
    assert "no file is chosen" in r["hdri_file_error"]
    assert r["preview_poll"] and r["preview"] == ["FINISHED"]
    assert r["world"] == ["DoRA HDRI", "studio.exr", pytest.approx(0.8)]
    assert r["live"] == [pytest.approx(2.5), True, "night.exr"]
    assert {"hdri_preview.png", "hdri_turntable.png"} <= set(r["files"])
    assert r["sizes"] == {"hdri_preview.png": [36, 48], "hdri_turntable.png": [72, 96]}
    assert r["render_engine_restored"] != "" and r["n_worlds"] == r["n_worlds_again"]


# ============================================================================ dependencies


def child_install(pkg_dir: str) -> dict:
    import threading

    import bpy

    import dora_face
    from dora_face.core.errors import DoraError
    from dora_face.dora_addon import deps, jobs, preferences

    dora_face.register()
    r = {}
    try:
        target = deps.site_packages_dir()
        r["on_path"] = str(target) in sys.path
        cmd = deps.pip_command(target, ["torch>=2.4"], torch_cpu_only=True)
        r["cmd"] = cmd
        import numpy

        r["numpy"] = numpy.__version__
        r["before"] = deps.package_status("dora-test-pkg", "dora_test_pkg").found
        # A real pip run (offline: a local project) through the same job the operator starts.
        local = [sys.executable, "-m", "pip", "install", "--target", str(target), "--no-index",
                 "--no-build-isolation", "--disable-pip-version-check", "--progress-bar", "off", pkg_dir]
        job = deps.start_install(cmd=local)
        seen = []  # every Progress the job's queue brought to this (main) thread
        job.on_progress = lambda j, p: (seen.append([p.stage, p.step, p.total, p.message]), j._progressed(j, p))
        r["poll_while_running"] = bpy.ops.dora.install_dependencies.poll()
        r["is_the_job"] = [jobs.current() is job, jobs.is_running(), bpy.ops.dora.reconstruct_appearance.poll()]
        r["interrupt"] = jobs.interrupt("another .blend file was opened")  # pip belongs to no file: it goes on
        try:
            jobs.start(jobs.Job("second", lambda p, c: None))
            r["second"] = "started"
        except DoraError as e:
            r["second"] = str(e)
        r["final"] = job.wait(timeout=180)
        r["state"], r["progress"], r["message"] = job.state, job.progress, job.message
        r["seen"] = seen
        st_bar = bpy.context.window_manager.dora_job
        r["bar"] = [st_bar.state, st_bar.stage, st_bar.step, st_bar.total, st_bar.factor, st_bar.eta]
        r["worker_is_main"] = job.worker_thread_id == threading.get_ident()
        r["threads_left"] = [t.name for t in threading.enumerate() if t.name.startswith("dora-")]
        r["log_has_success"] = any(line.startswith("Successfully installed") for line in job.log)
        st = deps.package_status("dora-test-pkg", "dora_test_pkg")
        r["after"] = [st.found, st.version, str(target) in st.location]
        r["rows"] = [row[0] for row in preferences.status_rows()]
        bad = deps.start_install(cmd=[sys.executable, "-m", "pip", "install", "--no-index", "--target", str(target),
                                      "no-such-package-dora"])
        bad.wait(timeout=120)
        r["bad"] = [bad.state, bad.message, bpy.context.window_manager.dora_job.state]
    finally:
        dora_face.unregister()
    r["on_path_after"] = any(p.endswith("site-packages") and "_dev" in p for p in sys.path)
    return r


def test_install_dependencies_runs_pip_off_the_main_thread_into_the_extension_folder(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "dora_test_pkg").mkdir(parents=True)
    (pkg / "dora_test_pkg" / "__init__.py").write_text("__version__ = '1.2.3'\n")
    (pkg / "pyproject.toml").write_text('[build-system]\nrequires = ["setuptools"]\nbuild-backend = '
                                        '"setuptools.build_meta"\n[project]\nname = "dora-test-pkg"\n'
                                        'version = "1.2.3"\n')
    r = bs.run_child(__file__, "child_install", tmp_path, pkg_dir=str(pkg), timeout=300)
    assert r["on_path"] and not r["before"]
    cmd = r["cmd"]
    assert cmd[1:4] == ["-m", "pip", "install"] and cmd[cmd.index("--target") + 1].endswith("site-packages")
    assert "torch>=2.4" in cmd and f"numpy=={r['numpy']}" in cmd  # Blender's numpy stays the one in use
    assert "https://download.pytorch.org/whl/cpu" in cmd
    assert r["poll_while_running"] is False
    # The install is the exclusive jobs.Job: nothing else starts while pip runs.
    assert r["is_the_job"] == [True, True, False] and "'Install Dependencies' is still running" in r["second"]
    assert r["interrupt"] is None and r["final"] == "done" and r["state"] == "done", r["message"]
    assert r["progress"] == 1.0 and r["log_has_success"] and r["message"] == "dependencies installed"
    # pip's phases came as core Progress through the job's queue, in order, to the panel's bar (no ETA guessed).
    seen = r["seen"]
    assert seen[0] == ["pip", 0, 100, "starting pip"] and seen[-1][:3] == ["pip", 100, 100], seen
    assert any(m.startswith("Processing") for _, _, _, m in seen) and [s[1] for s in seen] == sorted(s[1] for s in seen)
    assert r["bar"] == ["DONE", "pip", 100, 100, 1.0, -1.0]
    assert not r["worker_is_main"] and r["threads_left"] == []
    assert r["after"] == [True, "1.2.3", True]
    assert r["rows"] == ["torch", "numpy", "trimesh", "OpenEXR", "xatlas", "safetensors", "pypng", "tqdm", "pillow",
                         "numba"]
    assert r["bad"][0] == "failed" and "no-such-package-dora" in r["bad"][1] and r["bad"][2] == "FAILED"
    assert r["on_path_after"] is False
