"""The GPU side of the dependencies: is there a CUDA GPU for torch, before torch is installed (`nvidia_gpu`,
`torch_build_choice`: which torch build to install) and after (`probe_cuda`, `cuda_state`).

The probe is a light dora_addon/jobs.Job beside whatever runs: a subprocess that imports torch and asks it (or,
when torch is loaded here already, torch itself on the worker), killed on cancel; its answer is applied on the
main thread and cached until `forget_cuda()` (pip changed torch). Never touches torch on the UI thread.
"""

from __future__ import annotations

import subprocess
import sys
import threading
from typing import Callable, Sequence

from ..core.errors import Cancelled
from . import jobs

_cuda: dict = {"state": "unknown", "detail": ""}  # unknown | probing | yes | no
_probe: jobs.Job | None = None
PROBE_TIMEOUT = 120.0  # seconds for the subprocess to import torch and ask it
PROBE_CODE = ("import sys; sys.path.extend(sys.argv[1:]); import torch; "
              "ok = torch.cuda.is_available(); print('yes' if ok else 'no'); "
              "print(torch.cuda.get_device_name(0) if ok else 'torch ' + torch.__version__ + ' sees no CUDA device')")


def cuda_state() -> tuple[str, str]:
    """("unknown" | "probing" | "yes" | "no", detail): the cached answer of probe_cuda.

    Never touches torch: this is called from the preferences' draw and the
    operator's execute, on the UI thread, where even torch.cuda.is_available()
    on a loaded torch can take seconds (CUDA driver initialisation). Called
    there, it first drains the probe's job (a queue read, no waiting): headless
    no timer does, and its answer is applied on this thread.
    """
    job = _probe
    if job is not None and not job.finished and threading.get_ident() == job.main_thread_id:
        job.drain()
    return _cuda["state"], _cuda["detail"]


def probe_cuda(on_done: Callable[[], None] | None = None, force: bool = False,
               extra_paths: Sequence[str] = ()) -> jobs.Job | None:
    """Start the CUDA probe, a light jobs.Job beside whatever runs, unless the answer is known (or being found).

    Its worker asks torch when torch is loaded here already (a job ran), else a
    subprocess that imports it (seconds; killed on cancel). The answer is
    applied on the main thread (the job's on_done), then `on_done()` runs
    there. `extra_paths` go on the subprocess's sys.path (the extension's
    site-packages, where pip put torch). Returns the probe's job (the running one when a probe is under
    way), or None when the answer is known; headless, a caller may wait() on
    it (cuda_state() drains it too).
    """
    global _probe
    if _probe is not None and not _probe.finished:
        return _probe
    if _cuda["state"] in ("yes", "no") and not force:
        return None
    _cuda["state"] = "probing"
    _probe = jobs.start(_probe_job(on_done, list(extra_paths)), exclusive=False)
    return _probe


def _probe_job(on_done: Callable[[], None] | None, extra: list[str]) -> jobs.Job:
    """The probe as a job: its work returns (state, detail); cancel kills its subprocess at once."""
    running: dict = {}  # the worker's subprocess, for on_cancel

    def ask(cancel) -> tuple[str, str]:
        torch = sys.modules.get("torch")
        if torch is not None:  # loaded already: ask it, on the worker
            try:
                ok = bool(torch.cuda.is_available())
                return ("yes", torch.cuda.get_device_name(0)) if ok else ("no", "torch sees no CUDA device")
            except Exception as e:  # a broken CUDA install
                return "no", f"{type(e).__name__}: {e}"
        proc = subprocess.Popen([sys.executable, "-c", PROBE_CODE, *extra], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        running["proc"] = proc
        if cancel.is_set():  # cancelled while it started: stop() found no process yet
            proc.kill()
        try:
            out, err = proc.communicate(timeout=PROBE_TIMEOUT)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
            return "no", f"importing torch took over {PROBE_TIMEOUT:.0f} s"
        lines = out.strip().splitlines()
        if proc.returncode == 0 and lines and lines[0] in ("yes", "no"):
            return lines[0], lines[1] if len(lines) > 1 else ""
        return "no", (err.strip().splitlines() or ["torch is not importable"])[-1]

    def work(progress, cancel) -> tuple[str, str]:
        answer = ask(cancel)
        if cancel.is_set():  # killed (the subprocess) or asked too late (a loaded torch): no answer
            raise Cancelled("cancelled")
        return answer

    def stop(job) -> None:
        proc = running.get("proc")
        if proc is not None and proc.poll() is None:
            proc.kill()

    def done(job, answer) -> None:
        job.message = f"CUDA {answer[0]}: {answer[1]}"
        if job is _probe:  # not a probe forget_cuda() replaced
            _cuda.update(state=answer[0], detail=answer[1])

    def finish(job) -> None:
        if job is not _probe:
            return
        if job.state == "cancelled":  # no answer: the next draw asks again
            _cuda.update(state="unknown", detail="")
        elif job.state == "failed":
            _cuda.update(state="no", detail=job.message)
        if on_done is not None:
            on_done()

    return jobs.Job("CUDA probe", work, on_done=done, on_finish=finish, on_cancel=stop)


def forget_cuda() -> None:
    """The cached answer is stale (pip changed torch): cancel a running probe; the next draw probes again."""
    global _probe
    if _probe is not None and not _probe.finished:
        _probe.cancel()
    _probe = None
    _cuda.update(state="unknown", detail="")


def nvidia_gpu(timeout: float = 10.0) -> tuple[bool, str]:
    """(found, why): a CUDA GPU is there when nvidia-smi exists and lists one. Runs a subprocess: not on the UI
    thread."""
    import shutil

    exe = shutil.which("nvidia-smi")
    if exe is None:
        return False, "nvidia-smi not found"
    try:
        r = subprocess.run([exe, "-L"], capture_output=True, text=True, timeout=timeout)
    except (OSError, subprocess.TimeoutExpired) as e:
        return False, f"nvidia-smi failed ({type(e).__name__})"
    gpus = [ln.strip() for ln in r.stdout.splitlines() if ln.strip().startswith("GPU ")]
    if r.returncode != 0 or not gpus:
        last = (r.stderr.strip() or r.stdout.strip()).splitlines()[-1:] or [f"exit code {r.returncode}"]
        return False, f"nvidia-smi lists no GPU ({last[0][:80]})"
    return True, gpus[0][:80]


def torch_build_choice(choice: str) -> tuple[bool, str]:
    """(cpu_only, why) for the preference "auto" | "cpu" | "cuda"; auto: CPU unless nvidia-smi finds a GPU."""
    if choice == "cpu":
        return True, "CPU build of torch (chosen in the preferences)"
    if choice == "cuda":
        return False, "CUDA build of torch (chosen in the preferences)"
    found, why = nvidia_gpu()
    if found:
        return False, f"CUDA GPU found ({why}): the CUDA build of torch"
    return True, f"no CUDA GPU ({why}): the CPU build of torch (about 200 MB instead of several GB)"


def shutdown() -> None:
    """Unregister: cancel a running probe (its subprocess) and leave no "probing" answer for the next register."""
    global _probe
    if _probe is not None and not _probe.finished:
        _probe.cancel()
        _probe.thread.join(timeout=10)
    if _cuda["state"] == "probing":
        _cuda.update(state="unknown", detail="")
    _probe = None
