"""The ``torchtrack`` command line: one module per subcommand, each with
``add_parser(subparsers)`` and ``run(args) -> int``.

Exit codes: 0 success, 1 a failure the message explains (bad input file, no
person found, ...), 2 bad command-line usage (argparse, or a :class:`UsageError`),
130 interrupted (Ctrl-C; ``track`` keeps what it tracked, see ``--resume``).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from ..errors import TorchtrackError



class UsageError(TorchtrackError):
    """Options that cannot work together or with the inputs given (exit code 2)."""


SUBCOMMANDS = ("synth", "calibrate", "build-db", "track", "track-many", "export", "benchmark", "convert", "demo")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="torchtrack",
        description="Personalised full-body depth tracking: shape from two depth images, "
                    "a per-actor pose database, real-time tracking, evaluation.",
        epilog="Run `torchtrack <command> --help` for a command's options and an example.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="command")
    for name in SUBCOMMANDS:
        importlib.import_module(f".{name.replace('-', '_')}", __name__).add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from ..runtime import keep_freed_memory

    keep_freed_memory()
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except UsageError as exc:
        print(f"torchtrack {args.command}: usage error: {exc}", file=sys.stderr)
        return 2
    except TorchtrackError as exc:
        print(f"torchtrack {args.command}: error: {exc}", file=sys.stderr)
        return 1
