"""Closed-loop servo runs: build the diagram, simulate, record the trajectory and deviations.

The diagram is the station and its servo loop (servo/builder.py: ground truth, estimator,
controller, recorder; Meshcat drawing), sampled once per control step by a
:class:`TrajectoryRecorder`. ``RunServo`` writes, into a folder that
holds no earlier run (or with ``overwrite``),

- ``trajectory.csv``: one row per control step, appended and flushed as the step is made; columns
  ``step,t_s``, then ``bs_``, ``est_``, ``true_``, ``err_`` and ``u_`` 6-vectors (mm, deg), then
  ``force_n`` (the magnitude of the TacTip's hydroelastic contact force; empty if not recorded),
  then ``feature`` (the feature the step servoed on: it changes where a feature switch switched);
- ``summary.json``: written (atomically) when the run starts, with ``status: running``, and again
  at its end: the status, mean and standard deviation of each ground-truth component over the run
  (and after the settling steps), the contact path length and, if any, what ended the run.

A run that fails (an unreachable pose, a lost ground truth, a faulted arm) keeps every step made
before the failure, and the error names what went wrong. SIGINT or SIGTERM stops the run at the
end of the step (:class:`StopRequest`): no further command, the driver closed, the summary says
which signal. A run on a recorded video ends when the video does (``ended_by``). Without an object
in the station (a real rig whose stimulus is not modelled) there is no ground truth: the ``true_``
columns are empty.
"""

from __future__ import annotations

import json
import logging
import shutil
import subprocess
from pathlib import Path
from typing import Optional

import numpy as np
from pydrake.geometry import Meshcat
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Diagram

from pbts_drake.core.features import Feature, resolve_feature
from pbts_drake.core.outputs import (
    RUN_FILES,
    CheckOutputPath,
    LineWriter,
    OpenNew,
    PrepareRunFolder,
    RewriteInPlace,
    WriteAtomically,
)
from pbts_drake.core.pose import COMPONENTS, UNITS, to_transform
from pbts_drake.core.threads import SetComputeThreads
from pbts_drake.servo.builder import BuildServoDiagram, ModelDir
from pbts_drake.servo.scenario import EstimatorName, PoseNet, Scenario
from pbts_drake.servo.stop_request import StopRequest
from pbts_drake.station.make_station import MakeMeshcat, StationVisualizer
from pbts_drake.tactip.config import DOME_RADIUS_MM
from pbts_drake.tactip.tactip_camera import CameraStreamEnded

logger = logging.getLogger(__name__)

SETTLING_STEPS = 10


def _stats(values: np.ndarray) -> dict[str, dict[str, Optional[float]]]:
    out = {}
    for i, (c, u) in enumerate(zip(COMPONENTS, UNITS)):
        column = values[:, i] if len(values) else np.array([])
        column = column[~np.isnan(column)]
        out[f"{c}_{u}"] = {
            "mean": float(column.mean()) if len(column) else None,
            "std": float(column.std()) if len(column) else None,
        }
    return out


def _contact_points(recorded: dict[str, np.ndarray]) -> np.ndarray:
    """Contact-frame origins in B (m) from the measured and true poses; NaN where unknown."""
    points = []
    for bs, true in zip(recorded["bs"], recorded["true"]):
        if np.any(np.isnan(true)):
            points.append(np.full(3, np.nan))
        else:
            points.append((to_transform(bs) @ to_transform(true).inverse()).translation())
    return np.array(points).reshape(-1, 3)


def _rows(recorded: dict[str, np.ndarray], rows: slice) -> dict[str, np.ndarray]:
    return {key: value[rows] for key, value in recorded.items()}


