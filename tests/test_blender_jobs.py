"""The background job in real bpy 4.5: the operators end to end on a tiny synthetic capture (the core's
`optimize` method, seconds), torch only on the worker thread, live progress and preview, cancel, one job at a
time, the interactive timer path, a light job beside the exclusive one (its on_cancel hook), and bad input
reported clearly with nothing half-written."""

from __future__ import annotations

import sys
import threading
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import blender_support as bs  # noqa: E402

from dora_face.core.settings import DEFAULT_POSTERIOR_SAMPLES  # noqa: E402
from test_blender_scene import make_capture  # noqa: E402


MAP_FILES = {"diffuse_albedo.png", "specular_albedo.png", "normal.png", "roughness.png", "diffuse_albedo.exr",
             "normal.exr"}


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return make_capture(tmp_path_factory.mktemp("cap") / "capture")


@pytest.fixture(scope="module")
def prior(tmp_path_factory):
    return bs.make_tiny_prior(tmp_path_factory.mktemp("prior") / "tiny_prior.safetensors")


def _setup(capture: str, out: str, steps: int = 10, prior: str = ""):
    """(child) Register, import the capture through the operator, set a tiny run (DPS with `prior`, else optimize)."""
    import bpy

    import dora_face

    dora_face.register()
    s = bpy.context.scene.dora
    s.capture_dir = capture
    bpy.ops.dora.import_capture()
    s.method = "dps" if prior else "optimize"
    s.prior, s.steps, s.resolution, s.views, s.output_dir = prior, steps, 64, 3, out
    return s


class TorchCallWatch:
    """Counts calls into torch per thread with sys.setprofile / threading.setprofile (no change to our code)."""

    def __init__(self):
        import importlib.util

        spec = importlib.util.find_spec("torch")  # no import here
        self.torch_dir = str(Path(spec.submodule_search_locations[0]))
        self.calls: dict[int, int] = {}

    def _prof(self, frame, event, arg):
        hit = False
        if event == "call":
            hit = frame.f_code.co_filename.startswith(self.torch_dir)
        elif event == "c_call":
            hit = (getattr(arg, "__module__", None) or "").startswith("torch")
        if hit:
            tid = threading.get_ident()
            self.calls[tid] = self.calls.get(tid, 0) + 1

    def __enter__(self):
        sys.setprofile(self._prof)
        threading.setprofile(self._prof)
        return self

    def __exit__(self, *exc):
        sys.setprofile(None)
        threading.setprofile(None)


# ============================================================================ a full run


def child_full_run(capture: str, out: str, prior: str) -> dict:
    import bpy

    import dora_face
    from dora_face.dora_addon import jobs

    s = _setup(capture, out, steps=4, prior=prior)
    main = threading.get_ident()
    seen = []
    try:
        with TorchCallWatch() as watch:
            assert bpy.ops.dora.reconstruct_appearance.poll()
            ret = bpy.ops.dora.reconstruct_appearance()
        job = jobs.current()
        st = bpy.context.window_manager.dora_job
        mat = s.target.data.materials[0]
        nodes = mat.node_tree.nodes
        seen = {
            "ret": sorted(ret), "state": job.state, "wm_state": st.state, "factor": st.factor,
            "step_total": [st.step, st.total], "message": job.message,
            "worker_is_main": job.worker_thread_id == main,
            "torch_calls_main": watch.calls.get(main, 0),
            "torch_calls_worker": watch.calls.get(job.worker_thread_id, 0),
            "previews_shown": job.previews_shown,
            "preview_size": list(bpy.data.images[jobs.PREVIEW_IMAGE].size),
            "diffuse_file": nodes["DoRA diffuse"].image.filepath,
            "files": sorted(p.name for p in Path(out).iterdir()),
            "torch_loaded": "torch" in sys.modules,
        }
        # A second run replaces the images in place (no new datablocks).
        n_images = len(bpy.data.images)
        bpy.ops.dora.reconstruct_appearance()
        seen["second_state"] = jobs.current().state
        seen["images_after_second"] = [n_images, len(bpy.data.images)]
        seen["same_material"] = s.target.data.materials[0] == mat
    finally:
        dora_face.unregister()
    seen["leftovers"] = bs.leftovers("dora_face")
    return seen


