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
    "prior.import_prior",
    "registration.commands",
]
# The training wing (dora_face.training, outside core: absent from the extension zip): make-dataset,
# train-prior, eval-prior. Imported by name so that core never imports it.
TRAINING_COMMANDS = {
    "training.procedural": ["make-dataset"],
    "training.train": ["train-prior"],
    "training.prior_eval": ["eval-prior"],
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dora", description="DoRA Face Capture: facial appearance capture at home.")
    parser.missing = {}  # training commands whose package is absent: command -> error message
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"{__package__}.{name}").add_commands(sub)
    root = __package__.rpartition(".")[0]  # dora_face
    for name, commands in TRAINING_COMMANDS.items():
        try:
            module = importlib.import_module(f"{root}.{name}")
        except ModuleNotFoundError as e:
            if e.name not in (f"{root}.training", f"{root}.{name}"):
                raise  # a missing dependency of training/, not training/ itself
            for command in commands:
                sub.add_parser(command, help="(needs the training package of a source checkout)")
                parser.missing[command] = (
                    f"{command}: the training package ({name.replace('.', '/')}.py) is not installed here (the "
                    "Blender extension ships without it). Fix: run it from a source checkout (pip install -e .).")
        else:
            module.add_commands(sub)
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
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in parser.missing:  # before parsing: its options are unknown here
        print(f"dora: error: {parser.missing[argv[0]]}", file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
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
