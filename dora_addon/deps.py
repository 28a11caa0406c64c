"""Finding and installing the Python dependencies (torch & co.) into the extension's user folder.

Where: `bpy.utils.extension_path_user(<package>, path="site-packages")`, which
an extension update leaves alone (the extension's own folder is wiped on every
update). That folder is *appended* to sys.path at register, so Blender's bundled
modules (numpy above all) keep precedence over anything pip put there.

What: the small pure/abi3 packages (safetensors, pypng, tqdm) come
with the extension as manifest wheels, which Blender installs itself. torch,
and what only torch needs, plus the Python-version-specific wheels (Pillow,
OpenEXR, xatlas) are installed from the preferences, as KeenTools does for its
core: online from PyPI (the CPU build of torch from the PyTorch index unless
nvidia-smi finds a CUDA GPU), or offline from a folder of wheels (`pip
--no-index --find-links FOLDER`).

How: pip in a subprocess (`sys.executable -m pip install --target ...`) as the
exclusive dora_addon/jobs.Job "Install Dependencies" (`InstallJob`): the
one runner's worker reads pip's output into a log the preferences show and
reports pip's phases as core Progress (a rough fraction), on the job's bar.
Never on the UI thread; online only when Blender's "Allow Online Access" is on
(bpy.app.online_access; the caller checks). Cancel terminates pip's whole
process group (SIGKILL if it is still there 5 s later) and the job ends
"cancelled". A failure for lack of network says so (pip itself then blames "no
matching distribution").

Status: package versions come from importlib.metadata and find_spec, which read
metadata and never import the package (importing torch takes seconds); CUDA
availability is probed by a light jobs.Job beside whatever runs (`probe_cuda`:
a subprocess that imports torch, killed on cancel), its answer applied on the
main thread.
"""

from __future__ import annotations

import collections
import importlib
import importlib.metadata
import importlib.util
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from ..core.errors import Cancelled, DoraError
from ..core.results import Progress
from . import ROOT_PACKAGE, gpu, jobs
from .gpu import cuda_state, forget_cuda, nvidia_gpu, torch_build_choice  # noqa: F401 (the callers' names)

# (distribution name, import name, required for reconstruction)
PACKAGES: list[tuple[str, str, bool]] = [
    ("torch", "torch", True),
    ("numpy", "numpy", True),
    ("trimesh", "trimesh", False),
    ("OpenEXR", "OpenEXR", True),
    ("xatlas", "xatlas", False),
    ("safetensors", "safetensors", True),
    ("pypng", "png", True),
    ("tqdm", "tqdm", False),
    ("pillow", "PIL", True),
    ("numba", "numba", False),
]

# What "Install Dependencies" asks pip for (pyproject.toml's ranges). numpy is
# pinned to the version Blender bundles, so compiled modules match its ABI.
# safetensors, pypng and tqdm are not here: they come with the extension as
# manifest wheels (BUNDLED), which Blender installs. trimesh (optional) is in
# neither: nothing imports it.
REQUIREMENTS = [
    "torch>=2.4,<2.15",
    "pillow>=10.0",
    "OpenEXR>=3.2",
    "xatlas>=0.0.9",
    "numba>=0.60",  # optional: the compiled shading kernel (core/render/numba_kernel.py), else the torch block
]
BUNDLED = ["safetensors", "pypng", "tqdm"]
TORCH_CPU_INDEX = "https://download.pytorch.org/whl/cpu"
# Windows' PyPI torch is CPU-only: the CUDA build comes from the PyTorch index there.
TORCH_CUDA_INDEX_WINDOWS = "https://download.pytorch.org/whl/cu126"


# ----------------------------------------------------------------------------- the folder


def site_packages_dir(create: bool = False) -> Path | None:
    """The extension's private site-packages folder (None when Blender has no user folder)."""
    import bpy

    if ROOT_PACKAGE.startswith("bl_ext."):
        p = bpy.utils.extension_path_user(ROOT_PACKAGE, path="site-packages", create=create)
    else:  # imported from a checkout (development, tests): a folder of its own
        p = bpy.utils.user_resource("EXTENSIONS", path=os.path.join(".user", "_dev", ROOT_PACKAGE, "site-packages"))
        if p and create:
            os.makedirs(p, exist_ok=True)
    return Path(p) if p else None


_added_path: str | None = None


def add_site_packages() -> str | None:
    """Append the folder to sys.path (idempotent); returns the entry added, if any."""
    global _added_path
    p = site_packages_dir(create=True)
    if p is None:
        return None
    s = str(p)
    if s not in sys.path:
        sys.path.append(s)
        _added_path = s
        importlib.invalidate_caches()
    return s


