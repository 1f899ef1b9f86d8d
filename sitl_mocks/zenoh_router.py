"""A Zenoh router as a process (zenoh-python in router mode), a stand-in for ``zenohd``.

``python -m sitl_mocks.zenoh_router --listen tcp/127.0.0.1:PORT [--config FILE]`` opens a
session in router mode and prints ``READY <endpoint,...>`` once it listens; it runs until
SIGTERM / SIGINT. ``--config`` is a JSON file with the keys of the mission config's
``[zenoh]`` table (TLS, usrpwd dictionary, access_control, raw ``config`` keys); relative
paths in it are taken from its folder.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Sequence

from adapters.errors import AdapterError
from adapters.zenoh_session import exposure_warning, open_session, settings_from_flags
from planner.errors import InputError

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    """Run the router until a signal; returns the exit code."""
    p = argparse.ArgumentParser(prog="python -m sitl_mocks.zenoh_router",
                                description="A Zenoh router (zenoh-python, router mode).")
    p.add_argument("--listen", action="append", default=[], metavar="EP",
                   help="endpoint to listen on (repeatable), e.g. tcp/127.0.0.1:7447")
    p.add_argument("--connect", action="append", default=[], metavar="EP",
                   help="another router to connect to (repeatable)")
    p.add_argument("--config", metavar="FILE", help="JSON file of [zenoh] keys")
    args = p.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        settings = settings_from_flags("router", args.listen, args.connect, args.config)
        warning = exposure_warning(settings)
        if warning:
            print(f"zenoh_router: warning: {warning}", file=sys.stderr, flush=True)
        session = open_session(settings, source=args.config or "zenoh router flags")
    except (InputError, AdapterError) as e:
        print(f"zenoh_router: error: {e}", file=sys.stderr)
        return 2
    print(f"READY {','.join(settings.get('listen', []))}", flush=True)
    try:
        stop.wait()
    finally:
        session.close()
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
