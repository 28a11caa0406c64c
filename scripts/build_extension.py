"""Build the installable extension zip: `python scripts/build_extension.py [--out dist/]`.

Which builder runs (--tool auto tries them in this order):
1. `blender`: a Blender binary ($BLENDER or `blender` on PATH) runs
   `blender --command extension build`;
2. `bpy`: the extension tool that ships inside the bpy module,
   `<site-packages>/bpy/<ver>/scripts/addons_core/bl_pkg/cli/blender_ext.py build`,
   run under this Python (it needs no Blender);
3. `python`: this script's own builder, which applies the manifest's
   `[build] paths_exclude_pattern` the same way (gitignore rules for the
   pattern forms we use), walks the tree in the same order and writes the
   same ZIP_DEFLATED level-9 entries, so it makes the same zip.

What goes in: the manifest's `paths_exclude_pattern` leaves out tests/,
scripts/, training/ and benchmarks/ (`dora bench`, the fidelity benchmark and its skin model are
development tools; `dora bench` says in one line that they need a source checkout). The README
and docs/ travel with their pictures, so every relative link in them resolves inside the zip
(tests/test_blender_extension.py).

Before building, the manifest's `wheels` (small pure or abi3 wheels that
Blender installs with the extension) are fetched into wheels/ with `pip
download` from PyPI, unless they are there already (wheels/ is not committed).
`--no-fetch` builds with what is there; a missing wheel is then an error.

Prints the path of the zip; exit code 0 on success.
"""

from __future__ import annotations

import argparse
import fnmatch
import glob
import importlib.util
import os
import shutil
import subprocess
import sys
import tempfile
import tomllib
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MANIFEST = "blender_manifest.toml"
# Files the Blender tool stores without compression (same list as blender_ext.filepath_skip_compress).
_STORED_SUFFIXES = (".whl", ".bz2", ".gz", ".lz4", ".lzma", ".rar", ".xz", ".zip", ".zst",
                    ".tbz2", ".tgz", ".txz", ".tzst")


def read_manifest(source: Path = ROOT) -> dict:
    with open(source / MANIFEST, "rb") as f:
        return tomllib.load(f)


def zip_name(manifest: dict) -> str:
    return f"{manifest['id']}-{manifest['version']}.zip"


# ----------------------------------------------------------------------------- the bundled wheels


def wheel_tags(filename: str) -> tuple[str, str, str, str, list[str]]:
    """(name, version, python tag, abi tag, platform tags) of a wheel file name (PEP 427)."""
    parts = filename[:-len(".whl")].split("-")
    if not filename.endswith(".whl") or len(parts) not in (5, 6):
        raise SystemExit(f"build_extension.py: {MANIFEST}: wheels: '{filename}' is not a wheel file name "
                         "(name-version-python-abi-platform.whl)")
    name, version, py, abi, plat = parts[0], parts[1], parts[-3], parts[-2], parts[-1]
    return name, version, py, abi, plat.split(".")


def pip_download_command(filename: str, dest: Path) -> list[str]:
    """pip download for exactly this wheel: its version, and for a binary wheel its platform and ABI."""
    name, version, py, abi, plats = wheel_tags(filename)
    cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:", "--disable-pip-version-check",
           "--no-input", "--progress-bar", "off", "--dest", str(dest)]
    if plats != ["any"]:
        for plat in plats:
            cmd += ["--platform", plat]
        cmd += ["--implementation", py[:2], "--abi", abi]
        digits = py[2:]
        cmd += ["--python-version", f"{digits[0]}.{digits[1:]}" if len(digits) > 1 else digits]
    return cmd + [f"{name}=={version}"]


def fetch_wheels(source: Path = ROOT, log=print) -> list[Path]:
    """Download the manifest's wheels that wheels/ lacks; returns all of them. Raises SystemExit on failure."""
    manifest = read_manifest(source)
    paths = []
    for rel in manifest.get("wheels", []):
        path = (source / rel).resolve()
        paths.append(path)
        if path.is_file():
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=path.parent, prefix=".download.") as tmp:
            cmd = pip_download_command(path.name, Path(tmp))
            log(f"fetching {path.name}")
            r = subprocess.run(cmd, capture_output=True, text=True)
            got = Path(tmp) / path.name
            if r.returncode != 0 or not got.is_file():
                found = [p.name for p in Path(tmp).glob("*.whl")]
                tail = (r.stderr or r.stdout).strip().splitlines()[-1:] or [""]
                raise SystemExit(f"build_extension.py: cannot fetch {path.name} from PyPI"
                                 + (f" (pip gave {found[0]}: update {MANIFEST}'s wheels)" if found else "")
                                 + f": {tail[0]}. Fix: check the network, or put the wheel into "
                                   f"{path.parent} by hand.")
            os.replace(got, path)
    # wheels/ is ours: a wheel the manifest no longer lists would still be packed by the walk, so it goes.
    for folder in {p.parent for p in paths}:
        for stale in folder.glob("*.whl"):
            if stale.resolve() not in paths:
                log(f"removing {stale.name} (not in {MANIFEST}'s wheels)")
                stale.unlink()
    return paths


# ----------------------------------------------------------------------------- finding the tools


def find_blender_binary() -> str | None:
    exe = os.environ.get("BLENDER") or shutil.which("blender")
    return exe if exe and os.access(exe, os.X_OK) else None


