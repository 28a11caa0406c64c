"""Helpers for the Blender tests: real bpy 4.5 in a child process per test, the built zip, tiny captures.

Why a child process: bpy keeps global state (registered classes, timers, the
user folders) for the life of the process, and a process that exits with a
class or timer still registered hangs (BLENDER_FACTS.md). Each test runs one
function of its own test module in a fresh `python blender_support.py ...`
child with the user folders, cache and TMPDIR inside the test's tmp folder.
The child prints the function's JSON result after MARKER and leaves with
os._exit (or, with clean_exit=True, with a normal exit: a hang then means a
leftover registration and fails the test by timeout).

A test module's child functions import bpy inside themselves; the modules
never import bpy at the top, so pytest itself never loads bpy.
"""

from __future__ import annotations

import importlib.abc
import importlib.util
import json
import os
import subprocess
import sys
import traceback
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MARKER = "@@DORA_CHILD_RESULT@@"
BLOCK_ENV = "DORA_TEST_BLOCK_MODULES"


def ict_dir() -> Path:
    """The template the tests use: $DORA_ICT_DIR when set, else the core's own lookup (the shipped copy)."""
    from dora_face.core.mesh import ict_dir as core_ict_dir

    return core_ict_dir()


def child_env(tmp: Path, block: list[str] | None = None) -> dict:
    env = dict(os.environ)
    for sub in ("user", "cache", "tmp"):
        (tmp / sub).mkdir(parents=True, exist_ok=True)
    env.update(BLENDER_USER_RESOURCES=str(tmp / "user"), XDG_CACHE_HOME=str(tmp / "cache"), TMPDIR=str(tmp / "tmp"),
               PYTHONDONTWRITEBYTECODE="1", OMP_NUM_THREADS="1")
    if block:
        env[BLOCK_ENV] = ",".join(block)
    else:
        env.pop(BLOCK_ENV, None)
    return env


def run_child(module_file: str, func: str, tmp: Path, timeout: float = 240, clean_exit: bool = False,
              block: list[str] | None = None, **kwargs) -> dict:
    """Run `func(**kwargs)` of the test module `module_file` in a fresh bpy child; returns its JSON result."""
    tmp = Path(tmp)
    cmd = [sys.executable, str(Path(__file__).resolve()), str(Path(module_file).resolve()), func,
           json.dumps(kwargs), "clean" if clean_exit else "hard"]
    try:
        proc = subprocess.run(cmd, env=child_env(tmp, block), cwd=str(tmp), capture_output=True, text=True,
                              timeout=timeout)
    except subprocess.TimeoutExpired as e:
        out = (e.stdout or b"").decode(errors="replace") if isinstance(e.stdout, bytes) else (e.stdout or "")
        raise AssertionError(f"{func}: the bpy child did not exit within {timeout} s (a registration left behind "
                             f"keeps bpy from exiting). Output tail:\n{out[-3000:]}") from None
    result = None
    for line in proc.stdout.splitlines():
        if line.startswith(MARKER):
            result = json.loads(line[len(MARKER):])
    if proc.returncode != 0 or result is None:
        raise AssertionError(f"{func}: bpy child failed (exit {proc.returncode}).\nstdout:\n{proc.stdout[-4000:]}\n"
                             f"stderr:\n{proc.stderr[-4000:]}")
    return result


# ----------------------------------------------------------------------------- the child side


class _Blocker(importlib.abc.MetaPathFinder):
    """Makes the named top-level modules unimportable, as on a Blender without them installed."""

    def __init__(self, names):
        self.names = set(names)

    def find_spec(self, fullname, path=None, target=None):
        if fullname.split(".")[0] in self.names:
            raise ModuleNotFoundError(f"No module named '{fullname}' (blocked by the test)", name=fullname)
        return None


