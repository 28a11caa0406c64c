"""The background runner: core work on a worker thread, bpy only on the main thread.

    job = jobs.start(jobs.Job("Reconstruct", work, on_done=apply))
    job.wait()          # headless: drain the queue here until the worker ends

`work(progress, cancel)` runs on the worker thread and must never touch bpy:
it is a core callable (core.api.reconstruct with its config bound), reports
`core.api.Progress` objects through `progress`, and checks the
threading.Event `cancel`. Everything it reports goes through a queue.Queue;
the main thread drains that queue, either

- interactively, in a `bpy.app.timers` callback (`_tick`, every 0.2 s), which
  updates WindowManager.dora_job (the progress bar, step, ETA), refreshes the
  live preview image every time a Progress carries one, and calls `on_done`
  with the result, or
- headless (no event loop, timers never fire), in `Job.wait()`, which the
  caller runs on the main thread.

Cancel sets the event; the worker stops at its next step (the core checks the
event; the progress callback raises Cancelled too) and the job ends as
"cancelled", not "failed". A job whose worker waits on something that checks no
event (a subprocess: pip, the CUDA probe) passes `on_cancel`, which cancel()
calls once on the main thread to stop it at once. A DoraError ends it as
"failed" with the core's message; any other exception as "failed" with its
type and the traceback kept.

One exclusive job at a time (reconstruct, capture, register, the dependency
install ...): `current()`, shown on the panel's bar, cancelled by the Cancel
button. Beside it, light jobs started with `start(job, exclusive=False)` (the
CUDA probe): they neither wait for the exclusive one nor block it, never touch
the panel's bar, and the same timer drains them; headless their caller
wait()s on them. This module is the Blender side's one runner: the only place
that creates a thread.
"""

from __future__ import annotations

import queue
import threading
import time
import traceback
from typing import Any, Callable

from ..core.errors import Cancelled, DoraError

PREVIEW_IMAGE = "DoRA Preview"
TICK_SECONDS = 0.2

WorkFn = Callable[[Callable[[Any], None], threading.Event], Any]


class Job:
    def __init__(self, name: str, work: WorkFn, *,
                 on_done: Callable[["Job", Any], None] | None = None,
                 on_finish: Callable[["Job"], None] | None = None,
                 on_progress: Callable[["Job", Any], None] | None = None,
                 on_cancel: Callable[["Job"], None] | None = None,
                 translate: Callable[[str], str] | None = None):
        self.name = name
        self.translate = translate  # the core's message as the front end words it (messages.for_blender)
        self.work = work
        self.on_done = on_done  # main thread: apply the result (build the material, ...)
        self.on_finish = on_finish  # main thread: after done/cancelled/failed (reports)
        self.on_progress = on_progress
        self.on_cancel = on_cancel  # main thread, from cancel(): stop what the worker waits on (a subprocess) now
        self.exclusive = True  # start() sets it: False for a light job beside the exclusive one (no panel bar)
        self.file_bound = True  # its result belongs to the open .blend: opening another cancels it (interrupt)
        self.cancel_event = threading.Event()
        self.queue: queue.Queue = queue.Queue()
        self.state = "pending"  # running | done | cancelled | failed
        self.result: Any = None
        self.message = ""
        self.traceback: str | None = None
        self.last_progress: Any = None
        self.previews_shown = 0
        self.worker_thread_id: int | None = None
        self.main_thread_id = threading.get_ident()
        self.started = 0.0
        self.ended = 0.0
        self.thread = threading.Thread(target=self._run, name=f"dora-{name}", daemon=True)

    # ------------------------------------------------------------------ worker side
    def _run(self) -> None:
        self.worker_thread_id = threading.get_ident()
        try:
            result = self.work(self._post, self.cancel_event)
            self.queue.put(("done", result, None))
        except Cancelled as e:
            self.queue.put(("cancelled", str(e) or "cancelled", None))
        except DoraError as e:
            self.queue.put(("failed", str(e), None))
        except BaseException as e:  # noqa: BLE001 - the worker must always report
            self.queue.put(("failed", f"{type(e).__name__}: {e}", traceback.format_exc()))

    def _post(self, progress: Any) -> None:
        self.queue.put(("progress", progress, None))
        if self.cancel_event.is_set():
            raise Cancelled("cancelled by the user")

    # ------------------------------------------------------------------ main thread
    @property
    def running(self) -> bool:
        return self.state == "running"

    @property
    def finished(self) -> bool:
        return self.state in ("done", "cancelled", "failed")

    def cancel(self) -> None:
        """Ask the worker to stop; the first call also runs `on_cancel` (main thread) while the job runs."""
        first = not self.cancel_event.is_set()
        self.cancel_event.set()
        if first and self.on_cancel is not None and not self.finished:
            try:
                self.on_cancel(self)
            except Exception:  # noqa: BLE001 - the event is set: the worker still stops at its next check
                traceback.print_exc()

    def drain(self) -> bool:
        """Handle everything queued so far; True when the job has finished."""
        while not self.finished:
            try:
                msg = self.queue.get_nowait()
            except queue.Empty:
                break
            self._handle(*msg)
        return self.finished

    def wait(self, timeout: float | None = None, poll: float = 0.05) -> str:
        """Headless: drain on this (main) thread until the worker ends; returns the final state."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.finished:
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"{self.name}: still running after {timeout} s")
            try:
                msg = self.queue.get(timeout=poll)
            except queue.Empty:
                continue
            self._handle(*msg)
        return self.state

    def _handle(self, kind: str, payload: Any, tb: str | None) -> None:
        if kind == "progress":
            self.last_progress = payload
            _show_progress(self, payload)
            if self.on_progress is not None:
                self.on_progress(self, payload)
            return
        if kind == "done":
            self.result = payload
            try:
                if self.on_done is not None:
                    self.on_done(self, payload)
                self.state = "done"
                self.message = self.message or "finished"
            except DoraError as e:
                self.state, self.message = "failed", str(e)
            except Exception as e:  # applying the result failed: report it, keep the files
                self.state, self.message = "failed", f"{type(e).__name__}: {e}"
                self.traceback = traceback.format_exc()
        else:
            if kind == "failed" and tb is None and self.translate is not None:
                payload = self.translate(payload)
            self.state, self.message, self.traceback = kind, payload, tb
        self.ended = time.monotonic()
        self.thread.join(timeout=5)
        _show_final(self)
        if self.on_finish is not None:
            self.on_finish(self)


# ============================================================================ one exclusive job at a time

_current: Job | None = None
_side: list[Job] = []  # light jobs beside it (start(..., exclusive=False)), drained by the same tick


def current() -> Job | None:
    """The exclusive job (running or the last one to end): what the panel's bar and Cancel follow."""
    return _current


