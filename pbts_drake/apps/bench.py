"""``pbts bench``: the speed figures of the servo loop (not tests: nothing here asserts a time)."""

from __future__ import annotations

import importlib.util
import json
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator

from pbts_drake.core.features import resolve_feature
from pbts_drake.core.machine import CpuModel
from pbts_drake.core.outputs import WriteResultFile
from pbts_drake.core.paths import scenarios_file
from pbts_drake.core.pose import from_transform, to_transform
from pbts_drake.core.threads import SetComputeThreads
from pbts_drake.servo.pbts_controller import PbtsController
from pbts_drake.servo.scenario import LoadScenario, PoseNet, Scenario
from pbts_drake.station.make_station import MakeKinematics, MakeStation

#: Steps of a fresh servo diagram timed apart from the steady state (its first estimates and
#: moves warm caches, allocate and, for PoseNet, choose kernels).
FIRST_STEPS = 10


def _median_of(repeats: int, run: Callable[[], float]) -> float:
    return statistics.median(run() for _ in range(max(1, repeats)))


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
    return _median_of(repeats, run)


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
    return _median_of(repeats, run)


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
        period = scenario.experiment.period_sec
        start = time.perf_counter()
        for k in range(1, steps + 1):
            command.FixValue(context, to_transform(start_pose + [k, 0, 0, 0, 0, 0]))
            simulator.AdvanceTo(k * period)
        return (time.perf_counter() - start) / steps * 1e3
    return _median_of(repeats, run)


def _servo_step_ms(scenario: Scenario, repeats: int, record: bool = True) -> tuple[float, float]:
    """Wall time per control step of a servo run (``record``: with ground truth and the recorder):
    the medians over ``repeats`` fresh diagrams of its first :data:`FIRST_STEPS` steps and of the
    steps after them (the steady state)."""
    from pbts_drake.servo.builder import BuildServoDiagram

    period = scenario.experiment.period_sec
    steps = scenario.experiment.steps

    def run() -> tuple[float, float]:
        servo = BuildServoDiagram(scenario, record=record)
        simulator = Simulator(servo.diagram)
        simulator.Initialize()
        start = time.perf_counter()
        simulator.AdvanceTo(FIRST_STEPS * period)
        warm = time.perf_counter()
        simulator.AdvanceTo((steps - 1) * period)
        end = time.perf_counter()
        return (warm - start) / FIRST_STEPS * 1e3, (end - warm) / (steps - 1 - FIRST_STEPS) * 1e3
    runs = [run() for _ in range(max(1, repeats))]
    return statistics.median(r[0] for r in runs), statistics.median(r[1] for r in runs)


def _sensor_fps(object_file: str, object_pose6, sensor_pose6, repeats: int, n: int = 200) -> float:
    """Processed TacTip frames per second, geometry to 128x128 image, in contact."""
    from pbts_drake.station.config import ObjectSpec
    from pbts_drake.station.tactip_rig import TactipRig

    rig = TactipRig([ObjectSpec(object_file, list(object_pose6))])
    poses = [to_transform(np.array(sensor_pose6) + [0.01 * (i % 50), 0, -0.01 * (i % 7), 0.1 * (i % 5), 0, 0])
             for i in range(n)]
    rig.press(poses[0])

    def run() -> float:
        start = time.perf_counter()
        for X in poses:
            rig.frame(X)
        return n / (time.perf_counter() - start)
    return _median_of(repeats, run)


def _inference(model_dir, repeats: int, mirror_average: "bool | str | None") -> tuple[float, float]:
    """PoseNet inference: ms per estimate at batch 1, estimates/s at batch 64 (one thread, as in
    the loop), on random binary images inside the circular mask of the model's training data."""
    import torch

    from pbts_drake.posenet.predictor import PosePredictor
    from pbts_drake.tactip.config import ImageProcessingConfig
    from pbts_drake.tactip.image_processing import circular_mask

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
    return _median_of(repeats, one), _median_of(repeats, batch)


