"""The result folder (`--out`): checked before any work, one writer at a time, published all or nothing and
durably, recovered after a crash.

One writer per folder: a run holds the advisory lock `OUT/.dora_lock` (flock on
POSIX, msvcrt.locking on Windows) from before its first staged file to the end
of publishing (`Writer`; the pipeline takes it as soon as OUT exists, so a
second run learns at once). A second run into the same OUT never waits and
never mixes: it stops with one line naming the holder (pid, command, since
when), exit 2. The operating system drops the lock of a process that dies, so
the next run takes it over, and `recover` below undoes what the dead one left.

A run writes every file into a staging folder `OUT/.dora_staging_<pid>_<thread>`.
Publishing then replaces the result files of OUT in one short step (milliseconds):

1. check that OUT can be written and that no result name is taken by a folder;
   fsync every staged file and the staging folder;
2. create the journal `OUT/.dora_publish.json` (exclusively: one publisher at a
   time) naming the files, the staging folder and a backup folder; the journal
   is fsynced before its name appears, and OUT after it appears;
3. move the old result files into `OUT/.dora_previous_<pid>_<thread>`
   (report.json first), then the new ones into OUT (report.json last); fsync
   the backup folder and OUT;
4. delete the journal: this is the commit; fsync OUT; then remove the backup.

So after a power cut the folder holds whole files only: the old result (the
journal, on disk before the first rename, brings it back) or, once the commit
is on disk, the whole new one; never renamed but empty files.

A failed write anywhere (a full disk, an I/O error) leaves the previous result,
removes the run's staging, and is one line (`WriteError`) naming the file, how
much space the result needs and where.

Any error or signal (SIGINT, SIGTERM: core/cli.py turns both into
`errors.Interrupted`) before step 4 rolls back: the old files return, the new
ones go, and the exception goes on. After a SIGKILL (or a power cut) in steps
2-4, the journal stays behind, and `recover(OUT)` rolls back the same way; every
reader calls it first (`dora reconstruct` into OUT, `dora evaluate`, batch.py's
--maps, the Blender import), so nobody sees a mix of two runs. `recover` also
removes the staging and backup folders of processes that no longer run.

Files in OUT that are not result files (the user's own, batch.py's face.blend)
are never touched. Torch-free and numpy-free: the Blender side imports it.

Test hook: `DORA_TEST_PUBLISH_HOOK=pause:NAME` makes step 3 print
"dora-test: publishing paused at NAME" on stderr and sleep 60 s just before NAME
is moved into OUT (so a test can send a signal at a known point);
`fail:NAME` raises an OSError there instead. `pause:staging` pauses the same way
once the writer holds the lock and has created its staging folder.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from .errors import DoraError, SettingsError, WriteError, describe, os_reason
# one writer per folder (re-exported: callers use outdir.lock, outdir.busy, outdir.Writer, ...)
from .outlock import (LOCK, Lock, OutputBusy, Writer, _remove_stale_lock, busy, lock, set_holder_name,  # noqa: F401
                      write_failure)

STAGING_PREFIX = ".dora_staging_"
BACKUP_PREFIX = ".dora_previous_"
JOURNAL = ".dora_publish.json"
HOOK_ENV = "DORA_TEST_PUBLISH_HOOK"
# a live publisher holds the journal for milliseconds; a reader waits this long before giving up
_WAIT_FOR_LIVE_S = 15.0


# ============================================================================ before the work


def check_target(out: str | Path, capture: str | Path | None, force: bool, result_files: tuple[str, ...]) -> None:
    """Every check of --out that needs no work: raises SettingsError (one line, the fix) before anything is
    created. `result_files` are the names a run replaces."""
    out = Path(out)
    if capture is not None:
        o, c = out.resolve(), Path(capture).resolve()
        if o == c or c in o.parents:
            raise SettingsError(f"--out {out} is {'the capture folder' if o == c else 'inside the capture folder'} "
                                f"{capture}; results never go into a capture (it is your data). Fix: choose an "
                                "--out outside it, e.g. next to it.")
    if out.exists() and not out.is_dir():
        raise SettingsError(f"--out {out}: exists and is not a folder. Fix: choose another --out.")
    if out.is_dir():
        held = busy(out)  # another live run: refused at once, naming it (before waiting on its publish)
        if held:
            raise OutputBusy(held)
        recover(out)
        existing = [p for p in _entries(out) if not _ours(p.name)]
        if existing and not force:
            raise SettingsError(f"{out} is not empty ({len(existing)} entries); pass --force to replace the result "
                                "files in it, or choose another --out.")
        _check_names(out, result_files)
        _check_writable(out)
    else:
        parent = next((p for p in out.absolute().parents if p.exists()), None)
        if parent is None or not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
            raise SettingsError(f"--out {out}: cannot be created ({parent} is not a writable folder). Fix: check "
                                "the permissions, or choose another --out.")


def _entries(out: Path) -> list[Path]:
    try:
        return list(out.iterdir())
    except OSError as e:
        raise SettingsError(f"--out {out}: cannot be listed ({describe(e)}). Fix: check its permissions.") from None


def _ours(name: str) -> bool:
    return name.startswith((STAGING_PREFIX, BACKUP_PREFIX)) or name in (JOURNAL, LOCK)


def _check_names(out: Path, names) -> None:
    for n in names:
        p = out / n
        if p.is_symlink() or (p.exists() and not p.is_file()):
            what = "a link" if p.is_symlink() else "a folder" if p.is_dir() else "not a regular file"
            raise SettingsError(f"{p}: is {what}, where the result file {n} goes. Fix: move or remove it, then "
                                "run again.")


def _probe_writable(out: Path) -> None:
    probe = out / f"{STAGING_PREFIX}probe_{os.getpid()}_{threading.get_ident()}"
    probe.mkdir()
    probe.rmdir()


def _check_writable(out: Path) -> None:
    try:
        _probe_writable(out)
    except OSError as e:
        raise SettingsError(f"--out {out}: cannot be written ({describe(e)}). Fix: check its permissions, or "
                            "choose another --out.") from None


# ============================================================================ durability


def _fsync_path(path: Path, folder: bool = False) -> None:
    """fsync a file, or a folder (its entries: names that were created, renamed or removed). A folder cannot be
    opened on Windows, and some filesystems refuse to sync one (EINVAL): nothing to do there. Any other error
    (EIO) is the disk's and is raised."""
    if folder and os.name == "nt":
        return
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) if folder else os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError as e:
        if e.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EBADF):
            raise
    finally:
        os.close(fd)


