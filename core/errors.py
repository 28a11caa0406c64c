"""User-facing errors of the core.

Every error a user can cause (a bad capture folder, a wrong setting, a missing
template) is a `DoraError` whose message names the file, the field and the fix.
The CLI prints it as one line; the Blender operators show it as a report.
"""

from __future__ import annotations

from pathlib import Path


class DoraError(Exception):
    """An error with a message meant for the user, not a stack trace."""


class CaptureError(DoraError, ValueError):
    """A capture folder that does not follow CAPTURE_FORMAT.md."""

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


class Cancelled(DoraError):
    """Raised from a progress callback when the user cancelled a job."""


def check_cancel(cancel) -> None:
    """The one cancellation check (a threading.Event or None), called between units of work: per batch of patches
    while sampling, per iteration in the fits, per stage in the pipeline."""
    if cancel is not None and cancel.is_set():
        raise Cancelled()
