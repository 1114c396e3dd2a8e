"""Tests for pbts_drake.servo.scenario: typed scenarios loaded with yaml_load_typed, and their validation."""

import dataclasses
import re
from importlib.resources import files
from pathlib import Path

import numpy as np
import pytest

from pbts_drake.core.features import FeatureConfig, resolve_feature
from pbts_drake.servo.scenario import DiscretePi, LoadScenario, Scenario, replace
from pbts_drake.station.config import Irb120SimDriver, ObjectSpec, SensorMount, StationConfig

SDF_DIR = Path(str(files("pbts_drake.sdf")))
PAPER_YAML = Path(str(files("pbts_drake.scenarios"))) / "paper.yaml"

NAMED = """
slow:
  experiment:
    controller: !DiscretePi {period_sec: 0.5}
    steps: 3
edge_run:
  station:
    objects:
    - file: package://pbts_drake/objects/disk.sdf
      pose: [350, 0, 200, 0, 0, 0]
    start_pose: [405, 0, 197, 0, 0, 0]
    driver: {mode: dynamic, tcp_speed_mm_s: 50}
  experiment:
    feature:
      name: edge
      reference: [1, 1, -3, 0, 0, 0]
      kp: [1, 1, 1, 1, 1, 1]
"""
STATION_KEYS = ("objects", "mount", "sensor", "driver", "start_pose", "plant_config", "lcm_buses")


def split(text: str) -> str:
    """One-line flat YAML (``driver: {...}``) put under its part, ``station:`` or ``experiment:``."""
    key = text.split(":", 1)[0].strip()
    if text.startswith("-") or ":" not in text:
        return text
    part = "station" if key in STATION_KEYS else "experiment"
    return part + ":\n" + "\n".join("  " + line for line in text.splitlines())


# --- defaults ------------------------------------------------------------------------------------


def test_empty_mapping_gives_the_dataclass_defaults():
    s = LoadScenario(data="{}")
    assert isinstance(s, Scenario)
    assert s == Scenario()
    assert s.experiment.period_sec == 0.1
    assert not s.experiment.learned
    assert s.station.driver.mode == "kinematic"
    assert s.experiment.feature.name == "surface"
    assert len(s.station.objects) == 1 and s.station.objects[0].file.endswith("sphere.sdf")
    assert len(s.station.start_pose) == 6 and s.station.mount.mounting_offset == [0.0] * 6
    assert s.experiment.edge_probe_depth_mm is None


def test_default_feature_resolves_to_the_paper_surface():
    f = resolve_feature(LoadScenario(data="{}").experiment.feature)
    np.testing.assert_array_equal(f.kp, [1, 1, 0.5, 0.5, 0.5, 1])
    np.testing.assert_array_equal(f.reference, [0, 1, -3, 0, 0, 0])


def test_default_start_pose_is_on_the_sphere_apex_3mm_deep():
    """The defaults are one consistent experiment: start = sphere centre + radius - 3 mm, upright."""
    s = Scenario()
    assert s.station.objects[0].file == "package://pbts_drake/objects/sphere.sdf"
    sdf = (SDF_DIR / "objects" / "sphere.sdf").read_text()
    collision = re.search(r"<collision.*?</collision>", sdf, re.S).group(0)
    radius_m = float(re.search(r"<radius>\s*([0-9.eE+-]+)\s*</radius>", collision).group(1))
    centre = np.array(s.station.objects[0].pose)
    start = np.array(s.station.start_pose)
    np.testing.assert_allclose(start[:2], centre[:2])
    assert start[2] == pytest.approx(centre[2] + radius_m * 1000 - 3.0)
    np.testing.assert_array_equal(start[3:], 0.0)


