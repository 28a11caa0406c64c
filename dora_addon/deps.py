"""Finding and installing the Python dependencies (torch & co.) into the extension's user folder.

Where: `bpy.utils.extension_path_user(<package>, path="site-packages")`, which
an extension update leaves alone (the extension's own folder is wiped on every
update). That folder is *appended* to sys.path at register, so Blender's bundled
modules (numpy above all) keep precedence over anything pip put there.

How: pip in a subprocess (`sys.executable -m pip install --target ...`) on a
worker thread; its output lines go to a log the preferences show, and a rough
progress fraction follows pip's phases. Never on the UI thread, and only when
Blender's "Allow Online Access" is on (bpy.app.online_access); the caller checks.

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
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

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
]

# What "Install Dependencies" asks pip for (pyproject.toml's ranges). numpy is
# pinned to the version Blender bundles, so compiled modules match its ABI.
REQUIREMENTS = [
    "torch>=2.4,<2.15",
    "trimesh>=4.0",
    "xatlas>=0.0.9",
    "OpenEXR>=3.2",
    "pillow>=10.0",
    "pypng>=0.20220715",
    "tqdm>=4.66",
    "safetensors>=0.4",
]
TORCH_CPU_INDEX = "https://download.pytorch.org/whl/cpu"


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


def pip_command(target: Path, requirements: list[str], torch_cpu_only: bool = False) -> list[str]:
    """The pip invocation: this Python's pip, or the pip wheel bundled with ensurepip."""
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
    if torch_cpu_only:
        cmd += ["--index-url", TORCH_CPU_INDEX, "--extra-index-url", "https://pypi.org/simple"]
    reqs = list(requirements)
    np_status = package_status("numpy", "numpy")
    if np_status.found and np_status.version != "unknown version" and not any(r.startswith("numpy") for r in reqs):
        reqs.append(f"numpy=={np_status.version}")
    return cmd + reqs


class InstallJob:
    """pip in a subprocess, watched by a thread; the UI polls `progress`, `log` and `state`."""

    def __init__(self, cmd: list[str]):
        self.cmd = cmd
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
        self._cancel.set()
        if self._proc is not None and self._proc.poll() is None:
            self._proc.terminate()

    @property
    def finished(self) -> bool:
        return self.state in ("done", "failed", "cancelled")

    def _run(self) -> None:
        self.log.append("$ " + " ".join(self.cmd))
        n_collected = 0
        try:
            env = dict(os.environ, PYTHONNOUSERSITE="1", PIP_NO_INPUT="1")
            self._proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                          bufsize=1, env=env)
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
            last = next((ln for ln in reversed(self.log) if ln.startswith("ERROR")), None)
            self.message = last or f"pip exited with code {self.returncode}"


_install: InstallJob | None = None


def current_install() -> InstallJob | None:
    return _install


def start_install(requirements: list[str] | None = None, torch_cpu_only: bool = False,
                  cmd: list[str] | None = None) -> InstallJob:
    """Start an install (one at a time). The caller checks bpy.app.online_access first."""
    global _install
    if _install is not None and not _install.finished:
        raise RuntimeError("an installation is already running")
    if cmd is None:
        target = site_packages_dir(create=True)
        if target is None:
            raise RuntimeError("Blender has no user extensions folder to install into")
        cmd = pip_command(target, REQUIREMENTS if requirements is None else requirements, torch_cpu_only)
    _install = InstallJob(cmd).start()
    return _install


def shutdown() -> None:
    """Stop a running install (unregister): terminate pip and forget the job."""
    global _install
    if _install is not None and not _install.finished:
        _install.cancel()
        _install.thread.join(timeout=5)
    _install = None
