"""``pbts rapid-emulator``: serve the RAPID server emulator until Ctrl-C.

``main(argv)`` parses ``--host`` (default 127.0.0.1, loopback only), ``--port`` (default 5000; 0
picks a free port) and ``--time-scale`` (default 1.0: moves take real time), starts a
:class:`~pbts_drake.abb.rapid_emulator.RapidEmulator`, logs its address and serves until
interrupted (Ctrl-C or SIGTERM). It returns an exit status and never calls ``sys.exit``.

``--inject offset_pose|offset_joints|freeze_joints`` arms one of the emulator's reading faults from
the end of the ``--inject-after``-th move on (the driver's move to the start pose is the first),
with ``--offset-mm X,Y,Z`` (offset_pose), ``--joint`` and ``--offset-deg`` (offset_joints): a
dry run of the driver's read-back plausibility check.

To hook it into the ``pbts`` command as a subcommand: ``add_arguments(subparser)``, then
``run(args)`` with the parsed namespace (the caller configures logging).
"""

from __future__ import annotations

import argparse
import logging
import threading
from typing import Optional, Sequence

from pbts_drake.apps import emulator_cli

#: The faults ``--inject`` arms (the emulator's reading faults; a copy, so that parsing needs no Drake).
INJECTABLE = ("offset_pose", "offset_joints", "freeze_joints")

logger = logging.getLogger("pbts.rapid_emulator")


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Adds the emulator's arguments to ``parser`` and returns it."""
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to listen on (default 127.0.0.1, loopback only)")
    parser.add_argument("--port", type=int, default=5000, help="TCP port (default 5000; 0 picks a free port)")
    parser.add_argument("--time-scale", type=float, default=1.0,
                        help="multiplies every move's duration (1 = real time, 0 = instantaneous)")
    parser.add_argument("--inject", choices=INJECTABLE, metavar="FAULT",
                        help=f"a reading fault: the joints read back contradict the arm ({'|'.join(INJECTABLE)})")
    parser.add_argument("--inject-after", type=int, default=0, metavar="MOVES",
                        help="--inject holds from the end of this many moves on (default 0: at once)")
    parser.add_argument("--offset-mm", type=_offset_mm, metavar="X,Y,Z",
                        help="--inject offset_pose: where the reading puts the sensor, mm in B (default 0,30,0)")
    parser.add_argument("--joint", type=int, help="--inject offset_joints: the joint, 1..6 (default 1)")
    parser.add_argument("--offset-deg", type=float, help="--inject offset_joints: the offset (default 1.2 deg)")
    return parser


def _offset_mm(text: str) -> tuple[float, float, float]:
    values = [float(v) for v in text.split(",")]
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z (mm), got {text!r}")
    return tuple(values)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pbts rapid-emulator",
        description="Emulate the IRC5's RAPID socket server with the IRB 120 model, for dry runs.")
    add_arguments(parser)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging (every command)")
    return parser


def run(args: argparse.Namespace, stop_event: Optional[threading.Event] = None) -> int:
    """Serves until Ctrl-C (or until ``stop_event`` is set); returns 0, or 2 on bad arguments or a busy port."""
    if not args.time_scale >= 0:
        logger.error("--time-scale must be >= 0, got %g", args.time_scale)
        return 2
    if not 0 <= args.port <= 65535:
        logger.error("--port must be in 0..65535, got %d", args.port)
        return 2
    options = {"after_moves": args.inject_after, "offset_mm": args.offset_mm, "joint": args.joint,
               "offset_deg": args.offset_deg}
    if args.inject is None and (args.inject_after or any(v is not None for v in list(options.values())[1:])):
        logger.error("--inject-after, --offset-mm, --joint and --offset-deg go with --inject")
        return 2

    # The stop signals are handled from here on: a SIGTERM even before the ready line ends it cleanly.
    with emulator_cli.stop_signals(stop_event) as stop:
        from pbts_drake.abb.rapid_emulator import RapidEmulator
        from pbts_drake.station.make_station import Irb120ModelOf

        logger.info("building the IRB 120 model ...")
        emulator = RapidEmulator(args.host, args.port, time_scale=args.time_scale, model=Irb120ModelOf())
        if args.inject is not None:
            try:
                emulator.inject(args.inject, **{k: v for k, v in options.items() if v is not None})
            except ValueError as e:
                logger.error("--inject %s: %s", args.inject, e)
                return 2
        return emulator_cli.serve(emulator, (args.host, args.port), stop,
                                  "RAPID emulator serving on %s:%d; press Ctrl-C to stop", logger)


def main(argv: Optional[Sequence[str]] = None, stop_event: Optional[threading.Event] = None) -> int:
    """``pbts rapid-emulator [--host H] [--port P] [--time-scale S] [--inject FAULT ...] [-v]``; returns the
    exit status."""
    return emulator_cli.main(build_parser, run, argv, stop_event)
