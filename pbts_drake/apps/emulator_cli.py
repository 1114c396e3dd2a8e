"""What the emulators' commands share: serving until stopped, and the stand-alone ``main``.

A command handles its stop signals from *before* it starts serving, so that a SIGTERM (or Ctrl-C)
sent as soon as it says it is serving, or even while it is still building its model, ends it
cleanly (status 0) rather than killing it:

    with emulator_cli.stop_signals(stop_event) as stop:
        ...  # build and start the emulator
        logger.info("... serving on %s:%d ...", host, port)  # the ready line, handlers in place
        emulator_cli.wait(stop)
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import threading
from typing import Callable, Iterator, Optional, Sequence

logger = logging.getLogger("pbts.emulator")

#: How often the wait for a stop wakes up (a stop event that is not a threading.Event may need it).
_POLL_S = 0.5


@contextlib.contextmanager
def stop_signals(stop_event: Optional[threading.Event] = None) -> Iterator[threading.Event]:
    """While active (when entered from the main thread), SIGTERM and Ctrl-C (SIGINT) set the stop
    event it yields (``stop_event``, or a new one) instead of ending the process; a second Ctrl-C
    after the event is set raises KeyboardInterrupt (a stop that hangs). A SIGINT the process
    ignores (a background job) stays ignored. The previous handlers come back on exit."""
    stop_event = stop_event if stop_event is not None else threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        def handler(signum, frame):
            if signum == signal.SIGINT:
                if stop_event.is_set():
                    raise KeyboardInterrupt
                logger.info("interrupted")
            else:
                logger.info("stopping on %s", signal.Signals(signum).name)
            stop_event.set()

        for sig in (signal.SIGTERM, signal.SIGINT):
            if sig == signal.SIGINT and signal.getsignal(sig) is signal.SIG_IGN:
                continue
            previous[sig] = signal.signal(sig, handler)
    try:
        yield stop_event
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def wait(stop_event) -> None:
    """Blocks until ``stop_event`` is set (anything with ``wait(timeout)``) or a KeyboardInterrupt."""
    try:
        while not stop_event.wait(_POLL_S):
            pass
    except KeyboardInterrupt:
        logger.info("interrupted")


def serve(emulator, bind: tuple[str, int], stop_event, ready: str, logger: logging.Logger = logger,
          after_stop: Optional[Callable[[], None]] = None) -> int:
    """Starts ``emulator`` (which binds ``bind``), logs ``ready`` (formatted with the host and port
    it serves on) once it serves, and serves until ``stop_event``; then stops it and calls
    ``after_stop``. Returns the exit status (2 if it cannot bind)."""
    try:
        emulator.start()
    except OSError as e:
        logger.error("cannot bind %s:%d: %s", *bind, e)
        return 2
    try:
        logger.info(ready, *emulator.address)
        wait(stop_event)
    finally:
        emulator.stop()
        if after_stop is not None:
            after_stop()
    return 0


def wait_for_stop(stop_event: Optional[threading.Event] = None) -> None:
    """Blocks until Ctrl-C, SIGTERM (when called from the main thread) or ``stop_event`` is set.

    The handlers are in place only from this call on: a command should rather enter
    :func:`stop_signals` before it says it is serving, and :func:`wait` inside it."""
    with stop_signals(stop_event) as stop:
        wait(stop)


def main(build_parser: Callable[[], argparse.ArgumentParser],
         run: Callable[[argparse.Namespace, Optional[threading.Event]], int],
         argv: Optional[Sequence[str]], stop_event: Optional[threading.Event]) -> int:
    """Parses ``argv``, configures logging unless the caller did (``-v``: debug) and returns ``run``'s status."""
    args = build_parser().parse_args(argv)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                            format="%(levelname)s %(name)s: %(message)s")
    return run(args, stop_event)
