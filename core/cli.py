"""The `dora` command: one sub-command per capability, each defined next to its code.

Every module in COMMAND_MODULES exposes `add_commands(subparsers)`, which adds
its sub-commands with `set_defaults(func=...)`. User errors (DoraError) are
printed as one line with exit code 2; Ctrl-C exits with 130 after the command
has cleaned up.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .errors import Cancelled, DoraError

COMMAND_MODULES = [
    "synth",
    "bench",
    "reconstruct",
    "evaluate",
    "prior.train",
    "prior.import_prior",
    "prior.evaluate",
    "prior.procedural",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dora", description="DoRA Face Capture: facial appearance capture at home.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"{__package__}.{name}").add_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except Cancelled as e:
        print(f"dora: cancelled{': ' + str(e) if str(e) else ''}", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print("dora: cancelled by Ctrl-C", file=sys.stderr)
        return 130
    except DoraError as e:
        print(f"dora: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
