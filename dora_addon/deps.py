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

How: pip in a subprocess (`sys.executable -m pip install --target ...`) on a
worker thread; its output lines go to a log the preferences show, and a rough
progress fraction follows pip's phases. Never on the UI thread; online only when
Blender's "Allow Online Access" is on (bpy.app.online_access; the caller
checks). Cancel terminates pip's whole process group. A failure for lack of
network says so (pip itself then blames "no matching distribution").

Status: package versions come from importlib.metadata and find_spec, which read
metadata and never import the package (importing torch takes seconds); CUDA
availability is probed in a subprocess on a thread (`probe_cuda`).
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
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from . import ROOT_PACKAGE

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


# ----------------------------------------------------------------------------- CUDA probe

_cuda: dict = {"state": "unknown", "detail": ""}  # unknown | probing | yes | no
_cuda_lock = threading.Lock()


def cuda_state() -> tuple[str, str]:
    """("unknown" | "probing" | "yes" | "no", detail): the cached answer of probe_cuda.

    Never touches torch: this is called from the preferences' draw and the
    operator's execute, on the UI thread, where even torch.cuda.is_available()
    on a loaded torch can take seconds (CUDA driver initialisation).
    """
    return _cuda["state"], _cuda["detail"]


def probe_cuda(on_done=None, force: bool = False) -> None:
    """Start the one background probe (a thread; a subprocess when torch is not loaded here) unless known."""
    with _cuda_lock:
        if _cuda["state"] == "probing" or (_cuda["state"] in ("yes", "no") and not force):
            return
        _cuda["state"] = "probing"

    def run():
        torch = sys.modules.get("torch")
        if torch is not None:  # loaded already (a job ran): ask it, on this thread
            try:
                ok = bool(torch.cuda.is_available())
                _cuda.update(state="yes" if ok else "no",
                             detail=torch.cuda.get_device_name(0) if ok else "torch sees no CUDA device")
            except Exception as e:  # a broken CUDA install
                _cuda.update(state="no", detail=f"{type(e).__name__}: {e}")
            if on_done is not None:
                on_done()
            return
        code = ("import sys; sys.path.extend(sys.argv[1:]); import torch; "
                "ok = torch.cuda.is_available(); print('yes' if ok else 'no'); "
                "print(torch.cuda.get_device_name(0) if ok else 'torch ' + torch.__version__ + ' sees no CUDA device')")
        extra = [p for p in [_added_path] if p]
        try:
            r = subprocess.run([sys.executable, "-c", code, *extra], capture_output=True, text=True, timeout=120)
            lines = r.stdout.strip().splitlines()
            if r.returncode == 0 and lines and lines[0] in ("yes", "no"):
                _cuda.update(state=lines[0], detail=lines[1] if len(lines) > 1 else "")
            else:
                _cuda.update(state="no", detail=(r.stderr.strip().splitlines() or ["torch is not importable"])[-1])
        except Exception as e:
            _cuda.update(state="no", detail=f"{type(e).__name__}: {e}")
        if on_done is not None:
            on_done()

    threading.Thread(target=run, name="dora-cuda-probe", daemon=True).start()


# ----------------------------------------------------------------------------- install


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