def remove_site_packages() -> None:
    global _added_path
    if _added_path is not None:
        while _added_path in sys.path:
            sys.path.remove(_added_path)
        _added_path = None
        importlib.invalidate_caches()


# ----------------------------------------------------------------------------- status


@dataclass
class PackageStatus:
    dist: str
    module: str
    required: bool
    version: str | None  # None: not installed
    location: str = ""

    @property
    def found(self) -> bool:
        return self.version is not None


def package_status(dist: str, module: str, required: bool = True) -> PackageStatus:
    """Version and location of one package without importing it."""
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, ValueError):
        spec = None
    if spec is None:
        return PackageStatus(dist, module, required, None)
    mod = sys.modules.get(module)
    version = getattr(mod, "__version__", None) if mod is not None else None
    if version is None:
        try:
            version = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            version = "unknown version"
    loc = spec.origin or (list(spec.submodule_search_locations or [""])[0])
    return PackageStatus(dist, module, required, str(version), str(loc or ""))


_status_cache: dict = {"time": -1e9, "rows": None}
STATUS_TTL = 5.0  # seconds; panels redraw often, metadata lookups scan sys.path


def status(refresh: bool = False) -> list[PackageStatus]:
    """The status of every package in PACKAGES (cached for STATUS_TTL seconds)."""
    import time

    now = time.monotonic()
    if refresh or _status_cache["rows"] is None or now - _status_cache["time"] > STATUS_TTL:
        importlib.invalidate_caches()
        _status_cache.update(time=now, rows=[package_status(d, m, r) for d, m, r in PACKAGES])
    return _status_cache["rows"]


def missing_required(refresh: bool = False) -> list[str]:
    return [s.dist for s in status(refresh) if s.required and not s.found]


def torch_available() -> bool:
    try:
        return importlib.util.find_spec("torch") is not None
    except (ImportError, ValueError):
        return False


# ----------------------------------------------------------------------------- the GPU (dora_addon/gpu.py)


def probe_cuda(on_done: Callable[[], None] | None = None, force: bool = False) -> jobs.Job | None:
    """gpu.probe_cuda with this folder on the probe's sys.path (where pip put torch)."""
    return gpu.probe_cuda(on_done, force, [p for p in [_added_path] if p])


# ----------------------------------------------------------------------------- install


def pip_command(target: Path, requirements: list[str], torch_cpu_only: bool = False,
                find_links: Path | None = None) -> list[str]:
    """The pip invocation: this Python's pip, or the pip wheel bundled with ensurepip.

    find_links: offline, from that folder of wheels only (`--no-index --find-links`)."""
    try:
        has_pip = importlib.util.find_spec("pip") is not None
    except (ImportError, ValueError):
        has_pip = False
    if has_pip:
        pip = [sys.executable, "-m", "pip"]
    else:  # a wheel is importable as a zip: run pip straight from ensurepip's bundled wheel
        import ensurepip

        bundled = sorted((Path(ensurepip.__file__).parent / "_bundled").glob("pip-*.whl"))
        if not bundled:
            raise RuntimeError("this Python has neither pip nor ensurepip's bundled pip wheel")
        pip = [sys.executable, str(bundled[-1] / "pip")]
    cmd = pip + ["install", "--target", str(target), "--upgrade", "--no-input", "--disable-pip-version-check",
                 "--progress-bar", "off"]
    reqs = list(requirements)
    np_status = package_status("numpy", "numpy")
    pin = (np_status.found and np_status.version != "unknown version"
           and not any(r.startswith("numpy") for r in reqs))
    if find_links is not None:
        cmd += ["--no-index", "--find-links", str(find_links)]
        # --target ignores installed packages, so pip wants numpy from the folder when a package needs it;
        # pin Blender's version only when the folder has it (else pip says which wheel is missing).
        pin = pin and any(Path(find_links).glob(f"numpy-{np_status.version}-*.whl"))
    elif torch_cpu_only and sys.platform != "darwin":  # macOS' PyPI torch is the CPU/MPS build already
        cmd += ["--index-url", TORCH_CPU_INDEX, "--extra-index-url", "https://pypi.org/simple"]
    elif not torch_cpu_only and sys.platform == "win32":
        cmd += ["--extra-index-url", TORCH_CUDA_INDEX_WINDOWS]
    if pin:
        reqs.append(f"numpy=={np_status.version}")
    return cmd + reqs