def test_reconstruct_operator_runs_the_core_on_a_worker_thread_and_builds_the_material(capture, prior, tmp_path):
    out = tmp_path / "maps"
    r = bs.run_child(__file__, "child_full_run", tmp_path, capture=str(capture), out=str(out), prior=str(prior),
                     clean_exit=True)
    assert r["ret"] == ["FINISHED"] and r["state"] == "done" and r["wm_state"] == "DONE", r["message"]
    k = 4 * DEFAULT_POSTERIOR_SAMPLES  # the panel's 4 steps for each of the default posterior samples
    assert r["factor"] == 1.0 and r["step_total"] == [k, k]
    assert not r["worker_is_main"]
    assert r["torch_calls_worker"] > 100, "the reconstruction's torch work ran on the worker"
    assert r["torch_calls_main"] == 0, "no torch call on the main (UI) thread"
    assert r["previews_shown"] >= 1 and r["preview_size"] == [64, 64]
    assert Path(r["diffuse_file"]).parent == out
    assert MAP_FILES <= set(r["files"]) and not any(f.startswith(".dora_staging") for f in r["files"])
    assert r["second_state"] == "done" and r["images_after_second"][0] == r["images_after_second"][1]
    assert r["same_material"]
    assert r["leftovers"] == []


# ============================================================================ cancel, one at a time


def child_cancel(capture: str, out: str) -> dict:
    import bpy

    import dora_face
    from dora_face.core.errors import DoraError
    from dora_face.dora_addon import jobs

    _setup(capture, out, steps=2000)
    r = {}
    try:
        bpy.ops.dora.reconstruct_appearance(wait=False)  # returns at once; we drain here
        job = jobs.current()
        r["running"] = job.running
        r["poll_while_running"] = bpy.ops.dora.reconstruct_appearance.poll()
        try:
            jobs.start(jobs.Job("second", lambda p, c: None))
            r["second_start"] = "started"
        except DoraError as e:
            r["second_start"] = str(e)
        while job.last_progress is None or job.last_progress.stage != "sample" or job.last_progress.step < 2:
            job.drain()
            if job.finished:
                break
            threading.Event().wait(0.02)
        r["cancel_poll"] = bpy.ops.dora.cancel_job.poll()
        job.drain()  # everything the worker posted so far, then cancel at once
        r["step_at_cancel"] = job.last_progress.step
        bpy.ops.dora.cancel_job()
        r["final"] = job.wait(timeout=60)
        r["step_after"] = job.last_progress.step
        r["wm_state"] = bpy.context.window_manager.dora_job.state
        r["message"] = job.message
        r["poll_after"] = bpy.ops.dora.reconstruct_appearance.poll()
        r["files"] = sorted(p.name for p in Path(out).rglob("*")) if Path(out).exists() else []
    finally:
        dora_face.unregister()
    return r


def test_cancel_stops_within_a_step_reports_cancelled_and_leaves_no_files(capture, tmp_path):
    out = tmp_path / "maps"
    r = bs.run_child(__file__, "child_cancel", tmp_path, capture=str(capture), out=str(out))
    assert r["running"] and r["poll_while_running"] is False and r["cancel_poll"] is True
    assert "still running" in r["second_start"]
    assert r["final"] == "cancelled" and r["wm_state"] == "CANCELLED", r["message"]
    assert r["step_after"] - r["step_at_cancel"] <= 2  # stops at the next step, not at the end (2000)
    assert r["poll_after"] is True
    assert r["files"] == []  # no maps, no staging folder


# ============================================================================ the interactive (timer) path


def child_timer_path() -> dict:
    import time

    import bpy
    import numpy as np

    import dora_face
    from dora_face.core.api import Progress
    from dora_face.dora_addon import jobs

    dora_face.register()
    r = {}
    try:
        def work(progress, cancel):
            for i in range(1, 6):
                time.sleep(0.01)
                progress(Progress(stage="sample", step=i, total=5, elapsed=0.01 * i,
                                  preview=np.full((8, 8, 3), 40 * i, np.uint8) if i % 2 else None))
            return "result"

        applied = []
        job = jobs.start(jobs.Job("t", work, on_done=lambda j, res: applied.append(res)), interactive=True)
        r["timer_registered"] = bpy.app.timers.is_registered(jobs._tick)
        returns = []
        while True:  # what Blender's event loop does with a registered timer
            ret = jobs._tick()
            returns.append(ret)
            if ret is None:
                break
            time.sleep(ret)
        st = bpy.context.window_manager.dora_job
        img = bpy.data.images[jobs.PREVIEW_IMAGE]
        px = np.empty(8 * 8 * 4, np.float32)
        img.pixels.foreach_get(px)
        r.update(state=job.state, applied=applied, last_return=returns[-1], n_ticks=len(returns),
                 text=jobs.progress_text(st), wm=[st.state, st.step, st.total, st.factor],
                 preview_value=float(px[0]))

        def failing(progress, cancel):
            raise ValueError("boom")

        job2 = jobs.start(jobs.Job("f", failing), interactive=False)
        r["fail"] = [job2.wait(timeout=10), job2.message, "ValueError" in (job2.traceback or "")]
    finally:
        dora_face.unregister()
    r["timer_after_unregister"] = bpy.app.timers.is_registered(jobs._tick)
    return r