def is_running() -> bool:
    """Whether the exclusive job runs (a light job beside it does not count)."""
    return _current is not None and not _current.finished


def side_jobs() -> list[Job]:
    """The light jobs still running beside the exclusive one."""
    return [j for j in _side if not j.finished]


def start(job: Job, interactive: bool | None = None, exclusive: bool = True) -> Job:
    """Start the job's worker; interactively also the timer that drains it.

    exclusive: the one job at a time (refused with a DoraError while another
    runs), shown on the panel's bar. False: a light job that runs beside it
    whatever runs (the CUDA probe); it leaves the bar alone.
    """
    global _current
    import bpy

    if exclusive and is_running():
        raise DoraError(f"'{_current.name}' is still running: cancel it or wait for it to finish.")
    if interactive is None:
        interactive = not bpy.app.background
    job.exclusive = exclusive
    job.state = "running"
    job.started = time.monotonic()
    if exclusive:
        _current = job
        _reset_state(job)
    else:
        _side[:] = [*side_jobs(), job]
    job.thread.start()
    if interactive and not bpy.app.timers.is_registered(_tick):
        bpy.app.timers.register(_tick, first_interval=TICK_SECONDS)
    return job


def cancel() -> bool:
    """Cancel the exclusive job (the panel's Cancel); light jobs are cancelled by whoever started them."""
    if is_running():
        _current.cancel()
        return True
    return False


def _tick() -> float | None:
    """The timer: drain the exclusive job and the light ones; it stops once none of them runs."""
    for job in [j for j in (_current, *_side) if j is not None and not j.finished]:
        try:
            job.drain()
        except Exception as e:  # a timer that raises is dropped by Blender: end the job as failed instead
            traceback.print_exc()
            job.cancel()
            job.state, job.message, job.traceback = "failed", f"{type(e).__name__}: {e}", traceback.format_exc()
            _show_final(job)
    _side[:] = side_jobs()  # an on_done above may have started another: it keeps the timer going
    _redraw()
    return TICK_SECONDS if is_running() or _side else None


def interrupt(reason: str, timeout: float = 10.0) -> Job | None:
    """Cancel a running job for `reason` (e.g. another file is opened) and end it as cancelled, saying why.

    The worker stops at its next step and leaves no map behind; the result
    (applied to the old file's objects) is dropped. Returns the job, or None
    when none was running, or when the running job belongs to no file
    (file_bound False: the dependency install) and goes on, as light jobs do.
    """
    job = _current
    if job is None or job.finished or not job.file_bound:
        return None
    job.cancel()
    job.thread.join(timeout=timeout)
    job.on_done = None  # the objects it would fill belong to the file being closed
    job.state, job.message = "cancelled", f"cancelled: {reason}"
    job.ended = time.monotonic()
    _show_final(job)
    return job


def shutdown() -> None:
    """Unregister: cancel the running jobs (light ones too), wait briefly for their workers, remove the timer."""
    global _current
    import bpy

    running = [j for j in (_current, *_side) if j is not None and not j.finished]
    for job in running:
        job.cancel()
    for job in running:
        job.thread.join(timeout=10)
    if bpy.app.timers.is_registered(_tick):
        bpy.app.timers.unregister(_tick)
    _current = None
    _side.clear()


