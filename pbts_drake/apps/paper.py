"""``pbts experiment NAME``: the paper's experiments, one command each, with their figures.

Each experiment builds its servo runs from the shipped scenarios (``paper.yaml``, ``objects.yaml``),
runs them (in worker processes, one per CPU), and writes into ``out/NAME/``:

- one folder per run (``trajectory.csv``, ``summary.json``, as ``pbts servo`` writes them);
- ``results.json``: per run the reference, whether the object was traced, why the run stopped,
  and the mean and standard deviation of each predicted component's deviation from the reference
  after the settling steps; plus the experiment's own figures of merit;
- the paper's figure(s) for it (:mod:`pbts_drake.apps.figures`).

``quick`` runs a short version of each (a few runs, a few steps) for tests and notebooks. The
learned loop (PoseNet) is the default estimator; ``estimator="oracle"`` closes the loop on the
ground truth instead, as a reference.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import multiprocessing
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np
from pydrake.common.yaml import yaml_dump_typed

from pbts_drake.core.outputs import PrepareRunFolder, RefuseEarlierRun, WriteAtomically
from pbts_drake.core.paths import scenarios_file
from pbts_drake.core.pose import COMPONENTS, PREDICTED_COMPONENTS, UNITS
from pbts_drake.servo.scenario import EstimatorName, EstimatorNamed, LoadScenario, PoseNet, Scenario

logger = logging.getLogger(__name__)

OBJECTS_FILE = scenarios_file().with_name("objects.yaml")
SETTLING_STEPS = 10  # as the servo summary's
#: Seeds of the PoseNet accuracy's fresh test sets (the shipped models were trained on others).
ACCURACY_SEEDS = (1001, 1002, 1003)


@dataclasses.dataclass
class PaperRun:
    """One servo run of an experiment: its folder name, scenario and (for a sweep) what it varies."""

    name: str
    scenario: Scenario
    swept: Optional[tuple[str, float]] = None  # (component, reference value)


@dataclasses.dataclass
class ExperimentSettings:
    """What every experiment is run with."""

    out_dir: Path
    quick: bool = False
    estimator: str = "posenet"
    jobs: int = 1
    overwrite: bool = False
    progress: bool = False
    models: Optional[Path] = None  # a folder of surface/ and/or edge/ PoseNets instead of the shipped ones

    def model_dir(self, feature: str) -> Path:
        """The PoseNet folder the experiments use for ``feature``: ``models``' own, else the shipped one."""
        from pbts_drake.core.paths import models_dir

        if self.models is not None and (self.models / feature).is_dir():
            return self.models / feature
        return models_dir() / feature


def _with_models(scenario: Scenario, ctx: ExperimentSettings) -> Scenario:
    """``scenario`` with ``ctx.models``' PoseNets for its feature (and the feature it switches to)."""
    experiment = scenario.experiment
    if ctx.models is None or not isinstance(experiment.estimator, PoseNet):
        return scenario
    experiment.estimator.model = str(ctx.model_dir(experiment.feature.name))
    if experiment.switch is not None:
        experiment.switch.model = str(ctx.model_dir(experiment.switch.to.name))
    return scenario


def _scenario(name: str, file: Path = None, *, reference=None, steps=None, estimator="posenet",
              quick_steps: Optional[int] = None, quick: bool = False) -> Scenario:
    scenario = LoadScenario(filename=file or scenarios_file(), scenario_name=name)
    scenario.experiment.estimator = EstimatorNamed(estimator)
    if reference is not None:
        scenario.experiment.feature.reference = [float(v) for v in reference]
    if steps is not None:
        scenario.experiment.steps = steps
    if quick and quick_steps is not None:
        scenario.experiment.steps = min(scenario.experiment.steps, quick_steps)
    return scenario.validate()


