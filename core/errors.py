"""User-facing errors of the core.

Every error a user can cause (a bad capture folder, a wrong setting, a missing
template) is a `DoraError` whose message names the file, the field and the fix.
The CLI prints it as one line; the Blender operators show it as a report.
"""

from __future__ import annotations

import errno
import signal
from pathlib import Path

# Where messages send people for the format. blender_manifest.toml names no website, so this is the path in the
# repository; once the project has a public URL, put docs/capture_format.md's URL here (every message uses this).
FORMAT_DOC = "docs/capture_format.md"


class DoraError(Exception):
    """An error with a message meant for the user, not a stack trace."""


class CaptureError(DoraError, ValueError):
    """A capture folder (or another input file) that does not follow docs/capture_format.md."""

    def __init__(self, path: str | Path, problem: str, fix: str = ""):
        self.path = str(path)
        self.problem = problem
        self.fix = fix
        msg = f"{self.path}: {problem}"
        if fix:
            msg += f" Fix: {fix}"
        super().__init__(msg)


class SettingsError(DoraError, ValueError):
    """A setting (CLI option, operator property, config field) that cannot work."""


class TemplateError(DoraError, FileNotFoundError):
    """The ICT face template is missing or broken."""


class WriteError(DoraError, OSError):
    """A file that could not be written: a full disk (ENOSPC, EDQUOT), an I/O error (EIO), a read-only or
    vanished folder. Names the file and the system's reason in one line. Also an OSError (with its errno), so
    code that treats a failed write as an OSError (the rasterization cache) still does."""

    def __init__(self, path: str | Path, e: BaseException, message: str | None = None):
        code = getattr(e, "errno", None)
        OSError.__init__(self, code, os_reason(e), str(path))
        self.path = Path(path)
        self.message = message or f"{path}: could not be written ({os_reason(e)})."

    def __str__(self) -> str:
        return self.message


def os_reason(e: BaseException) -> str:
    """'No space left on device (ENOSPC)': the system's words and the errno's name, once."""
    code = getattr(e, "errno", None)
    text = (e.strerror if isinstance(e, OSError) and e.strerror else str(e)).strip() or type(e).__name__
    name = errno.errorcode.get(code) if isinstance(code, int) else None
    return f"{text} ({name})" if name and name not in text else text


class Cancelled(DoraError):
    """Raised from a progress callback when the user cancelled a job."""


def check_cancel(cancel) -> None:
    """The one cancellation check (a threading.Event or None), called between units of work: per batch of patches
    while sampling, per iteration in the fits, per stage in the pipeline."""
    if cancel is not None and cancel.is_set():
        raise Cancelled()


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM turned into an exception, so every `finally` and cleanup runs as for Ctrl-C.

    A KeyboardInterrupt (not an Exception) so that no `except Exception` swallows it."""

    def __init__(self, signum: int = signal.SIGINT):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)

    @property
    def exit_code(self) -> int:
        return 128 + self.signum  # the shell's convention: 130 for SIGINT, 143 for SIGTERM


def describe(e: BaseException) -> str:
    """'Name: text' once: some libraries (pypng) already start their message with the class name."""
    name = type(e).__name__
    text = str(e.strerror if isinstance(e, OSError) and e.strerror else e).strip()
    if not text:
        return name
    return text if text.startswith(name) else f"{name}: {text}"


def os_error(path: str | Path, e: OSError, what: str = "file") -> CaptureError:
    """One clear message (with the right fix) for an OS error while reading `path`."""
    if isinstance(e, PermissionError) or e.errno in (errno.EACCES, errno.EPERM):
        return CaptureError(path, f"cannot read the {what} (permission denied).",
                            "check its permissions (and those of the folders above it).")
    if isinstance(e, IsADirectoryError):
        a = "an" if what[:1] in "aeiou" else "a"
        return CaptureError(path, f"is a folder, not {a} {what}.", f"replace it with the {what}, or remove it.")
    if isinstance(e, FileNotFoundError):
        return CaptureError(path, f"the {what} does not exist.", "check the path.")
    return CaptureError(path, f"cannot read the {what} ({os_reason(e)}).", "check the disk and the file.")
