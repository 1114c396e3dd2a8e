"""Hand-integrated velocity control vs Drake's DifferentialInverseKinematicsIntegrator, on the disk.

    .venv/bin/python scripts/compare_diff_ik.py [--steps 100] [--out runs/diff_ik/compare.json]

The oracle disk run under velocity control (20 mm/s, 250 Hz command ticks) is built several times,
identical but for who integrates the joints:

- ``a``: today's PbtsVelocityController (DoDifferentialInverseKinematics on its twist, with the
  last commanded joint velocity as v_current, then q <- q + v h);
- ``b``: the same law (PI integral, smoothed twist V_BS, computed by the controller's own methods)
  turned into a desired pose X_BS(q) exp(V_BS h) that feeds DifferentialInverseKinematicsIntegrator
  (same parameters; its joints' FK is the station's command). The integrator takes v_current from
  its plant context, whose velocities it never sets: zero, so |v| <= a_max h binds every tick;
- ``b_relaxed``: ``b`` with the acceleration limit relaxed (1e9 rad/s^2);
- ``a_relaxed``: ``a`` with the same relaxed limit (does the limit bind in ``a`` at all?).

Each variant is compared step by step with ``a`` (recorded measured and commanded sensor poses);
each run's ground-truth deviation after settling and the median cost of one controller tick
(outside the diagram) are written to the JSON and printed.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.inverse_kinematics import DifferentialInverseKinematicsIntegrator
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem

from pbts_drake.core.features import resolve_feature
from pbts_drake.core.paths import scenarios_file
from pbts_drake.servo.builder import AddGroundTruth, ApplyEstimator, ApplyRecorder, BuildServoDiagram, ServoLoop
from pbts_drake.servo.pbts_velocity_controller import PbtsVelocityController
from pbts_drake.servo.scenario import LoadScenario, Oracle, WithVelocityControl
from pbts_drake.station.config import CommandPeriod
from pbts_drake.station.make_station import MakeKinematics, MakeStation, SolveStartConfiguration
from pbts_drake.station.sensor_pose import SensorPose

RELAXED_RAD_S2 = 1e9
SETTLING_STEPS = 10  # as the servo summary's


class DesiredPose(LeafSystem):
    """PbtsVelocityController's law as a desired sensor pose X_BS(q) exp(V_BS h) (its I and V_BS as state)."""

    def __init__(self, law: PbtsVelocityController, kinematics):
        super().__init__()
        self._law, self._kinematics, self._h = law, kinematics, law.command_period_sec
        self._estimate = self.DeclareAbstractInputPort("X_FS_estimated", AbstractValue.Make(RigidTransform()))
        self._q = self.DeclareVectorInputPort("q", 6)
        self._integral, self._twist = self.DeclareDiscreteState(6), self.DeclareDiscreteState(6)
        self.DeclareAbstractOutputPort("X_BS_desired", lambda: AbstractValue.Make(RigidTransform()), self._desired)
        self.DeclareVectorOutputPort("pose_error", 6, lambda c, o: o.SetFromVector(self._step(c)[0]))
        self.DeclareVectorOutputPort("control_correction", 6, lambda c, o: o.SetFromVector(self._step(c)[2]))
        self.DeclarePeriodicDiscreteUpdateEvent(self._h, 0.0, self._update)

    def _step(self, context):
        """E, I and U of the law (as PbtsVelocityController._law) and this tick's smoothed twist V_BS."""
        law = self._law
        integral = context.get_discrete_state(self._integral).get_value()
        E, integral, U = law._pi_law(self._estimate.Eval(context), integral, self._h / law._T)
        V = context.get_discrete_state(self._twist).get_value()
        return E, integral, U, V + law._smoothing * (law._twist(U, self._q.Eval(context)) - V)

    def _desired(self, context, output):
        V = self._step(context)[3] * self._h
        X = self._kinematics.CalcSensorPose(self._q.Eval(context))
        angle = np.linalg.norm(V[:3])
        R = RotationMatrix(AngleAxis(angle, V[:3] / angle)) if angle > 0 else RotationMatrix()
        output.set_value(RigidTransform(R @ X.rotation(), X.translation() + V[3:]))

    def _update(self, context, discrete_state):
        _, integral, _, V = self._step(context)
        discrete_state.set_value(self._integral, integral)
        discrete_state.set_value(self._twist, V)


def MakeScenario(steps: int):
    scenario = WithVelocityControl(LoadScenario(filename=scenarios_file(), scenario_name="disk"), speed_mm_s=20.0)
    scenario.experiment.estimator, scenario.experiment.steps = Oracle(), steps
    return scenario