def _run_one(job: tuple[str, str, str, bool]) -> dict:
    """Worker: runs one scenario (as YAML text, so that it crosses a process boundary) into a folder."""
    from pbts_drake.servo.run import RunServo

    name, yaml_text, out_dir, overwrite = job
    scenario = LoadScenario(data=yaml_text)
    try:
        summary = RunServo(scenario, Path(out_dir), overwrite=overwrite)
    except ValueError as e:  # e.g. an unreachable start: the run is recorded as not traced
        summary = {"status": "failed", "error": str(e), "steps_recorded": 0}
    return {"name": name, "summary": summary}


def _map(function: Callable, jobs: list, ctx: ExperimentSettings, what: str) -> list:
    """``function`` over ``jobs``, in ``ctx.jobs`` spawned worker processes (in order)."""
    if ctx.jobs <= 1 or len(jobs) <= 1:
        return [function(job) for job in jobs]
    with multiprocessing.get_context("spawn").Pool(min(ctx.jobs, len(jobs))) as pool:
        results = pool.imap(function, jobs)
        if ctx.progress:
            from tqdm import tqdm
            results = tqdm(results, total=len(jobs), desc=what, unit="run")
        return list(results)


def MaxAbsDeviation(folder: Path, reference: list[float], predicted,
                       first_step: int = 0) -> dict[str, Optional[float]]:
    """Per predicted component, the largest |true - reference| from ``first_step`` on, after the settling steps."""
    from pbts_drake.apps.plots import ReadTrajectory

    path = folder / "trajectory.csv"
    data = ReadTrajectory(path) if path.is_file() else {}
    out = {}
    for c, u, r in zip(COMPONENTS, UNITS, reference):
        if c in predicted:
            values = data.get(f"true_{c}_{u}", np.array([]))[first_step + SETTLING_STEPS:] - r
            values = values[np.isfinite(values)]
            out[f"{c}_{u}"] = float(np.max(np.abs(values))) if len(values) else None
    return out


def _run_result(run: PaperRun, summary: dict, folder: Path) -> dict:
    """The results.json entry of one run (see module docstring). A run that switched features is
    judged on the feature it switched to, from the switch on."""
    feature = run.scenario.experiment.feature.name
    deviation = summary.get("deviation_from_reference_after_settling") or {}
    reference = list(run.scenario.experiment.feature.reference)
    switch, first_step = summary.get("switch"), 0
    if switch is not None and switch["step"] is not None:
        from pbts_drake.core.features import resolve_feature

        feature, first_step = switch["to"], switch["step"]
        reference = list(resolve_feature(run.scenario.experiment.switch.to).reference)
    predicted = PREDICTED_COMPONENTS[feature]
    result = {
        "name": run.name,
        "folder": str(folder),
        "object": run.scenario.station.objects[0].file if run.scenario.station.objects else None,
        "feature": feature,
        "vertical": bool(getattr(run.scenario.experiment.feature, "vertical", False)),
        "estimator": EstimatorName(run.scenario.experiment.estimator),
        "reference": reference,
        "swept": {"component": run.swept[0], "value": run.swept[1]} if run.swept else None,
        "steps_requested": run.scenario.experiment.steps,
        "steps_recorded": summary.get("steps_recorded", 0),
        "traced": summary.get("status") == "completed",
        "status": summary.get("status"),
        "stopped_by": summary.get("error") or summary.get("ended_by"),
        "deviation_after_settling": {k: v for k, v in deviation.items() if k.split("_")[0] in predicted},
        "true_after_settling": {k: v for k, v in (summary.get("ground_truth_after_settling") or {}).items()
                                if k.split("_")[0] in predicted},
        "max_abs_deviation_after_settling": MaxAbsDeviation(folder, reference, predicted, first_step),
        "contact_path_length_mm": summary.get("contact_path_length_mm"),
        "loop_closed_at_step": summary.get("loop_closed_at_step"),
        "loop_closure_mm": summary.get("loop_closure_mm"),
    }
    if run.scenario.experiment.switch is not None:
        result["switch"] = switch
    return result


