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

What goes in: the manifest's `paths_exclude_pattern` leaves out tests/, docs/,
scripts/ and benchmarks/ (the fidelity benchmark and its skin model are
development tools; `dora bench fidelity` says so when they are absent).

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


def list_files(source: Path, patterns: list[str]) -> list[tuple[str, str]]:
    """(absolute path, archive name) of every file to pack, in the Blender tool's walk order."""
    if any(p.startswith("!") or "**" in p for p in patterns):
        raise SystemExit("build_extension.py: negated and ** patterns need Blender's tool (--tool bpy)")
    out: list[tuple[str, str]] = [(str(source / MANIFEST), MANIFEST)]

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
            elif entry.is_file() and rel.lower() != MANIFEST:
                out.append((entry.path, rel))

    walk(str(source))
    return out


def build_with_python(source: Path, out_file: Path) -> None:
    manifest = read_manifest(source)
    patterns = manifest.get("build", {}).get("paths_exclude_pattern")
    if patterns is None:  # the Blender tool's default
        patterns = ["__pycache__/", ".*", "/*.zip"]
    files = list_files(source, patterns)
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


def build(out_dir: Path, tool: str = "auto", source: Path = ROOT) -> Path:
    """Build the zip into out_dir with the chosen tool; returns its path."""
    manifest = read_manifest(source)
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
    args = ap.parse_args(argv)
    print(build(Path(args.out), args.tool))
    return 0


if __name__ == "__main__":
    sys.exit(main())