def test_interactive_path_drains_through_the_timer_and_shows_progress(tmp_path):
    r = bs.run_child(__file__, "child_timer_path", tmp_path, clean_exit=True)
    assert r["timer_registered"] and r["state"] == "done" and r["applied"] == ["result"]
    assert r["last_return"] is None and r["n_ticks"] >= 1
    assert r["wm"] == ["DONE", 5, 5, 1.0] and r["text"].startswith("sample 5/5")
    assert abs(r["preview_value"] - 200 / 255) < 1e-3  # the latest preview (step 5) is shown
    assert r["fail"] == ["failed", "ValueError: boom", True]
    assert r["timer_after_unregister"] is False


# ============================================================================ a light job beside the exclusive one


def child_side_job() -> dict:
    import time

    import bpy

    import dora_face
    from dora_face.core.api import Progress
    from dora_face.core.errors import Cancelled, DoraError
    from dora_face.dora_addon import jobs

    dora_face.register()
    r = {}
    main = threading.get_ident()
    try:
        def slow(progress, cancel):
            for k in range(6000):
                if cancel.is_set():
                    raise Cancelled("cancelled")
                progress(Progress(stage="sample", step=k + 1, total=6000, message="the exclusive job"))
                time.sleep(0.01)

        release = threading.Event()
        applied, hooks = [], []

        def light(progress, cancel):
            progress(Progress(stage="probe", step=1, total=2, message="the light job"))
            release.wait(30)
            return 7

        exclusive = jobs.start(jobs.Job("Reconstruct", slow, on_cancel=lambda j: hooks.append(("x", j.name))),
                               interactive=True)
        side = jobs.start(jobs.Job("side", light, on_done=lambda j, res: applied.append([res, threading.get_ident()
                                                                                        == main])),
                          interactive=True, exclusive=False)
        try:
            jobs.start(jobs.Job("second", lambda p, c: None), interactive=False)
            r["second"] = "started"
        except DoraError as e:
            r["second"] = str(e)
        r["lists"] = [jobs.current() is exclusive, jobs.side_jobs() == [side], jobs.is_running()]
        returns = [jobs._tick()]
        release.set()
        while not side.finished and len(returns) < 500:  # what Blender's event loop does with the timer
            time.sleep(0.02)
            returns.append(jobs._tick())
        st = bpy.context.window_manager.dora_job
        r["side"] = [side.state, applied, jobs.side_jobs(), returns[-1] == jobs.TICK_SECONDS]
        r["bar"] = [st.state, st.stage, st.message]  # the exclusive job's, never the light one's
        r["cancel_returns"] = jobs.cancel()
        exclusive.cancel()  # a second cancel: on_cancel ran once
        while returns[-1] is not None and len(returns) < 1000:
            time.sleep(0.02)
            returns.append(jobs._tick())
        r["exclusive"] = [exclusive.state, list(hooks), st.state, returns[-1]]
        # A light job's on_cancel runs on cancel (the probe kills its subprocess there); jobs.cancel() leaves it.
        gate = threading.Event()

        def waits(progress, cancel):
            gate.wait(30)
            if cancel.is_set():
                raise Cancelled("cancelled")

        side2 = jobs.start(jobs.Job("side2", waits, on_cancel=lambda j: (hooks.append(("s", j.name)), gate.set())),
                           interactive=False, exclusive=False)
        r["jobs_cancel_leaves_side"] = [jobs.cancel(), side2.running]
        side2.cancel()
        r["side2"] = [side2.wait(timeout=10), hooks[-1]]
    finally:
        dora_face.unregister()
    r["timer_after_unregister"] = bpy.app.timers.is_registered(jobs._tick)
    return r


def test_a_light_job_runs_beside_the_exclusive_one_on_the_same_tick(tmp_path):
    r = bs.run_child(__file__, "child_side_job", tmp_path, clean_exit=True)
    assert "'Reconstruct' is still running" in r["second"]  # still one exclusive job at a time
    assert r["lists"] == [True, True, True]
    assert r["side"] == ["done", [[7, True]], [], True]  # on_done on the main thread; the tick goes on for the other
    assert r["bar"] == ["RUNNING", "sample", "the exclusive job"]
    assert r["cancel_returns"] is True
    assert r["exclusive"] == ["cancelled", [["x", "Reconstruct"]], "CANCELLED", None]
    assert r["jobs_cancel_leaves_side"] == [False, True]
    assert r["side2"] == ["cancelled", ["s", "side2"]]
    assert r["timer_after_unregister"] is False


# ============================================================================ bad input


