"""The user cache folder (derived data only, safe to delete), bounded in size, least recently used pruned first.

The per-view G-buffers (core/raster.py) are the only thing cached. They live in
`$DORA_CACHE_DIR`, else `$XDG_CACHE_HOME/dora-face`, else `~/.cache/dora-face`,
never in the capture folder (a capture is the user's data and may be read-only
or shared). `dora reconstruct --cache-dir DIR` (ReconstructConfig.cache_dir)
picks another folder for one run; the Blender extension calls
`set_cache_root(<Blender's extension cache folder>)` once at registration.

Every use of a cached file refreshes its modification time, so pruning by
modification time drops the least recently used files first. Pure standard
library: the Blender side imports it without numpy or torch.
"""

from __future__ import annotations

import os
from pathlib import Path

from .errors import SettingsError, describe

CACHE_ENV = "DORA_CACHE_DIR"
# One 960 x 720 view is ~25 MB of G-buffer; 4 GiB keeps about eight 20-view captures.
DEFAULT_MAX_BYTES = 4 * 1024**3

_root_override: Path | None = None


def set_cache_root(path: str | Path | None) -> None:
    """Use `path` as the cache root of this process (None: back to the environment's); for the Blender side."""
    global _root_override
    _root_override = Path(path) if path else None


def cache_root(override: str | Path | None = None) -> Path:
    if override:
        return Path(override)
    if _root_override is not None:
        return _root_override
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "dora-face"


def cache_dir(kind: str, root: str | Path | None = None) -> Path:
    """`<root>/<kind>`, created; a folder that cannot be written is a SettingsError (one line, the fix)."""
    d = cache_root(root) / kind
    try:
        d.mkdir(parents=True, exist_ok=True)
        probe = d / f".probe_{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise SettingsError(f"{d}: the cache folder cannot be written ({describe(e)}). Fix: check its permissions, "
                            f"or choose a writable cache folder with --cache-dir (or ${CACHE_ENV}).") from None
    return d


def touch(path: Path) -> None:
    try:
        os.utime(path)
    except OSError:
        pass  # a read-only or vanished entry just ages


def prune(folder: Path, max_bytes: int = DEFAULT_MAX_BYTES, keep: set[Path] | frozenset = frozenset(),
          pattern: str = "*.npz") -> int:
    """Delete the least recently used files of `folder` until the rest fit in max_bytes; never those in keep
    (the ones the current job uses). Returns the bytes freed."""
    entries = []
    for p in Path(folder).glob(pattern):
        try:
            st = p.stat()
        except OSError:
            continue
        entries.append((st.st_mtime, st.st_size, p))
    total = sum(e[1] for e in entries)
    keep = {Path(k) for k in keep}
    freed = 0
    for _, size, p in sorted(entries, key=lambda e: e[0]):
        if total <= max_bytes:
            break
        if p in keep:
            continue
        try:
            p.unlink()
        except OSError:
            continue  # another process removed it, or it cannot be removed: skip
        total -= size
        freed += size
    return freed
