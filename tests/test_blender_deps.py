"""Dependencies and the ICT template in real bpy 4.5: the zip bundles the manifest's wheels and Blender installs
them; torch & co. install offline from a folder of wheels (a real pip --no-index run, the install a jobs.Job); a
pip failure for lack of network says so; Cancel stops the pip subprocess (its whole process group, SIGKILL when it
ignores SIGTERM); the CPU build of torch unless nvidia-smi finds a GPU; the installed extension imports a capture
without the ICT template, names one meaningful folder when the prior needs it, prepares it from an ICT-FaceKit
download and makes the demo capture."""

from __future__ import annotations

import base64
import hashlib
import os
import socket
import sys
import zipfile
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import blender_support as bs  # noqa: E402

ID = "dora_face"
MODULE = f"bl_ext.user_default.{ID}"


@pytest.fixture(scope="module")
def built_zip(tmp_path_factory):
    return bs.build_zip(tmp_path_factory.mktemp("dist"))


def make_tiny_wheel(folder: Path, name: str = "dora_tiny", version: str = "0.3") -> Path:
    """A minimal pure wheel (PEP 427) written with zipfile: no build backend, no network."""
    folder.mkdir(parents=True, exist_ok=True)
    dist = f"{name}-{version}.dist-info"
    files = {f"{name}/__init__.py": f"__version__ = '{version}'\n",
             f"{dist}/METADATA": f"Metadata-Version: 2.1\nName: {name.replace('_', '-')}\nVersion: {version}\n",
             f"{dist}/WHEEL": "Wheel-Version: 1.0\nGenerator: dora-test\nRoot-Is-Purelib: true\nTag: py3-none-any\n"}
    record = []
    for n, text in files.items():
        digest = base64.urlsafe_b64encode(hashlib.sha256(text.encode()).digest()).rstrip(b"=").decode()
        record.append(f"{n},sha256={digest},{len(text.encode())}")
    files[f"{dist}/RECORD"] = "\n".join(record + [f"{dist}/RECORD,,"]) + "\n"
    path = folder / f"{name}-{version}-py3-none-any.whl"
    with zipfile.ZipFile(path, "w") as zf:
        for n, text in files.items():
            zf.writestr(n, text)
    return path


# ----------------------------------------------------------------------------- bundled wheels


def child_installed_wheels(zip_path: str) -> dict:
    import bpy

    bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
    local = Path(bpy.utils.user_resource("EXTENSIONS", path=".local"))
    dists = sorted(p.name for p in local.rglob("*.dist-info"))
    return {"enabled": MODULE in bpy.context.preferences.addons, "dists": dists,
            "local_on_path": any(str(local) in p for p in sys.path)}


def test_zip_bundles_the_manifest_wheels_and_blender_installs_them(built_zip, tmp_path):
    import tomllib

    manifest = tomllib.loads((bs.REPO / "blender_manifest.toml").read_text())
    assert set(manifest["platforms"]) == {"linux-x64", "windows-x64", "macos-arm64"}
    wheels = [w.removeprefix("./") for w in manifest["wheels"]]
    names = set(zipfile.ZipFile(built_zip).namelist())
    assert set(wheels) <= names
    for plat in ("manylinux", "win_amd64", "macosx_11_0_arm64"):  # the binary one for every platform
        assert any(w.startswith("wheels/safetensors-") and plat in w for w in wheels), plat
    assert all("-abi3-" in w or "-none-any" in w for w in wheels), "a cp311 wheel would pin Blender's Python"
    r = bs.run_child(__file__, "child_installed_wheels", tmp_path, zip_path=str(built_zip))
    assert r["enabled"] and r["local_on_path"]
    want = {f"{w.split('/')[-1].split('-')[0]}-{w.split('-')[1]}.dist-info" for w in wheels}
    assert want <= set(r["dists"]), r["dists"]  # safetensors-0.8.0, pypng-..., tqdm-...


