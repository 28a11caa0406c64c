"""The Blender side's layers (issue 13, item 5): imports point down only (root -> operators/panels ->
dora_addon -> core), the CUDA probe never runs torch on the UI thread, it is a light jobs.Job beside the exclusive
one and cancels (its subprocess killed), and dora_addon/jobs.py is the one place that starts a thread."""

from __future__ import annotations

import ast
import sys
import threading
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import blender_support as bs  # noqa: E402

LAYERS = {"root": 3, "operators": 2, "panels": 2, "dora_addon": 1, "core": 0}


def _layer(rel: Path) -> str:
    return "root" if len(rel.parts) == 1 else rel.parts[0]


def _imports(path: Path):
    """(target layer, line) of every import of this package inside `path` (relative imports resolved)."""
    rel = path.relative_to(bs.REPO)
    pkg = list(rel.parts[:-1])  # the module's package, as folders under the root
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.ImportFrom) and node.level > 0:
            base = pkg[:len(pkg) - (node.level - 1)] if node.level > 1 else pkg
            parts = base + (node.module.split(".") if node.module else [])
            targets = [parts] if node.module else [parts + [a.name] for a in node.names]
            for t in targets:
                yield ("root" if not t or t[0] not in LAYERS else t[0]), node.lineno
        elif isinstance(node, (ast.Import, ast.ImportFrom)) and getattr(node, "level", 0) == 0:
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
            for n in names:
                parts = n.split(".")
                if parts[0] == "dora_face" and len(parts) > 1 and parts[1] in LAYERS:
                    yield parts[1], node.lineno


def test_imports_point_down_only():
    bad = []
    files = [bs.REPO / "__init__.py", bs.REPO / "batch.py"]
    for folder in ("operators", "panels", "dora_addon", "core"):
        files += sorted((bs.REPO / folder).rglob("*.py"))
    for path in files:
        rel = path.relative_to(bs.REPO)
        src = _layer(rel)
        for target, line in _imports(path):
            if target == src:
                continue
            if LAYERS[target] >= LAYERS[src]:  # sideways (operators <-> panels) or up
                bad.append(f"{rel}:{line} ({src}) imports {target}")
    assert bad == []
    assert not (bs.REPO / "dora_addon" / "registration.py").exists()  # registration lives at the root
    builders = {p.stem for p in (bs.REPO / "dora_addon" / "builders").glob("*.py")}
    assert {"cameras", "meshes", "materials", "worlds", "lights", "renders", "importer"} <= builders


def test_operators_leave_node_building_to_the_builders():
    """Every material, world and node graph is built in dora_addon/builders (Export for Engines included)."""
    bad = [f"{p.relative_to(bs.REPO)}:{i}" for folder in ("operators", "panels")
           for p in sorted((bs.REPO / folder).rglob("*.py"))
           for i, line in enumerate(p.read_text().splitlines(), 1) if "nodes.new(" in line or "links.new(" in line]
    assert bad == []
    src = (bs.REPO / "dora_addon" / "builders" / "materials.py").read_text()
    assert "def engine_copy(" in src and "ShaderNodeSeparateColor" in src


# ----------------------------------------------------------------------------- the CUDA probe


