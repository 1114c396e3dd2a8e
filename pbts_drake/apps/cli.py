"""The ``pbts`` command: servo runs, the demo and benchmarks.

Arguments are checked (poses, numbers, files, output folders, option combinations) before a
command imports Drake or torch, so a bad one is refused at once.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
from pathlib import Path
from typing import Callable, Optional, Sequence
from urllib.parse import urlparse

from pbts_drake.core.outputs import CheckResultFile, WriteResultFile

logger = logging.getLogger("pbts")


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option's help ends with its default, unless the help already says it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        unset = action.default is None or action.default is False or action.default == argparse.SUPPRESS
        if "default" in text or unset or not action.option_strings:
            return text
        return super()._get_help_string(action)


def _pose_argument(text: str) -> list[float]:
    """A pose option's value: six numbers, mm and degrees (argparse reports a bad one at once)."""
    from pbts_drake.core.pose_vector import parse_pose6

    try:
        return [float(v) for v in parse_pose6(text)]
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _number_argument(kind: type, minimum: float, what: str, exclusive: bool = False) -> Callable[[str], float]:
    """An argparse type: a finite ``kind`` number of at least (``exclusive``: above) ``minimum``."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
        if not math.isfinite(value) or value < minimum or (exclusive and value == minimum):
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}")
        return value
    parse.__name__ = what
    return parse


_count = _number_argument(int, 0, "an integer >= 0")
_positive_count = _number_argument(int, 1, "a positive integer")
_positive = _number_argument(float, 0, "a positive number", exclusive=True)


def _version() -> str:
    """``pbts --version``: this package's version and those of the libraries it runs on."""
    from importlib.metadata import PackageNotFoundError, version

    import pbts_drake

    parts = []
    for name in ("drake", "torch"):
        try:
            parts.append(f"{name} {version(name)}")
        except PackageNotFoundError:
            parts.append(f"{name} missing")
    return f"pbts {pbts_drake.__version__} ({', '.join(parts)}, Python {sys.version.split()[0]})"


def _add_servo_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario-file", type=Path, help="YAML file of scenarios (default: the shipped paper.yaml)")
    p.add_argument("--scenario-name", help="named scenario in --scenario-file (default: sphere, or disk for edges)")
    p.add_argument("--scenario-text", metavar="YAML",
                   help="a YAML snippet layered on the scenario, e.g. \"{experiment: {estimator: !PoseNet {}}}\"")
    p.add_argument("--object", help="SDF file (or package:// URI) holding one object model (default: the "
                                    "scenario's, the sphere or the disk)")
    p.add_argument("--object-pose", type=_pose_argument,
                   help="object pose in B: 'x,y,z,alpha,beta,gamma' (mm, deg; default: the scenario's, 350,0,200,0,0,0 "
                        "for the shipped sphere and disk)")
    p.add_argument("--feature", choices=["surface", "edge"], help="the feature servoed (default: the scenario's, surface)")
    p.add_argument("--start", type=_pose_argument,
                   help="initial sensor pose in B: 'x,y,z,alpha,beta,gamma' (mm, deg; default: the scenario's)")
    p.add_argument("--reference", type=_pose_argument,
                   help="reference pose F_P_R: 'x,y,z,alpha,beta,gamma' (mm, deg; default: the feature's, "
                        "1,0,-3,0,0,0 for a surface, 0,1,-3,0,0,0 for an edge)")
    p.add_argument("--vertical", action="store_true",
                   help="edge: keep the sensor vertical, the controller acting on x, z and yaw only (the paper's 2D mode)")
    p.add_argument("--steps", type=_count, help="number of control steps (default: the scenario's; under "
                                                "--control velocity with --speed, as many as slide the discrete run's path)")
    p.add_argument("--switch-to", choices=["edge"],
                   help="explore the surface (--feature surface, along the reference's x) until the edge "
                        "detector sees an edge, then trace the edge")
    p.add_argument("--edge-detector", help="--switch-to: the edge detector (a folder or a shipped network's "
                                            "name; default: the shipped edge_detector)")
    p.add_argument("--control", choices=["discrete", "velocity"],
                   help="the paper's discrete PI controller (default: the scenario's, discrete), or the same "
                        "law as a twist through differential IK, a command every tick of the arm interface")
    p.add_argument("--speed", type=_positive, metavar="MM_S",
                   help="velocity control: the slide's speed (mm/s; default: the discrete law's, 10)")
    p.add_argument("--frame-rate", type=_positive, default=60.0, metavar="HZ",
                   help="velocity control: the TacTip's frame rate, and so the estimate's")
    p.add_argument("--command-rate", type=_positive, default=250.0, metavar="HZ",
                   help="velocity control: the command rate of the simulated arm or of EGM")
    p.add_argument("--estimator", choices=["oracle", "posenet"], help="pose estimator (default: the scenario's)")
    p.add_argument("--model", help="PoseNet model: a folder, a shipped network's name (surface, edge) or "
                                   "package://pbts_drake/models/NAME (default: the shipped one for the feature)")
    p.add_argument("--mode", choices=["kinematic", "dynamic"],
                   help="simulated arm: kinematic or dynamic (default: the scenario's, kinematic)")
    p.add_argument("--lcm", help="publish the tactile image, estimate and command on this LCM URL (e.g. udpm://...; "
                                 "default: none)")
    _add_rig_arguments(p)
    p.add_argument("--seed", type=_count, help="random seed of the simulated sensor's noise (default: the "
                                              "scenario's, 0)")
    p.add_argument("--out", type=Path, default=Path("runs/servo"), help="output folder")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an earlier run's files in --out (and --html, --diagram); without it they are kept "
                        "and the run is refused")
    p.add_argument("--meshcat", action="store_true",
                   help="show the run live in Meshcat (prints the URL, and keeps serving until Enter)")
    p.add_argument("--realtime", action="store_true",
                   help="pace the simulation to the wall clock, to watch it (with --meshcat)")
    _add_meshcat_host_argument(p)
    p.add_argument("--html", type=Path, help="write a self-contained Meshcat replay to this HTML file (default: none)")
    p.add_argument("--diagram", type=Path, help="write the Diagram's picture (SVG with Graphviz, else .dot; "
                                                "default: none)")
    p.add_argument("--plot", action="store_true", help="also write deviations.png")