def RunServoSet(runs: list[PaperRun], folder: Path, ctx: ExperimentSettings) -> list[dict]:
    """Runs ``runs`` into ``folder/<run name>/``; returns their results.json entries."""
    jobs = [(r.name, yaml_dump_typed(_with_models(r.scenario, ctx)), str(folder / r.name), ctx.overwrite)
            for r in runs]
    done = {d["name"]: d["summary"] for d in _map(_run_one, jobs, ctx, folder.name)}
    return [_run_result(r, done[r.name], folder / r.name) for r in runs]


# --- the experiments ----------------------------------------------------------------------------


def _sphere_directions(ctx: ExperimentSettings) -> list[PaperRun]:
    phis = range(0, 360, 90 if ctx.quick else 45)
    return [PaperRun(f"phi_{phi:03d}", _scenario("sphere", reference=[math.cos(math.radians(phi)),
                                                                      math.sin(math.radians(phi)), -3, 0, 0, 0],
                                                 steps=80, estimator=ctx.estimator, quick_steps=20, quick=ctx.quick),
                     ("phi", float(phi))) for phi in phis]


def _sphere_yaw(ctx: ExperimentSettings) -> list[PaperRun]:
    return [PaperRun(f"phi_{phi:03d}", _scenario("sphere", reference=[math.cos(math.radians(phi)),
                                                                      math.sin(math.radians(phi)), -3, 0, 0, 2],
                                                 steps=185, estimator=ctx.estimator, quick_steps=20, quick=ctx.quick),
                     ("phi", float(phi))) for phi in ((0, 180) if ctx.quick else (0, 90, 180, 270))]


#: The sweeps of the paper's Figs 10 (sphere) and 13 (disk): reference component -> values.
SPHERE_SWEEPS = {"z": [-4.0, -3.5, -3.0, -2.5, -2.0], "alpha": [-10.0, -5.0, 0.0, 5.0, 10.0],
                 "beta": [-10.0, -5.0, 0.0, 5.0, 10.0]}
DISK_SWEEPS = {"x": [-3.0, -2.0, -1.0, 0.0, 1.0, 2.0], "z": [-4.0, -3.0, -2.0], "gamma": [-10.0, 0.0, 10.0]}


def _sweep(name: str, base: list[float], sweeps: dict, steps: int, ctx: ExperimentSettings,
           quick_steps: int) -> list[PaperRun]:
    runs = []
    for component, values in sweeps.items():
        if ctx.quick:
            values = [values[0], values[-1]]
        for value in values:
            reference = list(base)
            reference[COMPONENTS.index(component)] = value
            runs.append(PaperRun(f"r{component}_{value:+g}", _scenario(
                name, reference=reference, steps=steps, estimator=ctx.estimator, quick_steps=quick_steps,
                quick=ctx.quick), (component, value)))
    return runs


def _sphere_sweeps(ctx: ExperimentSettings) -> list[PaperRun]:
    return _sweep("sphere", [1, 0, -3, 0, 0, 0], {k: v for k, v in SPHERE_SWEEPS.items()
                                                   if not ctx.quick or k == "z"}, 60, ctx, 20)


def _disk(ctx: ExperimentSettings) -> list[PaperRun]:
    return [PaperRun("disk", _scenario("disk", steps=360, estimator=ctx.estimator, quick_steps=40, quick=ctx.quick))]


def _disk_sweeps(ctx: ExperimentSettings) -> list[PaperRun]:
    return _sweep("disk", [0, 1, -3, 0, 0, 0], {k: v for k, v in DISK_SWEEPS.items() if not ctx.quick or k == "x"},
                  360, ctx, 40)


def _objects(names: list[str], ctx: ExperimentSettings, *, vertical: bool = False,
             quick_steps: int = 40) -> list[PaperRun]:
    runs = []
    for name in names[:1] if ctx.quick else names:
        scenario = _scenario(name, OBJECTS_FILE, estimator=ctx.estimator, quick_steps=quick_steps, quick=ctx.quick)
        if vertical:
            scenario.experiment.feature.vertical = True
            scenario.validate()
        runs.append(PaperRun(name, scenario))
    return runs