def offline_download_command(folder: str = "WHEELS_FOLDER", cpu_only: bool = True) -> str:
    """The command that fills a folder of wheels for this Blender on a machine with internet access."""
    import platform

    plat = {"win32": "win_amd64", "darwin": "macosx_11_0_arm64"}.get(sys.platform,
                                                                     f"manylinux_2_28_{platform.machine()}")
    np_status = package_status("numpy", "numpy")
    reqs = REQUIREMENTS + ([f"numpy=={np_status.version}"] if np_status.found else [])
    index = f" --index-url {TORCH_CPU_INDEX} --extra-index-url https://pypi.org/simple" if (
        cpu_only and sys.platform != "darwin") else ""
    v = sys.version_info
    return (f"pip download --dest {folder} --only-binary=:all: --platform {plat} --python-version {v.major}.{v.minor}"
            f"{index} " + " ".join(f'"{r}"' for r in reqs))


# pip's log lines when it could not reach an index (urllib3 and requests wording).
NETWORK_ERRORS = ("NewConnectionError", "Failed to establish a new connection", "Temporary failure in name resolution",
                  "Name or service not known", "nodename nor servname", "getaddrinfo failed", "Network is unreachable",
                  "ConnectTimeoutError", "ProxyError", "Connection refused", "No route to host",
                  "Max retries exceeded", "SSLError", "Read timed out")


def index_url(cmd: list[str]) -> str:
    """The primary index pip uses: --index-url, else $PIP_INDEX_URL, else PyPI."""
    if "--index-url" in cmd:
        return cmd[cmd.index("--index-url") + 1]
    return os.environ.get("PIP_INDEX_URL") or "https://pypi.org/simple"


def unreachable(url: str, timeout: float = 5.0) -> str | None:
    """Why the index's host cannot be reached (None when a TCP connection works). Not on the UI thread."""
    import socket
    from urllib.parse import urlsplit

    u = urlsplit(url)
    if u.scheme not in ("http", "https") or not u.hostname:
        return None
    try:
        with socket.create_connection((u.hostname, u.port or (443 if u.scheme == "https" else 80)), timeout=timeout):
            return None
    except OSError as e:
        return f"{u.hostname}: {e.strerror or type(e).__name__}"


def failure_message(log: list[str], returncode: int | None, cmd: list[str]) -> str:
    """One line for a failed pip run: no network, a wheel missing from the offline folder, or pip's error."""
    offline = "--no-index" in cmd
    missing = next((ln.split("No matching distribution found for", 1)[1].strip() for ln in log
                    if "No matching distribution found for" in ln), None)
    if not offline:
        hit = next((ln for ln in log if any(k in ln for k in NETWORK_ERRORS)), None)
        why = next(k for k in NETWORK_ERRORS if k in hit) if hit is not None else None
        if why is None and missing:  # pip blames "no matching distribution" when it never reached the index
            why = unreachable(index_url(cmd))
        if why is not None:
            return (f"No network: pip could not reach the package index ({why}). Fix: connect to the internet "
                    "(and check a proxy), or use Install from Folder with a folder of wheels downloaded elsewhere.")
    if offline and missing:
        folder = cmd[cmd.index("--find-links") + 1] if "--find-links" in cmd else "the folder"
        return (f"The folder of wheels {folder} has no wheel for {missing}. Fix: add it there "
                "(see the pip download command in the preferences), then install again.")
    last = next((ln for ln in reversed(log) if ln.startswith("ERROR")), None)
    return last or f"pip exited with code {returncode}"


TERM_GRACE = 5.0  # seconds between SIGTERM and SIGKILL for a pip that does not stop
INSTALL_JOB = "Install Dependencies"