def _add_meshcat_host_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--meshcat-host", default=None, metavar="HOST",
                   help="the interface Meshcat listens on (default: localhost only; '*' opens it to the network, "
                        "with no authentication)")


def _meshcat(args: argparse.Namespace):
    """A Meshcat server on the loopback interface, or on ``--meshcat-host`` if asked for."""
    from pbts_drake.station.make_station import MESHCAT_HOST, MakeMeshcat

    host = args.meshcat_host or MESHCAT_HOST
    if host != MESHCAT_HOST:
        logger.warning("Meshcat listens on %s: anyone who can reach it can see and change the scene", host)
    return MakeMeshcat(host)


def _add_rig_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", help="a real (or emulated) arm: rapid://HOST:PORT (its RAPID socket server), or "
                                   "egm://HOST:PORT (the address the EGM driver binds; velocity control); "
                                   "default: the simulated arm")
    p.add_argument("--camera", metavar="SOURCE",
                   help="a real TacTip: a camera device index (0), a device path or a video file; without "
                        "it (the default) the simulated TacTip senses the simulated object")


def _apply_rig_arguments(args: argparse.Namespace, station, *, capture_on_demand: bool = False) -> None:
    """``--robot`` and ``--camera`` into the station config."""
    from pbts_drake.tactip.config import TactipCamera

    if args.robot:
        station.driver = _robot_driver(args.robot, station.driver)
    if args.camera is not None:
        source = int(args.camera) if args.camera.strip().isdigit() else args.camera
        camera = station.sensor if isinstance(station.sensor, TactipCamera) else TactipCamera()
        camera.source = source
        camera.capture_on_demand = capture_on_demand
        station.sensor = camera


def _check_file(option: str, value) -> None:
    """A file option naming a local file (not a URI) must name one that exists."""
    if value is not None and "://" not in str(value) and not Path(value).is_file():
        raise ValueError(f"cannot load {option} {value}: the file does not exist")


def _check_network(option: str, value) -> None:
    """A network option must name a folder or a shipped network (see :func:`ResolveNetworkFolder`)."""
    from pbts_drake.core.paths import ResolveNetworkFolder

    if value is not None:
        try:
            ResolveNetworkFolder(value)
        except ValueError as e:
            raise ValueError(f"{option}: {e}") from None


def _refuse_earlier_output(args: argparse.Namespace, folder: Optional[Path], names: Sequence[str],
                           files: Sequence[Optional[Path]] = ()) -> None:
    """Without ``--overwrite``, an output folder holding an earlier run's ``names`` (or an output
    file that exists) is refused before anything runs."""
    from pbts_drake.core.outputs import RefuseEarlierRun

    if getattr(args, "overwrite", False):
        return
    if folder is not None:
        RefuseEarlierRun(folder, names)
    for path in files:
        if path is not None:
            RefuseEarlierRun(path.parent, [path.name])


def _check_rig_arguments(args: argparse.Namespace) -> None:
    """``--robot`` must be a rig URL, and ``--camera`` a device index or an existing device or video."""
    if args.robot:
        _robot_address(args.robot)
    camera = args.camera
    if camera is not None and not camera.strip().isdigit() and "://" not in camera and not Path(camera).exists():
        raise ValueError(f"--camera {camera}: neither a camera index nor an existing device or video file")


def _check_servo_arguments(args: argparse.Namespace, run_files: Sequence[str]) -> None:
    """What ``pbts servo`` (and ``replay``) can tell of its arguments without Drake: the rig, files,
    networks, option pairs and the output folder."""
    _check_rig_arguments(args)
    _check_file("--object", args.object)
    _check_file("--scenario-file", args.scenario_file)
    _check_network("--model", args.model)
    _check_network("--edge-detector", args.edge_detector)
    if args.edge_detector and not args.switch_to:
        raise ValueError("--edge-detector is the feature switch's: add --switch-to edge")
    if args.mode and args.robot:
        raise ValueError("--mode applies to the simulated arm, not to --robot")
    if args.speed is not None and args.control == "discrete":
        raise ValueError("--speed sets the slide of velocity control: use --control velocity, not discrete")
    if args.control == "velocity" and args.robot and _robot_address(args.robot)[0] == "rapid":
        raise ValueError("--control velocity streams a command every tick of the arm interface: it needs the "
                         "simulated arm or --robot egm://HOST:PORT; the RAPID socket server (rapid://) takes "
                         "one move at a time (--control discrete)")
    if args.realtime and args.robot:
        raise ValueError("--realtime paces a simulation; with --robot the real arm sets the pace")
    _refuse_earlier_output(args, args.out, run_files, [args.html, args.diagram])