def test_partial_nested_mapping_keeps_other_defaults():
    s = LoadScenario(data="station: {driver: {mode: dynamic}}\nexperiment: {feature: {name: edge}}\n")
    assert s.station.driver.mode == "dynamic"
    assert s.station.driver.tcp_speed_mm_s == Irb120SimDriver().tcp_speed_mm_s
    assert s.station.driver.initial_joint_guess_deg == Irb120SimDriver().initial_joint_guess_deg
    assert s.experiment.feature == FeatureConfig(name="edge")
    assert s.station.start_pose == Scenario().station.start_pose
    assert s.station.objects == Scenario().station.objects


def test_object_list_entries_take_object_defaults():
    s = LoadScenario(data=split("objects:\n- file: package://pbts_drake/objects/disk.sdf\n- {pose: [1, 2, 3, 4, 5, 6]}\n"))
    assert s.station.objects[0] == ObjectSpec(file="package://pbts_drake/objects/disk.sdf")
    assert s.station.objects[1] == ObjectSpec(pose=[1.0, 2.0, 3.0, 4.0, 5.0, 6.0])


# --- named scenarios and files -------------------------------------------------------------------


def test_named_child_scenario_from_text():
    s = LoadScenario(data=NAMED, scenario_name="slow")
    assert s.experiment.period_sec == 0.5 and s.experiment.steps == 3
    assert s.experiment.feature.name == "surface" and s.station.start_pose == Scenario().station.start_pose

    e = LoadScenario(data=NAMED, scenario_name="edge_run")
    assert e.station.objects == [ObjectSpec(file="package://pbts_drake/objects/disk.sdf", pose=[350.0, 0.0, 200.0, 0, 0, 0])]
    assert e.station.start_pose == [405.0, 0.0, 197.0, 0.0, 0.0, 0.0]
    assert e.station.driver.mode == "dynamic" and e.station.driver.tcp_speed_mm_s == 50.0
    assert e.experiment.period_sec == Scenario().experiment.period_sec


def test_missing_child_name_is_reported():
    with pytest.raises(ValueError, match="nope"):
        LoadScenario(data=NAMED, scenario_name="nope")


def test_named_scenarios_at_the_top_level_need_a_name():
    with pytest.raises(ValueError, match="unknown"):
        LoadScenario(data=NAMED)


def test_load_from_file(tmp_path):
    path = tmp_path / "scenarios.yaml"
    path.write_text(NAMED)
    for filename in (path, str(path)):
        s = LoadScenario(filename=filename, scenario_name="edge_run")
        assert s.experiment.feature.name == "edge" and s.station.driver.mode == "dynamic"
    single = tmp_path / "single.yaml"
    single.write_text("experiment: {steps: 7}\nstation: {sensor: !SimTactip {seed: 3}}\n")
    s = LoadScenario(filename=single)
    assert s.experiment.steps == 7 and s.station.sensor.seed == 3