def MakeLaw(scenario, a_max_rad_s2):
    kinematics = MakeKinematics(scenario.station)
    law = PbtsVelocityController(
        resolve_feature(scenario.experiment.feature), CommandPeriod(scenario.station), kinematics,
        SolveStartConfiguration(kinematics, scenario.station), time_constant_sec=scenario.experiment.period_sec,
        speed_mm_s=scenario.experiment.controller.speed_mm_s, joint_acceleration_limit_rad_s2=a_max_rad_s2)
    return law, kinematics


def AddIntegratorChain(builder, law, kinematics):
    """DesiredPose -> DifferentialInverseKinematicsIntegrator (the law's parameters) -> FK; returns the three."""
    desired = builder.AddNamedSystem("desired_pose", DesiredPose(law, kinematics))
    plant = kinematics.plant
    integrator = builder.AddNamedSystem("diff_ik_integrator", DifferentialInverseKinematicsIntegrator(
        plant, plant.GetFrameByName("tactip_tip"), law.command_period_sec, law._params))
    fk = builder.AddNamedSystem("command_fk", SensorPose(kinematics))
    builder.Connect(integrator.GetOutputPort("joint_positions"), desired.GetInputPort("q"))
    builder.Connect(desired.GetOutputPort("X_BS_desired"), integrator.GetInputPort("X_AE_desired"))
    builder.Connect(integrator.GetOutputPort("joint_positions"), fk.get_input_port())
    return desired, integrator, fk


def Build(variant: str, steps: int):
    """(scenario, diagram, station, recorder, integrator or None) of one variant."""
    scenario = MakeScenario(steps)
    a_max = RELAXED_RAD_S2 if variant.endswith("relaxed") else np.radians(
        scenario.experiment.controller.joint_acceleration_limit_deg_s2)
    if variant.startswith("a"):
        scenario.experiment.controller.joint_acceleration_limit_deg_s2 = np.degrees(a_max)
        servo = BuildServoDiagram(scenario)
        return scenario, servo.diagram, servo.station, servo.loop.recorder, None
    builder = DiagramBuilder()  # b: as AddServoLoop, the integrator chain for the controller
    station = builder.AddNamedSystem("station", MakeStation(
        scenario.station, control_period_sec=scenario.experiment.period_sec))
    feature = resolve_feature(scenario.experiment.feature)
    truth = AddGroundTruth(builder, station, scenario, feature)
    estimator = ApplyEstimator(scenario.experiment.estimator, builder, station, scenario, feature, truth, "")
    desired, integrator, fk = AddIntegratorChain(builder, *MakeLaw(scenario, a_max))
    builder.Connect(estimator.GetOutputPort("X_FS_estimated"), desired.GetInputPort("X_FS_estimated"))
    builder.Connect(fk.get_output_port(), station.GetInputPort("irb120.X_BS_command"))
    loop = ServoLoop((feature,), estimator.GetOutputPort("X_FS_estimated"),
                     truth.GetOutputPort("X_FS_true_vector"), desired)
    recorder = ApplyRecorder(scenario.experiment.recording, builder, station, scenario, loop)
    return scenario, builder.Build(), station, recorder, integrator


def Pose6(X: RigidTransform) -> np.ndarray:
    return np.concatenate([X.translation() * 1e3, np.degrees(X.rotation().ToRollPitchYaw().vector())])


def Run(variant: str, steps: int) -> dict:
    scenario, diagram, station, recorder, integrator = Build(variant, steps)
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    if integrator is not None:  # the integrator starts at the start configuration (as the controller)
        integrator.SetPositions(integrator.GetMyMutableContextFromRoot(context), StartJoints(scenario))
    station_context = station.GetMyContextFromRoot(context)
    command = station.GetInputPort("irb120.X_BS_command")
    commanded, error, period = [], None, scenario.experiment.period_sec
    start = time.perf_counter()
    try:
        simulator.Initialize()
        commanded.append(Pose6(command.Eval(station_context)))
        for k in range(1, steps):
            simulator.AdvanceTo(k * period)
            commanded.append(Pose6(command.Eval(station_context)))
    except Exception as e:  # noqa: BLE001 -- keep what was recorded
        error = f"t = {context.get_time():.3f} s: {type(e).__name__}: {e}"
    recorded = recorder.GetLog(context).Recorded()
    n = min(len(recorded["t"]), len(commanded))
    return {"wall_s": time.perf_counter() - start, "error": error, "steps": n,
            "measured": recorded["bs"][:n], "commanded": np.array(commanded[:n]), "true": recorded["true"][:n],
            "reference": resolve_feature(scenario.experiment.feature).reference, "period": period}