PLANAR_EDGES = ["volute", "teardrop", "clover", "spiral"]


def _mounting_offset(ctx: ExperimentSettings) -> list[PaperRun]:
    """The disk with a 1.5 deg mounting error the arm does not know, and with it calibrated; with
    the oracle (the sensor exactly normal: the precession is the error's alone) and the estimator."""
    runs = []
    for estimator in dict.fromkeys(("oracle", ctx.estimator)):
        for name, calibrated in (("uncalibrated", False), ("calibrated", True)):
            scenario = _scenario("disk", steps=360, estimator=estimator, quick_steps=60, quick=ctx.quick)
            scenario.station.mount.mounting_offset = list(MOUNTING_ERROR)
            if calibrated:
                scenario.station.mount.tcp_calibration = list(MOUNTING_ERROR)
            runs.append(PaperRun(f"{estimator}_{name}", scenario.validate()))
    return runs


MOUNTING_ERROR = [0.0, 0.0, 0.0, 1.5, 0.0, 0.0]  # mm, deg: a roll of the TacTip on the flange

#: Velocity control's slide speeds (mm/s) tried on the sphere and the disk.
VELOCITY_SPEEDS = (10.0, 20.0, 40.0, 80.0)
#: The path each run covers (mm), after 10 settling steps: the sphere's arc of the discrete run,
#: once round the disk (the arm's reach and joint 6's range end the paths a little further on).
VELOCITY_PATHS_MM = {"sphere": 80.0, "disk": 350.0}


def _velocity(name: str, ctx: ExperimentSettings) -> list[PaperRun]:
    """The discrete loop and velocity control at each of :data:`VELOCITY_SPEEDS` over the same path."""
    from pbts_drake.servo.scenario import WithVelocityControl

    path = VELOCITY_PATHS_MM[name]
    discrete = _scenario(name, steps=int(path) + SETTLING_STEPS, estimator=ctx.estimator, quick_steps=30,
                         quick=ctx.quick)
    runs = [PaperRun("discrete", discrete)]
    for speed in VELOCITY_SPEEDS[1:2] if ctx.quick else VELOCITY_SPEEDS:  # each speed over the same path
        runs.append(PaperRun(f"speed_{speed:g}", WithVelocityControl(discrete, speed_mm_s=speed, same_path=True),
                             ("speed", speed)))
    return runs


#: The deviations velocity control must keep within the discrete loop's: the depth, and an edge's
#: horizontal position.
VELOCITY_CRITERIA = ("z_mm", "x_mm")


#: The turntable of ``moving-disk``: its speed, and its axis's offset from the disk's centre (mm, along B's x).
TURNTABLE_SPEED_DEG_S = 2.0
TURNTABLE_OFFSET_MM = 20.0


#: The constant twist of ``moving-disk``: the disk sliding along B's x (mm/s).
SLIDE_SPEED_MM_S = 1.0


def _moving_disk(ctx: ExperimentSettings) -> list[PaperRun]:
    """The disk at rest, turning on a turntable whose axis is off its centre (so its rim moves),
    and sliding at a constant twist."""
    from pbts_drake.station.config import ConstantTwist, Turntable

    runs = []
    for name in ("static", f"turntable_{TURNTABLE_SPEED_DEG_S:g}_deg_s", f"sliding_{SLIDE_SPEED_MM_S:g}_mm_s"):
        scenario = _scenario("disk", steps=360, estimator=ctx.estimator, quick_steps=60, quick=ctx.quick)
        pose = scenario.station.objects[0].pose
        if name.startswith("turntable"):
            scenario.station.objects[0].motion = Turntable(TURNTABLE_SPEED_DEG_S,
                                                           [pose[0] + TURNTABLE_OFFSET_MM, pose[1]])
        elif name.startswith("sliding"):
            scenario.station.objects[0].motion = ConstantTwist([SLIDE_SPEED_MM_S, 0.0, 0.0], [0.0, 0.0, 0.0])
        runs.append(PaperRun(name, scenario.validate()))
    return runs


