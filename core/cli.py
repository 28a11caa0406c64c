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
    "job_commands",
    "reconstruct.command",
    "evaluate",
    "ict_prepare",
    "registration.commands",
]
# The training wing (dora_face.training, outside core: absent from the extension zip): make-dataset,
# train-prior, eval-prior. Imported by name so that core never imports it.
TRAINING_COMMANDS = {
    "training.procedural": ["make-dataset"],
    "training.train": ["train-prior"],
    "training.prior_eval": ["eval-prior"],
}


# Commands that live outside core and are found through this entry point group of the installed distribution
# (pyproject.toml `[project.entry-points."dora_face.commands"]`: name = "dora_face.<module>:add_commands"), so
# core never imports them. One listed here that no installed entry point provides (the extension zip, a wheel
# without benchmarks/) answers with one line.
PLUGIN_GROUP = "dora_face.commands"
PLUGIN_COMMANDS = {
    "bench": ("bench: benchmarks need a source checkout (benchmarks/ is not in the extension zip or this install). "
              "Fix: run `dora bench` in a git clone of DoRA Face Capture after `pip install -e .` there."),
}


def _add_plugin_commands(sub, missing: dict, root: str) -> None:
    from importlib.metadata import entry_points

    found = set()
    for ep in entry_points(group=PLUGIN_GROUP):
        if not ep.value.startswith(f"{root}."):
            continue  # another copy of the package (its own entry point names its own root)
        module = ep.value.partition(":")[0]
        try:
            add = ep.load()
        except ModuleNotFoundError as e:
            if not module.startswith(f"{e.name}.") and e.name != module:
                raise  # a missing dependency of the command's module, not the module itself
            continue
        add(sub)
        found.add(ep.name)
    for command, message in PLUGIN_COMMANDS.items():
        if command not in found:
            sub.add_parser(command, help="(needs a source checkout)")
            missing[command] = message


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dora", description="DoRA Face Capture: facial appearance capture at home.")
    parser.missing = {}  # training and plugin commands whose code is absent: command -> error message
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"{__package__}.{name}").add_commands(sub)
    root = __package__.rpartition(".")[0]  # dora_face
    _add_plugin_commands(sub, parser.missing, root)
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
