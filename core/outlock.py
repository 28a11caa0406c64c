"""One writer per result folder: OUT's advisory lock (core/outdir.py's module docstring has the whole contract),
and the one line for a write into OUT that failed.

A run holds `OUT/.dora_lock` (flock on POSIX, msvcrt.locking on Windows) through an open file from before its
first staged file to the end of publishing (`Writer`); the file names the holder (pid, host, command, since).
A second run gets `OutputBusy` at once, naming it. The system drops the lock of a process that dies, however
it dies, so the next run takes the file over. Torch-free and numpy-free: the Blender side imports it.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import socket
import sys
import time
from pathlib import Path

from .errors import DoraError, WriteError, os_reason

LOCK = ".dora_lock"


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
            f"(`{info.get('command') or 'unknown command'}`), {when}. Fix: wait for it to finish (or stop it), "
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
        self.staging = None  # core.outdir.Staging, set by outdir.prepare()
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