# ============================================================================ staging


@dataclass
class Staging:
    out: Path
    path: Path
    created_out: bool  # this run created OUT (so a failed run removes it again)

    def discard(self) -> None:
        """Remove what this run created: the staging folder, and OUT itself when this run made it and it is
        empty again."""
        shutil.rmtree(self.path, ignore_errors=True)
        if self.created_out:
            with contextlib.suppress(OSError):
                self.out.rmdir()  # only if empty


def prepare(out: str | Path, writer: Writer | None = None, need_bytes: int | None = None) -> Staging:
    """Create OUT (if needed) and this run's staging folder. With a `writer`, its lock is taken first (when OUT
    did not exist before, this is where) and it learns the staging and the space the result needs."""
    out = Path(out)
    if writer is not None:
        writer.writing = True
        writer.need = need_bytes
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    if created:
        with contextlib.suppress(OSError):
            _fsync_path(out.parent, folder=True)  # OUT's own name, durable before anything goes into it
    try:
        if writer is not None:
            writer.take()
        recover(out)
        path = out / f"{STAGING_PREFIX}{os.getpid()}_{threading.get_ident()}"
        if path.exists():
            shutil.rmtree(path)
        path.mkdir()
    except BaseException:
        if created:
            if writer is not None:
                writer.release()
            with contextlib.suppress(OSError):
                out.rmdir()
        raise
    staging = Staging(out, path, created)
    if writer is not None:
        writer.staging = staging
    _hook("staging")
    return staging


# ============================================================================ publishing