def test_malformed_file_error_names_the_file(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("experiment: {stepz: 7}\n")
    with pytest.raises(ValueError) as info:
        LoadScenario(filename=path)
    assert str(path) in str(info.value) and "stepz" in str(info.value)


@pytest.mark.parametrize("name, feature", [("sphere", "surface"), ("sphere_dynamic", "surface"), ("disk", "edge")])
def test_shipped_paper_scenarios_load(name, feature):
    s = LoadScenario(filename=PAPER_YAML, scenario_name=name)
    assert s.experiment.feature.name == feature
    resolve_feature(s.experiment.feature)


def test_exactly_one_source():
    with pytest.raises(ValueError, match="exactly one"):
        LoadScenario()
    with pytest.raises(ValueError, match="exactly one"):
        LoadScenario(filename="x.yaml", data="{}")


# --- feature overrides ---------------------------------------------------------------------------


def test_feature_overrides_from_yaml():
    s = LoadScenario(data=NAMED, scenario_name="edge_run")
    assert s.experiment.feature.reference == [1.0, 1.0, -3.0, 0.0, 0.0, 0.0]
    f = resolve_feature(s.experiment.feature)
    np.testing.assert_array_equal(f.reference, [1, 1, -3, 0, 0, 0])
    np.testing.assert_array_equal(f.kp, [1, 1, 1, 1, 1, 1])
    np.testing.assert_array_equal(f.ki, [0.3, 0, 0.3, 0.1, 0.1, 0.1])  # paper edge value kept
    np.testing.assert_array_equal(f.integral_bounds, [5, 0, 5, 15, 15, 45])


def test_feature_bounds_override_from_yaml():
    s = LoadScenario(data=split("feature: {integral_bounds: [0, 0, 2, 10, 10, 0], ki: [0, 0, 0.2, 0, 0, 0]}"))
    f = resolve_feature(s.experiment.feature)
    np.testing.assert_array_equal(f.integral_bounds, [0, 0, 2, 10, 10, 0])
    np.testing.assert_array_equal(f.ki, [0, 0, 0.2, 0, 0, 0])


# --- malformed scenarios -------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, fragments",
    [
        ("bogus_field: 3", ["bogus_field", "unknown"]),
        ("driver: {foo: 1}", ["foo", "unknown"]),
        ("feature: {name: edge, gain: 3}", ["gain", "unknown"]),
        ("objects: [{pose: [1, 2]}]", ["objects[0].pose", "6 values"]),
        ("objects: []", ["objects", "needs"]),
        ("feature: {name: corner}", ["unknown feature", "corner"]),
        ("feature: {name: edge, kp: [1, 2]}", ["kp", "6 values"]),
        ("feature: {integral_bounds: [0, 0, -5, 15, 15, 0]}", ["integral_bounds", "non-negative"]),
        ("driver: {mode: fast}", ["driver.mode", "fast"]),
        ("driver: {tcp_speed_mm_s: 0}", ["driver.tcp_speed_mm_s", "positive"]),
        ("driver: {initial_joint_guess_deg: [0, 0]}", ["initial_joint_guess_deg"]),
        ("controller: {period_sec: -0.1}", ["controller.period_sec", "a period in [0.0001, 10] s"]),
        ("controller: !VelocityPi {period_sec: 0}", ["controller.period_sec", "a period"]),
        ("controller: {period_sec: 1e-300}", ["controller.period_sec", "a period", "at most 10000 Hz"]),
        ("driver: {interpolation_period_sec: 1e-7}", ["driver.interpolation_period_sec", "a period"]),
        ("feature: {reference: [1, 0, -500, 0, 0, 0]}", ["reference", "skin's travel", "[-8, 0) mm"]),
        ("feature: {reference: [1, 0, 2, 0, 0, 0]}", ["reference", "must press into the surface"]),
        ("controller: {period_sec: abc}", ["abc", "float"]),
        ("start_pose: [1, 2, a, 4, 5, 6]", ["'a'", "float"]),
        ("start_pose: [1, 2, .nan, 4, 5, 6]", ["finite"]),
        ("steps: 1.5", ["steps", "int"]),
        ("steps: -1", ["steps", ">= 0"]),
        ("estimator: !Magic {}", ["estimator", "Magic"]),
        ("estimator: !PoseNet {threads: 0}", ["estimator.threads", "positive"]),
        ("estimator: !PoseNet {mirror_average: all}", ["mirror_average", "'all'"]),
        ("controller: !TorquePi {}", ["controller", "TorquePi"]),
        ("lcm_bus: nowhere", ["lcm_bus", "nowhere", "lcm_buses"]),
        ("- 1\n- 2\n", ["dict"]),
    ],
)
def test_malformed_scenarios_raise_value_error_naming_the_problem(text, fragments):
    with pytest.raises(ValueError) as info:
        LoadScenario(data=split(text))
    message = str(info.value)
    for fragment in fragments:
        assert fragment in message, f"{fragment!r} not in {message!r}"


def test_wrong_start_pose_length_raises():
    with pytest.raises(ValueError, match="6 values"):
        LoadScenario(data=split("start_pose: [1, 2, 3]"))