def test_build_fetches_missing_wheels_with_pip_download_for_the_right_platform():
    import importlib.util

    spec = importlib.util.spec_from_file_location("_be", bs.REPO / "scripts" / "build_extension.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    cmd = mod.pip_download_command("safetensors-0.8.0-cp310-abi3-win_amd64.whl", Path("/x"))
    assert cmd[1:4] == ["-m", "pip", "download"] and "--no-deps" in cmd and cmd[-1] == "safetensors==0.8.0"
    assert cmd[cmd.index("--platform") + 1] == "win_amd64" and cmd[cmd.index("--abi") + 1] == "abi3"
    assert cmd[cmd.index("--python-version") + 1] == "3.10"
    pure = mod.pip_download_command("tqdm-4.70.1-py3-none-any.whl", Path("/x"))
    assert "--platform" not in pure and pure[-1] == "tqdm==4.70.1"
    assert "/wheels/" in (bs.REPO / ".gitignore").read_text()  # fetched, never committed


# ----------------------------------------------------------------------------- pip: offline, network, cancel


def child_offline_install(folder: str, empty: str) -> dict:
    import bpy

    import dora_face
    from dora_face.dora_addon import deps

    dora_face.register()
    r = {"online_access": bpy.app.online_access}
    try:
        target = deps.site_packages_dir()
        r["before"] = deps.package_status("dora-tiny", "dora_tiny").found
        job = deps.start_install(requirements=["dora-tiny"], find_links=Path(folder))
        job.wait(timeout=180)
        r["cmd"], r["state"], r["message"] = job.cmd, job.state, job.message
        st = deps.package_status("dora-tiny", "dora_tiny")
        r["after"] = [st.found, st.version, str(target) in st.location]
        # The button installs torch & co. from the folder: here it has only the tiny wheel, and says what is missing.
        r["button"] = bs.op_error(bpy.ops.dora.install_from_folder, directory=folder)
        r["button_cmd"] = deps.current_install().cmd
        r["empty"] = bs.op_error(bpy.ops.dora.install_from_folder, directory=empty)
    finally:
        dora_face.unregister()
    return r


def test_offline_install_from_a_folder_of_wheels_runs_pip_no_index(tmp_path):
    folder = tmp_path / "wheels"
    make_tiny_wheel(folder)
    (tmp_path / "empty").mkdir()
    r = bs.run_child(__file__, "child_offline_install", tmp_path, folder=str(folder), empty=str(tmp_path / "empty"),
                     timeout=300)
    assert r["online_access"] is False  # bpy's default: offline, and the folder install still runs
    assert not r["before"]
    cmd = r["cmd"]
    assert "--no-index" in cmd and cmd[cmd.index("--find-links") + 1] == str(folder)
    assert not any("pytorch.org" in c or "pypi.org" in c for c in cmd)
    assert r["state"] == "done", r["message"]
    assert r["after"] == [True, "0.3", True]
    assert "--no-index" in r["button_cmd"] and any(c.startswith("torch") for c in r["button_cmd"])
    assert r["button"] is not None and f"The folder of wheels {folder} has no wheel for " in r["button"]
    assert any(f"has no wheel for {req}" in r["button"] for req in ("torch", "pillow", "OpenEXR", "xatlas"))
    assert "holds no .whl files" in r["empty"]


def child_network_failure(port: int) -> dict:
    import dora_face
    from dora_face.dora_addon import deps

    dora_face.register()
    try:
        # Nothing listens on the port: a connection refused, as without network (the index cannot be reached).
        os.environ.update(PIP_INDEX_URL=f"http://127.0.0.1:{port}/simple", PIP_RETRIES="0", PIP_TIMEOUT="5")
        job = deps.start_install(requirements=["dora-no-such-thing"], torch_cpu_only=False)
        job.wait(timeout=120)
        pip_said = next((ln for ln in job.log if "No matching distribution" in ln), "")
        return {"state": job.state, "message": job.message, "pip_said": pip_said}
    finally:
        dora_face.unregister()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_pip_failing_for_lack_of_network_says_so(tmp_path):
    r = bs.run_child(__file__, "child_network_failure", tmp_path, port=_free_port(), timeout=200)
    assert r["state"] == "failed"
    assert "dora-no-such-thing" in r["pip_said"]  # what pip itself blames
    assert r["message"].startswith("No network: pip could not reach the package index"), r["message"]
    assert "Install from Folder" in r["message"] and "no matching distribution" not in r["message"].lower()


def _group_alive(pgid: int, grace: float = 3.0) -> bool:
    """Whether a process of the group `pgid` is left `grace` s on (pip leads its own group; a killed child
    orphaned by pip stays a zombie, which a signal still reaches, until init reaps it)."""
    import time

    deadline = time.monotonic() + grace
    while True:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return False
        if time.monotonic() > deadline:
            return True
        time.sleep(0.05)


def _pid_alive(pid: int, grace: float = 3.0) -> bool:
    """Whether process `pid` is there (not a zombie) `grace` s on."""
    import time

    deadline = time.monotonic() + grace
    while True:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except (FileNotFoundError, ProcessLookupError):
            return False
        if state == "Z" or time.monotonic() > deadline:
            return state != "Z"
        time.sleep(0.05)


def child_cancel() -> dict:
    import threading
    import time

    import bpy

    import dora_face
    from dora_face.dora_addon import deps, jobs

    dora_face.register()
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)  # accepts the connection (kernel backlog) and never answers: pip waits
    try:
        os.environ.update(PIP_INDEX_URL=f"http://127.0.0.1:{srv.getsockname()[1]}/simple", PIP_RETRIES="0",
                          PIP_TIMEOUT="120")
        job = deps.start_install(requirements=["dora-slow"], torch_cpu_only=False)
        t0 = time.monotonic()
        while job.pid is None and time.monotonic() - t0 < 30:
            job.drain()
            time.sleep(0.05)
        time.sleep(3.0)  # pip is up and waiting for the index
        r = {"running_before": job._proc.poll() is None, "poll": bpy.ops.dora.cancel_install.poll(),
             "is_the_job": jobs.current() is job}
        t1 = time.monotonic()
        bpy.ops.dora.cancel_install()
        r["final"] = job.wait(timeout=30)
        r["seconds_to_stop"] = time.monotonic() - t1
        r["state"], r["message"], r["returncode"] = job.state, job.message, job.returncode
        r["bar"] = bpy.context.window_manager.dora_job.state
        try:
            os.kill(job.pid, 0)
            r["pid_alive"] = True
        except ProcessLookupError:
            r["pid_alive"] = False
        r["group_alive"] = _group_alive(job.pid)
        r["poll_after"] = bpy.ops.dora.cancel_install.poll()
        r["threads_left"] = [t.name for t in threading.enumerate() if t.name.startswith("dora-")]
        return r
    finally:
        srv.close()
        dora_face.unregister()


