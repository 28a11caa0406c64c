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

STAGING_PREFIX = ".dora_staging_"
BACKUP_PREFIX = ".dora_previous_"
JOURNAL = ".dora_publish.json"
LOCK = ".dora_lock"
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


# ============================================================================ one writer per folder


class OutputBusy(DoraError):
    """Another run holds OUT's writer lock (the message names it)."""


_holder_name: str | None = None


def set_holder_name(name: str | None) -> None:
    """How this process names itself to a second run that finds OUT locked (default: its command line); the
    Blender extension sets "Blender ... (Reconstruct Appearance)" at registration."""
    global _holder_name
    _holder_name = name or None


def _command() -> str:
    if _holder_name:
        return _holder_name
    argv = list(sys.argv) or ["python"]
    first = Path(argv[0])
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    by_module = spec is not None and (spec.name or "").endswith("core.cli")  # python -m dora_face.core.cli
    if first.name == "dora" or by_module or (first.name in ("cli.py", "__main__.py") and "dora_face" in first.parts):
        argv[0] = "dora"  # `dora ...` or `python -m dora_face.core.cli ...`
    elif first.name == "__main__.py":
        argv[0] = f"python -m {first.parent.name}"
    else:
        argv[0] = first.name or "python"
    text = " ".join(argv)
    return text if len(text) <= 400 else text[:397] + "..."


class Lock:
    """OUT's advisory writer lock, held through an open file: the system releases it when the process ends, however
    it ends. Not reentrant: a second `lock()` of the same folder, even in this process, is refused."""

    def __init__(self, out: Path, fd: int, info: dict):
        self.out, self.fd, self.info = out, fd, info

    @property
    def held(self) -> bool:
        return self.fd >= 0

    def release(self) -> None:
        """Remove the lock file and let go (the name goes first, while still held: see `_acquire`)."""
        if self.fd < 0:
            return
        fd, self.fd = self.fd, -1
        if os.name != "nt":
            with contextlib.suppress(OSError):
                os.unlink(self.out / LOCK)
        _unlock(fd)
        os.close(fd)
        if os.name == "nt":
            with contextlib.suppress(OSError):  # refused while another process has it open: it takes it over
                os.unlink(self.out / LOCK)


_LOCK_BYTE = 1 << 20  # Windows: the locked byte lies past the holder's description, which stays readable

if os.name == "nt":  # pragma: no cover - exercised on Windows only
    import msvcrt

    def _try_flock(fd: int) -> bool:
        os.lseek(fd, _LOCK_BYTE, os.SEEK_SET)
        try:
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
        except OSError:
            return False
        return True

    def _unlock(fd: int) -> None:
        with contextlib.suppress(OSError):
            os.lseek(fd, _LOCK_BYTE, os.SEEK_SET)
            msvcrt.locking(fd, msvcrt.LK_UNLCK, 1)
else:
    import fcntl

    def _try_flock(fd: int) -> bool:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                return False
            raise
        return True

    def _unlock(fd: int) -> None:
        with contextlib.suppress(OSError):
            fcntl.flock(fd, fcntl.LOCK_UN)


def _acquire(path: Path) -> int | None:
    """An open descriptor holding the lock on `path`, or None when another holder has it. The holder removes the
    file as it lets go, so a lock taken on a file that has just lost its name is dropped and taken again."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            if not _try_flock(fd):
                os.close(fd)
                return None
            if os.name == "nt":
                return fd
            try:
                now = os.stat(path)
            except FileNotFoundError:
                now = None
            mine = os.fstat(fd)
            if now is not None and (now.st_dev, now.st_ino) == (mine.st_dev, mine.st_ino):
                return fd
        except BaseException:
            os.close(fd)
            raise
        _unlock(fd)
        os.close(fd)


def _holder(out: Path) -> dict:
    for _ in range(5):  # the new holder may be writing it this very moment
        try:
            info = json.loads((out / LOCK).read_text())
            if isinstance(info, dict):
                return info
        except (OSError, ValueError):
            pass
        time.sleep(0.02)
    return {}


def _busy_message(out: Path, info: dict) -> str:
    since = info.get("since")
    when = "at an unknown time"
    if isinstance(since, (int, float)):
        ago = max(0, int(time.time() - since))
        h, m = divmod(ago // 60, 60)
        when = (f"since {time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(since))} "
                f"({f'{h} h {m} min' if h else f'{m} min' if m else f'{ago} s'} ago)")
    host = info.get("host")
    where = f" on {host}" if host and host != socket.gethostname() else ""
    return (f"{out}: another run is writing a result there: process {info.get('pid', '?')}{where} "
            f"({info.get('command') or 'unknown command'}), {when}. Fix: wait for it to finish (or stop it), "
            "or choose another --out.")


def lock(out: str | Path, command: str | None = None) -> Lock:
    """Take OUT's writer lock without waiting (OUT must exist); raises OutputBusy naming the holder."""
    out = Path(out)
    try:
        fd = _acquire(out / LOCK)
    except OSError as e:
        raise WriteError(out / LOCK, e, f"{out}: cannot take the result folder's lock ({os_reason(e)}). Fix: check "
                                        "that the folder can be written, or choose another --out.") from None
    if fd is None:
        raise OutputBusy(_busy_message(out, _holder(out)))
    info = {"pid": os.getpid(), "host": socket.gethostname(), "command": command or _command(), "since": time.time()}
    try:
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, json.dumps(info).encode())
    except OSError:
        pass  # a full disk: the lock holds all the same, a second run just cannot say who has it
    return Lock(out, fd, info)