def _switch_summary(scenario: Scenario, recorded: dict[str, np.ndarray]) -> tuple[dict, Optional[int]]:
    """The ``switch`` part of a switched run's summary, and the step it switched at (None if not)."""
    switch = scenario.experiment.switch
    switched = np.flatnonzero(recorded["feature"] == switch.to.name) if len(recorded["t"]) else np.array([])
    step = int(switched[0]) if len(switched) else None
    explore = _rows(recorded, slice(0, step))
    explore_depth = explore["true"][:, 2] - resolve_feature(scenario.experiment.feature).reference[2]
    out = {"from": scenario.experiment.feature.name, "to": switch.to.name, "step": step,
           "t_s": float(recorded["t"][step]) if step is not None else None,
           "explore_path_length_mm": float(np.nansum(np.linalg.norm(np.diff(
               _contact_points(explore), axis=0), axis=1)) * 1e3) if len(explore["t"]) > 1 else 0.0,
           "explore_max_abs_depth_error_mm": (float(np.nanmax(np.abs(explore_depth)))
                                               if np.isfinite(explore_depth).any() else None),
           # The ground truth's edge x at the switch: how far inside (< 0) the edge the sensor was.
           "edge_x_at_switch_mm": (float(recorded["true"][step, 0])
                                   if step is not None and np.isfinite(recorded["true"][step, 0]) else None)}
    return out, step


def Summarize(scenario: Scenario, feature: Feature, recorded: dict[str, np.ndarray],
              error: Optional[str], ended_by: Optional[str] = None) -> dict:
    """The summary.json content: deviation statistics and path figures.

    Under a feature switch the statistics are those of the feature switched to, over the steps
    from the switch on (settling counted from it), and ``switch`` says when it switched and how
    the exploration went; a run that never switched is summarised as the exploration."""
    steps_recorded = int(len(recorded["t"]))
    switch = None
    if scenario.experiment.switch is not None and "feature" in recorded:
        switch, step = _switch_summary(scenario, recorded)
        if step is not None:
            feature, recorded = resolve_feature(scenario.experiment.switch.to), _rows(recorded, slice(step, None))
    true = recorded["true"]
    points = _contact_points(recorded)
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1) if len(points) > 1 else np.array([])
    reference = feature.reference
    settled = true[SETTLING_STEPS:]
    deviation = true - reference  # per-component deviation from the reference
    summary = {
        "feature": feature.name,
        "estimator": EstimatorName(scenario.experiment.estimator),
        "model": str(ModelDir(scenario, feature)) if isinstance(scenario.experiment.estimator, PoseNet) else None,
        "object": scenario.station.objects[0].file if scenario.station.objects else None,
        "reference": reference.tolist(),
        "steps_requested": scenario.experiment.steps,
        "steps_recorded": steps_recorded,
        "completed": error is None and steps_recorded == scenario.experiment.steps,
        "error": error,
        "ended_by": ended_by,
        "predicted_components": list(feature.predicted_components),
        "ground_truth": _stats(true),
        "ground_truth_after_settling": _stats(settled),
        "settling_steps": SETTLING_STEPS,
        "deviation_from_reference_after_settling": _stats(deviation[SETTLING_STEPS:]),
        "max_abs_depth_error_after_settling_mm": (
            float(np.nanmax(np.abs(settled[:, 2] - reference[2]))) if np.isfinite(settled[:, 2]).any() else None),
        "steps_without_ground_truth": int(np.isnan(true).any(axis=1).sum()) if scenario.station.objects else None,
        "contact_path_length_mm": float(np.nansum(steps) * 1e3),
        "force_n": ({"mean": float(np.mean(recorded["force"])), "std": float(np.std(recorded["force"]))}
                    if "force" in recorded and len(recorded["force"]) else None),
    }
    summary.update(_loop_closure(points))
    if switch is not None:
        summary["switch"] = switch
    return summary