def find_bpy_extension_tool() -> Path | None:
    """blender_ext.py inside an installed bpy module, found without importing bpy."""
    try:
        spec = importlib.util.find_spec("bpy")
    except (ImportError, ValueError):
        spec = None
    if spec is None or not spec.submodule_search_locations:
        return None
    for loc in spec.submodule_search_locations:
        hits = sorted(glob.glob(os.path.join(loc, "*", "scripts", "addons_core", "bl_pkg", "cli", "blender_ext.py")))
        if hits:
            return Path(hits[-1])
    return None


# ----------------------------------------------------------------------------- the builders


def build_with_blender(exe: str, source: Path, out_file: Path) -> None:
    subprocess.run([exe, "--factory-startup", "--command", "extension", "build", "--source-dir", str(source),
                    "--output-filepath", str(out_file)], check=True)


def build_with_tool(tool: Path, source: Path, out_file: Path) -> None:
    subprocess.run([sys.executable, str(tool), "build", "--source-dir", str(source),
                    "--output-filepath", str(out_file)], check=True)


def _matches(pattern: str, rel: str, is_dir: bool) -> bool:
    """gitignore matching for the pattern forms the manifest uses: `name`, `/name`, `name/`, `/a/b`, globs."""
    anchored = pattern.startswith("/")
    dir_only = pattern.endswith("/")
    core = pattern.strip("/")
    if dir_only and not is_dir:
        return False
    if anchored or "/" in core:
        return fnmatch.fnmatchcase(rel, core)
    return fnmatch.fnmatchcase(rel.rsplit("/", 1)[-1], core)


def list_files(source: Path, patterns: list[str], wheels: list[str] = ()) -> list[tuple[str, str]]:
    """(absolute path, archive name) of every file to pack, in the Blender tool's order: the manifest, the
    manifest's wheels (in its order), then the walk (skipping those)."""
    if any(p.startswith("!") or "**" in p for p in patterns):
        raise SystemExit("build_extension.py: negated and ** patterns need Blender's tool (--tool bpy)")
    out: list[tuple[str, str]] = [(str(source / MANIFEST), MANIFEST)]
    extra = {MANIFEST}
    for w in wheels:
        rel = os.path.normpath(w).replace(os.sep, "/")
        out.append((str(source / rel), rel))
        extra.add(rel.lower())

    def walk(path: str) -> None:
        for entry in os.scandir(path):
            if entry.is_symlink():
                continue
            rel = os.path.relpath(entry.path, source).replace(os.sep, "/")
            is_dir = entry.is_dir()
            if any(_matches(p, rel, is_dir) for p in patterns):
                continue
            if is_dir:
                walk(entry.path)
            elif entry.is_file() and rel.lower() not in extra:
                out.append((entry.path, rel))

    walk(str(source))
    return out


def build_with_python(source: Path, out_file: Path) -> None:
    manifest = read_manifest(source)
    patterns = manifest.get("build", {}).get("paths_exclude_pattern")
    if patterns is None:  # the Blender tool's default
        patterns = ["__pycache__/", ".*", "/*.zip"]
    files = list_files(source, patterns, manifest.get("wheels", []))
    if not any(rel.startswith("__init__.") for _, rel in files):
        raise SystemExit("build_extension.py: not a Python package (no __init__.py at the root)")
    out_file.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + out_file.name, dir=out_file.parent)
    os.close(fd)
    try:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
            for abs_path, rel in files:
                stored = abs_path.lower().endswith(_STORED_SUFFIXES)
                zf.write(abs_path, rel, compress_type=zipfile.ZIP_STORED if stored else None)
        os.replace(tmp, out_file)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def build(out_dir: Path, tool: str = "auto", source: Path = ROOT, fetch: bool = True) -> Path:
    """Build the zip into out_dir with the chosen tool (after fetching the wheels); returns its path."""
    manifest = read_manifest(source)
    if fetch:
        fetch_wheels(source, log=lambda m: print(m, file=sys.stderr))
    missing = [w for w in manifest.get("wheels", []) if not (source / w).is_file()]
    if missing:
        raise SystemExit(f"build_extension.py: {missing[0]} is missing. Fix: build without --no-fetch "
                         "(pip download from PyPI), or put the wheel there.")
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    out_file = out_dir / zip_name(manifest)
    if tool in ("auto", "blender") and (exe := find_blender_binary()):
        build_with_blender(exe, source, out_file)
    elif tool == "blender":
        raise SystemExit("build_extension.py: no Blender binary ($BLENDER or `blender` on PATH)")
    elif tool in ("auto", "bpy") and (ext_tool := find_bpy_extension_tool()):
        build_with_tool(ext_tool, source, out_file)
    elif tool == "bpy":
        raise SystemExit("build_extension.py: the bpy module's blender_ext.py was not found")
    else:
        build_with_python(source, out_file)
    return out_file


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "dist"), help="output folder (default: dist/)")
    ap.add_argument("--tool", choices=["auto", "blender", "bpy", "python"], default="auto")
    ap.add_argument("--no-fetch", action="store_true", help="do not download the manifest's wheels (offline)")
    args = ap.parse_args(argv)
    print(build(Path(args.out), args.tool, fetch=not args.no_fetch))
    return 0


if __name__ == "__main__":
    sys.exit(main())