def _tap_lcm(scenario, url: str) -> None:
    """``--lcm URL``: the servo's taps on the station's LCM bus of that URL, added as ``servo`` if
    no bus has it (one DrakeLcm per URL)."""
    from pydrake.lcm import DrakeLcmParams

    from pbts_drake.core.config_checks import check_lcm_url

    check_lcm_url(url)
    buses = scenario.station.lcm_buses
    named = [name for name, params in buses.items() if params.lcm_url == url]
    if named:
        scenario.experiment.lcm_bus = named[0]
        return
    name = "servo" if "servo" not in buses else "servo_taps"
    buses[name] = DrakeLcmParams(lcm_url=url)
    scenario.experiment.lcm_bus = name


def scenario_from_args(args: argparse.Namespace):
    """The Scenario named by --scenario-file/--scenario-name, with --scenario-text layered on it
    and then the command-line overrides."""
    from pbts_drake.core.features import FeatureConfig
    from pbts_drake.core.paths import ResolveNetworkFolder, scenarios_file
    from pbts_drake.servo.scenario import (
        DiscretePi,
        EstimatorName,
        EstimatorNamed,
        LoadScenario,
        PoseNet,
        WithVelocityControl,
    )
    from pbts_drake.station.config import ObjectSpec

    if args.scenario_file is not None:  # a file of named scenarios, or one unnamed scenario
        scenario = LoadScenario(filename=args.scenario_file, scenario_name=args.scenario_name,
                                scenario_text=getattr(args, "scenario_text", None))
    else:
        name = args.scenario_name or ("disk" if args.feature == "edge" else "sphere")
        scenario = LoadScenario(filename=scenarios_file(), scenario_name=name, scenario_text=getattr(args, "scenario_text", None))
    if args.object:
        pose = args.object_pose or scenario.station.objects[0].pose
        scenario.station.objects = [ObjectSpec(file=str(Path(args.object).resolve()) if "://" not in args.object
                                               else args.object, pose=pose)]
    elif args.camera is not None:  # a real sensor: the stimulus is modelled only if --object names it
        scenario.station.objects = []
        if args.estimator is None:
            scenario.experiment.estimator = PoseNet()
    elif args.object_pose:
        scenario.station.objects[0].pose = args.object_pose
    if args.feature and args.feature != scenario.experiment.feature.name:
        scenario.experiment.feature = FeatureConfig(name=args.feature)
    if args.reference:
        scenario.experiment.feature.reference = args.reference
    if args.vertical:
        scenario.experiment.feature.vertical = True
    if args.start:
        scenario.station.start_pose = args.start
    if args.switch_to:
        from pbts_drake.servo.scenario import EXPLORE_REFERENCE, FeatureSwitchConfig

        if scenario.experiment.switch is None:
            scenario.experiment.switch = FeatureSwitchConfig(to=FeatureConfig(name=args.switch_to))
        if scenario.experiment.feature.reference is None and not args.reference:
            scenario.experiment.feature.reference = list(EXPLORE_REFERENCE)
    if args.edge_detector:
        if scenario.experiment.switch is None:
            raise ValueError("--edge-detector is the feature switch's: add --switch-to edge")
        scenario.experiment.switch.detector = str(ResolveNetworkFolder(args.edge_detector))
    if args.steps is not None:
        scenario.experiment.steps = args.steps
    if args.estimator is not None and args.estimator != EstimatorName(scenario.experiment.estimator):
        scenario.experiment.estimator = EstimatorNamed(args.estimator)
    if args.seed is not None:
        if not scenario.station.simulated_sensor:
            raise ValueError("--seed seeds the simulated sensor's noise: a camera (--camera) has none")
        scenario.station.sensor.seed = args.seed
    _apply_rig_arguments(args, scenario.station)
    if args.lcm:
        _tap_lcm(scenario, args.lcm)
    if args.mode:
        if not scenario.station.simulated_arm:
            raise ValueError("--mode applies to the simulated arm, not to --robot")
        scenario.station.driver.mode = args.mode
    if args.model:
        if not scenario.experiment.learned:
            if args.estimator is not None:
                raise ValueError("--model is PoseNet's: it does not go with --estimator oracle")
            scenario.experiment.estimator = PoseNet()
        scenario.experiment.estimator.model = str(ResolveNetworkFolder(args.model))
    if args.speed is not None and args.control != "velocity" and not scenario.experiment.velocity:
        raise ValueError("--speed sets the slide of velocity control: add --control velocity")
    if args.control == "velocity":  # the discrete run's path, unless --steps says otherwise
        scenario = WithVelocityControl(scenario, args.speed, args.command_rate, args.frame_rate,
                                       same_path=args.steps is None)
    elif args.control == "discrete" and scenario.experiment.velocity:
        scenario.experiment.controller = DiscretePi(period_sec=scenario.experiment.period_sec)
    elif args.speed is not None:
        scenario.experiment.controller.speed_mm_s = args.speed
    return scenario.validate()


#: ``--robot``'s schemes and their default ports.
ROBOT_PORTS = {"rapid": 5000, "egm": 6510}


def _robot_address(url: str) -> tuple[str, str, int]:
    """(scheme, host, port) of ``--robot rapid://HOST:PORT`` or ``egm://HOST:PORT``; ValueError otherwise."""
    parsed = urlparse(url)
    try:
        port = parsed.port
    except ValueError:
        port = -1
    if parsed.scheme not in ROBOT_PORTS or not parsed.hostname or port == -1 or parsed.path not in ("", "/"):
        raise ValueError(f"--robot {url!r}: expected rapid://HOST:PORT or egm://HOST:PORT")
    return parsed.scheme, parsed.hostname, port or ROBOT_PORTS[parsed.scheme]