def child_cuda_probe() -> dict:
    import time

    import bpy  # noqa: F401
    import torch  # loaded, as after a job: the case that used to ask torch on this thread

    import dora_face
    from dora_face.dora_addon import deps, preferences
    from dora_face.operators import reconstruct_appearance
    from test_blender_jobs import TorchCallWatch

    dora_face.register()
    main = threading.get_ident()
    r = {}
    try:
        class Prefs(preferences._Defaults):
            device = "cuda"

        s = bpy.context.scene.dora
        s.capture_dir = str(Path(bpy.app.tempdir or "/tmp"))  # no transforms.json: build_config stops early
        # the probe's answer waits until the first draw has returned: that the draw does not wait for it is then
        # seen in what it shows, not in how long it took (that is a benchmark's number: `dora bench ui`)
        gate = threading.Event()
        real = torch.cuda.is_available
        torch.cuda.is_available = lambda: gate.wait(120) and real()
        with TorchCallWatch() as watch:
            r["first_line"] = preferences.cuda_line()  # what the preferences' draw shows
            r["states_seen"] = [deps.cuda_state()[0]]
            gate.set()
            try:
                reconstruct_appearance.build_config(s, Prefs())
            except Exception as e:  # noqa: BLE001 - any report; what matters is where torch ran
                r["build_error"] = type(e).__name__
            deadline = time.monotonic() + 120
            while deps.cuda_state()[0] in ("unknown", "probing") and time.monotonic() < deadline:
                time.sleep(0.05)
                preferences.cuda_line()  # draw keeps being called while the probe runs
            r["states_seen"].append(deps.cuda_state()[0])
            r["final_line"] = preferences.cuda_line()
        r["torch_calls_main"] = watch.calls.get(main, 0)
        r["torch_calls_other"] = sum(v for k, v in watch.calls.items() if k != main)
        r["timer_registered"] = bpy.app.timers.is_registered(preferences.cuda_redraw_tick)
    finally:
        dora_face.unregister()
    r["leftovers"] = bs.leftovers("dora_face")
    return r


def test_cuda_probe_runs_once_in_the_background_and_draw_shows_checking(tmp_path):
    r = bs.run_child(__file__, "child_cuda_probe", tmp_path, clean_exit=True, timeout=240)
    # The first draw starts the probe and returns while the probe still waits for its answer.
    assert r["first_line"] == "checking ..." and r["states_seen"][0] == "probing", r
    assert r["states_seen"][1] in ("yes", "no"), r
    assert r["final_line"].startswith(("available", "not available"))
    assert r["torch_calls_main"] == 0, "torch was called on the UI thread"
    assert r["torch_calls_other"] > 0  # the probe asked the loaded torch on its own thread
    assert r["timer_registered"] and r["leftovers"] == []


FAKE_TORCH = ("import os, time\n"
              "open(os.environ['DORA_TEST_PROBE_PID'], 'w').write(str(os.getpid()))\n"
              "time.sleep(600)  # a torch whose import never ends: the probe waits until it is cancelled\n")


def _alive(pid: int, grace: float = 3.0) -> bool:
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


def child_probe_beside_a_job(fake: str) -> dict:
    import os
    import time

    import bpy

    import dora_face
    from dora_face.core.errors import Cancelled
    from dora_face.dora_addon import deps, jobs

    def slow(progress, cancel):
        from dora_face.core.api import Progress

        for k in range(6000):
            if cancel.is_set():
                raise Cancelled("cancelled")
            progress(Progress(stage="sample", step=k, total=6000, message=f"sample {k}"))
            time.sleep(0.02)

    def probe_pid(path: Path) -> int:
        deadline = time.monotonic() + 60
        while not (path.is_file() and path.read_text()) and time.monotonic() < deadline:
            time.sleep(0.05)
        return int(path.read_text())

    os.environ["PYTHONPATH"] = fake  # the probe's subprocess imports the fake torch
    dora_face.register()
    r = {"torch_loaded": "torch" in sys.modules}
    try:
        # A reconstruction runs; the probe starts beside it, and only once.
        recon = jobs.start(jobs.Job("Reconstruct", slow), interactive=False)
        os.environ["DORA_TEST_PROBE_PID"] = str(Path(fake) / "pid1")
        probe = deps.probe_cuda()
        r["beside"] = [probe is not None and probe.running, probe is not recon, jobs.current() is recon,
                       jobs.is_running(), jobs.side_jobs() == [probe], probe.exclusive, deps.probe_cuda() is probe,
                       deps.cuda_state()[0]]
        pid = probe_pid(Path(fake) / "pid1")
        r["pid_alive"] = _alive(pid, grace=0)
        recon.drain()
        # Cancel the probe: its subprocess is killed at once, the reconstruction runs on, its bar untouched.
        t0 = time.monotonic()
        probe.cancel()
        r["probe_final"] = [probe.wait(timeout=20), time.monotonic() - t0]
        r["pid_after_cancel"] = _alive(pid)
        r["cuda_after_cancel"] = list(deps.cuda_state())
        st = bpy.context.window_manager.dora_job
        recon.drain()
        r["recon_after_probe"] = [recon.state, st.state, st.stage, st.message.startswith("sample")]
        jobs.cancel()
        r["recon_final"] = recon.wait(timeout=20)
        # The other way round: a probe runs, and a reconstruction starts beside it.
        os.environ["DORA_TEST_PROBE_PID"] = str(Path(fake) / "pid2")
        probe2 = deps.probe_cuda()
        pid2 = probe_pid(Path(fake) / "pid2")
        recon2 = jobs.start(jobs.Job("Reconstruct", slow), interactive=False)
        r["second"] = [recon2.running, jobs.current() is recon2, probe2.running, deps.cuda_state()[0]]
    finally:
        dora_face.unregister()  # cancels both: the probe's subprocess is killed
    r["after_unregister"] = [recon2.state, probe2.state, _alive(pid2), deps.cuda_state()[0]]
    r["threads_left"] = [t.name for t in threading.enumerate() if t.name.startswith("dora-")]
    r["leftovers"] = bs.leftovers("dora_face")
    return r