#: The starts of ``explore-then-trace``: (run name, scenario, its file, start offset from the
#: object's top-face origin (x, y mm in B), heading of the exploration (deg about B's z), steps).
EXPLORE_STARTS = (
    ("disk_centre_0deg", "disk", None, (0.0, 0.0), 0.0, 420),
    ("disk_offcentre_135deg", "disk", None, (-15.0, 10.0), 135.0, 430),
    ("clover_centre_0deg", "clover", OBJECTS_FILE, (0.0, 0.0), 0.0, 440),
)


def _explore_then_trace(ctx: ExperimentSettings) -> list[PaperRun]:
    """From inside a flat top, explore along the sensor's x until the edge detector sees the rim,
    then trace the rim all the way round."""
    from pbts_drake.core.features import FeatureConfig
    from pbts_drake.servo.scenario import EXPLORE_REFERENCE, FeatureSwitchConfig

    runs = []
    for name, base, file, (dx, dy), heading, steps in EXPLORE_STARTS[:2] if ctx.quick else EXPLORE_STARTS:
        scenario = _scenario(base, file, steps=steps, estimator=ctx.estimator, quick_steps=90, quick=ctx.quick)
        edge = scenario.experiment.feature
        x, y, z = scenario.station.objects[0].pose[:3]
        scenario.station.start_pose = [x + dx, y + dy, z - 3.0, 0.0, 0.0, heading]
        scenario.experiment.feature = FeatureConfig(name="surface", reference=list(EXPLORE_REFERENCE))
        scenario.experiment.switch = FeatureSwitchConfig(to=FeatureConfig(name="edge", reference=edge.reference))
        runs.append(PaperRun(name, scenario.validate()))
    return runs


def FastestWithinDiscrete(runs: list[dict]) -> Optional[float]:
    """The fastest traced velocity run whose largest depth (and, on an edge, horizontal) deviation
    after settling is within the discrete run's, or None."""
    discrete = next((r for r in runs if r["name"] == "discrete"), None)
    if discrete is None:
        return None
    bound = {k: v for k, v in discrete["max_abs_deviation_after_settling"].items() if k in VELOCITY_CRITERIA}
    fastest = None
    for run in runs:
        if run["swept"] is None or not run["traced"]:
            continue
        deviation = run["max_abs_deviation_after_settling"]
        if all(deviation[k] is not None and bound[k] is not None and deviation[k] <= bound[k] for k in bound):
            fastest = max(fastest or 0.0, run["swept"]["value"])
    return fastest


@dataclasses.dataclass(frozen=True)
class PaperExperiment:
    """One of the paper's experiments: its runs, what the paper reports, and its figure."""

    name: str
    title: str
    paper: str
    runs: Optional[Callable[[ExperimentSettings], list[PaperRun]]] = None
    figure: Optional[str] = None  # name of the plotting function in figures.py
    run: Optional[Callable[[ExperimentSettings, Path], dict]] = None  # experiments that are not servo runs
    beyond_paper: bool = False  # not one of the paper's: left out of ``all`` and of docs/results.md


def _accuracy(ctx: ExperimentSettings, folder: Path) -> dict:
    """The shipped PoseNets' test MAE on fresh test sets of three seeds (the paper's Table)."""
    n = 100 if ctx.quick else 2000
    seeds = ACCURACY_SEEDS[:1] if ctx.quick else ACCURACY_SEEDS
    jobs = [(feature, seed, n, str(folder / f"{feature}_seed{seed}"), ctx.overwrite, str(ctx.model_dir(feature)))
            for feature in ("surface", "edge") for seed in seeds]
    per_set = _map(_accuracy_one, jobs, ctx, "accuracy")
    from pbts_drake.posenet.evaluate import PAPER_MAE

    results = {"n_per_set": n, "seeds": list(seeds), "sets": per_set, "features": {}}
    for feature in ("surface", "edge"):
        maes = [s["mae"] for s in per_set if s["feature"] == feature]
        mean = {k: float(np.mean([m[k] for m in maes])) for k in maes[0]}
        results["features"][feature] = {
            "mae_mean": mean, "paper_mae": PAPER_MAE[feature],
            "meets_paper": {k: mean[k] <= PAPER_MAE[feature][k] for k in mean if k in PAPER_MAE[feature]}}
    return results