def _collect_rate(feature: str, samples: int = 100) -> float:
    import tempfile

    from pbts_drake.apps.collect import Collect

    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        Collect(feature, samples, 0, Path(folder) / "data", progress=False)
        return samples / (time.perf_counter() - start)


def Machine() -> dict:
    """What the figures were measured on."""
    from importlib.metadata import PackageNotFoundError, version

    import torch

    try:
        drake = version("drake")
    except PackageNotFoundError:  # a Drake built from source
        drake = "unknown"
    return {"cpu": CpuModel(), "cpus": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "torch": torch.__version__, "drake": drake,
            "load_average_1min": os.getloadavg()[0]}


def PeerStepMs(make_env: Callable[[], object], repeats: int, steps: int = 50) -> tuple[float, float]:
    """A gym environment's step (ms): the medians over ``repeats`` fresh environments of its
    first :data:`FIRST_STEPS` steps and of the ``steps`` after them, with random actions."""
    def run() -> tuple[float, float]:
        env = make_env()
        env.reset()
        times = []
        for _ in range(FIRST_STEPS + steps):
            action = env.action_space.sample()
            start = time.perf_counter()
            env.step(action)
            times.append(time.perf_counter() - start)
        env.close()
        return 1e3 * sum(times[:FIRST_STEPS]) / FIRST_STEPS, 1e3 * sum(times[FIRST_STEPS:]) / steps
    runs = [run() for _ in range(max(1, repeats))]
    return statistics.median(r[0] for r in runs), statistics.median(r[1] for r in runs)


#: The peer's environment timed beside our edge step: tactile_gym's TacTip edge following.
TACTILE_GYM_ENV = "edge_follow-v0"


def _tactile_gym_env() -> Optional[Callable[[], object]]:
    """A factory of tactile_gym's edge-following environment (a TacTip in PyBullet), or None
    where tactile_gym is not installed (docs/performance.md says how to install it)."""
    if importlib.util.find_spec("tactile_gym") is None:
        return None
    import gym
    import tactile_gym.rl_envs  # noqa: F401  (registers the environments)

    return lambda: gym.make(TACTILE_GYM_ENV)