def _robot_driver(url: str, current):
    """The driver config of ``rapid://HOST:PORT`` (the RAPID server) or ``egm://HOST:PORT`` (the
    address the EGM driver binds, where the controller's UCdevice sends)."""
    from pbts_drake.station.config import Irb120EgmDriver, Irb120RapidDriver

    scheme, host, port = _robot_address(url)
    kind = {"rapid": Irb120RapidDriver, "egm": Irb120EgmDriver}[scheme]
    driver = current if isinstance(current, kind) else kind()
    driver.host = host
    driver.port = port
    return driver


def _print_summary(summary: dict, out: Path) -> None:
    truth = summary["ground_truth_after_settling"]
    parts = [f"{k} {v['mean']:+.3f}±{v['std']:.3f}" for k, v in truth.items()
             if k.split("_")[0] in summary["predicted_components"] and v["mean"] is not None]
    print(f"{summary['steps_recorded']}/{summary['steps_requested']} steps, contact path "
          f"{summary['contact_path_length_mm']:.1f} mm; true pose after settling: {', '.join(parts)}")
    if summary.get("loop_closed_at_step") is not None:
        print(f"loop closed at step {summary['loop_closed_at_step']}")
    print(f"wrote {out / 'trajectory.csv'} and {out / 'summary.json'}")


def cmd_servo(args: argparse.Namespace) -> int:
    from pbts_drake.core.outputs import RUN_FILES

    _check_servo_arguments(args, RUN_FILES)
    from pbts_drake.apps.plots import PlotDeviations
    from pbts_drake.servo.run import RunServo

    scenario = scenario_from_args(args)
    for path in (args.html, args.diagram):
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
    meshcat = None
    if args.meshcat or args.html:
        meshcat = _meshcat(args)
        if args.meshcat:
            print(f"Meshcat: {meshcat.web_url()}", flush=True)
    summary = RunServo(scenario, args.out, meshcat=meshcat, html_path=args.html, diagram_path=args.diagram,
                       progress=sys.stderr.isatty(), overwrite=args.overwrite, realtime=args.realtime)
    if args.plot:
        PlotDeviations(args.out / "trajectory.csv", args.out / "deviations.png", summary)
    _print_summary(summary, args.out)
    if summary["signal"]:
        print(f"the run was interrupted ({summary['signal']}): {summary['steps_recorded']} steps kept",
              file=sys.stderr)
        return _signal_exit_code(summary["signal"])
    if args.html:
        print(f"wrote {args.html}")
    if summary["ended_by"]:
        print(f"the run ended: {summary['ended_by']}")
    if args.meshcat:
        _serve_until_enter(meshcat)
    if summary["error"]:
        print(f"error: the run stopped early: {summary['error']}", file=sys.stderr)
        return 1
    return 0


def _serve_until_enter(meshcat) -> None:
    """Keeps Meshcat serving the finished run until Enter (or the end of standard input)."""
    print(f"Meshcat is still serving {meshcat.web_url()}: press Enter to close it", flush=True)
    try:
        input()
    except (EOFError, KeyboardInterrupt, OSError):  # no input to wait for (e.g. < /dev/null)
        pass


def _signal_exit_code(name: str) -> int:
    """The shell's exit status of a process ended by the signal ``name`` (130 SIGINT, 143 SIGTERM)."""
    import signal

    return 128 + int(signal.Signals[name])


#: The demo's runs: the shipped scenario and what it shows.
DEMO_RUNS = {"sphere": "sliding over a 150 mm-radius sphere (the surface feature)",
             "disk": "tracing the edge of a 110 mm disk (the edge feature)"}


def cmd_demo(args: argparse.Namespace) -> int:
    from pbts_drake.core.outputs import RUN_FILES

    for name in DEMO_RUNS:
        _refuse_earlier_output(args, args.out / name, RUN_FILES, [args.out / name / "replay.html"])
    print(f"pbts demo: the servo loop on the paper's sphere and disk, into {args.out} "
          "(loading Drake and the networks)", flush=True)
    from pbts_drake.apps.plots import PlotDeviations
    from pbts_drake.core.paths import models_dir, scenarios_file
    from pbts_drake.servo.run import RunServo
    from pbts_drake.servo.scenario import LoadScenario, PoseNet

    status = 0
    meshcat = _meshcat(args)
    for name, what in DEMO_RUNS.items():
        out = args.out / name
        scenario = LoadScenario(filename=scenarios_file(), scenario_name=name)
        # The learned loop where the shipped PoseNet exists, else the oracle.
        if not args.oracle and (models_dir() / scenario.experiment.feature.name / "model.pt").is_file():
            scenario.experiment.estimator = PoseNet()
        loop = "the shipped PoseNet" if scenario.experiment.learned else "the oracle (ground truth)"
        print(f"== {name}: {what}, {scenario.experiment.steps} steps on {loop} ==", flush=True)
        meshcat.Delete()
        summary = RunServo(scenario, out, meshcat=meshcat, html_path=out / "replay.html",
                           diagram_path=out / "diagram.svg" if name == "sphere" else None, overwrite=args.overwrite,
                           progress=sys.stderr.isatty())
        PlotDeviations(out / "trajectory.csv", out / "deviations.png", summary)
        _print_summary(summary, out)
        print(f"wrote {out / 'deviations.png'} and {out / 'replay.html'}")
        if summary["signal"]:
            return _signal_exit_code(summary["signal"])
        status |= bool(summary["error"])
    return int(status)


