"""The ``tele360`` command line: a thin dispatcher.

Each group of subcommands lives in viewer_py/commands/ and exposes
``register(subparsers)``; every subcommand's handler returns an exit code.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

from .format.records import RecordError

COMMAND_MODULES = ("format_cmds", "render_cmds", "interop_cmds", "server_cmds")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tele360",
        description="Tele360 Live: encode, stream, decode and render live Gaussian telepresence streams.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(f"viewer_py.commands.{name}")
        except ModuleNotFoundError as e:
            if e.name != f"viewer_py.commands.{name}":
                raise
            continue
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not getattr(args, "handler", None):
        parser.print_help()
        return 2
    try:
        return int(args.handler(args) or 0)
    except (RecordError, ValueError, FileNotFoundError, KeyError) as e:
        print(f"tele360 {args.command}: error: {e}", file=sys.stderr)
        return 1
    except BrokenPipeError:  # output piped into head & co.
        return 0
    except KeyboardInterrupt:
        print(f"tele360 {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