# ============================================================================ showing it (main thread)


def _wm_state():
    import bpy

    wm = getattr(bpy.context, "window_manager", None)
    return getattr(wm, "dora_job", None) if wm is not None else None


def _reset_state(job: Job) -> None:
    st = _wm_state()
    if st is None:
        return
    st.state, st.stage, st.step, st.total, st.factor = "RUNNING", "start", 0, 0, 0.0
    st.elapsed, st.eta, st.loss, st.message = 0.0, -1.0, -1.0, f"{job.name}: starting"


# Counted stages whose count is not the bar's (core/reconstruct/pipeline.py: the refinement after sampling).
OWN_COUNT_STAGES = ("refine",)
# Stages whose steps are not evenly timed (pip's phases as a percentage, dora_addon/deps.py): no ETA from them.
NO_ETA_STAGES = ("pip",)


def _show_progress(job: Job, p: Any) -> None:
    if not job.exclusive:  # a light job beside the exclusive one leaves the panel's bar to it
        return
    preview = getattr(p, "preview", None)
    if preview is not None:
        update_preview_image(preview)
        job.previews_shown += 1
    st = _wm_state()
    if st is None:
        return
    step, total = int(getattr(p, "step", 0) or 0), int(getattr(p, "total", 0) or 0)
    elapsed = float(getattr(p, "elapsed", 0.0) or (time.monotonic() - job.started))
    eta = getattr(p, "eta", None)
    if eta is None and total and step and str(getattr(p, "stage", "")) not in NO_ETA_STAGES:
        eta = elapsed / step * (total - step)
    st.stage = str(getattr(p, "stage", ""))
    # stages without steps ("write", "done") keep the sampling's count, and so does the short data-consistency
    # phase after it ("refine"), whose own count is in its message: step/total are the panel's Steps
    if total and st.stage not in OWN_COUNT_STAGES:
        st.step, st.total = step, total
        st.factor = min(1.0, step / total)
    st.elapsed = elapsed
    st.eta = -1.0 if eta is None else float(eta)
    loss = getattr(p, "loss", None)
    st.loss = -1.0 if loss is None else float(loss)
    st.message = str(getattr(p, "message", "") or st.stage)
    if preview is not None:
        st.preview_image = PREVIEW_IMAGE


def _show_final(job: Job) -> None:
    if not job.exclusive:
        return
    st = _wm_state()
    if st is None:
        return
    st.state = job.state.upper()
    if job.state == "done":
        st.factor = 1.0
    st.message = job.message


def show_message(state: str, message: str) -> None:
    """Put a job's final state and message into WindowManager.dora_job (the panel's status line)."""
    st = _wm_state()
    if st is not None:
        st.state, st.message = state, message


def progress_text(st) -> str:
    """The progress bar's text: "sample 12/50 · ETA 0:42"."""
    parts = [st.stage or "working"]
    if st.total and st.stage not in OWN_COUNT_STAGES:
        parts[0] += f" {st.step}/{st.total}"
    if st.eta >= 0:
        m, s = divmod(int(round(st.eta)), 60)
        parts.append(f"ETA {m}:{s:02d}")
    return " · ".join(parts)


def update_preview_image(rgb_u8) -> Any:
    """Write an sRGB uint8 [h, w, 3] (row 0 = top) into the image "DoRA Preview"."""
    import bpy
    import numpy as np

    a = np.asarray(rgb_u8)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        return None
    h, w = a.shape[:2]
    img = bpy.data.images.get(PREVIEW_IMAGE)
    if img is None or tuple(img.size) != (w, h):
        if img is not None:
            bpy.data.images.remove(img)
        img = bpy.data.images.new(PREVIEW_IMAGE, width=w, height=h, alpha=False)
        img.colorspace_settings.name = "sRGB"
    rgba = np.ones((h, w, 4), dtype=np.float32)
    rgba[..., :3] = a[..., :3].astype(np.float32) / (255.0 if a.dtype == np.uint8 else 1.0)
    flat = rgba[::-1].ravel()  # bpy stores the bottom row first
    img.pixels.foreach_set(flat)
    img.update()
    # The panel draws the image's preview icon; previews of generated images
    # do not follow pixel edits, so write the preview's pixels too.
    pv = img.preview_ensure()
    pv.image_size = (w, h)
    pv.image_pixels_float.foreach_set(flat)
    pv.icon_size = (w, h)
    pv.icon_pixels_float.foreach_set(flat)
    return img


def _redraw() -> None:
    import bpy

    wm = getattr(bpy.context, "window_manager", None)
    if wm is None:
        return
    for win in wm.windows:
        for area in win.screen.areas:
            if area.type in ("VIEW_3D", "IMAGE_EDITOR", "PREFERENCES"):
                area.tag_redraw()