def cmd_render(args: argparse.Namespace) -> int:
    from pbts_drake.core.outputs import RENDER_FILES

    _check_file("--object", args.object)
    _refuse_earlier_output(args, args.out, RENDER_FILES)
    from pbts_drake.apps.sensor_images import RenderSensor
    from pbts_drake.station.config import ObjectSpec

    obj = args.object if "://" in args.object else str(Path(args.object).resolve())
    spec = ObjectSpec(file=obj, pose=args.object_pose)
    frame = RenderSensor(spec, args.pose, args.out, slide_from6=args.slide_from, seed=args.seed,
                         overwrite=args.overwrite)
    state = "in contact" if frame.in_contact else "no contact"
    print(f"{state}, deepest indentation {frame.indentation_max * 1e3:.3f} mm; wrote "
          f"{args.out / 'raw.png'}, {args.out / 'tactile.png'} and {args.out / 'markers.csv'}")
    return 0


def cmd_sensor_panel(args: argparse.Namespace) -> int:
    from pbts_drake.apps.sensor_images import SensorPanel

    print(f"wrote {SensorPanel(args.out, seed=args.seed)}")
    return 0


def cmd_collect(args: argparse.Namespace) -> int:
    _check_rig_arguments(args)
    _check_file("--object", args.object)
    if args.curved and (args.robot or args.camera is not None or args.object):
        raise ValueError("--curved is the simulated collection's; with --robot, --camera or --object "
                         "the stimulus is --object")
    if (args.robot or args.camera is not None) and not args.object:
        raise ValueError("collecting on a real rig needs the stimulus: --object STIMULUS.sdf --object-pose POSE")
    if args.object_pose and not args.object:
        raise ValueError("--object-pose places --object: give the stimulus's SDF file too")
    from pbts_drake.apps.collect import Collect, CollectionStation
    from pbts_drake.station.config import ObjectSpec

    station = None
    if args.object:
        station = CollectionStation(args.feature)
        file = args.object if "://" in args.object else str(Path(args.object).resolve())
        station.objects = [ObjectSpec(file=file, pose=args.object_pose or station.objects[0].pose)]
        _apply_rig_arguments(args, station, capture_on_demand=True)
        station.validate()
    meta = Collect(args.feature, args.samples, args.seed, args.out, displacement=not args.no_displacement,
                   progress=sys.stderr.isatty(), curved=args.curved, station=station, workers=args.workers,
                   ray=args.ray, randomise=args.randomise)
    print(f"{args.out}: {meta['samples']} {args.feature} samples (seed {args.seed})")
    return 0


def cmd_train_edge_detector(args: argparse.Namespace) -> int:
    from pbts_drake.posenet.edge_detector import train_edge_detector

    if args.epochs < 1:
        raise ValueError(f"--epochs must be at least 1, got {args.epochs}")
    if (args.out / "model.pt").exists() and not args.overwrite:
        raise ValueError(f"{args.out} already holds a model; give --overwrite to replace it")
    meta = train_edge_detector(args.surface, args.edge, args.val_surface, args.val_edge, args.out,
                               epochs=args.epochs, seed=args.seed)
    logger.info("edge detector in %s: validation accuracy %.4f on %d images", args.out,
                meta["validation"]["accuracy"], meta["validation"]["samples"])
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    """Collects an independent test set through the station (unless --data) and reports MAE."""
    from pbts_drake.core.paths import ResolveNetworkFolder

    model = ResolveNetworkFolder(args.model)
    if args.data is not None and not args.data.is_dir():
        raise ValueError(f"--data {args.data}: no such dataset folder")
    from pbts_drake.apps.collect import Collect
    from pbts_drake.posenet.dataset import load_dataset
    from pbts_drake.posenet.evaluate import evaluate, format_comparison
    from pbts_drake.posenet.predictor import PosePredictor

    predictor = PosePredictor(model)
    data_dir = args.data
    if data_dir is None:
        trained_on = (predictor.meta.get("dataset") or {}).get("seed")
        if trained_on is not None and int(trained_on) == args.seed:
            raise ValueError(f"--seed {args.seed} is the seed of the model's training data: "
                             "an independent test set needs another seed")
        data_dir = args.out / "test_data"
        Collect(predictor.feature, args.samples, args.seed, data_dir, progress=sys.stderr.isatty(),
                displacement=not args.no_displacement, curved=args.curved)
    metrics = evaluate(predictor, load_dataset(data_dir), args.out, overwrite=args.overwrite)
    print(f"test MAE on {metrics['n']} {predictor.feature} samples ({data_dir}):")
    print(format_comparison(metrics))
    print(f"wrote {args.out / 'metrics.json'}")
    return 0