def _accuracy_one(job: tuple) -> dict:
    from pbts_drake.apps.collect import Collect
    from pbts_drake.posenet.dataset import load_dataset
    from pbts_drake.posenet.evaluate import evaluate
    from pbts_drake.posenet.predictor import PosePredictor

    feature, seed, n, folder, overwrite, model = job
    data = Path(folder) / "test_data"
    Collect(feature, n, seed, data, progress=False)
    metrics = evaluate(PosePredictor(model), load_dataset(data), Path(folder), overwrite=overwrite)
    return {"feature": feature, "seed": seed, "n": metrics["n"], "mae": metrics["mae"]}


def _shear(ctx: ExperimentSettings, folder: Path) -> dict:
    """PoseNets trained with and without the unlabelled displacement, tested with it."""
    from pbts_drake.apps.shear_study import ShearStudy

    sizes = dict(n_train=60, n_val=30, n_test=40, time_limit_s=5) if ctx.quick else \
        dict(n_train=1500, n_val=500, n_test=1000, time_limit_s=150)
    return ShearStudy("surface", folder, seed=500, progress=ctx.progress, overwrite=ctx.overwrite, **sizes)


EXPERIMENTS: dict[str, PaperExperiment] = {e.name: e for e in [
    PaperExperiment("sphere-directions", "Sphere, 8 directions (Fig. 11a-c)",
                    "vertical deviation < 0.1 mm for 30 steps, drifting to ~0.4 mm; roll/pitch biased a few deg",
                    _sphere_directions, "SphereDirectionsFigure"),
    PaperExperiment("sphere-yaw", "Sphere, yaw reference 2 deg/step (Fig. 11d)",
                    "trajectories close at the apex", _sphere_yaw, "TrajectoriesFigure"),
    PaperExperiment("sphere-sweeps", "Sphere, reference sweeps (Fig. 10)",
                    "vertical deviation <~ 0.2 mm, angular <~ (5, 0) deg, each deviation linear in its reference",
                    _sphere_sweeps, "SweepFigure"),
    PaperExperiment("disk", "Disk edge (Fig. 12)",
                    "deviation <~ 0.3 mm horizontal, <~ 0.2 mm vertical, <~ 3 deg yaw", _disk, "TrajectoriesFigure"),
    PaperExperiment("disk-sweeps", "Disk edge, reference sweeps (Figs 12c, 13)",
                    "accurate and linear over r_x in [-3, 2] mm", _disk_sweeps, "SweepFigure"),
    PaperExperiment("surfaces", "Saddle, 3D wave and head surfaces (Fig. 14)", "traced",
                    lambda ctx: _objects(["saddle", "wave", "head"], ctx), "TrajectoriesFigure"),
    PaperExperiment("planar-edges", "Volute, teardrop, clover, spiral, 3D control (Fig. 15)",
                    "traced; 3D control fails at the teardrop's point and the spiral's inner tip",
                    lambda ctx: _objects(PLANAR_EDGES, ctx), "TrajectoriesFigure"),
    PaperExperiment("planar-edges-vertical", "Planar edges, the sensor kept vertical (Fig. 15)",
                    "all traced", lambda ctx: _objects(PLANAR_EDGES, ctx, vertical=True), "TrajectoriesFigure"),
    PaperExperiment("edges-3d", "Saddle, wave and lid 3D edges (Fig. 16)", "traced",
                    lambda ctx: _objects(["saddle_edge", "wave_edge", "lid"], ctx), "TrajectoriesFigure"),
    PaperExperiment("soft-brain", "Squishy brain (Fig. 14)", "traced",
                    lambda ctx: _objects(["brain"], ctx), "TrajectoriesFigure"),
    PaperExperiment("mounting-offset", "A 1.5 deg mounting error round the disk (Fig. 12c)",
                    "an apparent roll/pitch precession of the sensor as the wrist turns round the disk",
                    _mounting_offset, "MountingOffsetFigure"),
    PaperExperiment("posenet-accuracy", "PoseNet accuracy on fresh test sets (Table 3)",
                    "surface MAE z 0.1 mm, alpha 0.4, beta 0.5 deg; edge x 0.3, z 0.2 mm, alpha 1.2, beta 2.4, "
                    "gamma 4.1 deg", figure="AccuracyFigure", run=_accuracy),
    PaperExperiment("shear", "Shear insensitivity: trained with and without the displacement",
                    "training with the unlabelled displacement makes PoseNet insensitive to shear",
                    figure="ShearFigure", run=_shear),
    PaperExperiment("moving-disk", "Tracking a disk turning on a turntable, or sliding (beyond the paper)",
                    "future work: tracking moving objects", _moving_disk, "TrajectoriesFigure", beyond_paper=True),
    PaperExperiment("velocity-sphere", "Velocity control over the sphere (beyond the paper)",
                    "future work: velocity control through differential kinematics",
                    lambda ctx: _velocity("sphere", ctx), "TrajectoriesFigure", beyond_paper=True),
    PaperExperiment("explore-then-trace", "Explore a flat top, switch at its edge, trace it (beyond the paper)",
                    "future work: explore a smooth part until an edge, then trace its boundary",
                    _explore_then_trace, "TrajectoriesFigure", beyond_paper=True),
    PaperExperiment("velocity-disk", "Velocity control round the disk (beyond the paper)",
                    "future work: velocity control through differential kinematics",
                    lambda ctx: _velocity("disk", ctx), "TrajectoriesFigure", beyond_paper=True),
]}