def RunBench(repeats: int = 5) -> dict:
    """Times the pieces of the loop and returns {"machine": ..., "figures": [...]}: each figure
    the median over ``repeats`` runs; servo steps also with ``first_steps``, the median of a fresh
    diagram's first :data:`FIRST_STEPS` steps (the value is the steady state after them)."""
    SetComputeThreads(torch_threads=1, opencv_threads=1)

    sphere = LoadScenario(filename=scenarios_file(), scenario_name="sphere")
    disk = LoadScenario(filename=scenarios_file(), scenario_name="disk")
    # The bare loop: no images, no force logging; then the whole station.
    bare_sphere = LoadScenario(filename=scenarios_file(), scenario_name="sphere")
    bare_sphere.station.sensor.simulate_images = False
    bare_sphere.experiment.recording.contact_force = False
    dynamic = LoadScenario(filename=scenarios_file(), scenario_name="sphere_dynamic")
    dynamic.experiment.steps = 2 * FIRST_STEPS
    figures = []

    def add(name: str, value: "float | tuple[float, float]", unit: str, target: str = "") -> dict:
        figure = {"name": name, "unit": unit, "target": target}
        if isinstance(value, tuple):
            figure["first_steps"], value = float(value[0]), value[1]
        figure["value"] = float(value)
        figures.append(figure)
        return figure

    add("controller update", _controller_update_us(repeats), "us")
    add("IK solve (1 step, warm start)", _ik_us(repeats), "us")
    add("driver IK+motion per control step", _driver_step_ms(bare_sphere, repeats), "ms")
    add("oracle servo step, sphere, kinematic (no images, no force)", _servo_step_ms(bare_sphere, repeats),
        "ms", "<= 2 ms")
    add("oracle servo step, sphere, kinematic, with TacTip frames + force", _servo_step_ms(sphere, repeats), "ms")
    add("oracle servo step, disk edge, kinematic, with TacTip frames + force", _servo_step_ms(disk, repeats), "ms")
    add("oracle servo step, sphere, dynamic", _servo_step_ms(dynamic, 1), "ms")
    add("TacTip frames/s, sphere (primitive)",
        _sensor_fps("package://pbts_drake/objects/sphere.sdf", [0, 0, 0, 0, 0, 0], [0, 0, 147, 0, 0, 0], repeats),
        "frames/s", ">= 500")
    add("TacTip frames/s, head (11k-triangle mesh)",
        _sensor_fps("package://pbts_drake/objects/head.sdf", [0, 0, 0, 0, 0, 0], [0, 0, 47.01, 0, 0, 0], repeats),
        "frames/s", ">= 200")
    from pbts_drake.core.paths import models_dir

    add("collection, surface", _collect_rate("surface"), "samples/s", ">= 100")
    learned_steps = {}
    for feature in ("surface", "edge"):
        model = models_dir() / feature
        if not (model / "model.pt").is_file():
            continue
        per_image, per_second = _inference(model, repeats, mirror_average=False)
        add(f"PoseNet inference ({feature}), batch 1", per_image, "ms/image", "<= 2 ms")
        add(f"PoseNet inference ({feature}), batch 64", per_second, "images/s")
        per_estimate, _ = _inference(model, repeats, mirror_average=None)
        add(f"PoseNet estimate ({feature}), as the loop makes it (the model's test-time mirroring)", per_estimate, "ms")
        meta = json.loads((model / "meta.json").read_text())
        wall = (meta.get("metrics") or {}).get("train_wall_time_s") or meta.get("train_wall_time_s")
        if wall and "fine_tuned_from" in meta:
            add(f"PoseNet training wall time ({feature}, the shipped model's last fine-tune)", float(wall) / 60, "min")
        elif wall:
            add(f"PoseNet training wall time ({feature}, shipped model)", float(wall) / 60, "min", "<= 15 min")
        learned = LoadScenario(filename=scenarios_file(), scenario_name="sphere" if feature == "surface" else "disk")
        learned.experiment.estimator = PoseNet()
        learned.experiment.recording.contact_force = False
        learned.experiment.steps = 60
        learned_steps[feature] = add(
            f"learned servo step ({feature}; the loop alone: sensor, PoseNet, controller, kinematic arm)",
            _servo_step_ms(learned, repeats, record=False), "ms", "<= 3.5 ms")
        add(f"learned servo step ({feature}), with the ground truth and the recorder of a servo run",
            _servo_step_ms(learned, repeats), "ms")
        learned.experiment.estimator.mirror_average = False
        add(f"learned servo step ({feature}), the loop alone, one image per estimate (no test-time mirroring)",
            _servo_step_ms(learned, repeats, record=False), "ms")
        if feature == "edge":
            from pbts_drake.servo.scenario import WithVelocityControl

            learned.experiment.estimator.mirror_average = None
            velocity = WithVelocityControl(learned, speed_mm_s=20.0)
            ticks = velocity.experiment.period_sec / velocity.station.driver.interpolation_period_sec
            first, steady = _servo_step_ms(velocity, repeats, record=False)
            add("velocity loop (edge, 20 mm/s): wall time per 4 ms command tick, with the 60 fps TacTip and PoseNet",
                (first / ticks, steady / ticks), "ms", "<= 4 ms")
    peer = None
    make_peer = _tactile_gym_env()
    if make_peer is not None:
        peer_step = add(f"tactile_gym step ({TACTILE_GYM_ENV}, PyBullet TacTip)", PeerStepMs(make_peer, repeats), "ms")
        peer = {"env": TACTILE_GYM_ENV, "step_ms": peer_step["value"]}
        if "edge" in learned_steps:
            peer["over_learned_edge_step"] = peer_step["value"] / learned_steps["edge"]["value"]
    return {
        "machine": Machine(),
        "repeats": repeats,
        "control_period_sec": sphere.experiment.period_sec,
        "interpolation_period_sec": sphere.station.driver.interpolation_period_sec,
        "figures": figures,
        "peer": peer,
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
    scenario.experiment.estimator = PoseNet()
    scenario.experiment.steps = steps
    from pbts_drake.servo.builder import BuildServoDiagram

    servo = BuildServoDiagram(scenario, record=False)
    simulator = Simulator(servo.diagram)
    period = scenario.experiment.period_sec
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


def _speed_path_rows(speed_paths: list[dict]) -> list[str]:
    rows = ["| speed path | decision | sphere step (ms): with -> without it | disk step (ms): with -> without it | commit |",
            "|---|---|---|---|---|"]
    for path in speed_paths:
        cells = []
        for name in ("sphere", "disk"):
            d = path[name]
            cells.append(f"{d['with_ms']:.3f} -> {d['without_ms']:.3f} ({100 * (d['without_ms'] / d['with_ms'] - 1):+.1f} %)")
        rows.append(f"| {path['path']} | {path['decision']} | {cells[0]} | {cells[1]} | {path.get('change', '')} |")
    return rows


def WritePerformanceReport(results: dict, path: Path, speed_paths: Optional[dict] = None,
                           overwrite: bool = False) -> Path:
    """docs/performance.md from a :func:`RunBench` result, with the table of the speed paths
    judged by alternating runs (``speed_paths``: their JSON, see scripts/compare_step.py)."""
    machine = results["machine"]
    lines = ["# Performance", "",
             "Generated by `pbts bench --report docs/performance.md --speed-paths docs/speed_paths.json`"
             " (`make bench`); do not edit by hand. Earlier measurements and what was ruled out:"
             " [performance_history.md](performance_history.md).", "",
             f"Machine: {machine['cpu']}, {machine['cpus']} cores; {machine['platform']}; Python "
             f"{machine['python']}, torch {machine['torch']}, drake {machine['drake']}; load average "
             f"{machine['load_average_1min']:.2f} at the start.", "",
             f"Each figure is the median of {results['repeats']} runs. A servo step's value is the steady"
             f" state; *first steps* is the median over fresh diagrams of their first {FIRST_STEPS} steps.", "",
             "| figure | value | first steps | unit | target |", "|---|---|---|---|---|"]
    for figure in results["figures"]:
        first = f"{figure['first_steps']:.4g}" if "first_steps" in figure else ""
        lines.append(f"| {figure['name']} | {figure['value']:.4g} | {first} | {figure['unit']} | {figure['target']} |")
    lines.append("")
    peer = results.get("peer")
    if peer:
        ratio = peer.get("over_learned_edge_step")
        lines.append(f"tactile_gym's `{peer['env']}` step took {peer['step_ms']:.2f} ms"
                     + (f", {ratio:.1f} times our learned edge step." if ratio else "."))
    else:
        lines += ["tactile_gym was not installed here, so the peer's step was not measured. To compare in the"
                  " same run, install it beside the project (it is not on PyPI):"
                  " `git clone https://github.com/dexterousrobot/tactile_gym && .venv/bin/pip install -e"
                  " tactile_gym`; `pbts bench` then times its `edge_follow-v0` step and prints the ratio."]
    if speed_paths:
        lines += ["", "## Speed paths", "", speed_paths.get("method", ""), "",
                  *_speed_path_rows(speed_paths["paths"])]
        for note in speed_paths.get("notes", []):
            lines += ["", note]
    return WriteResultFile(path, "\n".join(lines) + "\n", overwrite)