def publish(staging: Staging, names: tuple[str, ...] | list[str]) -> dict[str, Path]:
    """Replace OUT's result files by the staged ones, all or nothing and durably (see the module docstring). A
    failed write or rename anywhere puts the old files back, removes the staging folder and raises one
    WriteError line."""
    out, src = staging.out, staging.path
    names = sorted(names, key=lambda n: n == "report.json")  # report.json moves in last
    missing = [n for n in names if not (src / n).is_file()]
    if missing:
        raise RuntimeError(f"publish: staging lacks {missing}")  # a bug, not a user error
    old = [n for n in names if (out / n).is_file()]
    backup = out / f"{BACKUP_PREFIX}{os.getpid()}_{threading.get_ident()}"
    journal = {"pid": os.getpid(), "host": socket.gethostname(), "time": time.time(), "staging": src.name,
               "backup": backup.name, "files": names, "old": old}
    need = sum((src / n).stat().st_size for n in names)
    current = str(out)  # the file the step at hand writes or moves (for the message)
    try:
        _check_names(out, names)
        _probe_writable(out)
        for n in names:  # 1. the data on disk before any name changes
            current = str(src / n)
            _fsync_path(src / n)
        current = str(src)
        _fsync_path(src, folder=True)
        current = str(out / JOURNAL)
        _create_journal(out, journal)  # 2.
        current = str(backup)
        backup.mkdir(exist_ok=True)
        for n in sorted(old, key=lambda n: n != "report.json"):  # 3. report.json goes aside first
            current = str(out / n)
            os.replace(out / n, backup / n)
        for n in names:
            current = str(out / n)
            _hook(n)
            os.replace(src / n, out / n)
        current = str(backup)
        _fsync_path(backup, folder=True)
        current = str(out)
        _fsync_path(out, folder=True)
        current = str(out / JOURNAL)
        with _signals_deferred():
            (out / JOURNAL).unlink()  # 4. the commit
    except BaseException as e:
        with _signals_deferred():
            try:
                if _holds_journal(out, journal):  # not when it failed to get the journal (another has it)
                    _roll_back(out, journal)
                    with contextlib.suppress(OSError):
                        _fsync_path(out, folder=True)
            except OSError as e2:  # the disk fails the rollback too: the journal stays for the next reader
                err = WriteError(out, e2, f"{current}: could not be written while publishing ({os_reason(e)}), "
                                          f"and putting the previous result back failed too ({os_reason(e2)}). "
                                          f"The journal {out / JOURNAL} stays: the next dora run or reader of "
                                          f"{out} restores the previous result. Fix: check the disk.")
                err.explained = True
                raise err from None
            finally:
                shutil.rmtree(src, ignore_errors=True)
        if isinstance(e, OSError) and not getattr(e, "explained", False):
            raise write_failure(out, Path(current), e, need, " while publishing") from None
        raise
    with _signals_deferred():
        try:
            _fsync_path(out, folder=True)  # the commit on disk: a power cut from here on keeps the new result
        except OSError as e:
            print(f"dora: warning: {out}: the new result is in place, but flushing the folder to disk failed "
                  f"({os_reason(e)}); a power cut now could bring back the previous result.", file=sys.stderr)
        shutil.rmtree(backup, ignore_errors=True)
        shutil.rmtree(src, ignore_errors=True)
    return {n: out / n for n in names}