def Difference(a: np.ndarray, b: np.ndarray) -> dict:
    n = min(len(a), len(b))
    dp = np.linalg.norm(a[:n, :3] - b[:n, :3], axis=1)
    dr = np.abs((a[:n, 3:] - b[:n, 3:] + 180.0) % 360.0 - 180.0).max(axis=1)  # largest angle component
    return {"steps": n, "pos_max_mm": float(dp.max()), "pos_rms_mm": float(np.sqrt(np.mean(dp**2))),
            "rot_max_deg": float(dr.max()), "rot_rms_deg": float(np.sqrt(np.mean(dr**2)))}


def Summary(run: dict) -> dict:
    """Ground-truth deviation from the reference after settling (x, z mm; gamma deg) and how far the sensor went."""
    deviation, out = (run["true"] - run["reference"])[SETTLING_STEPS:], {}
    for i, name in ((0, "x_mm"), (2, "z_mm"), (5, "gamma_deg")):
        column = deviation[:, i][~np.isnan(deviation[:, i])]
        out[name] = {"mean": float(column.mean()), "std": float(column.std()), "max_abs": float(np.abs(column).max())}
    p, yaw = run["measured"][:, :3], np.unwrap(np.radians(run["measured"][:, 5]))
    path = float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
    return {"deviation_after_settling": out, "path_mm": path, "mean_speed_mm_s": path / ((len(p) - 1) * run["period"]),
            "yaw_turn_deg": float(np.degrees(yaw[-1] - yaw[0]))}


def StartJoints(scenario) -> np.ndarray:
    return SolveStartConfiguration(MakeKinematics(scenario.station), scenario.station)


def TickTime(variant: str, ticks: int = 500) -> float:
    """Median ms of one controller tick (update and command FK) outside the diagram, the estimate fixed."""
    scenario = MakeScenario(10)
    law, kinematics = MakeLaw(scenario, np.radians(scenario.experiment.controller.joint_acceleration_limit_deg_s2))
    builder = DiagramBuilder()
    if variant == "a":
        first = last = builder.AddSystem(law)
    else:
        first, integrator, last = AddIntegratorChain(builder, law, kinematics)
    builder.ExportInput(first.GetInputPort("X_FS_estimated"))
    builder.ExportOutput(last.GetOutputPort("X_BS_command" if variant == "a" else "X_BS"))
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    if variant != "a":
        integrator.SetPositions(integrator.GetMyMutableContextFromRoot(context), StartJoints(scenario))
    X_FS = RigidTransform(RotationMatrix.MakeZRotation(0.01), [0.0005, 0.0, -0.003])  # a small pose error
    diagram.get_input_port(0).FixValue(context, AbstractValue.Make(X_FS))
    times = []
    for _ in range(ticks):
        start = time.perf_counter()
        context.SetDiscreteState(diagram.EvalUniquePeriodicDiscreteUpdate(context).Clone())
        diagram.get_output_port(0).Eval(context)
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--out", type=Path, default=Path("runs/diff_ik/compare.json"))
    args = parser.parse_args()
    runs = {v: Run(v, args.steps) for v in ("a", "b", "b_relaxed", "a_relaxed")}
    result = {"steps_requested": args.steps, "settling_steps": SETTLING_STEPS, "runs": {}, "vs_a": {},
              "tick_ms_median": {v: TickTime(v) for v in ("a", "b")}}
    for v, run in runs.items():
        result["runs"][v] = {"steps_recorded": run["steps"], "error": run["error"], "wall_s": run["wall_s"],
                             **Summary(run)}
        if v != "a":
            result["vs_a"][v] = {k: Difference(runs["a"][k], run[k]) for k in ("commanded", "measured")}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print("run        steps  x mean/std mm   z mean/std mm  gamma mean/std deg  path mm  mm/s  turn deg  error")
    for v, r in result["runs"].items():
        d, t = r["deviation_after_settling"], r
        cells = "  ".join(f"{d[c]['mean']:+7.3f}/{d[c]['std']:6.3f}" for c in ("x_mm", "z_mm", "gamma_deg"))
        print(f"{v:10} {r['steps_recorded']:5}  {cells}  {t['path_mm']:7.1f} {t['mean_speed_mm_s']:5.2f} "
              f"{t['yaw_turn_deg']:8.2f}  {r['error'] or ''}")
    print("\nvs a, max/rms  commanded: pos mm, rot deg      measured: pos mm, rot deg")
    for v, d in result["vs_a"].items():
        cells = "  ".join(f"{d[k][c + '_max_' + u]:9.3g}/{d[k][c + '_rms_' + u]:<9.3g}"
                          for k in ("commanded", "measured") for c, u in (("pos", "mm"), ("rot", "deg")))
        print(f"{v:10}  {cells}")
    print("\ntick (median ms): " + ", ".join(f"{v} {t:.3f}" for v, t in result["tick_ms_median"].items()))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
