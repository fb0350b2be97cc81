"""The SDK's command line: a thin dispatcher and the one place errors are reported.

Each group of subcommands lives in a module that exposes ``register(subparsers)``: the
SDK's own in viewer_py/commands/ (:data:`COMMAND_MODULES`); the full ``tele360`` command
line (tele360/cli.py, above viewer_py and server/) passes the server's group in too, with
an explainer for the server's errors, so that nothing here imports the server
(docs/ARCHITECTURE.md). Every subcommand's handler returns an exit code or raises.
Whatever a handler raises is turned by :func:`explain` into ONE line on stderr
(``tele360 CMD: error: ...``, saying what to do next) and an exit code from the table
below (also in docs/VIEWER.md "Exit codes"); ``--debug`` shows the traceback instead.
"""
from __future__ import annotations

import argparse
import errno
import importlib
import logging
import os
import sys
from pathlib import Path
from typing import Callable, Iterable, Optional

# The SDK's command groups, in the order of ``tele360 --help``.
COMMAND_MODULES = tuple(f"viewer_py.commands.{m}" for m in ("format_cmds", "render_cmds", "interop_cmds", "live_cmds",
                                                            "push_cmds", "publish_cmds"))

# An explainer turns an exception it knows into (exit code, one-line message), else None.
Explainer = Callable[[BaseException], Optional[tuple[int, str]]]

# Exit codes (docs/VIEWER.md "Exit codes").
EXIT_OK = 0
EXIT_ERROR = 1  # the input data or the work failed (bad recording, decode error, ...)
EXIT_USAGE = 2  # bad arguments or settings (argparse's own code too)
EXIT_FILE = 3  # a file or folder is missing, exists already, or cannot be read / written
EXIT_NETWORK = 4  # cannot connect, timed out, refused by the server, port in use
EXIT_INTERRUPTED = 130  # Ctrl-C


class CLIError(Exception):
    """An error a command reports as one line with an exit code (default EXIT_ERROR)."""

    def __init__(self, message: str, code: int = EXIT_ERROR):
        super().__init__(message)
        self.code = code


class UsageError(CLIError):
    def __init__(self, message: str):
        super().__init__(message, EXIT_USAGE)


# ---- output paths (shared by every command that writes) ------------------------------------
def output_path(path, *, force: bool = False, folder: bool = False, what: str = "output",
                can_force: bool = True) -> Path:
    """Check where a command will write before it starts working: the parent folder must
    exist; an existing target (a non-empty folder) is refused unless ``force``; a file
    target must not be a folder (and a folder target not a file). ``can_force``: the
    command has a --force flag to suggest."""
    p = Path(path)
    hint = ", or pass --force to overwrite it" if can_force else " (recordings are never overwritten)"
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise CLIError(f"cannot write {p}: the folder {parent} does not exist (create it first)", EXIT_FILE)
    if folder:
        if p.exists() and not p.is_dir():
            raise CLIError(f"{what} {p} is a file, not a folder: choose a folder name", EXIT_FILE)
        if p.is_dir() and any(p.iterdir()) and not force:
            raise CLIError(f"{what} folder {p} is not empty: choose a new folder{hint}", EXIT_FILE)
        return p
    if p.is_dir():
        raise CLIError(f"{what} {p} is a folder: give a file name", EXIT_FILE)
    if p.exists() and not force:
        raise CLIError(f"{p} exists: choose a new file name{hint}", EXIT_FILE)
    return p


def input_file(path, what: str = "recording") -> Path:
    """A file a command reads: it must exist and not be a folder (exit code 3 otherwise)."""
    p = Path(path)
    if p.is_dir():
        raise CLIError(f"{p} is a folder, not a {what} file", EXIT_FILE)
    if not p.is_file():
        raise CLIError(f"{p}: no such {what} file", EXIT_FILE)
    return p


# ---- errors -> one line + exit code ------------------------------------------------------------
def _network_types() -> tuple[type, ...]:
    types: list[type] = [ConnectionError, TimeoutError]
    try:
        import websockets

        types += [websockets.InvalidHandshake, websockets.InvalidURI, websockets.ConnectionClosed]
    except ImportError:
        pass
    return tuple(types)


