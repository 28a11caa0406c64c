"""Staging and publishing: every output file is written into a staging folder inside the output folder and
renamed into place only when complete, so a cancelled or failed run leaves no final files behind (and an existing
result is untouched until then)."""

from __future__ import annotations

import os
import shutil
import threading
from pathlib import Path

from ..errors import SettingsError


def _prepare_output(out: Path, force: bool) -> Path:
    """Refuse a non-empty output folder without force; return a fresh staging folder inside it."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SettingsError(f"{out} exists and is not a folder. Choose another --out.")
    if out.is_dir():
        existing = [p for p in out.iterdir() if not p.name.startswith(".dora_staging")]
        if existing and not force:
            raise SettingsError(f"{out} is not empty ({len(existing)} entries); pass --force to replace the result "
                                "files in it, or choose another --out.")
    out.mkdir(parents=True, exist_ok=True)
    staging = out / f".dora_staging_{os.getpid()}_{threading.get_ident()}"
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir()
    return staging


def _publish(staging: Path, out: Path) -> dict[str, Path]:
    files = {}
    for p in sorted(staging.iterdir()):
        dst = out / p.name
        os.replace(p, dst)
        files[p.name] = dst
    staging.rmdir()
    return files
