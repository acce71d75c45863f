"""The command line: argument parsing only; every command calls a library function.

Each area registers its commands in a ``commands`` module with a ``register(subparsers)``
function; :data:`COMMAND_MODULES` lists them. A command's parser sets ``func(args) -> int``.

Errors caused by input (:class:`dhmlite.errors.InputError`, missing files) print one line
on stderr naming the file or argument and exit with status 2; ``--debug`` shows the
traceback instead.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

# OpenMP workers that spin while waiting steal the main thread's core on a busy machine
# (a 2-thread batch-1 decode: 166 ms spinning, 7 ms passive, at load 14 on 2 cores). It
# only takes effect before torch is first imported, hence here; the environment wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from dhmlite import __version__
from dhmlite.errors import DhmliteError

COMMAND_MODULES = (
    "dhmlite.io.commands",  # info
    "dhmlite.synth.commands",  # synth
    "dhmlite.curate.commands",  # curate clean|select|render|template
    "dhmlite.model.commands",  # train
    "dhmlite.evaluate.commands",  # evaluate, experiments
    "dhmlite.runtime.commands",  # decode, export
    "dhmlite.view.commands",  # view
    "dhmlite.demo",  # demo
)

EXIT_INPUT = 2
#: commands that make large temporaries step after step (see dhmlite.memory)
HEAVY_COMMANDS = ("train", "evaluate", "experiments", "demo")


class _Formatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    pass


def build_parser(prog: str = "dhmlite") -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=prog,
        description=(
            "dhmlite: learn a personalised, high-resolution hand mesh from a few 3D scans of one\n"
            "hand and pose it in real time from 3D joint positions (DeepHandMesh-Lite).\n\n"
            "Every command runs on the embedded synthetic subject: start with `dhmlite demo`."
        ),
        formatter_class=_Formatter,
    )
    parser.add_argument("--version", action="version", version=f"dhmlite {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars, warnings only")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", title="commands")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name == name:  # an area not built yet
                continue
            raise
        module.register(sub, _Formatter)
    return parser


def main(argv: list[str] | None = None, prog: str = "dhmlite") -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()  # `curate X` is `dhmlite curate X`; its help says so
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO, format="%(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_INPUT if args.command is None and argv else 0
    if args.command in HEAVY_COMMANDS:
        from dhmlite.memory import keep_freed_memory

        keep_freed_memory()
    try:
        return int(args.func(args) or 0)
    except (DhmliteError, FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError) as e:
        if args.debug:
            raise
        msg = str(e) if isinstance(e, DhmliteError) else f"{getattr(e, 'filename', '') or ''}: {e.strerror or e}"
        print(f"{prog}: error: {msg}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


def _sub_main(command: str) -> int:
    return main([command, *sys.argv[1:]], prog=command)


def curate_main() -> int:
    """The ``curate`` console script: the same as ``dhmlite curate``."""
    return _sub_main("curate")


def train_main() -> int:
    """The ``train`` console script: the same as ``dhmlite train``."""
    return _sub_main("train")


if __name__ == "__main__":
    sys.exit(main())