def _os_message(e: OSError) -> tuple[int, str]:
    name = e.filename
    what = e.strerror or str(e)
    if e.errno == errno.EADDRINUSE:
        return EXIT_NETWORK, f"{what}: another program (maybe another tele360 serve) uses that port; " \
                             "stop it or pass --port N (--port 0 picks a free one)"
    if name is None:
        return EXIT_FILE, what
    if isinstance(e, FileExistsError):
        return EXIT_FILE, f"{name} exists: choose another name, or pass --force"
    if isinstance(e, FileNotFoundError):
        parent = Path(name).parent
        if str(parent) and not parent.exists():
            return EXIT_FILE, f"{name}: the folder {parent} does not exist"
        return EXIT_FILE, f"{name}: no such file or folder"
    if isinstance(e, PermissionError):
        return EXIT_FILE, f"{name}: permission denied (choose a folder you can write)"
    if e.errno == errno.ENOSPC:
        return EXIT_FILE, f"{name}: the disk is full"
    return EXIT_FILE, f"{name}: {what}"


def explain(e: BaseException, explainers: Iterable[Explainer] = ()) -> tuple[int, str]:
    """(exit code, one-line message) for an exception a command raised; ``explainers`` (of
    the layers above, e.g. the server's settings errors) are asked first."""
    if isinstance(e, CLIError):
        return e.code, str(e)
    for ex in explainers:
        known = ex(e)
        if known is not None:
            return known
    from .render.cameras_spec import CameraSpecError

    if isinstance(e, CameraSpecError):
        return EXIT_USAGE, str(e)
    if isinstance(e, _network_types()):
        msg = str(e) or type(e).__name__
        if isinstance(e, ConnectionRefusedError) or "Connect call failed" in msg or "[Errno 111]" in msg:
            msg += " (is the server running? start it with: tele360 serve)"
        return EXIT_NETWORK, msg
    if isinstance(e, OSError):
        return _os_message(e)
    if isinstance(e, (ValueError, KeyError, RuntimeError, MemoryError)):
        text = str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e)
        return EXIT_ERROR, text or type(e).__name__
    return EXIT_ERROR, (f"internal error: {type(e).__name__}: {e} "
                        "(run again with --debug for the traceback, and please report it)")


def one_line(text: str) -> str:
    return " ".join(str(text).split())


# ---- parser and main -------------------------------------------------------------------------
class Parser(argparse.ArgumentParser):
    """argparse, but a bad argument is one line too (not the usage block), exit code 2."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser(command_modules: Iterable[str] = COMMAND_MODULES) -> argparse.ArgumentParser:
    """The parser of every subcommand of ``command_modules`` (importable module names)."""
    parser = Parser(
        prog="tele360",
        description="Tele360 Live: encode, stream, decode and render live Gaussian telepresence streams.",
        epilog="Exit codes: 0 ok, 1 error in the data or the work, 2 bad arguments, 3 file problem, "
               "4 network problem, 130 interrupted (docs/VIEWER.md).",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error (implies -v)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in command_modules:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None, *, command_modules: Iterable[str] = COMMAND_MODULES,
         explainers: Iterable[Explainer] = ()) -> int:
    """Run one command of ``command_modules``; errors become one line and an exit code
    (:func:`explain`, asking ``explainers`` first)."""
    parser = build_parser(command_modules)
    args = parser.parse_args(argv)
    debug = args.debug or os.environ.get("TELE360_DEBUG", "") not in ("", "0")
    logging.basicConfig(level=logging.DEBUG if (args.verbose or debug) else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not getattr(args, "handler", None):
        parser.print_help()
        return EXIT_USAGE
    try:
        return int(args.handler(args) or 0)
    except BrokenPipeError:  # output piped into head & co.
        return EXIT_OK
    except KeyboardInterrupt:
        print(f"tele360 {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as e:  # noqa: BLE001 - the one place errors become messages
        if debug:
            raise
        code, msg = explain(e, explainers)
        print(f"tele360 {args.command}: error: {one_line(msg)}", file=sys.stderr)
        return code