def test_cancel_stops_the_pip_subprocess(tmp_path):
    r = bs.run_child(__file__, "child_cancel", tmp_path, timeout=200)
    assert r["running_before"] and r["poll"] and r["is_the_job"]
    assert r["final"] == "cancelled" and r["state"] == "cancelled" and r["message"] == "cancelled"
    assert r["bar"] == "CANCELLED"
    assert r["returncode"] not in (0, None) and r["pid_alive"] is False and r["group_alive"] is False
    assert r["seconds_to_stop"] < 10  # not pip's 120 s timeout
    assert r["poll_after"] is False and r["threads_left"] == []


# A "pip" that ignores SIGTERM and has a child that ignores it too: Cancel must SIGKILL the group 5 s later.
STUBBORN = ("import signal, subprocess, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
            "child = subprocess.Popen([sys.executable, '-c', 'import signal, time; "
            "signal.signal(signal.SIGTERM, signal.SIG_IGN); time.sleep(600)']); "
            "print('Collecting stubborn', flush=True); print('CHILD', child.pid, flush=True); time.sleep(600)")


def child_cancel_stubborn() -> dict:
    import time

    import dora_face
    from dora_face.dora_addon import deps

    dora_face.register()
    try:
        job = deps.start_install(cmd=[sys.executable, "-c", STUBBORN])
        t0 = time.monotonic()
        while not any(line.startswith("CHILD") for line in job.log) and time.monotonic() - t0 < 60:
            job.drain()
            time.sleep(0.05)
        job.drain()
        child = int(next(line for line in job.log if line.startswith("CHILD")).split()[1])
        r = {"message_before": job.message, "progress_before": job.progress}
        t1 = time.monotonic()
        job.cancel()
        time.sleep(1.0)
        r["alive_after_sigterm"] = [job._proc.poll() is None, _pid_alive(child, grace=0)]
        r["final"] = job.wait(timeout=30)
        r["seconds_to_stop"] = time.monotonic() - t1
        r["message"] = job.message
        r["group_alive"] = _group_alive(job.pid)
        r["child_alive"] = _pid_alive(child)
        return r
    finally:
        dora_face.unregister()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="process groups, SIGTERM and /proc: Linux")