def cmd_shear_study(args: argparse.Namespace) -> int:
    from pbts_drake.apps.shear_study import ShearStudy

    results = ShearStudy(args.feature, args.out, n_train=args.n_train, n_val=args.n_val, n_test=args.n_test,
                         seed=args.seed, config=args.config, time_limit_s=args.time_limit,
                         with_data=args.with_data, progress=sys.stderr.isatty(), overwrite=args.overwrite)
    print(f"{'component':<12}{'with':>10}{'without':>10}{'ratio':>8}   (test MAE on data with displacement)")
    for key, value in results["with_displacement"].items():
        other = results["without_displacement"][key]
        print(f"{key:<12}{value:>10.3f}{other:>10.3f}{other / max(value, 1e-12):>8.2f}")
    print(f"wrote {args.out / 'shear_study.json'}")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    _check_file("--log", args.log)
    _check_servo_arguments(args, ["replay.csv"])
    from pbts_drake.apps.replay import ReplayLog
    from pbts_drake.core.features import resolve_feature
    from pbts_drake.servo.builder import ModelDir

    scenario = scenario_from_args(args)
    model = ModelDir(scenario, resolve_feature(scenario.experiment.feature))
    result = ReplayLog(args.log, scenario, model, args.out, overwrite=args.overwrite)
    print(f"replayed {result['steps']} steps: max |estimate difference| {result['max_estimate_difference']:.2e}, "
          f"max |command difference| {result['max_command_difference']:.2e} (mm, deg); wrote {args.out / 'replay.csv'}")
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    from pbts_drake.apps.paper import EXPERIMENTS, ExperimentSettings, RunExperiments

    if args.list or not args.names:
        for name, experiment in EXPERIMENTS.items():
            print(f"{name:<24}{experiment.title}")
        print(f"{'all':<24}every one of the paper's experiments above, in turn")
        return 0
    unknown = [n for n in args.names if n != "all" and n not in EXPERIMENTS]
    if unknown:
        raise ValueError(f"unknown experiment(s) {unknown}; `pbts experiment --list` lists them")
    if args.models is not None and not any((args.models / f).is_dir() for f in ("surface", "edge")):
        raise ValueError(f"--models {args.models} holds neither a surface/ nor an edge/ model folder")
    ctx = ExperimentSettings(args.out, quick=args.quick, estimator=args.estimator, jobs=args.jobs,
                             overwrite=args.overwrite, progress=sys.stderr.isatty(), models=args.models)
    results = RunExperiments(args.names, ctx)
    for name, r in results.items():
        traced = f", traced {r['traced']}" if "traced" in r else ""
        print(f"{name}: {r['wall_time_s']:.0f} s{traced}; wrote {args.out / name / 'results.json'}")
    if args.report:
        from pbts_drake.apps.report import WriteReport

        print(f"wrote {WriteReport(args.out, args.report)}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from pbts_drake.apps.bench import RunBench, Soak

    out = CheckResultFile(args.out or Path("runs/soak.json" if args.soak else "runs/bench.json"), args.overwrite)
    if args.report is not None:
        CheckResultFile(args.report, args.overwrite)
    if args.soak:
        soak = Soak(args.soak, progress=sys.stderr.isatty())
        WriteResultFile(out, json.dumps(soak, indent=2), args.overwrite)
        rss = soak["rss_mib"]
        print(f"soak: {soak['steps']} learned-loop steps ({soak['scenario']}) in {soak['wall_s']:.0f} s, "
              f"{soak['ms_per_step']:.2f} ms/step; RSS {rss['start']:.0f} MiB at start, {rss['after_warm_up']:.0f} "
              f"after warm-up, {rss['end']:.0f} at the end ({rss['growth_after_warm_up']:+.1f} MiB after warm-up)")
        print(f"wrote {out}")
        return 0
    speed_paths = None
    if args.speed_paths:
        try:
            speed_paths = json.loads(args.speed_paths.read_text())
        except (OSError, ValueError) as error:
            raise ValueError(f"--speed-paths {args.speed_paths}: {error}") from error
    results = RunBench(repeats=args.repeats)
    WriteResultFile(out, json.dumps(results, indent=2), args.overwrite)
    width = max(len(r["name"]) for r in results["figures"])
    print(f"{'figure':<{width}}  {'value':>12}  {'first steps':>12}  unit          target")
    for r in results["figures"]:
        first = f"{r['first_steps']:>12.4g}" if "first_steps" in r else " " * 12
        print(f"{r['name']:<{width}}  {r['value']:>12.4g}  {first}  {r['unit']:<12}  {r.get('target', '')}")
    peer = results.get("peer")
    if peer and peer.get("over_learned_edge_step"):
        print(f"tactile_gym {peer['env']}: {peer['step_ms']:.2f} ms a step, "
              f"{peer['over_learned_edge_step']:.1f}x the learned edge step")
    elif not peer:
        print("tactile_gym is not installed: no peer step (docs/performance.md says how to add it)")
    print(f"wrote {out}")
    if args.report:
        from pbts_drake.apps.bench import WritePerformanceReport

        print(f"wrote {WritePerformanceReport(results, args.report, speed_paths, args.overwrite)}")
    return 0


class _Subcommands:
    """The sub-command parsers, each with the help formatter that shows defaults."""

    def __init__(self, action):
        self._action = action

    def add_parser(self, name: str, **kwargs) -> argparse.ArgumentParser:
        return self._action.add_parser(name, formatter_class=_HelpFormatter, **kwargs)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pbts", description=__doc__.split("\n\n")[0],
                                     formatter_class=_HelpFormatter)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("--version", action="version", version=_version(), help="show the versions and exit")
    sub = _Subcommands(parser.add_subparsers(dest="command", required=True))
    servo = sub.add_parser("servo", help="run the pose-based tactile servo loop (simulated or real rig)")
    _add_servo_arguments(servo)
    servo.set_defaults(func=cmd_servo)
    demo = sub.add_parser("demo", help="trace the sphere and the disk (learned loop, or --oracle)")
    demo.add_argument("--out", type=Path, default=Path("runs/demo"), help="output folder (a folder per run)")
    demo.add_argument("--oracle", action="store_true", help="close the loop on ground truth instead of PoseNet")
    demo.add_argument("--overwrite", action="store_true", help="replace an earlier demo's files in --out")
    _add_meshcat_host_argument(demo)
    demo.set_defaults(func=cmd_demo)
    render = sub.add_parser("render", help="render the simulated TacTip at a pose against an object")
    render.add_argument("--object", default="package://pbts_drake/objects/disk.sdf",
                        help="SDF file (or package:// URI) of the object (default: the disk)")
    render.add_argument("--object-pose", type=_pose_argument, default="0,0,0,0,0,0",
                        help="object pose in B (mm, deg; default 0,0,0,0,0,0: the model frame at B's origin, "
                             "where servo and collect put the shipped objects at 350,0,200,0,0,0)")
    render.add_argument("--pose", type=_pose_argument, required=True,
                        help="sensor pose in B: 'x,y,z,alpha,beta,gamma' (mm, deg)")
    render.add_argument("--slide-from", type=_pose_argument,
                        help="touch down at this pose first, then slide in contact to --pose (default: press "
                             "straight to --pose)")
    render.add_argument("--seed", type=_count, default=0, help="seed of the camera noise")
    render.add_argument("--out", type=Path, default=Path("runs/render"), help="output folder")
    render.add_argument("--overwrite", action="store_true", help="replace an earlier render's files in --out")
    render.set_defaults(func=cmd_render)
    panel = sub.add_parser("sensor-panel", help="the README figure of simulated TacTip images")
    panel.add_argument("--out", type=Path, default=Path("docs/tactip_panel.png"), help="the PNG to write")
    panel.add_argument("--seed", type=_count, default=0, help="seed of the camera noise")
    panel.set_defaults(func=cmd_sensor_panel)
    collect = sub.add_parser("collect", help="collect PoseNet training data through the station")
    collect.add_argument("--feature", choices=["surface", "edge"], required=True, help="the feature the labels are of")
    collect.add_argument("--samples", type=_positive_count, required=True,
                         help="samples the folder holds at the end (a smaller collection there is resumed)")
    collect.add_argument("--seed", type=_count, default=0, help="seed of the samples' poses and noise")
    collect.add_argument("--out", type=Path, required=True, help="the dataset folder")
    collect.add_argument("--no-displacement", action="store_true",
                         help="no unlabelled displacement (no sliding: for the shear-insensitivity comparison)")
    collect.add_argument("--curved", action="store_true",
                         help="surface: spread the samples over the flat disk and two spheres (radius 80, 250 mm)")
    collect.add_argument("--object", help="the stimulus: SDF file (or package:// URI) of one model (default: the disk)")
    collect.add_argument("--object-pose", type=_pose_argument,
                         help="the stimulus's pose in B: 'x,y,z,alpha,beta,gamma' (mm, deg; default 350,0,200,0,0,0)")
    collect.add_argument("--workers", type=_positive_count, metavar="N",
                         help="simulated station: take the samples in N local processes, a station each (the same "
                              "data for any N; default 1, with --ray the cluster's CPUs)")
    collect.add_argument("--ray", metavar="ADDRESS",
                         help="take the samples on Ray actors, a station each: 'local' starts a local cluster of "
                              "--workers CPUs; else a running cluster's address (e.g. 'auto'). Needs pbts-drake[ray]")
    collect.add_argument("--randomise", metavar="SPEC",
                         help="domain randomisation, drawn per sample: some of stiffness,pins,noise,mounting,curvature "
                              "(default levels), or a YAML file mapping those names to their levels "
                              "(see pbts_drake/apps/randomisation.py)")
    _add_rig_arguments(collect)
    collect.set_defaults(func=cmd_collect)
    from pbts_drake.apps import learning_cli as learning_cli

    train = sub.add_parser("train", help="train a PoseNet on collected data")
    learning_cli.add_train_arguments(train)
    train.set_defaults(func=learning_cli.run_train)
    detector = sub.add_parser("train-edge-detector",
                              help="train the feature switch's edge detector on surface and edge collections")
    detector.add_argument("--surface", type=Path, nargs="+", required=True, help="surface collections (no edge)")
    detector.add_argument("--edge", type=Path, nargs="+", required=True, help="edge collections")
    detector.add_argument("--val-surface", type=Path, nargs="+", required=True, help="validation surface collections")
    detector.add_argument("--val-edge", type=Path, nargs="+", required=True, help="validation edge collections")
    detector.add_argument("--out", type=Path, required=True, help="the detector folder to write")
    detector.add_argument("--epochs", type=_positive_count, default=6, help="training epochs")
    detector.add_argument("--seed", type=_count, default=0, help="seed of the training")
    detector.add_argument("--overwrite", action="store_true", help="replace a detector in --out")
    detector.set_defaults(func=cmd_train_edge_detector)
    evaluate = sub.add_parser("evaluate", help="test a PoseNet on fresh data collected through the station")
    evaluate.add_argument("--model", required=True,
                          help="trained model: a folder, a shipped network's name or package://pbts_drake/models/NAME")
    evaluate.add_argument("--samples", type=_positive_count, default=2000, help="test samples to collect")
    evaluate.add_argument("--seed", type=int, default=1000, help="seed of the test data (not the training seed)")
    evaluate.add_argument("--out", type=Path, required=True, help="folder for metrics.json, plots and the test data")
    evaluate.add_argument("--data", type=Path, help="use this test dataset instead of collecting one")
    evaluate.add_argument("--overwrite", action="store_true", help="replace an earlier evaluation in --out")
    evaluate.add_argument("--no-displacement", action="store_true", help="test data without sliding")
    evaluate.add_argument("--curved", action="store_true",
                          help="surface test data on the flat disk and two spheres (as collect --curved)")
    evaluate.set_defaults(func=cmd_evaluate)
    search = sub.add_parser("search", help="Optuna hyper-parameter search on validation loss")
    learning_cli.add_search_arguments(search)
    search.set_defaults(func=learning_cli.run_search)
    study = sub.add_parser("shear-study", help="PoseNets trained with and without the unlabelled displacement")
    study.add_argument("--feature", choices=["surface", "edge"], required=True, help="the feature of the data")
    study.add_argument("--out", type=Path, required=True, help="folder of the data, models and results")
    study.add_argument("--n-train", type=_positive_count, default=2000, help="training samples of each model")
    study.add_argument("--n-val", type=_positive_count, default=1000, help="validation samples of each model")
    study.add_argument("--n-test", type=_positive_count, default=1000, help="test samples (with displacement)")
    study.add_argument("--seed", type=_count, default=500, help="seed of the collections")
    study.add_argument("--config", choices=["cpu", "paper"], default="cpu", help="the PoseNet preset")
    study.add_argument("--time-limit", type=_positive, help="training time limit per model (s; default: none)")
    study.add_argument("--with-data", type=Path, help="an existing dataset collected with displacement")
    study.add_argument("--overwrite", action="store_true", help="replace the models and results of an earlier study")
    study.set_defaults(func=cmd_shear_study)
    replay = sub.add_parser("replay", help="re-run the estimator and controller on an LCM log of a run")
    _add_servo_arguments(replay)
    replay.add_argument("--log", type=Path, required=True, help="lcm-logger file of a `pbts servo --lcm` run")
    replay.set_defaults(func=cmd_replay, out=Path("runs/replay"))
    from pbts_drake.apps import rapid_cli

    emulator = sub.add_parser("rapid-emulator", help="serve the RAPID socket protocol for dry runs (loopback)")
    rapid_cli.add_arguments(emulator)
    emulator.set_defaults(func=rapid_cli.run)
    from pbts_drake.apps import egm_cli

    egm_emulator = sub.add_parser("egm-emulator", help="emulate the robot side of EGM joint streaming (loopback)")
    egm_cli.add_arguments(egm_emulator)
    egm_emulator.set_defaults(func=egm_cli.run)
    experiment = sub.add_parser("experiment", help="run one of the paper's experiments (--list), with its figures")
    experiment.add_argument("names", nargs="*", metavar="NAME", help="experiment(s) to run, or 'all'")
    experiment.add_argument("--list", action="store_true", help="list the experiments")
    experiment.add_argument("--quick", action="store_true", help="a short version (a few runs and steps)")
    experiment.add_argument("--estimator", choices=["posenet", "oracle"], default="posenet",
                            help="the learned loop (default) or the ground truth, as a reference")
    experiment.add_argument("--models", type=Path, metavar="DIR",
                            help="a folder of surface/ and/or edge/ PoseNets to use instead of the shipped ones "
                                 "(a feature it has no folder for keeps the shipped model)")
    experiment.add_argument("--out", type=Path, default=Path("runs/experiments"), help="output folder")
    experiment.add_argument("--jobs", type=_positive_count, default=os.cpu_count() or 1,
                            help="worker processes (default: one per CPU)")
    experiment.add_argument("--overwrite", action="store_true", help="replace an earlier experiment's files in --out")
    experiment.add_argument("--report", type=Path, help="also write the results report (e.g. docs/results.md)")
    experiment.set_defaults(func=cmd_experiment)
    bench = sub.add_parser("bench", help="time the controller, driver, servo loop and sensor")
    bench.add_argument("--out", type=Path, help="results file (default runs/bench.json, or runs/soak.json)")
    bench.add_argument("--overwrite", action="store_true",
                       help="replace a symbolic link at --out or --report (never written through)")
    bench.add_argument("--repeats", type=_positive_count, default=5, help="runs per figure; each figure is their median")
    bench.add_argument("--report", type=Path, metavar="MD", help="also write this markdown report (docs/performance.md)")
    bench.add_argument("--speed-paths", type=Path, metavar="JSON",
                       help="the alternating-runs table of the speed paths to put in the report")
    bench.add_argument("--soak", type=_positive_count, metavar="STEPS",
                       help="instead, run the learned loop for STEPS steps and report its memory (e.g. 10000)")
    bench.set_defaults(func=cmd_bench)
    return parser


