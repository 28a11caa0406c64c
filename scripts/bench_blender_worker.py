"""Thread or worker process for the reconstruction inside Blender? Prints the numbers docs/blender.md quotes.

    PYTHONPATH=<folder holding dora_face> python scripts/bench_blender_worker.py [--steps 30] [--threads 2]

For each mode the same tiny reconstruction (method optimize, 64^2 maps, 3 views)
runs while Blender's main thread does what the UI does: every 20 ms a small
piece of bpy work (a depsgraph update and reading the face's vertices, about a
redraw's worth of Python), and we record how late each tick comes
(the UI's responsiveness), the job's wall time, the process's OS threads, and a
Cycles render of a 96x72 frame after the job (does torch's thread pool slow
Blender's own threads?).

    idle     no job (the main loop's own baseline)
    thread   the job on a thread of this process (what the add-on does)
    process  the job in a spawned worker process, progress through a queue
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def os_threads() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("Threads:"):
            return int(line.split()[1])
    return -1


def config(capture: Path, out: Path, steps: int, threads: int):
    from dora_face.core.api import ReconstructConfig

    return ReconstructConfig(capture=capture, out=out, method="optimize", steps=steps, resolution=64, views=3,
                             threads=threads, force=True)


def _process_main(capture, out, steps, threads, q):
    t0 = time.perf_counter()
    import torch  # noqa: F401 - timed apart: every worker process pays it

    from dora_face.core import api

    t1 = time.perf_counter()
    api.reconstruct(config(Path(capture), Path(out), steps, threads), progress=lambda p: q.put(("p", p.step)))
    q.put(("done", (round(t1 - t0, 2), round(time.perf_counter() - t1, 2))))


def ui_loop(busy, face, period=0.02):
    """Run UI-like ticks until busy() is False; returns the lateness of every tick in ms."""
    import bpy
    import numpy as np

    late = []
    co = np.empty(len(face.data.vertices) * 3)
    nxt = time.perf_counter() + period
    while busy():
        now = time.perf_counter()
        if now < nxt:
            time.sleep(nxt - now)
        late.append((time.perf_counter() - nxt) * 1e3)
        bpy.context.view_layer.update()
        face.data.vertices.foreach_get("co", co)
        nxt += period
        if time.perf_counter() > nxt:  # a long stall: count it once, do not queue up ticks
            nxt = time.perf_counter() + period
    return late


def stats(late):
    s = sorted(late)
    return {"ticks": len(s), "p50_ms": round(statistics.median(s), 2), "p99_ms": round(s[int(0.99 * (len(s) - 1))], 2),
            "max_ms": round(s[-1], 2)}


def render_seconds(cam, out: Path) -> float:
    import bpy

    from dora_face.dora_addon.builders import renders

    t0 = time.perf_counter()
    renders.render_still(bpy.context.scene, cam, out, samples=16)
    return round(time.perf_counter() - t0, 2)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--capture", type=Path)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--modes", default="idle,process,thread")  # thread last: it leaves torch in this process
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="dora_bench_worker_"))
    capture = args.capture
    if capture is None:
        capture = tmp / "capture"
        subprocess.run([sys.executable, "-m", "dora_face.core.cli", "synth", str(capture), "--views", "3", "--width",
                        "96", "--height", "72", "--map-resolution", "64", "--seed", "0"], check=True,
                       capture_output=True)
    import bpy

    from dora_face.core.capture import load_capture
    from dora_face.dora_addon.builders import importer, materials, worlds

    bpy.ops.wm.read_factory_settings(use_empty=True)
    res = importer.import_capture(bpy.context, load_capture(capture))
    materials.build_material(res.face, capture / "gt")
    worlds.setup_world(bpy.context.scene, worlds.studio_hdri("courtyard"), up=res.up)
    cam = res.cameras[0]
    print(f"cpu cores {os.cpu_count()}, torch threads asked {args.threads}, steps {args.steps}")
    print(f"render before any job: {render_seconds(cam, tmp / 'r0.png')} s; OS threads {os_threads()}")
    for mode in args.modes.split(","):
        out = tmp / f"out_{mode}"
        t0 = time.perf_counter()
        row = {"mode": mode}
        if mode == "idle":
            end = time.perf_counter() + 5.0
            late = ui_loop(lambda: time.perf_counter() < end, res.face)
        elif mode == "thread":
            from dora_face.dora_addon import jobs

            cfg = config(capture, out, args.steps, args.threads)

            def work(progress, cancel):
                from dora_face.core import api

                return api.reconstruct(cfg, progress=progress, cancel=cancel)

            first = "torch" not in sys.modules
            job = jobs.start(jobs.Job("bench", work), interactive=False)
            late = ui_loop(lambda: job.thread.is_alive(), res.face)
            job.wait()
            row["state"] = job.state
            row["torch_imported_by_this_job"] = first
        else:
            ctx = mp.get_context("spawn")
            q = ctx.Queue()
            p = ctx.Process(target=_process_main, args=(str(capture), str(out), args.steps, args.threads, q))
            p.start()
            done = []

            def busy():
                while not q.empty():
                    msg = q.get_nowait()
                    if msg[0] == "done":
                        done.append(msg[1])
                return p.is_alive() or not done and not q.empty()

            late = ui_loop(busy, res.face)
            p.join()
            row["state"] = "done" if done else f"exit {p.exitcode}"
            row["child_import_s"], row["child_job_s"] = done[0] if done else (None, None)
        row["wall_s"] = round(time.perf_counter() - t0, 2)
        row.update(stats(late))
        row["os_threads_after"] = os_threads()
        row["render_after_s"] = render_seconds(cam, tmp / f"r_{mode}.png")
        if mode == "thread":
            row["torch_threads_in_blender"] = sys.modules["torch"].get_num_threads()
        print(row, flush=True)
    os._exit(0)  # bpy's exit would print its leak report; nothing is left to clean


if __name__ == "__main__":
    main()
