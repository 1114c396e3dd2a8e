"""``pbts bench``: the speed figures of the servo loop (not tests: nothing here asserts a time)."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path
import time
from typing import Callable

import numpy as np
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator

from pbts_drake.features import resolve_feature
from pbts_drake.paths import scenarios_file
from pbts_drake.pose import from_transform, to_transform
from pbts_drake.scenario import LoadScenario, Scenario
from pbts_drake.station import MakeKinematics, MakeStation
from pbts_drake.systems.pbts_controller import PbtsController


def _best_of(repeats: int, run: Callable[[], float]) -> float:
    return min(run() for _ in range(max(1, repeats)))


def _controller_update_us(repeats: int, n: int = 2000) -> float:
    controller = PbtsController(resolve_feature("edge"), 0.1, RigidTransform())
    context = controller.CreateDefaultContext()
    measured = controller.GetInputPort("X_BS_measured")
    estimate = controller.GetInputPort("X_FS_estimated")
    measured.FixValue(context, to_transform([350, 0, 197, 0, 0, 0]))
    poses = [to_transform([0.1 * (i % 7), 0, -3 + 0.01 * i, 1, -1, 0.1 * i]) for i in range(n)]
    def run() -> float:
        start = time.perf_counter()
        for X in poses:  # a new estimate each update (no cached result), as in the loop
            estimate.FixValue(context, X)
            controller.EvalUniquePeriodicDiscreteUpdate(context)
        return (time.perf_counter() - start) / n * 1e6
    return _best_of(repeats, run)


def _ik_us(repeats: int, n: int = 500) -> float:
    kinematics = MakeKinematics(Scenario().station)
    q = kinematics.Solve(to_transform([350, 0, 197, 0, 0, 0]), np.radians([0, 10, 20, 0, 60, 0]))
    targets = [to_transform([350 + 0.1 * i, 0, 197, 0, 0.05 * i, 0]) for i in range(n)]

    def run() -> float:
        q_now = q.copy()
        start = time.perf_counter()
        for X in targets:
            q_now = kinematics.Solve(X, q_now)
        return (time.perf_counter() - start) / n * 1e6
    return _best_of(repeats, run)


def _driver_step_ms(scenario: Scenario, repeats: int, steps: int = 50) -> float:
    """Wall time of the station alone for one control period after a new 1 mm command."""
    def run() -> float:
        station = MakeStation(scenario.station)
        simulator = Simulator(station)
        context = simulator.get_mutable_context()
        command = station.GetInputPort("irb120.X_BS_command")
        start_pose = np.array(scenario.station.start_pose)
        command.FixValue(context, to_transform(start_pose))
        simulator.Initialize()
        period = scenario.experiment.control_period_sec
        start = time.perf_counter()
        for k in range(1, steps + 1):
            command.FixValue(context, to_transform(start_pose + [k, 0, 0, 0, 0, 0]))
            simulator.AdvanceTo(k * period)
        return (time.perf_counter() - start) / steps * 1e3
    return _best_of(repeats, run)


def _servo_step_ms(scenario: Scenario, repeats: int, record: bool = True) -> float:
    """Wall time per control step of a servo run (``record``: with ground truth and the recorder)."""
    from pbts_drake.experiments.servo import BuildServoDiagram

    def run() -> float:
        servo = BuildServoDiagram(scenario, record=record)
        simulator = Simulator(servo.diagram)
        simulator.Initialize()
        start = time.perf_counter()
        simulator.AdvanceTo((scenario.experiment.steps - 1) * scenario.experiment.control_period_sec)
        return (time.perf_counter() - start) / scenario.experiment.steps * 1e3
    return _best_of(repeats, run)


def _sensor_fps(object_file: str, object_pose6, sensor_pose6, repeats: int, n: int = 200) -> float:
    """Processed TacTip frames per second, geometry to 128x128 image, in contact."""
    from pbts_drake.scenario import ObjectSpec
    from pbts_drake.sensor.rig import TactipRig

    rig = TactipRig([ObjectSpec(object_file, list(object_pose6))])
    poses = [to_transform(np.array(sensor_pose6) + [0.01 * (i % 50), 0, -0.01 * (i % 7), 0.1 * (i % 5), 0, 0])
             for i in range(n)]
    rig.press(poses[0])

    def run() -> float:
        start = time.perf_counter()
        for X in poses:
            rig.frame(X)
        return n / (time.perf_counter() - start)
    return max(run() for _ in range(max(1, repeats)))


def _inference(model_dir, repeats: int, mirror_average: "bool | str | None") -> tuple[float, float]:
    """PoseNet inference: ms per estimate at batch 1, estimates/s at batch 64 (one thread, as in
    the loop), on random binary images inside the circular mask of the model's training data."""
    import torch

    from pbts_drake.learning.predictor import PosePredictor
    from pbts_drake.sensor.config import ImageProcessingConfig
    from pbts_drake.sensor.image_processing import circular_mask

    torch.set_num_threads(1)
    predictor = PosePredictor(model_dir, mirror_average=mirror_average)
    rng = np.random.default_rng(0)
    size = predictor.image_size
    images = (rng.random((64, size, size)) > 0.7).astype(np.uint8) * 255
    processing = predictor.sensor.get("image_processing", {})
    images &= circular_mask(size, processing.get("mask_radius_fraction", ImageProcessingConfig().mask_radius_fraction))
    predictor.predict(images[:1])

    def one() -> float:
        start = time.perf_counter()
        for image in images:
            predictor.predict_one(image)
        return (time.perf_counter() - start) / len(images) * 1e3

    def batch() -> float:
        start = time.perf_counter()
        for _ in range(5):
            predictor.predict(images)
        return 5 * len(images) / (time.perf_counter() - start)
    return min(one() for _ in range(repeats)), max(batch() for _ in range(repeats))


