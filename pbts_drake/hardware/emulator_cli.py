"""What the emulators' commands share: serving until stopped, and the stand-alone ``main``."""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from typing import Callable, Optional, Sequence

logger = logging.getLogger("pbts.emulator")


def wait_for_stop(stop_event: Optional[threading.Event] = None) -> None:
    """Blocks until Ctrl-C, SIGTERM (when called from the main thread) or ``stop_event`` is set."""
    stop_event = stop_event if stop_event is not None else threading.Event()
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, lambda signum, frame: stop_event.set())
    try:
        while not stop_event.wait(0.5):
            pass
    except KeyboardInterrupt:
        logger.info("interrupted")
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def main(build_parser: Callable[[], argparse.ArgumentParser],
         run: Callable[[argparse.Namespace, Optional[threading.Event]], int],
         argv: Optional[Sequence[str]], stop_event: Optional[threading.Event]) -> int:
    """Parses ``argv``, configures logging unless the caller did (``-v``: debug) and returns ``run``'s status."""
    args = build_parser().parse_args(argv)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                            format="%(levelname)s %(name)s: %(message)s")
    return run(args, stop_event)