def _loop_closure(points: np.ndarray, leave_mm: float = 20.0, return_mm: float = 2.0) -> dict:
    """Whether the contact path came back to its start after leaving it by ``leave_mm``."""
    out = {"start_to_end_mm": None, "loop_closed_at_step": None, "loop_closure_mm": None}
    if len(points) < 2 or np.any(np.isnan(points[0])):
        return out
    distance = np.linalg.norm(points - points[0], axis=1) * 1e3
    if not np.isnan(distance[-1]):
        out["start_to_end_mm"] = float(distance[-1])
    left = np.flatnonzero(distance > leave_mm)
    if len(left):
        after = distance[left[0]:]
        out["loop_closure_mm"] = float(np.nanmin(after))
        back = np.flatnonzero(after < return_mm)
        if len(back):
            out["loop_closed_at_step"] = int(left[0] + back[0])
    return out


def WriteDiagram(diagram: Diagram, path: Path, overwrite: bool = False) -> Path:
    """Writes Drake's Graphviz picture of ``diagram``: SVG where Graphviz's ``dot`` exists, else .dot."""
    path = Path(path)
    dot_text = diagram.GetGraphvizString(max_depth=2)
    dot = shutil.which("dot")
    if path.suffix.lower() == ".svg" and dot:
        result = subprocess.run([dot, "-Tsvg"], input=dot_text.encode(), capture_output=True)
        if result.returncode == 0:
            CheckOutputPath(path, overwrite)
            return WriteAtomically(path, result.stdout)
        logger.warning("graphviz failed (%s); writing the .dot source instead", result.stderr.decode().strip())
    elif path.suffix.lower() == ".svg":
        logger.warning("graphviz 'dot' not found; writing the .dot source next to %s", path)
    target = path if path.suffix.lower() == ".dot" else path.with_suffix(".dot")
    CheckOutputPath(target, overwrite)
    return WriteAtomically(target, dot_text)


def _status(error: Optional[str], ended_by: Optional[str], signal_name: Optional[str], completed: bool) -> str:
    if signal_name:
        return "interrupted"
    if error:
        return "failed"
    return "completed" if completed else "ended"


class TooDeepError(RuntimeError):
    """The sensor went deeper into the object than its dome is deep: the arm is pressing the
    sensor's body into it."""


def _check_depth(log, dome_depth_mm: float) -> None:
    """Ends the run where the newest step's true depth passes the dome's, whatever the estimate
    says (a soft object or a lost edge may press past the skin's travel for a few steps; no
    sensor survives the dome's depth)."""
    true = log.Last("true")
    if true is not None and true[2] < -dome_depth_mm:
        raise TooDeepError(f"step {len(log) - 1}: the sensor is {-true[2]:.1f} mm into the object, past its "
                           f"dome's depth of {dome_depth_mm:g} mm")


def _WriteFinalSummary(path: Path, summary: dict) -> None:
    """The run's summary, in place of its ``running`` one. On a full disk it goes into the blocks
    the running summary holds (its essentials if the whole does not fit), so the file never stays
    ``running``; the error is then the run's too."""
    try:
        WriteAtomically(path, json.dumps(summary, indent=2))
    except OSError as e:
        summary["status"] = "failed"
        summary["error"] = summary.get("error") or str(e)
        essentials = {key: summary.get(key) for key in ("status", "error", "steps_requested", "steps_recorded")}
        RewriteInPlace(path, json.dumps(summary, indent=2), json.dumps(essentials))
        logger.error("%s; wrote the summary in place", e)