def _collect_rate(feature: str, samples: int = 100) -> float:
    import tempfile

    from pbts_drake.experiments.collect import Collect

    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        Collect(feature, samples, 0, Path(folder) / "data", progress=False)
        return samples / (time.perf_counter() - start)


def RunBench(repeats: int = 3) -> dict:
    """Times the pieces of the loop and returns {"machine": ..., "figures": [...]}."""

    sphere = LoadScenario(filename=scenarios_file(), scenario_name="sphere")
    disk = LoadScenario(filename=scenarios_file(), scenario_name="disk")
    # The bare loop (the issue-2 figure): no images, no force logging; then the whole station.
    bare_sphere = LoadScenario(filename=scenarios_file(), scenario_name="sphere")
    bare_sphere.station.sensor.simulate_images = False
    bare_sphere.experiment.record_contact_force = False
    dynamic = LoadScenario(filename=scenarios_file(), scenario_name="sphere_dynamic")
    dynamic.experiment.steps = 20
    figures = []

    def add(name: str, value: float, unit: str, target: str = "") -> None:
        figures.append({"name": name, "value": float(value), "unit": unit, "target": target})

    add("controller update", _controller_update_us(repeats), "us")
    add("IK solve (1 step, warm start)", _ik_us(repeats), "us")
    add("driver IK+motion per control step", _driver_step_ms(bare_sphere, repeats), "ms")
    bare_ms = _servo_step_ms(bare_sphere, repeats)
    add("oracle servo step, sphere, kinematic (no images, no force)", bare_ms, "ms", "<= 2 ms")
    sphere_ms = _servo_step_ms(sphere, repeats)
    add("oracle servo step, sphere, kinematic, with TacTip frames + force", sphere_ms, "ms")
    disk_ms = _servo_step_ms(disk, repeats)
    add("oracle servo step, disk edge, kinematic, with TacTip frames + force", disk_ms, "ms")
    dynamic_ms = _servo_step_ms(dynamic, 1)
    add("oracle servo step, sphere, dynamic", dynamic_ms, "ms")
    add("TacTip frames/s, sphere (primitive)",
        _sensor_fps("package://pbts_drake/objects/sphere.sdf", [0, 0, 0, 0, 0, 0], [0, 0, 147, 0, 0, 0], repeats),
        "frames/s", ">= 500")
    add("TacTip frames/s, head (11k-triangle mesh)",
        _sensor_fps("package://pbts_drake/objects/head.sdf", [0, 0, 0, 0, 0, 0], [0, 0, 47.01, 0, 0, 0], repeats),
        "frames/s", ">= 200")
    from pbts_drake.paths import models_dir

    add("collection, surface", _collect_rate("surface"), "samples/s", ">= 100")
    for feature in ("surface", "edge"):
        model = models_dir() / feature
        if not (model / "model.pt").is_file():
            continue
        per_image, per_second = _inference(model, repeats, mirror_average=False)
        add(f"PoseNet inference ({feature}), batch 1", per_image, "ms/image", "<= 2 ms")
        add(f"PoseNet inference ({feature}), batch 64", per_second, "images/s")
        per_estimate, _ = _inference(model, repeats, mirror_average=None)
        add(f"PoseNet estimate ({feature}), as the loop makes it (the model's test-time mirroring)", per_estimate, "ms")
        if feature == "surface":
            per_estimate, _ = _inference(model, repeats, mirror_average=True)
            add(f"PoseNet estimate ({feature}), averaged over all four mirrors (mirror_average: true)",
                per_estimate, "ms")
        meta = json.loads((model / "meta.json").read_text())
        wall = (meta.get("metrics") or {}).get("train_wall_time_s") or meta.get("train_wall_time_s")
        if wall:
            add(f"PoseNet training wall time ({feature}, shipped model)", float(wall) / 60, "min", "<= 15 min")
        learned = LoadScenario(filename=scenarios_file(), scenario_name="sphere" if feature == "surface" else "disk")
        learned.experiment.estimator = "posenet"
        learned.experiment.record_contact_force = False
        learned.experiment.steps = 60
        add(f"learned servo step ({feature}; the loop alone: sensor, PoseNet, controller, kinematic arm)",
            _servo_step_ms(learned, repeats, record=False), "ms", "<= 3.5 ms")
        add(f"learned servo step ({feature}), with the ground truth and the recorder of a servo run",
            _servo_step_ms(learned, repeats), "ms")
        learned.experiment.estimator_threads = 2
        add(f"learned servo step ({feature}), the loop alone, PoseNet on 2 threads (estimator_threads: 2)",
            _servo_step_ms(learned, repeats, record=False), "ms", "<= 3.5 ms")
        learned.experiment.estimator_threads = 1
        learned.experiment.mirror_average = False
        add(f"learned servo step ({feature}), the loop alone, one image per estimate (no test-time mirroring)",
            _servo_step_ms(learned, repeats, record=False), "ms", "<= 3.5 ms")
        if feature == "surface":
            learned.experiment.mirror_average = True
            add(f"learned servo step ({feature}), the loop alone, averaged over all four mirrors",
                _servo_step_ms(learned, repeats, record=False), "ms")
    return {
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "cpus": os.cpu_count()},
        "control_period_sec": sphere.experiment.control_period_sec,
        "interpolation_period_sec": sphere.station.driver.interpolation_period_sec,
        "figures": figures,
    }


