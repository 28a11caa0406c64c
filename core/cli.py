"""The `dora` command: one sub-command per capability, each defined next to its code.

Every module in COMMAND_MODULES exposes `add_commands(subparsers)`, which adds
its sub-commands with `set_defaults(func=...)`. User errors (DoraError) are
printed as one line with exit code 2. SIGINT (Ctrl-C) and SIGTERM become
`errors.Interrupted`, so the command cleans up as on any error (a result
folder keeps its previous result: core/outdir.py), then exit 130 or 143.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import signal
import sys
import threading

from .errors import Cancelled, DoraError, Interrupted

COMMAND_MODULES = [
    "synth",
    "bench",
    "reconstruct",
    "evaluate",
    "ict_prepare",
    "prior.train",
    "prior.import_prior",
    "prior.evaluate",
    "prior.procedural",
    "registration.commands",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dora", description="DoRA Face Capture: facial appearance capture at home.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"{__package__}.{name}").add_commands(sub)
    return parser


@contextlib.contextmanager
def _signals_raise():
    """SIGINT and SIGTERM raise Interrupted in the main thread while a command runs."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise Interrupted(signum)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        with _signals_raise():
            return int(args.func(args) or 0)
    except Cancelled as e:
        print(f"dora: cancelled{': ' + str(e) if str(e) else ''}", file=sys.stderr)
        return 130
    except Interrupted as e:
        print(f"dora: stopped by {signal.Signals(e.signum).name}; cleaned up (an output folder keeps its previous "
              "result)", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print("dora: cancelled by Ctrl-C", file=sys.stderr)
        return 130
    except DoraError as e:
        print(f"dora: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
