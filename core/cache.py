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

The cache never fails a run. A full disk (ENOSPC, EDQUOT) while writing an
entry evicts the least recently used entries that the job does not use and
tries once more (`Store`); when that fails too, or on an I/O error, or when the
cache folder cannot even be created for lack of space, the run goes on without
writing to the cache and says so once on stderr ("dora: warning: ...").
"""

from __future__ import annotations

import errno
import os
import sys
from pathlib import Path
from typing import Callable

from .errors import SettingsError, describe, os_reason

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


# the disk's own failures: the cache is skipped (with a warning); a folder that cannot be written is a setting
DISK_ERRORS = (errno.ENOSPC, errno.EDQUOT, errno.EIO, errno.EFBIG)
_FULL = (errno.ENOSPC, errno.EDQUOT)


def cache_dir(kind: str, root: str | Path | None = None) -> Path | None:
    """`<root>/<kind>`, created. A folder that cannot be written (permissions, a file in the way) is a
    SettingsError (one line, the fix); a full or failing disk gives None (no cache for this run) and a warning."""
    d = cache_root(root) / kind
    try:
        d.mkdir(parents=True, exist_ok=True)
        probe = d / f".probe_{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        if e.errno in DISK_ERRORS:
            warn_skipped(d, e)
            return None
        raise SettingsError(f"{d}: the cache folder cannot be written ({describe(e)}). Fix: check its permissions, "
                            f"or choose a writable cache folder with --cache-dir (or ${CACHE_ENV}).") from None
    return d


def warn_skipped(folder: Path, e: BaseException, evicted: int = 0) -> None:
    """One line on stderr: the cache is skipped for this run, and why."""
    freed = f" after evicting {evicted / 1e6:.0f} MB of old entries" if evicted else ""
    print(f"dora: warning: the rasterization cache {folder} cannot be written ({os_reason(e)}){freed}; this run "
          "goes on without caching (slower next time). Fix: free space there, or choose another cache folder "
          f"with --cache-dir (or ${CACHE_ENV}).", file=sys.stderr, flush=True)


class Store:
    """One job's writes into a cache folder: `save(path, write, size)` writes an entry atomically. On a full disk
    it evicts the least recently used entries that the job does not use (`keep`), at least `need` bytes (what the
    job still has to write), and tries once more; when that fails, or on any other error, the job goes on
    without writing to the cache (one warning; an error that is not the disk's, e.g. the folder removed under
    it, silently). Never raises an OSError."""

    def __init__(self, folder: Path, keep: set[Path], pattern: str = "*.npz"):
        self.folder, self.keep, self.pattern = Path(folder), keep, pattern
        self.skipped = False
        self.evicted = 0

    def save(self, path: Path, write: Callable[[Path], None], need: int = 0) -> bool:
        from .fileio import atomic_path

        if self.skipped:
            return False
        for attempt in (0, 1):
            try:
                with atomic_path(path) as tmp:
                    write(tmp)
                return True
            except OSError as e:
                if attempt == 0 and e.errno in _FULL:
                    freed = evict(self.folder, need, self.keep | {Path(path)}, self.pattern)
                    self.evicted += freed
                    if freed:
                        continue
                self.skipped = True
                if e.errno in DISK_ERRORS:
                    warn_skipped(self.folder, e, self.evicted)
                return False
        return False


def evict(folder: Path, need: int, keep: set[Path] | frozenset = frozenset(), pattern: str = "*.npz") -> int:
    """Delete the least recently used entries (never those in keep) until `need` bytes are freed (at least
    one entry); returns the bytes freed."""
    entries = []
    for p in Path(folder).glob(pattern):
        try:
            st = p.stat()
        except OSError:
            continue
        entries.append((st.st_mtime, st.st_size, p))
    keep = {Path(k) for k in keep}
    freed = 0
    for _, size, p in sorted(entries, key=lambda e: e[0]):
        if p in keep:
            continue
        if freed and freed >= need:
            break
        try:
            p.unlink()
        except OSError:
            continue
        freed += size
    return freed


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