def test_cuda_probe_is_a_light_job_beside_the_exclusive_one_and_cancels(tmp_path):
    fake = tmp_path / "fake"
    (fake / "torch").mkdir(parents=True)
    (fake / "torch" / "__init__.py").write_text(FAKE_TORCH)
    r = bs.run_child(__file__, "child_probe_beside_a_job", tmp_path, clean_exit=True, timeout=240, fake=str(fake))
    assert r["torch_loaded"] is False  # so the probe runs its subprocess
    assert r["beside"] == [True, True, True, True, True, False, True, "probing"], r["beside"]
    assert r["pid_alive"] is True
    assert r["probe_final"][0] == "cancelled" and r["probe_final"][1] < 5, r["probe_final"]  # not the 120 s timeout
    assert r["pid_after_cancel"] is False
    assert r["cuda_after_cancel"] == ["unknown", ""]  # no answer: the next draw asks again
    assert r["recon_after_probe"] == ["running", "RUNNING", "sample", True]
    assert r["recon_final"] == "cancelled"
    assert r["second"] == [True, True, True, "probing"]
    assert r["after_unregister"][2:] == [False, "unknown"], r["after_unregister"]
    assert r["threads_left"] == [] and r["leftovers"] == []


# ----------------------------------------------------------------------------- one runner


THREAD_MAKERS = {"Thread", "Timer", "ThreadPoolExecutor", "start_new_thread", "ProcessPoolExecutor"}


def test_the_blender_side_starts_threads_only_in_jobs_py():
    """dora_addon/jobs.py is the one runner: no other Blender-side module makes a thread (or a Timer, a pool)."""
    made = []
    files = [bs.REPO / "__init__.py"] + [p for folder in ("dora_addon", "operators", "panels")
                                         for p in sorted((bs.REPO / folder).rglob("*.py"))]
    for path in files:
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Call):
                f = node.func
                name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", None)
                if name in THREAD_MAKERS:
                    made.append(f"{path.relative_to(bs.REPO)}:{node.lineno} {name}")
            elif isinstance(node, (ast.Import, ast.ImportFrom)):
                names = [a.name for a in node.names] + ([node.module] if isinstance(node, ast.ImportFrom) else [])
                if any(n in ("_thread", "concurrent.futures") for n in names if n):
                    made.append(f"{path.relative_to(bs.REPO)}:{node.lineno} import")
    assert made == ["dora_addon/jobs.py:%d Thread" % _jobs_thread_line()], made


def _jobs_thread_line() -> int:
    src = (bs.REPO / "dora_addon" / "jobs.py").read_text().splitlines()
    return next(i for i, line in enumerate(src, 1) if "threading.Thread(" in line)