def _child_main(argv: list[str]) -> None:
    module_file, func, kwargs_json, exit_mode = argv
    block = [b for b in os.environ.get(BLOCK_ENV, "").split(",") if b]
    if block:
        for name in list(sys.modules):
            if name.split(".")[0] in block:
                del sys.modules[name]
        sys.meta_path.insert(0, _Blocker(block))
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    try:
        spec = importlib.util.spec_from_file_location("_dora_child_" + Path(module_file).stem, module_file)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        result = getattr(mod, func)(**json.loads(kwargs_json))
        print(MARKER + json.dumps(result, default=str), flush=True)
    except BaseException:
        traceback.print_exc()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(1)
    sys.stdout.flush()
    sys.stderr.flush()
    if exit_mode == "clean":
        sys.exit(0)
    os._exit(0)


# ----------------------------------------------------------------------------- shared fixtures' work


def op_error(op, *args, **kwargs) -> str | None:
    """Call a bpy operator; its error report (bpy raises RuntimeError with it), or None when it ran."""
    try:
        op(*args, **kwargs)
        return None
    except RuntimeError as e:
        return str(e)


def build_zip(out_dir: Path, tool: str = "auto") -> Path:
    spec = importlib.util.spec_from_file_location("_dora_build_extension", REPO / "scripts" / "build_extension.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.build(Path(out_dir), tool)


def make_tiny_prior(path: Path) -> Path:
    """A tiny, untrained prior for 64^2 maps (seconds of DPS on the CPU); written with the core's own saver."""
    from dora_face.core.prior.checkpoint import save_prior
    from dora_face.core.prior.config import PriorConfig
    from dora_face.core.prior.edm import Prior

    cfg = PriorConfig(map_resolution=64, patch_size=32, widths=(16, 16), depths=(1, 1), attn=(False, False),
                      feats=16, group_size=8, head_size=16)
    path = Path(path)
    if not path.is_file():
        save_prior(Prior(cfg), path)
    return path


def leftovers(root: str) -> list[str]:
    """(child side, bpy imported) Everything of ours still registered in Blender: empty means clean."""
    import bpy

    found = []
    for name in dir(bpy.types):
        if name.startswith("DORA_"):
            found.append(f"class {name}")
    for base in (bpy.types.PropertyGroup, bpy.types.AddonPreferences):
        for cls in base.__subclasses__():
            if cls.__module__.startswith(root) and getattr(cls, "is_registered", False):
                found.append(f"class {cls.__name__}")
    for owner in (bpy.types.Scene, bpy.types.WindowManager, bpy.types.Object):
        for prop in ("dora", "dora_job"):
            if prop in owner.bl_rna.properties.keys() or hasattr(owner, prop):
                found.append(f"property {owner.__name__}.{prop}")
    for attr in dir(bpy.app.handlers):
        lst = getattr(bpy.app.handlers, attr)
        if isinstance(lst, list):
            for fn in lst:
                if getattr(fn, "__module__", "").startswith(root):
                    found.append(f"handler {attr}:{fn.__name__}")
    for mod_name, mod in list(sys.modules.items()):
        if mod_name.startswith(root) and mod is not None:
            for fn_name in ("_tick", "install_tick", "cuda_redraw_tick"):
                fn = getattr(mod, fn_name, None)
                if callable(fn) and bpy.app.timers.is_registered(fn):
                    found.append(f"timer {mod_name}.{fn_name}")
    for p in sys.path:
        if "site-packages" in p and root.split(".")[-1] in p and ".user" in p:
            found.append(f"sys.path {p}")
    for op in ("import_capture", "reconstruct_appearance", "cancel_job", "preview_hdri", "install_dependencies",
               "build_material", "show_confidence", "report", "install_from_folder", "cancel_install",
               "copy_download_command", "prepare_ict", "demo_capture", "export_engines"):
        try:
            getattr(bpy.ops.dora, op).get_rna_type()
            found.append(f"operator dora.{op}")
        except (KeyError, RuntimeError, AttributeError):
            pass
    return found


if __name__ == "__main__":
    _child_main(sys.argv[1:])