def _rss_mib() -> float:
    """This process's resident memory now (Linux /proc), MiB."""
    resident_pages = int(Path("/proc/self/statm").read_text().split()[1])
    return resident_pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def Soak(steps: int = 10_000, scenario_name: str = "disk", samples: int = 20, progress: bool = False) -> dict:
    """Runs the learned loop alone (as on a robot) for ``steps`` control steps in one simulation
    and samples its resident memory: a leak shows as growth after the warm-up.

    The disk's edge is a closed loop, so the servo goes round it for as long as it runs."""
    scenario = LoadScenario(filename=scenarios_file(), scenario_name=scenario_name)
    scenario.experiment.estimator = "posenet"
    scenario.experiment.steps = steps
    from pbts_drake.experiments.servo import BuildServoDiagram

    servo = BuildServoDiagram(scenario, record=False)
    simulator = Simulator(servo.diagram)
    period = scenario.experiment.control_period_sec
    rss = [(0, _rss_mib())]
    start = time.perf_counter()
    simulator.Initialize()
    checkpoints = np.linspace(0, steps - 1, samples + 1).astype(int)[1:]
    if progress:
        from tqdm import tqdm
        checkpoints = tqdm(checkpoints, desc="soak", unit="checkpoint")
    for k in checkpoints:
        simulator.AdvanceTo(k * period)
        rss.append((int(k) + 1, _rss_mib()))
    wall = time.perf_counter() - start
    X_BS = servo.station.GetOutputPort("irb120.X_BS_measured").Eval(
        servo.station.GetMyContextFromRoot(simulator.get_context()))
    warm = rss[len(rss) // 10]  # after a tenth of the run: caches and allocator pools are filled
    return {
        "scenario": scenario_name, "steps": steps, "wall_s": wall, "ms_per_step": wall / steps * 1e3,
        "rss_mib": {"start": rss[0][1], "after_warm_up": warm[1], "end": rss[-1][1],
                    "growth_after_warm_up": rss[-1][1] - warm[1]},
        "rss_samples": [{"step": k, "rss_mib": m} for k, m in rss],
        "final_sensor_pose_mm_deg": from_transform(X_BS).round(3).tolist(),
    }
