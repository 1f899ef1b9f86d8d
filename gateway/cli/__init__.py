"""The ``fieldgw`` command line.

Each sub-command lives in its own ``gateway.cli.<command>`` module that exposes
``add_parser(subparsers)``; the parser it adds sets ``func(args) -> int``.

Exit codes: 0 done, 1 mission or check failed or a runtime failure (a recording that cannot
be written, an encoding bug), 2 bad input: a bad flag, config, field file or recording, or a
link the config names that cannot be opened (one line on stderr).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from adapters import errors as aerr
from adapters.errors import AdapterError
from planner.errors import InputError

__all__ = ["main", "build_parser", "UsageError"]

#: command -> the module that defines it (``fieldgw mock VEHICLE``: ``mock_<vehicle>``). Only
#: the module of the command given is imported (a mock UGV starts without the planner);
#: tests/test_cli_inputs.py checks this table against what the modules register.
COMMANDS = {"demo": "demo", "run": "run", "simulate": "simulate", "replay": "replay",
            "inspect": "inspect", "plot": "plot", "field": "field", "ugv-bridge": "bridge",
            "ros2-bridge": "ros2_bridge", "status": "status"}
MOCKS = {"uav": "mock_uav", "ugv": "mock_ugv"}
_TOP = list(COMMANDS.values())
_MOCK = list(MOCKS.values())


class UsageError(Exception):
    """A user error found by a command (bad flag combination, missing file): exit code 2."""


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("fieldgw")
    except Exception:  # pragma: no cover - running from a source tree without install
        return "0+unknown"


class _VersionAction(argparse.Action):
    """``--version``, looked up only when asked (the package metadata's lookup took 0.1 s of
    every start, each mock vehicle's and bridge's too)."""

    def __init__(self, option_strings: Sequence[str], dest: str = argparse.SUPPRESS,
                 default: str = argparse.SUPPRESS, help: str | None = None) -> None:
        super().__init__(option_strings, dest=dest, default=default, nargs=0,
                         help=help or "show the program's version number and exit")

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: object, option_string: str | None = None) -> None:
        sys.stdout.write(f"fieldgw {_version()}\n")    # on stdout, as argparse's own
        parser.exit()


def _load(name: str) -> object | None:
    try:
        return importlib.import_module(f"gateway.cli.{name}")
    except ModuleNotFoundError as e:
        if e.name == f"gateway.cli.{name}":
            return None
        raise


def _wanted(argv: Sequence[str]) -> tuple[list[str], list[str]] | None:
    """The modules a command line needs (top level, mock), or None for all of them (no
    command, a help request at the top, or a command not in :data:`COMMANDS`)."""
    words = [a for a in argv if not a.startswith("-")]
    if not words and "--version" in argv:
        return [], []
    if not words or words[0] not in COMMANDS and words[0] != "mock":
        return None
    if words[0] != "mock":
        return [COMMANDS[words[0]]], []
    if len(words) < 2 or words[1] not in MOCKS:
        return [], _MOCK
    return [], [MOCKS[words[1]]]


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The argument parser: every command, or (given the command line) only the module of
    the command it names, so that a command does not import what the others need."""
    wanted = None if argv is None else _wanted(argv)
    top, mocks = (_TOP, _MOCK) if wanted is None else wanted
    p = argparse.ArgumentParser(
        prog="fieldgw",
        description="Field gateway for UAV-UGV robot fleets: plans coverage from what the "
                    "drone sees, drives the ground robots over Zenoh, records every message "
                    "to MCAP.")
    p.add_argument("--version", action=_VersionAction)
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    p.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name in top:
        mod = _load(name)
        if mod is not None:
            mod.add_parser(sub)  # type: ignore[attr-defined]
    mock = sub.add_parser("mock", help="run a mock vehicle (real MAVLink / Zenoh on loopback)",
                          description="Mock vehicles for tests and demos.")
    msub = mock.add_subparsers(dest="vehicle", metavar="VEHICLE")
    for name in mocks:
        mod = _load(name)
        if mod is not None:
            mod.add_parser(msub)  # type: ignore[attr-defined]
    def mock_help(_args: argparse.Namespace) -> int:
        mock.print_help()
        return 2

    mock.set_defaults(func=mock_help)
    return p


def _setup_logging(verbose: int, quiet: bool) -> None:
    level = logging.WARNING if quiet else (logging.DEBUG if verbose > 1 else logging.INFO)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
                        datefmt="%H:%M:%S", stream=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``fieldgw`` console script; returns the exit code."""
    parser = build_parser(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    _setup_logging(args.verbose, args.quiet)
    try:
        return int(args.func(args) or 0)
    except (InputError, UsageError) as e:
        print(f"fieldgw: error: {e}", file=sys.stderr)
        return 2
    except AdapterError as e:
        print(f"fieldgw: error: {e}", file=sys.stderr)
        return 1 if _runtime_failure(e) else 2
    except KeyboardInterrupt:
        print("fieldgw: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


def _runtime_failure(e: AdapterError) -> bool:
    """Ours or the machine's fault (exit 1), not the input's (exit 2): a failed recording
    write (disk full), a recording that cannot be created, a message we failed to encode."""
    write_error = getattr(aerr, "RecordWriteError", None)
    if write_error is not None and isinstance(e, write_error):
        return True
    if isinstance(e, aerr.EncodeError):
        return True
    return isinstance(e, aerr.RecordingError) and "cannot create recording" in str(e)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