def test_empty_text_raises_value_error():
    with pytest.raises(ValueError, match="empty"):
        LoadScenario(data="")


def test_wrong_start_pose_length_names_the_field():
    with pytest.raises(ValueError, match="start_pose"):
        LoadScenario(data=split("start_pose: [1, 2, 3]"))


def test_wrong_mounting_offset_length_names_the_field():
    with pytest.raises(ValueError, match="mounting_offset"):
        LoadScenario(data=split("mount: {mounting_offset: [1]}"))


def test_nan_control_period_is_rejected():
    with pytest.raises(ValueError, match="controller.period_sec"):
        LoadScenario(data=split("controller: {period_sec: .nan}"))


def test_nan_driver_speed_is_rejected():
    with pytest.raises(ValueError, match="tcp_speed_mm_s"):
        LoadScenario(data=split("driver: {tcp_speed_mm_s: .nan}"))


# --- replace -------------------------------------------------------------------------------------


def test_replace_validates():
    s = LoadScenario(data="{}")
    t = replace(s, experiment=dataclasses.replace(s.experiment, steps=5, feature=FeatureConfig(name="edge")))
    assert t.experiment.steps == 5 and t.experiment.feature.name == "edge"
    assert s.experiment.steps == Scenario().experiment.steps
    with pytest.raises(ValueError, match="controller.period_sec"):
        replace(s, experiment=dataclasses.replace(s.experiment, controller=DiscretePi(period_sec=-1.0)))
    with pytest.raises(ValueError, match="unknown feature"):
        replace(s, experiment=dataclasses.replace(s.experiment, feature=FeatureConfig(name="corner")))
    with pytest.raises(ValueError, match="objects\\[0\\].pose"):
        replace(s, station=dataclasses.replace(s.station, objects=[ObjectSpec(pose=[0, 0, 0])]))


def test_validate_returns_self():
    s = Scenario(station=StationConfig(mount=SensorMount(mounting_offset=[0, 0, 5, 0, 0, 0])))
    assert s.validate() is s
    assert s.station.mount.mounting_offset == [0, 0, 5, 0, 0, 0]


# --- the station's arm and sensor, chosen by YAML tag -------------------------------------------


@pytest.mark.parametrize("driver, sensor", [
    ("!Irb120SimDriver {mode: dynamic}", "!SimTactip {noise_std: 1.0}"),
    ("!Irb120RapidDriver {host: 192.168.125.1, port: 5000}", "!TactipCamera {source: 0, exposure: -6}"),
    ("!Irb120LcmDriver {period_sec: 0.005}", "!TactipCamera {source: runs/video.avi}"),
])
def test_driver_and_sensor_by_yaml_tag(driver, sensor):
    from pbts_drake.station.config import Irb120LcmDriver, Irb120RapidDriver
    from pbts_drake.tactip.config import SimTactip, TactipCamera

    s = LoadScenario(data=f"station: {{driver: {driver}, sensor: {sensor}}}\nexperiment: {{estimator: !PoseNet {{}}}}\n")
    assert type(s.station.driver).__name__ == driver.split()[0][1:]
    assert type(s.station.sensor).__name__ == sensor.split()[0][1:]
    assert isinstance(s.station.driver, (Irb120SimDriver, Irb120RapidDriver, Irb120LcmDriver))
    assert isinstance(s.station.sensor, (SimTactip, TactipCamera))
    if isinstance(s.station.sensor, TactipCamera):
        assert s.station.sensor.source in (0, "runs/video.avi")


def test_a_real_sensor_needs_the_learned_estimator():
    with pytest.raises(ValueError, match="PoseNet"):
        LoadScenario(data="station: {sensor: !TactipCamera {source: 0}}\n")


def test_nan_workspace_bound_is_refused_by_name():
    with pytest.raises(ValueError, match="safety.workspace_min_mm"):
        LoadScenario(data="station: {driver: !Irb120RapidDriver {safety: {workspace_min_mm: [.nan, 0, 0]}}}\n")