class InstallJob(jobs.Job):
    """pip in a subprocess as the exclusive jobs.Job "Install Dependencies" (so nothing else runs meanwhile).

    Its worker starts pip in a process group of its own and reads pip's output:
    every line goes to `log` (the preferences show its tail), pip's phases to a
    core Progress (stage "pip", step/total a rough percentage, message the
    phase) that the job's bar and the preferences show (`progress`,
    `message`). Cancel (on_cancel, main thread) sends pip's group SIGTERM at
    once; the worker sends SIGKILL when pip is still there TERM_GRACE seconds
    later, then ends "cancelled". A failed pip ends it "failed" with
    failure_message(). Headless, wait() on it.
    """

    def __init__(self, cmd: list[str] | Callable[[], tuple[list[str], str]]):
        super().__init__(INSTALL_JOB, self._work, on_done=self._done, on_finish=self._finish,
                         on_progress=self._progressed, on_cancel=self._terminate)
        # A callable makes the command on the worker thread (it may probe nvidia-smi) and says why.
        self._make_cmd = cmd if callable(cmd) else None
        self.cmd: list[str] = [] if callable(cmd) else cmd
        # Written by the worker (deque appends are atomic), read by the preferences' draw.
        self.log: collections.deque[str] = collections.deque(maxlen=400)
        self.returncode: int | None = None
        self._proc: subprocess.Popen | None = None
        self._term_at: float | None = None  # when SIGTERM went to pip's group
        self.file_bound = False  # pip goes on when another .blend file is opened

    # ------------------------------------------------------------------ what the preferences read (main thread)
    @property
    def progress(self) -> float:
        """pip's rough progress in [0, 1], from the last Progress drained."""
        return self.last_progress.fraction if self.last_progress is not None else 0.0

    @property
    def pid(self) -> int | None:
        """pip's process id (also its process group's on POSIX) once it started."""
        return self._proc.pid if self._proc is not None else None

    def _progressed(self, job, p: Progress) -> None:
        self.message = p.message

    def _done(self, job, returncode) -> None:
        self.message = "dependencies installed"

    def _finish(self, job) -> None:
        importlib.invalidate_caches()
        _status_cache["rows"] = None  # show what pip installed
        if self.state == "done":
            forget_cuda()  # the cached "no torch" answer is stale now

    # ------------------------------------------------------------------ worker
    def _work(self, progress, cancel) -> int:
        def report(fraction: float, message: str) -> None:
            if not cancel.is_set():  # cancelled: pip is being stopped, the job ends "cancelled" below
                progress(Progress(stage="pip", step=round(100 * fraction), total=100, message=message))

        report(0.0, "starting pip")
        try:
            if self._make_cmd is not None:
                report(0.0, "checking for a CUDA GPU")
                self.cmd, why = self._make_cmd()
                self.log.append(why)
            self.log.append("$ " + " ".join(self.cmd))
            if cancel.is_set():
                raise Cancelled("cancelled")
            env = dict(os.environ, PYTHONNOUSERSITE="1", PIP_NO_INPUT="1", PYTHONIOENCODING="utf-8")
            # Its own process group, so Cancel stops pip's children (build backends) too.
            self._proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env,
                                          start_new_session=(os.name == "posix"))
        except Cancelled:
            raise Cancelled("cancelled") from None
        except Exception as e:  # no pip to run (no pip wheel, a command that does not exist): in the log too
            self.log.append(f"{type(e).__name__}: {e}")
            self.returncode = -1
            raise DoraError(failure_message(list(self.log), self.returncode, self.cmd)) from None
        proc = self._proc
        try:
            if cancel.is_set():  # cancelled while pip was starting: on_cancel found no process
                self._terminate()
            n_collected, fraction = 0, 0.0
            for line in _output_lines(proc, lambda: self._escalate(cancel)):
                self.log.append(line)
                if line.startswith("Collecting") or line.startswith("Processing"):
                    n_collected += 1
                    fraction = min(0.6, 0.05 + 0.03 * n_collected)
                    report(fraction, line[:80])
                elif line.startswith("Downloading"):
                    report(fraction, line[:80])
                elif line.startswith("Installing collected packages"):
                    fraction = 0.8
                    report(fraction, "installing")
                elif line.startswith("Successfully installed"):
                    fraction = 1.0
                    report(fraction, "installed")
        except Cancelled:  # the progress callback saw the cancel: stop reading, pip is being stopped
            pass
        finally:
            self.returncode = self._reap(proc, cancel)
        if cancel.is_set():
            raise Cancelled("cancelled")
        if self.returncode != 0:
            raise DoraError(failure_message(list(self.log), self.returncode, self.cmd))
        return self.returncode

    def _terminate(self, job=None) -> None:
        """on_cancel (main thread): SIGTERM to pip's process group now (Windows: terminate pip)."""
        proc = self._proc
        if proc is None or proc.poll() is not None:
            return
        self._term_at = time.monotonic()
        _signal_group(proc, hard=False)

    def _escalate(self, cancel: threading.Event) -> bool:
        """(worker, while pip is quiet) SIGKILL a pip that outlived SIGTERM by TERM_GRACE s; True: stop reading."""
        proc = self._proc
        if self._term_at is not None and proc.poll() is None and time.monotonic() - self._term_at > TERM_GRACE:
            _signal_group(proc, hard=True)
        # Cancelled and pip gone: a child that escaped may hold the pipe open; stop waiting for its end.
        return cancel.is_set() and proc.poll() is not None

    def _reap(self, proc: subprocess.Popen, cancel: threading.Event) -> int:
        """(worker) Wait for pip; cancelled, also SIGKILL its group (after the grace) and whatever outlived it."""
        if proc.poll() is None and not cancel.is_set():  # an error in the loop above: stop pip like a cancel
            self._terminate()
        if proc.poll() is None:
            grace = TERM_GRACE - (time.monotonic() - (self._term_at or time.monotonic()))
            try:
                proc.wait(timeout=max(grace, 0.0))
            except subprocess.TimeoutExpired:
                _signal_group(proc, hard=True)
        returncode = proc.wait()
        if cancel.is_set():
            _signal_group(proc, hard=True, even_if_exited=True)  # pip's children, if any outlived it
        if proc.stdout is not None:
            proc.stdout.close()
        return returncode