class InstallJob:
    """pip in a subprocess, watched by a thread; the UI polls `progress`, `log` and `state`."""

    def __init__(self, cmd: list[str] | Callable[[], tuple[list[str], str]]):
        # A callable makes the command on the worker thread (it may probe nvidia-smi) and says why.
        self._make_cmd = cmd if callable(cmd) else None
        self.cmd: list[str] = [] if callable(cmd) else cmd
        self.log: collections.deque[str] = collections.deque(maxlen=400)
        self.state = "pending"  # running | done | failed | cancelled
        self.progress = 0.0
        self.message = ""
        self.returncode: int | None = None
        self._proc: subprocess.Popen | None = None
        self._cancel = threading.Event()
        self.thread = threading.Thread(target=self._run, name="dora-pip", daemon=True)

    def start(self) -> "InstallJob":
        self.state = "running"
        self.message = "starting pip"
        self.thread.start()
        return self

    def cancel(self) -> None:
        """Stop pip (and anything it started: build backends) now; the job ends as "cancelled"."""
        self._cancel.set()
        proc = self._proc
        if proc is not None and proc.poll() is None:
            try:
                if os.name == "posix":
                    os.killpg(proc.pid, signal.SIGTERM)
                else:
                    proc.terminate()
            except (ProcessLookupError, PermissionError):
                pass
            # A pip that ignores SIGTERM is killed 5 s later.
            killer = threading.Timer(5.0, self._kill, args=(proc,))
            killer.daemon = True
            killer.start()

    @staticmethod
    def _kill(proc: subprocess.Popen) -> None:
        if proc.poll() is None:
            try:
                if os.name == "posix":
                    os.killpg(proc.pid, signal.SIGKILL)
                else:
                    proc.kill()
            except (ProcessLookupError, PermissionError):
                pass

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    @property
    def finished(self) -> bool:
        return self.state in ("done", "failed", "cancelled")

    def _run(self) -> None:
        n_collected = 0
        try:
            if self._make_cmd is not None:
                self.message = "checking for a CUDA GPU"
                self.cmd, why = self._make_cmd()
                self.log.append(why)
            self.log.append("$ " + " ".join(self.cmd))
            if self._cancel.is_set():
                raise InterruptedError("cancelled before pip started")
            env = dict(os.environ, PYTHONNOUSERSITE="1", PIP_NO_INPUT="1")
            # Its own process group, so Cancel stops pip's children too.
            self._proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                          bufsize=1, env=env, start_new_session=(os.name == "posix"))
            if self._cancel.is_set():  # cancelled while pip was starting
                self.cancel()
            for line in self._proc.stdout:
                line = line.rstrip()
                if not line:
                    continue
                self.log.append(line)
                if line.startswith("Collecting") or line.startswith("Processing"):
                    n_collected += 1
                    self.progress = min(0.6, 0.05 + 0.03 * n_collected)
                    self.message = line[:80]
                elif line.startswith("Downloading"):
                    self.message = line[:80]
                elif line.startswith("Installing collected packages"):
                    self.progress = 0.8
                    self.message = "installing"
                elif line.startswith("Successfully installed"):
                    self.progress = 1.0
            self.returncode = self._proc.wait()
            if self._cancel.is_set() and os.name == "posix":
                try:  # pip's children, if any outlived it
                    os.killpg(self._proc.pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass
        except Exception as e:
            self.log.append(f"{type(e).__name__}: {e}")
            self.returncode = -1
        importlib.invalidate_caches()
        _status_cache["rows"] = None  # show what pip installed
        if self._cancel.is_set():
            self.state, self.message = "cancelled", "cancelled"
        elif self.returncode == 0:
            self.state, self.progress, self.message = "done", 1.0, "dependencies installed"
        else:
            self.state = "failed"
            self.message = failure_message(list(self.log), self.returncode, self.cmd)


_install: InstallJob | None = None


def current_install() -> InstallJob | None:
    return _install


def start_install(requirements: list[str] | None = None, torch_cpu_only: bool | None = None,
                  cmd: list[str] | None = None, find_links: Path | None = None,
                  torch_build: str = "auto") -> InstallJob:
    """Start an install (one at a time). Online (find_links None) the caller checks bpy.app.online_access first.

    torch_cpu_only None: decided by torch_build ("auto": CPU unless nvidia-smi finds a GPU, on the worker thread).
    """
    global _install
    if _install is not None and not _install.finished:
        raise RuntimeError("an installation is already running")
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
    _install = InstallJob(cmd).start()
    return _install


def shutdown() -> None:
    """Stop a running install (unregister): terminate pip and forget the job."""
    global _install
    if _install is not None and not _install.finished:
        _install.cancel()
        _install.thread.join(timeout=5)
    _install = None
