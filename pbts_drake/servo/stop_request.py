"""Ctrl-C and SIGTERM as a request to stop at the next step boundary, not mid-command.

A run on a real arm must not be cut between sending a move and recording it. Inside
``with StopRequest() as stop:`` the first SIGINT or SIGTERM only sets :attr:`StopRequest.signal`;
the loop checks it between steps, sends nothing more, closes the driver and writes its summary.
A second signal raises :class:`StopNow` (a KeyboardInterrupt) at once (the run still keeps every
recorded step). Outside the main thread (where Python cannot catch signals) it does nothing.
"""

from __future__ import annotations

import logging
import signal
import threading
from typing import Optional

logger = logging.getLogger(__name__)

HANDLED_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupted(Exception):
    """A run that stopped on a signal, with everything it made kept; ``exit_code`` is the shell's."""

    def __init__(self, received: signal.Signals, message: str):
        super().__init__(message)
        self.signal = received
        self.exit_code = 128 + int(received)


class StopNow(KeyboardInterrupt):
    """A second signal while stopping: stop at once. ``signal`` is the one that was received."""

    def __init__(self, received: signal.Signals):
        super().__init__(f"second {received.name}")
        self.signal = received


class StopRequest:
    """Records the first SIGINT/SIGTERM while active (see module docstring)."""

    def __init__(self):
        self.signal: Optional[signal.Signals] = None
        self._previous = {}

    @property
    def exit_code(self) -> int:
        """The shell's convention for a process ended by the signal: 128 + its number (130, 143)."""
        return 128 + int(self.signal) if self.signal is not None else 0

    def _handle(self, signum, frame) -> None:
        if self.signal is not None:
            raise StopNow(signal.Signals(signum))
        self.signal = signal.Signals(signum)
        logger.warning("%s: stopping at the end of this step (again to stop at once)", self.signal.name)

    def __enter__(self) -> "StopRequest":
        if threading.current_thread() is threading.main_thread():
            for s in HANDLED_SIGNALS:
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous.clear()
