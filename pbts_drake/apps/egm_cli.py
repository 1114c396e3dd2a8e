"""``pbts egm-emulator``: play the robot side of EGM joint streaming until Ctrl-C.

``main(argv)`` parses ``--sensor HOST:PORT`` (where the EGM driver listens; default
127.0.0.1:6510), ``--host``/``--port`` (the robot's own address, loopback by default), the cycle
(``--period-ms``), the degraded link (``--latency-ms``, ``--jitter-ms``, ``--loss``,
``--late-every``/``--late-ms``, ``--silent-after`` cycles or ``--silent-after-s``, ``--seed``)
and one injected fault (``--inject FAULT --inject-after REPLIES``, with ``--burst-cycles`` for a
loss burst and ``--delay-ms`` for a late message), starts an
:class:`~pbts_drake.abb.egm_emulator.EgmEmulator` and runs until interrupted (Ctrl-C or SIGTERM); ``--report
FILE`` then writes its counts as JSON (cycles, messages sent and lost, EgmSensor messages
received and the last one's seqno). It returns an exit status and never calls ``sys.exit``.

To hook it into the ``pbts`` command as a subcommand: ``add_arguments(subparser)``, then
``run(args)`` with the parsed namespace (the caller configures logging).
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
from pathlib import Path
from typing import Optional, Sequence

from pbts_drake.apps import emulator_cli
from pbts_drake.core.outputs import CheckResultFile, WriteResultFile

logger = logging.getLogger("pbts.egm_emulator")

#: The faults --inject arms (as EgmEmulator.inject; the emulator module is imported only to run).
FAULTS = ("loss_burst", "late", "silent", "motors_off", "mci_error", "mci_stopped", "rapid_stopped")



def _address(text: str) -> tuple[str, int]:
    host, separator, port = text.rpartition(":")
    if not separator or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT (PORT in 1..65535), got {text!r}")
    return host, int(port)


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Adds the emulator's arguments to ``parser`` and returns it."""
    parser.add_argument("--sensor", type=_address, default=("127.0.0.1", 6510), metavar="HOST:PORT",
                        help="where to send EgmRobot messages: the EGM driver's address (default 127.0.0.1:6510)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="the robot's own address, which the driver replies to (default 127.0.0.1, loopback)")
    parser.add_argument("--port", type=int, default=0, help="the robot's own UDP port (default 0: a free one)")
    parser.add_argument("--start", metavar="POSE",
                        help="the arm's start: the sensor pose in B, 'x,y,z,alpha,beta,gamma' (mm, deg; default: "
                             "the default station's start pose, as the sphere scenario's)")
    parser.add_argument("--period-ms", type=float, default=4.0, help="the EGM cycle (default 4 ms, 250 Hz)")
    parser.add_argument("--latency-ms", type=float, default=0.0, help="each message's delay after its cycle")
    parser.add_argument("--jitter-ms", type=float, default=0.0, help="a uniform jitter of +- this on the latency")
    parser.add_argument("--loss", type=float, default=0.0, help="the probability that a message is lost (0..1)")
    parser.add_argument("--late-every", type=int, default=0, metavar="N",
                        help="hold back every N-th message by --late-ms (default 0: none)")
    parser.add_argument("--late-ms", type=float, default=0.0, help="how long --late-every holds a message back")
    parser.add_argument("--silent-after", type=int, metavar="CYCLES", help="send nothing after this many cycles")
    parser.add_argument("--silent-after-s", type=float, metavar="S", help="send nothing after this many seconds")
    parser.add_argument("--inject", choices=FAULTS, metavar="FAULT",
                        help=f"one fault, after --inject-after cycles: {', '.join(FAULTS)}")
    parser.add_argument("--inject-after", type=int, default=250, metavar="REPLIES",
                        help="--inject strikes once the driver has replied this many times (default 250)")
    parser.add_argument("--burst-cycles", type=int, default=20, help="--inject loss_burst: messages lost (default 20)")
    parser.add_argument("--delay-ms", type=float, default=200.0,
                        help="--inject late: how long the message is held back (default 200 ms)")
    parser.add_argument("--report", type=Path, metavar="FILE", help="write the emulator's counts here (JSON) on exit")
    parser.add_argument("--seed", type=int, default=0, help="seed of the loss and jitter (default 0)")
    return parser


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pbts egm-emulator",
        description="Emulate the robot side of ABB EGM joint streaming with the IRB 120 model, for dry runs.")
    add_arguments(parser)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return parser


def run(args: argparse.Namespace, stop_event: Optional[threading.Event] = None) -> int:
    """Runs until Ctrl-C (or until ``stop_event`` is set); returns 0, or 2 on bad arguments or a busy port."""
    if not 0 <= args.port <= 65535:
        logger.error("--port must be in 0..65535, got %d", args.port)
        return 2
    if args.inject_after < 0 or args.burst_cycles < 1 or not args.delay_ms > 0:
        logger.error("--inject-after must be >= 0, --burst-cycles >= 1 and --delay-ms > 0")
        return 2
    if args.report is not None:
        try:
            CheckResultFile(args.report)
        except ValueError as e:
            logger.error("--report: %s", e)
            return 2

    # The stop signals are handled from here on: a SIGTERM even before the ready line ends it cleanly.
    with emulator_cli.stop_signals(stop_event) as stop:
        from pbts_drake.abb.egm_emulator import EgmEmulator
        from pbts_drake.core.kinematics import UnreachablePoseError
        from pbts_drake.core.pose import parse_pose6, to_transform
        from pbts_drake.station.make_station import Irb120ModelOf

        logger.info("building the IRB 120 model ...")
        model = Irb120ModelOf()
        if args.start:
            try:
                model.q_start = model.kinematics.Solve(to_transform(parse_pose6(args.start)), model.q_start)
            except (ValueError, UnreachablePoseError) as e:
                logger.error("--start %s: %s", args.start, e)
                return 2
        try:
            emulator = EgmEmulator(
                args.sensor, args.host, args.port, period_s=args.period_ms * 1e-3, latency_s=args.latency_ms * 1e-3,
                jitter_s=args.jitter_ms * 1e-3, loss=args.loss, late_every=args.late_every, late_s=args.late_ms * 1e-3,
                silent_after_cycles=args.silent_after, silent_after_s=args.silent_after_s, seed=args.seed, model=model)
        except ValueError as e:
            logger.error("%s", e)
            return 2
        if args.inject is not None:
            emulator.inject(args.inject, cycles=args.burst_cycles, delay_s=args.delay_ms * 1e-3,
                            after_replies=args.inject_after)

        def write_report() -> None:
            if args.report is not None:
                received = emulator.received
                WriteResultFile(args.report, json.dumps({
                    "cycles": emulator.cycles, "sent": emulator.sent, "lost": emulator.lost, "received": len(received),
                    "last_received_seqno": received[-1].seqno if received else None}, indent=2))

        sensor = "%s:%d" % args.sensor
        return emulator_cli.serve(emulator, (args.host, args.port), stop,
                                  f"EGM emulator on %s:%d sending to {sensor}; press Ctrl-C to stop", logger,
                                  write_report)


def main(argv: Optional[Sequence[str]] = None, stop_event: Optional[threading.Event] = None) -> int:
    """``pbts egm-emulator [--sensor HOST:PORT] [--period-ms MS] [--latency-ms MS] ...``; returns the exit status."""
    return emulator_cli.main(build_parser, run, argv, stop_event)


if __name__ == "__main__":
    import sys

    sys.exit(main())