def _signal_group(proc: subprocess.Popen, hard: bool, even_if_exited: bool = False) -> None:
    """SIGTERM (hard: SIGKILL) to pip's process group on POSIX; on Windows terminate pip itself (final there).

    even_if_exited: signal the group although pip has exited (children that outlived it)."""
    if proc.poll() is not None and not even_if_exited:
        return
    try:
        if os.name == "posix":
            os.killpg(proc.pid, signal.SIGKILL if hard else signal.SIGTERM)
        elif proc.poll() is None:
            proc.terminate()
    except OSError:  # ProcessLookupError: the group is gone already; PermissionError
        pass


def _output_lines(proc: subprocess.Popen, idle: Callable[[], bool], poll: float = 0.2):
    """pip's output, line by line, until the pipe ends; `idle()` runs every `poll` s it stays quiet (True: stop).

    POSIX: select() on the pipe, so a cancelled pip that stops writing is still
    watched (its SIGKILL is due). Windows (no select on pipes): a blocking read;
    terminate there is final already.
    """
    if os.name != "posix":
        for raw in proc.stdout:
            line = raw.decode("utf-8", errors="replace").rstrip()
            if line:
                yield line
        return
    import select

    fd, buf = proc.stdout.fileno(), b""
    while True:
        ready, _, _ = select.select([fd], [], [], poll)
        if not ready:
            if idle():
                break
            continue
        chunk = os.read(fd, 65536)
        if not chunk:
            break
        buf += chunk
        *lines, buf = buf.split(b"\n")
        for raw in lines:
            line = raw.decode("utf-8", errors="replace").rstrip()
            if line:
                yield line
    line = buf.decode("utf-8", errors="replace").rstrip()
    if line:
        yield line


_install: InstallJob | None = None


def current_install() -> InstallJob | None:
    """The last install started (running or ended): what the preferences show."""
    return _install


def start_install(requirements: list[str] | None = None, torch_cpu_only: bool | None = None,
                  cmd: list[str] | None = None, find_links: Path | None = None,
                  torch_build: str = "auto", interactive: bool | None = None) -> InstallJob:
    """Start an install as the exclusive job (jobs.start raises DoraError while another job runs). Online
    (find_links None) the caller checks bpy.app.online_access first. Headless, wait() on the job returned.

    torch_cpu_only None: decided by torch_build ("auto": CPU unless nvidia-smi finds a GPU, on the worker thread).
    """
    global _install
    if jobs.is_running():
        raise DoraError(f"'{jobs.current().name}' is still running: cancel it or wait for it to finish.")
    if cmd is None:
        target = site_packages_dir(create=True)
        if target is None:
            raise RuntimeError("Blender has no user extensions folder to install into")
        reqs = REQUIREMENTS if requirements is None else requirements
        if find_links is not None:
            folder = Path(find_links)
            if not folder.is_dir():
                raise RuntimeError(f"{folder}: not a folder. Fix: choose the folder that holds the .whl files.")
            if not any(folder.glob("*.whl")):
                raise RuntimeError(f"{folder}: holds no .whl files. Fix: fill it with the pip download command "
                                   "shown in the preferences, on a machine with internet access.")
            cmd = pip_command(target, reqs, find_links=folder)
        elif torch_cpu_only is not None:
            cmd = pip_command(target, reqs, torch_cpu_only)
        else:
            def make():
                cpu, why = torch_build_choice(torch_build)
                return pip_command(target, reqs, cpu), why

            cmd = make
    _install = jobs.start(InstallJob(cmd), interactive=interactive)
    return _install


def shutdown() -> None:
    """Unregister: stop a running install (pip's group) and the CUDA probe (its subprocess), forget both.

    jobs.shutdown() has cancelled them already when the add-on unregisters;
    this also leaves no "probing" answer behind for the next register.
    """
    global _install
    if _install is not None and not _install.finished:
        _install.cancel()
        _install.thread.join(timeout=TERM_GRACE + 5)
    _install = None
    gpu.shutdown()