def RunExperiment(name: str, ctx: ExperimentSettings) -> dict:
    """Runs one experiment into ``ctx.out_dir / name``; writes results.json and its figure."""
    try:
        experiment = EXPERIMENTS[name]
    except KeyError:
        raise ValueError(f"unknown experiment {name!r}; `pbts experiment --list` lists them") from None
    folder = PrepareRunFolder(ctx.out_dir / name, ["results.json"], ctx.overwrite)
    start = time.perf_counter()
    results = {"experiment": name, "title": experiment.title, "paper": experiment.paper,
               "estimator": ctx.estimator, "quick": ctx.quick,
               "models": str(ctx.models) if ctx.models is not None else "shipped"}
    if experiment.runs is not None:
        results["runs"] = RunServoSet(experiment.runs(ctx), folder, ctx)
        results["traced"] = f"{sum(r['traced'] for r in results['runs'])}/{len(results['runs'])}"
        if name.startswith("velocity-"):
            results["fastest_speed_within_discrete_mm_s"] = FastestWithinDiscrete(results["runs"])
    else:
        results.update(experiment.run(ctx, folder))
    results["wall_time_s"] = time.perf_counter() - start
    if experiment.figure:
        from pbts_drake.apps import figures

        results["figures"] = [str(p) for p in getattr(figures, experiment.figure)(results, folder, ctx.overwrite)]
    WriteAtomically(folder / "results.json", json.dumps(results, indent=2, default=float))
    logger.info("%s: %.0f s", name, results["wall_time_s"])
    return results


def RunExperiments(names: list[str], ctx: ExperimentSettings) -> dict[str, dict]:
    """Runs each of ``names`` (``all``: every one of the paper's) in turn."""
    names = [n for n, e in EXPERIMENTS.items() if not e.beyond_paper] if names == ["all"] else names
    if not ctx.overwrite:  # an earlier result is refused before any experiment runs, not after some
        for name in names:
            RefuseEarlierRun(ctx.out_dir / name, ["results.json"])
    return {name: RunExperiment(name, ctx) for name in names}