def test_cancel_kills_a_pip_that_ignores_sigterm_and_its_children(tmp_path):
    r = bs.run_child(__file__, "child_cancel_stubborn", tmp_path, timeout=200)
    assert r["message_before"] == "Collecting stubborn" and r["progress_before"] == 0.08  # its phase, on the bar
    assert r["alive_after_sigterm"] == [True, True]  # SIGTERM ignored: still there 1 s later
    assert r["final"] == "cancelled" and r["message"] == "cancelled"
    assert 4.5 <= r["seconds_to_stop"] < 10, r["seconds_to_stop"]  # SIGKILL after the 5 s grace
    assert r["group_alive"] is False and r["child_alive"] is False


def child_torch_build(bin_dir: str) -> dict:
    import dora_face
    from dora_face.dora_addon import deps

    dora_face.register()
    try:
        target = deps.site_packages_dir()
        r = {}
        for case in ("none", "gpu", "broken"):
            os.environ["PATH"] = (os.path.join(bin_dir, case) + os.pathsep if case != "none" else "") + "/usr/bin:/bin"
            cpu, why = deps.torch_build_choice("auto")
            r[case] = [cpu, why, deps.TORCH_CPU_INDEX in deps.pip_command(target, deps.REQUIREMENTS, cpu)]
        r["forced_cpu"] = deps.torch_build_choice("cpu")[0]
        r["forced_cuda"] = deps.torch_build_choice("cuda")[0]
        return r
    finally:
        dora_face.unregister()


def test_torch_defaults_to_the_cpu_build_unless_nvidia_smi_finds_a_gpu(tmp_path):
    for case, script in {"gpu": "echo 'GPU 0: NVIDIA Test GPU (UUID: GPU-1234)'",
                         "broken": "echo 'NVIDIA-SMI has failed because it could not communicate with the driver' "
                                   ">&2; exit 9"}.items():
        d = tmp_path / "bin" / case
        d.mkdir(parents=True)
        (d / "nvidia-smi").write_text(f"#!/bin/sh\n{script}\n")
        (d / "nvidia-smi").chmod(0o755)
    r = bs.run_child(__file__, "child_torch_build", tmp_path, bin_dir=str(tmp_path / "bin"))
    assert r["none"][0] is True and "nvidia-smi not found" in r["none"][1] and r["none"][2] is True
    assert r["gpu"][0] is False and "NVIDIA Test GPU" in r["gpu"][1] and r["gpu"][2] is False
    assert r["broken"][0] is True and "could not communicate" in r["broken"][1] and r["broken"][2] is True
    assert r["forced_cpu"] is True and r["forced_cuda"] is False


def test_preferences_default_to_automatic_torch_build():
    src = (bs.REPO / "dora_addon" / "preferences.py").read_text()
    assert 'torch_build: EnumProperty(name="torch Build", default="auto"' in src
    assert "torch_cpu_only: BoolProperty" not in src  # the old default pulled the multi-GB CUDA build


# ----------------------------------------------------------------------------- the ICT template, the demo capture


