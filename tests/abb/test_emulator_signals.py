"""The emulators' commands handle their stop signals before they say they are ready.

``pbts rapid-emulator`` and ``pbts egm-emulator`` print a ready line ("... press Ctrl-C to stop");
a SIGTERM sent the moment that line is read must end the command cleanly (status 0), never kill it
(-15) because its handler was not in place yet. Each command is started several times and
signalled at once, so a handler installed after the line would show as a race.
"""

import signal
import subprocess
import sys
import threading

import pytest

from pbts_drake.apps import emulator_cli

pytestmark = pytest.mark.network

READY = "press Ctrl-C to stop"
TRIES = 3

COMMANDS = {
    "rapid-emulator": ["rapid-emulator", "--port", "0", "--time-scale", "0"],
    # Sending to a port nobody listens on: UDP, so nothing needs to answer.
    "egm-emulator": ["egm-emulator", "--sensor", "127.0.0.1:9", "--port", "0"],
}


def _start_and_stop_at_ready(args):
    """Starts ``pbts ARGS``, sends SIGTERM as soon as the ready line is read; (status, stderr)."""
    process = subprocess.Popen([sys.executable, "-m", "pbts_drake.apps.cli", *args], stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True)
    lines = []
    try:
        for line in process.stderr:
            lines.append(line)
            if READY in line:
                process.send_signal(signal.SIGTERM)
                break
        else:
            pytest.fail(f"no ready line: {''.join(lines)}")
        _, rest = process.communicate(timeout=60)
        return process.returncode, "".join(lines) + rest
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
        process.stderr.close()


@pytest.mark.slow
@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_sigterm_right_after_the_ready_line_is_a_clean_exit(command):
    for attempt in range(TRIES):
        code, stderr = _start_and_stop_at_ready(COMMANDS[command])
        assert code == 0, f"attempt {attempt + 1}: exit {code}\n{stderr}"
        assert "Traceback" not in stderr, stderr
        assert "stopped" in stderr, stderr  # the emulator was stopped, not killed


def test_signals_are_handled_from_entry_and_restored_on_exit():
    """In process: inside stop_signals a SIGTERM (and a Ctrl-C) only set the event."""
    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    with emulator_cli.stop_signals() as stop:
        signal.raise_signal(signal.SIGTERM)
        assert stop.wait(30)
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before
    event = threading.Event()
    with emulator_cli.stop_signals(event) as stop:
        assert stop is event
        if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
            signal.raise_signal(signal.SIGINT)
            assert event.wait(30)
            with pytest.raises(KeyboardInterrupt):  # a second Ctrl-C, once stopping: out
                signal.raise_signal(signal.SIGINT)
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before