def _create_journal(out: Path, journal: dict) -> None:
    """Write the journal to a private file, fsync it, then hard-link it to its name and fsync OUT: the link
    appears whole or not at all, is on disk before any file moves, and fails while another publisher holds the
    name (one at a time)."""
    tmp = out / f"{STAGING_PREFIX}{os.getpid()}_{threading.get_ident()}.journal"
    try:
        with open(tmp, "wb") as f:
            f.write(json.dumps(journal).encode())
            f.flush()
            os.fsync(f.fileno())  # on disk before any file moves
        deadline = time.monotonic() + _WAIT_FOR_LIVE_S
        while True:
            recover(out)
            try:
                os.link(tmp, out / JOURNAL)
                break
            except FileExistsError:
                if time.monotonic() > deadline:
                    raise DoraError(f"{out}: another process is publishing a result there. Fix: wait for it, or "
                                    "choose another --out.") from None
                time.sleep(0.05)
            except OSError as e:
                if e.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP):
                    raise
                # no hard links (FAT, some network shares): an exclusive create, then the content
                fd = os.open(out / JOURNAL, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
                try:
                    os.write(fd, tmp.read_bytes())
                    os.fsync(fd)
                except BaseException:
                    os.close(fd)
                    fd = -1
                    with contextlib.suppress(OSError):
                        os.unlink(out / JOURNAL)  # written partly: no journal at all
                    raise
                finally:
                    if fd >= 0:
                        os.close(fd)
                break
        _fsync_path(out, folder=True)  # the journal's name on disk before the first rename
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


def _holds_journal(out: Path, journal: dict) -> bool:
    try:
        j = json.loads((out / JOURNAL).read_text())
    except (OSError, ValueError):
        return False
    return j.get("pid") == journal["pid"] and j.get("backup") == journal["backup"] and j.get("time") == journal["time"]


def _hook(name: str) -> None:
    spec = os.environ.get(HOOK_ENV, "")
    action, _, target = spec.partition(":")
    if target != name:
        return
    if action == "pause":
        print(f"\ndora-test: publishing paused at {name}", file=sys.stderr, flush=True)
        time.sleep(60)
    elif action == "fail":
        raise OSError(errno.EIO, f"test hook: failing at {name}")


def _roll_back(out: Path, journal: dict) -> None:
    """Put OUT back as it was before the journal's publish: old files back, new ones removed."""
    backup = out / journal["backup"]
    old = set(journal["old"])
    for n in journal["files"]:
        if (backup / n).exists():
            os.replace(backup / n, out / n)
        elif n not in old:
            with contextlib.suppress(FileNotFoundError):
                (out / n).unlink()  # a new file (the name was free before)
    with contextlib.suppress(OSError):
        _fsync_path(out, folder=True)  # the old names on disk before the journal goes
    shutil.rmtree(backup, ignore_errors=True)
    shutil.rmtree(out / journal["staging"], ignore_errors=True)
    with contextlib.suppress(FileNotFoundError):
        (out / JOURNAL).unlink()


@contextlib.contextmanager
def _signals_deferred():
    """SIGINT/SIGTERM wait while the rollback or the commit runs (a few renames), then arrive."""
    mask = getattr(signal, "pthread_sigmask", None)
    if mask is None:
        yield
        return
    old = mask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        yield
    finally:
        mask(signal.SIG_SETMASK, old)


# ============================================================================ recovery


def _alive(pid: int, host: str | None = None) -> bool:
    if host is not None and host != socket.gethostname():
        return True  # another machine's process (a shared folder): cannot tell, so assume it runs
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


def _pid_of(name: str) -> int | None:
    rest = name[len(STAGING_PREFIX):] if name.startswith(STAGING_PREFIX) else name[len(BACKUP_PREFIX):]
    head = rest.split("_", 1)[0]
    return int(head) if head.isdigit() else None


def recover(out: str | Path) -> str | None:
    """Undo the interrupted publish of a process that died (see the module docstring) and remove dead
    processes' staging and backup folders and lock file. Returns a note when it changed something, else None. Waits (briefly)
    for a live publisher; raises DoraError when OUT cannot be put right."""
    out = Path(out)
    if not out.is_dir():
        return None
    note = None
    jpath = out / JOURNAL
    deadline = time.monotonic() + _WAIT_FOR_LIVE_S
    while jpath.exists():
        try:
            journal = json.loads(jpath.read_text())
        except FileNotFoundError:
            break
        except (OSError, ValueError):
            journal = None  # written partly: the process died before moving any file (the journal is fsynced)
        if journal is not None and _alive(int(journal.get("pid", -1)), journal.get("host")):
            if journal.get("pid") == os.getpid() or time.monotonic() > deadline:
                raise DoraError(f"{out}: a result is being published there by process {journal.get('pid')}. "
                                "Fix: wait for it to finish, then try again.")
            time.sleep(0.05)
            continue
        try:
            with _signals_deferred():
                if journal is None:
                    jpath.unlink()
                else:
                    _roll_back(out, journal)
        except OSError as e:
            raise DoraError(f"{out}: an interrupted publish (process {journal and journal.get('pid')}) could not be "
                            f"undone ({describe(e)}). Fix: check the folder's permissions; the previous result "
                            f"files are in {out / (journal or {}).get('backup', BACKUP_PREFIX + '*')}.") from None
        note = (f"{out}: undid the unfinished publish of process {journal.get('pid') if journal else '?'}; the "
                "previous result is back in place.")
    try:
        entries = list(out.iterdir())
    except OSError:
        return note
    for p in entries:
        if p.name == LOCK:
            _remove_stale_lock(out)  # its holder died; a live holder keeps it
        elif p.name.startswith((STAGING_PREFIX, BACKUP_PREFIX)):
            pid = _pid_of(p.name)
            if pid is not None and not _alive(pid):
                if p.is_dir():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    with contextlib.suppress(OSError):
                        p.unlink()
    return note