def busy(out: str | Path) -> str | None:
    """The one-line message naming the run that holds OUT's writer lock, or None when no run does (a quick probe:
    the lock is taken and let go at once; the Blender operator asks before it starts a job)."""
    out = Path(out)
    if not (out / LOCK).exists():
        return None
    try:
        fd = _acquire(out / LOCK)
    except OSError:
        return None  # cannot tell: the run itself will take the lock, or say why it cannot
    if fd is None:
        return _busy_message(out, _holder(out))
    Lock(out, fd, {}).release()  # nobody held it: a dead run's file, removed
    return None


def _remove_stale_lock(out: Path) -> None:
    """A lock file whose holder died (the system released its lock): take it over and remove it."""
    path = out / LOCK
    if not path.exists():
        return
    try:
        fd = _acquire(path)
    except OSError:
        return
    if fd is not None:
        Lock(out, fd, {}).release()


class Writer:
    """One run's hold on OUT, from before its first staged file to the end of publishing:

        with Writer(cfg.out) as w:       # the lock, at once when OUT exists (a second run learns now)
            ...                          # the work
            staging = prepare(cfg.out, w, need_bytes)  # creates OUT if needed, then takes the lock
            ...                          # staged writes
            publish(staging, names)

    On the way out it releases the lock; on an error it removes the staging folder (and OUT when this run made
    it) and turns a failed write into one WriteError line: the file, the space the result needs, where."""

    def __init__(self, out: str | Path, command: str | None = None):
        self.out = Path(out)
        self.command = command
        self.staging: Staging | None = None
        self.need: int | None = None
        self.writing = False  # prepare() has begun: OSErrors from here on are failed writes into OUT
        self.lock = lock(self.out, command) if self.out.is_dir() else None

    def __enter__(self) -> "Writer":
        return self

    def __exit__(self, et, e, tb) -> bool:
        self.release()  # first: the lock file must go before an OUT this run created can be removed
        if e is not None and self.staging is not None:
            self.staging.discard()
        if isinstance(e, OSError) and self.writing and not getattr(e, "explained", False):
            raise self.explain(e) from None
        return False

    def take(self) -> None:
        if self.lock is None or not self.lock.held:
            self.lock = lock(self.out, self.command)

    def release(self) -> None:
        if self.lock is not None:
            self.lock.release()

    def explain(self, e: OSError) -> WriteError:
        path = Path(getattr(e, "path", None) or e.filename or self.out)
        if self.staging is not None:
            with contextlib.suppress(ValueError):
                path = self.out / path.relative_to(self.staging.path)
        return write_failure(self.out, path, e, self.need)


def _size(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if n < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" or n >= 10 else f"{n:.1f} {unit}"
        n /= 1000


def write_failure(out: Path, path: Path, e: BaseException, need: int | None, during: str = "") -> WriteError:
    """The one line for a failed write into OUT: which file, why, the space the result needs and where, and
    that OUT holds what it held before."""
    code = getattr(e, "errno", None)
    try:
        free = shutil.disk_usage(out if out.exists() else out.parent).free
    except OSError:
        free = None
    space = ""
    if need:
        space = f"; the result needs up to {_size(need)} in {out}" + (f" ({_size(free)} free there)"
                                                                      if free is not None else "")
    if code in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        fix = "free space on that disk, or choose an --out on another disk."
    elif code == errno.EIO:
        fix = "the disk reported an I/O error: check it (dmesg, SMART), or choose an --out on another disk."
    elif code in (errno.EROFS, errno.EACCES, errno.EPERM):
        fix = "check that the folder can be written, or choose another --out."
    else:
        fix = "check the disk and the folder, or choose another --out."
    msg = (f"{path}: could not be written{during} ({os_reason(e)}){space}. {out} holds what it held before (this "
           f"run's unfinished files were removed). Fix: {fix}")
    err = WriteError(path, e, msg)
    err.explained = True
    return err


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