def child_ict_in_the_extension(zip_path: str, capture: str, facekit: str, demo_dir: str) -> dict:
    import bpy

    os.environ.pop("DORA_ICT_DIR", None)  # a user's Blender: nothing prepared, no environment
    os.environ["XDG_DATA_HOME"] = str(Path(capture).parent / "no_data_home")
    bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
    prefs_mod = sys.modules[MODULE + ".dora_addon.preferences"]
    import importlib

    mesh_mod = importlib.import_module(MODULE + ".core.mesh")  # torch-free
    r = {"ext_ict": str(prefs_mod.extension_ict_dir()), "shipped": str(mesh_mod.shipped_ict_dir())}
    r["shipped_files"] = sorted(p.name for p in Path(r["shipped"]).iterdir()) if Path(r["shipped"]).is_dir() else []
    r["status"] = prefs_mod.ict_status("")
    s = bpy.context.scene.dora
    s.capture_dir = capture
    r["import_error"] = bs.op_error(bpy.ops.dora.import_capture)
    r["face"] = s.target.name if s.target else None
    r["n_vertices"] = len(s.target.data.vertices) if s.target else 0
    out = Path(capture).parent / "maps"
    s.output_dir = str(out)
    s.method, s.steps, s.views, s.resolution = "dps", 1, 2, 64
    r["reconstruct_error"] = bs.op_error(bpy.ops.dora.reconstruct_appearance)  # the prior, with the shipped copy
    jobs = sys.modules[MODULE + ".dora_addon.jobs"]
    r["reconstruct_state"] = [jobs.current().state, bpy.context.window_manager.dora_job.message]
    r["maps"] = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
    r["demo"] = bs.op_error(bpy.ops.dora.demo_capture, directory=demo_dir, views=3, width=48, height=36,
                            map_resolution=32)
    r["demo_files"] = sorted(p.name for p in Path(demo_dir).iterdir()) if Path(demo_dir).is_dir() else []
    r["demo_capture_dir"] = s.capture_dir
    r["demo_face"] = [s.target.name, len(s.target.data.vertices)] if s.target else None
    r["cameras"] = len([o for o in bpy.data.objects if o.type == "CAMERA"])
    last = jobs.current().last_progress
    r["demo_progress"] = [last.stage, last.step, last.total]
    # Cancel right after the start: the job stops at its next stage and removes the folder it began.
    demo2 = Path(demo_dir).parent / "demo2"
    bpy.ops.dora.demo_capture(directory=str(demo2), views=3, width=48, height=36, map_resolution=32, wait=False)
    bpy.ops.dora.cancel_job()
    r["cancelled"] = [jobs.current().wait(timeout=120), demo2.exists()]
    # Prepare ICT Template (the full kit) still works, and its folder then comes before the shipped copy.
    r["prepare"] = bs.op_error(bpy.ops.dora.prepare_ict, directory=facekit)
    r["ict_files"] = sorted(p.name for p in Path(r["ext_ict"]).iterdir()) if Path(r["ext_ict"]).is_dir() else []
    r["status_after"] = prefs_mod.ict_status("")
    return r


def test_extension_ships_the_template_makes_the_demo_and_still_prepares_one(built_zip, tmp_path):
    from test_ict_prepare import make_fake_facekit

    from dora_face.core.synth import SynthConfig, make_synthetic_capture

    cap = tmp_path / "capture"
    make_synthetic_capture(cap, SynthConfig(seed=1, views=3, width=48, height=36, map_resolution=32))
    facekit = make_fake_facekit(tmp_path / "ICT-FaceKit-master", bs.ict_dir())
    r = bs.run_child(__file__, "child_ict_in_the_extension", tmp_path, timeout=400, zip_path=str(built_zip),
                     capture=str(cap), facekit=str(facekit), demo_dir=str(tmp_path / "demo"))
    ext_ict = r["ext_ict"]
    assert ext_ict.endswith("/extensions/.user/user_default/dora_face/ict"), ext_ict
    # The zip carries the template with its licence and checksums; with nothing prepared, it is the one in use.
    assert "/extensions/user_default/dora_face/core/data/ict" in r["shipped"], r["shipped"]
    assert {"face.obj", "identities.npz", "landmarks.json", "LICENSE", "SHA256SUMS"} <= set(r["shipped_files"])
    assert r["status"][0] is True and r["shipped"] in r["status"][1], r["status"]
    assert r["import_error"] is None and r["face"] and r["n_vertices"] >= 9409
    # The prior runs before any Prepare ICT Template.
    assert r["reconstruct_error"] is None and r["reconstruct_state"][0] == "done", r["reconstruct_state"]
    assert {"diffuse_albedo.png", "specular_albedo.png", "normal.png"} <= set(r["maps"]), r["maps"]
    assert r["demo"] is None, r["demo"]
    assert {"transforms.json", "mesh.obj", "image", "gt", "lighting.json"} <= set(r["demo_files"])
    assert Path(r["demo_capture_dir"]) == tmp_path / "demo"
    assert r["demo_face"] is not None and r["demo_face"][1] == 9409  # imported, cut to the ICT face
    assert r["cameras"] >= 3
    assert r["demo_progress"] == ["demo capture", 4, 4]
    assert r["cancelled"] == ["cancelled", False]
    assert r["prepare"] is None
    assert {"face.obj", "identities.npz", "landmarks.json", "LICENSE", "SHA256SUMS"} <= set(r["ict_files"])
    assert r["status_after"][0] is True and ext_ict in r["status_after"][1]