def child_bad_input(capture: str, out: str, case: str) -> dict:
    import bpy

    import dora_face

    s = _setup(capture, out) if case != "missing_capture" else None
    if s is None:
        dora_face.register()
        s = bpy.context.scene.dora
        me = bpy.data.meshes.new("f")
        me.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [], [(0, 1, 2)])
        ob = bpy.data.objects.new("f", me)
        bpy.context.scene.collection.objects.link(ob)
        s.target, s.capture_dir, s.output_dir, s.method = ob, capture, out, "optimize"
    if case == "no_prior":
        s.method, s.prior = "dps", str(Path(out).parent / "missing_prior.safetensors")
    try:
        return _try_reconstruct(out) | {"materials": len(bpy.data.materials)}
    finally:
        dora_face.unregister()


def _try_reconstruct(out: str) -> dict:
    """Press "Reconstruct Appearance" and report the operator's error, the files under `out` and the job state."""
    import bpy

    err = bs.op_error(bpy.ops.dora.reconstruct_appearance)
    files = sorted(str(p.relative_to(out)) for p in Path(out).rglob("*")) if Path(out).exists() else []
    return {"error": err, "files": files, "state": bpy.context.window_manager.dora_job.state}


@pytest.mark.parametrize("case", ["missing_capture", "not_ict", "no_prior"])
def test_bad_input_gives_a_clear_report_and_leaves_nothing_half_written(capture, prior, tmp_path, case):
    import shutil

    cap = tmp_path / "capture"
    shutil.copytree(capture, cap)
    want = {"missing_capture": "does not exist", "not_ict": "ICT topology", "no_prior": "prior checkpoint not found"}
    run_cap = str(tmp_path / "nope") if case == "missing_capture" else str(cap)
    out = tmp_path / "maps"
    if case == "not_ict":
        # Import the good mesh first (the face object), then break the capture's mesh: the core must refuse.
        r = bs.run_child(__file__, "child_bad_input_after_import", tmp_path, capture=str(cap), out=str(out),
                         prior=str(prior))
    else:
        r = bs.run_child(__file__, "child_bad_input", tmp_path, capture=run_cap, out=str(out), case=case)
    assert r["error"] is not None and want[case] in r["error"], r["error"]
    assert "Fix:" in r["error"]
    assert r["files"] == []
    assert r["state"] == ("FAILED" if case == "not_ict" else "IDLE")  # the core's error came from the worker


def child_bad_input_after_import(capture: str, out: str, prior: str) -> dict:
    import bpy

    import dora_face

    _setup(capture, out, steps=2, prior=prior)
    (Path(capture) / "mesh.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n")
    n_mat = len(bpy.data.materials)
    try:
        return _try_reconstruct(out) | {"new_materials": len(bpy.data.materials) - n_mat}
    finally:
        dora_face.unregister()


# ============================================================================ before the job: the lock, the memory


def child_before_the_job(capture: str, out: str) -> dict:
    """Reconstruct Appearance with OUT locked by another writer, then with too little memory, then normally: what
    the operator says and what the panel's state holds, before any job starts."""
    import os

    import bpy

    import dora_face
    from dora_face.core import outdir

    s = _setup(capture, out, steps=2)
    st = bpy.context.window_manager.dora_job
    r = {}
    try:
        Path(out).mkdir(parents=True, exist_ok=True)
        held = outdir.lock(out, command="dora reconstruct cap --out maps")  # a batch job writing there
        r["busy"] = _try_reconstruct(out)
        held.release()
        os.environ["DORA_MEMORY_AVAILABLE"] = "200M"
        r["small"] = _try_reconstruct(out) | {"estimate": st.estimate, "refused": st.memory_refused}
        del os.environ["DORA_MEMORY_AVAILABLE"]
        r["ok"] = _try_reconstruct(out) | {"estimate": st.estimate, "refused": st.memory_refused}
        job = dora_face.dora_addon.jobs.current()
        r["ok"]["final"] = job.wait(timeout=300) if job is not None else None
        return r
    finally:
        dora_face.unregister()


def test_reconstruct_says_who_holds_the_output_and_shows_the_memory_estimate_before_it_starts(capture, tmp_path):
    out = tmp_path / "maps"
    r = bs.run_child(__file__, "child_before_the_job", tmp_path, capture=str(capture), out=str(out))
    busy = r["busy"]
    assert busy["error"] and "another run is writing a result there" in busy["error"], busy
    assert "(`dora reconstruct cap --out maps`)" in busy["error"] and "'Output'" in busy["error"], busy["error"]
    assert busy["state"] == "IDLE" and busy["files"] == [".dora_lock"]  # refused before any job: only the holder's lock
    small = r["small"]
    assert small["refused"] and small["estimate"].startswith("estimate: peak memory"), small
    assert small["error"] and "Ignore Memory Estimate" in small["error"] and small["state"] == "IDLE", small
    ok = r["ok"]
    assert ok["error"] is None and not ok["refused"] and "200M" not in ok["estimate"], ok
    assert ok["estimate"].startswith("estimate: peak memory") and ok["final"] == "done", ok