#: Options whose value is a pose 6-vector, which may start with a minus sign.
POSE_OPTIONS = ("--object-pose", "--start", "--reference", "--pose", "--slide-from")


def _attach_pose_values(argv: Sequence[str]) -> list[str]:
    """``--start -1,0,...`` as ``--start=-1,0,...``: argparse would read a value that starts with a
    minus sign (and is not a single number) as an option."""
    argv = list(argv)
    out = []
    i = 0
    while i < len(argv):
        if argv[i] in POSE_OPTIONS and i + 1 < len(argv) and argv[i + 1][:1] == "-" and argv[i + 1][1:2].isdigit():
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:
    # Drake's C++ messages straight to stderr, not through Python's logging: a Ctrl-C that comes
    # while Drake logs (Meshcat's "listening" as it starts) is lost in that call otherwise.
    os.environ.setdefault("DRAKE_PYTHON_LOGGING", "0")
    try:
        args = build_parser().parse_args(_attach_pose_values(sys.argv[1:] if argv is None else argv))
    except SystemExit as e:  # --help, --version, or a bad argument (argparse has said which)
        return e.code if isinstance(e.code, int) else 2
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from pbts_drake.servo.stop_request import Interrupted

    try:
        return args.func(args)
    except Interrupted as e:  # a run stopped at a step boundary on SIGINT/SIGTERM, its record kept
        print(f"{e}", file=sys.stderr)
        return e.exit_code
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:  # e.g. an unreachable start pose
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C while loading, before a run took charge of the signal
        print("pbts: interrupted (Ctrl-C)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