def RunServo(scenario: Scenario, out_dir: Path, *, meshcat: Optional[Meshcat] = None,
             html_path: Optional[Path] = None, diagram_path: Optional[Path] = None,
             progress: bool = False, overwrite: bool = False, realtime: bool = False) -> dict:
    """Runs ``scenario.experiment.steps`` control steps, recording into ``out_dir`` (module docstring).

    The folder is checked (and an earlier run in it refused unless ``overwrite``) before the arm
    moves; ``realtime`` paces the simulation to the wall clock (to watch it in Meshcat). Returns the
    summary; ``summary["signal"]`` names a SIGINT/SIGTERM that stopped the run."""
    out_dir = PrepareRunFolder(out_dir, RUN_FILES, overwrite)
    SetComputeThreads(torch_threads=getattr(scenario.experiment.estimator, "threads", None))
    for path in (html_path, diagram_path):
        if path is not None:
            CheckOutputPath(path, overwrite)
    if html_path is not None and meshcat is None:
        meshcat = MakeMeshcat()
    summary_path = out_dir / "summary.json"
    servo = BuildServoDiagram(scenario, meshcat)  # moves nothing yet
    simulator = Simulator(servo.diagram)
    context = simulator.get_mutable_context()
    log = servo.GetLog(context)
    with OpenNew(out_dir / "trajectory.csv") as trajectory_csv:
        log.WriteTo(LineWriter(trajectory_csv, out_dir / "trajectory.csv"))
        WriteAtomically(summary_path, json.dumps(
            Summarize(scenario, servo.feature, log.Recorded(), None) | {"status": "running"}, indent=2))
        if meshcat is not None:
            target = to_transform(scenario.station.start_pose).translation()
            meshcat.SetCameraPose(target + np.array([0.45, -0.55, 0.3]), target)
        if diagram_path is not None:
            WriteDiagram(servo.diagram, diagram_path, overwrite)
        if realtime:
            simulator.set_target_realtime_rate(1.0)
        visualizer = None
        if meshcat is not None and html_path is not None:
            visualizer = StationVisualizer(servo.station)
            visualizer.StartRecording(True)
        error = ended_by = None
        period = scenario.experiment.period_sec
        dome_depth_mm = getattr(scenario.station.sensor, "dome_radius_mm", DOME_RADIUS_MM)
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=scenario.experiment.steps, desc="servo", unit="step")
        with StopRequest() as stop:
            try:
                simulator.Initialize()  # step 0, at t = 0
                _check_depth(log, dome_depth_mm)
                if bar is not None:
                    bar.update()
                for k in range(1, scenario.experiment.steps):
                    if stop.signal is not None:
                        break
                    simulator.AdvanceTo(k * period)
                    _check_depth(log, dome_depth_mm)
                    if bar is not None:
                        bar.update()
            except CameraStreamEnded as e:  # a recorded video has no more frames: the run is over
                ended_by = str(e)
                logger.info("servo run ended at t = %.3f s: %s", context.get_time(), ended_by)
            except KeyboardInterrupt:
                error = "KeyboardInterrupt: stopped in the middle of a step (a second signal)"
                logger.error("servo run stopped at t = %.3f s: %s", context.get_time(), error)
            except Exception as e:  # noqa: BLE001 -- the run ends, but what was recorded is kept
                error = f"{type(e).__name__}: {e}"
                logger.error("servo run stopped at t = %.3f s: %s", context.get_time(), error)
            finally:
                if bar is not None:
                    bar.close()
                driver, sensor = servo.station.GetDriver(), servo.station.GetSensor()
                arm_status = driver.status
                servo.station.Close()  # a RAPID server goes back to listening; a camera is released
            signal_name = stop.signal.name if stop.signal is not None else None
    if signal_name:
        ended_by = f"interrupted by {signal_name} after {len(log)} steps"
        logger.warning("servo run %s", ended_by)
    summary = Summarize(scenario, servo.feature, log.Recorded(), error, ended_by)
    summary["status"] = _status(error, ended_by, signal_name, summary["completed"])
    summary["signal"] = signal_name
    summary["station"] = {"arm": type(driver).__name__, "sensor": type(sensor).__name__,
                          "arm_status": {"faulted": arm_status.faulted, "message": arm_status.message}}
    _WriteFinalSummary(summary_path, summary)
    if visualizer is not None:
        visualizer.StopRecording()
        visualizer.PublishRecording()
        WriteAtomically(html_path, meshcat.StaticHtml())
    return summary
