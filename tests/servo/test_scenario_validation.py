"""Validation at the scenario boundary: each malformed value is refused by its full dotted field path."""

import dataclasses

import pytest
from pydrake.lcm import DrakeLcmParams
from pydrake.multibody.parsing import PackageMap, Parser
from pydrake.multibody.plant import MultibodyPlant

from pbts_drake.core.config_checks import check_lcm_url
from pbts_drake.core.paths import AddModelsFrom, resolve_model_file, sdf_dir
from pbts_drake.servo.scenario import LoadScenario, PoseNet, Scenario
from pbts_drake.station.config import Irb120LcmDriver, Irb120RapidDriver, ObjectSpec, SafetyLimits, StationConfig
from pbts_drake.tactip.config import SimTactip, TactipCamera

ESCAPE = "package://pbts_drake/../../../etc/passwd"


def refused(text: str) -> str:
    """The message of the ValueError that loading ``text`` raises."""
    with pytest.raises(ValueError) as info:
        LoadScenario(data=text)
    return str(info.value)


@pytest.mark.parametrize("text, message", [
    ("station: {driver: !Irb120RapidDriver {safety: {workspace_min_mm: [.nan, 0, 0]}}}\n"
     "experiment: {estimator: !PoseNet {}}",
     "scenario: station.driver.safety.workspace_min_mm[0] must be finite, got nan"),
    ("station: {plant_config: {penetration_allowance: .nan}}",
     "scenario: station.plant_config.penetration_allowance must be finite, got nan"),
    ("station: {plant_config: {time_step: .inf}}", "scenario: station.plant_config.time_step must be finite, got inf"),
    ("station: {driver: {initial_joint_guess_deg: [0, 10, .inf, 0, 60, 0]}}",
     "scenario: station.driver.initial_joint_guess_deg[2] must be finite, got inf"),
    ("experiment: {feature: {name: edge, kp: [1, .nan, 1, 1, 1, 1]}}",
     "scenario: experiment.feature.kp[1] must be finite, got nan"),
    ("experiment: {feature: {ki: [0, 0, -.inf, 0, 0, 0]}}",
     "scenario: experiment.feature.ki[2] must be finite, got -inf"),
    ("station: {sensor: {image_processing: {threshold_offset: .nan}}}",
     "scenario: station.sensor.image_processing.threshold_offset must be finite, got nan"),
    ("station: {sensor: {shear_relax_time_sec: .inf}}", "scenario: station.sensor.shear_relax_time_sec must be finite"),
    ("station: {sensor: !TactipCamera {exposure: .nan}}\nexperiment: {estimator: !PoseNet {}}",
     "scenario: station.sensor.exposure must be finite, got nan"),
    ("station: {sensor: !TactipCamera {markers: {min_area: .inf}}}\nexperiment: {estimator: !PoseNet {}}",
     "scenario: station.sensor.markers.min_area must be finite, got inf"),
    ("station: {objects: [{pose: [0, 0, 0, .nan, 0, 0]}]}", "scenario: station.objects[0].pose[3] must be finite"),
    ("experiment: {edge_probe_depth_mm: .nan}", "scenario: experiment.edge_probe_depth_mm must be finite, got nan"),
])
def test_a_non_finite_number_is_refused_by_its_field_path(text, message):
    assert message in refused(text)


@pytest.mark.parametrize("text, path", [
    ("station: {lcm_buses: {taps: {lcm_url: 'bogus://x'}}}", "station.lcm_buses['taps'].lcm_url"),
    ("station: {lcm_buses: {taps: {lcm_url: 'udpm://10.0.0.1:7667'}}}", "station.lcm_buses['taps'].lcm_url"),
    ("station: {lcm_buses: {taps: {lcm_url: 'udpm://239.255.76.67:7667?tll=0'}}}",  # a misspelt option
     "station.lcm_buses['taps'].lcm_url"),
    ("station: {lcm_buses: {default: {lcm_url: 'tcpq://localhost:7700'}}}", "station.lcm_buses['default'].lcm_url"),
])
def test_an_lcm_url_drake_lcm_cannot_open_is_refused(text, path):
    message = refused(text)
    assert message.startswith(f"scenario: {path}: ") and "udpm://" in message


def test_a_bogus_lcm_scheme_is_named():
    assert "'bogus'" in refused("station: {lcm_buses: {default: {lcm_url: 'bogus://x'}}}")


def test_the_taps_name_one_of_the_stations_lcm_buses():
    message = refused("experiment: {lcm_bus: taps}")
    assert message.startswith("scenario: experiment.lcm_bus 'taps' is not among station.lcm_buses ['default']")
    s = LoadScenario(data="experiment: {lcm_bus: taps}\nstation: {lcm_buses: {taps: {lcm_url: 'memq://'}}}")
    assert s.experiment.lcm_bus == "taps"


@pytest.mark.parametrize("url", ["udpm://239.255.76.67:7667?ttl=0", "udpm://239.255.76.67:7667", "memq://",
                                 "udpm://224.0.0.1:1?ttl=1&recv_buf_size=2097152"])
def test_lcm_urls_drake_lcm_opens_are_accepted(url):
    assert check_lcm_url(url) == url
    s = LoadScenario(data=f"experiment: {{lcm_bus: default}}\n"
                          f"station: {{lcm_buses: {{default: {{lcm_url: '{url}'}}}}}}")
    assert s.experiment.lcm_bus == "default" and s.station.lcm_buses["default"].lcm_url == url


def test_an_lcm_bus_may_take_drake_lcms_default_url():
    s = LoadScenario(data="station: {lcm_buses: {default: {lcm_url: ''}}}")
    assert s.station.lcm_buses["default"].lcm_url == ""


def test_a_package_uri_that_escapes_the_package_is_refused():
    message = refused(f"station: {{objects: [{{file: '{ESCAPE}'}}]}}")
    assert message.startswith("scenario: station.objects[0].file: ") and ESCAPE in message and "outside" in message
    message = refused("station: {mount: {file: 'package://pbts_drake/../pyproject.toml'}}")
    assert message.startswith("scenario: station.mount.file: ") and "outside" in message


def test_a_missing_object_file_is_refused(tmp_path):
    missing = tmp_path / "no_such_object.sdf"
    message = refused(f"station: {{objects: [{{file: package://pbts_drake/objects/disk.sdf}}, {{file: '{missing}'}}]}}")
    assert message.startswith("scenario: station.objects[1].file: ") and str(missing) in message
    assert "no such file" in message
    message = refused("station: {objects: [{file: package://pbts_drake/objects/no_such_object.sdf}]}")
    assert message.startswith("scenario: station.objects[0].file: ")
    assert str(sdf_dir() / "objects" / "no_such_object.sdf") in message


def test_an_unknown_package_is_refused_by_name():
    message = refused("station: {objects: [{file: package://elsewhere/disk.sdf}]}")
    assert message.startswith("scenario: station.objects[0].file: ") and "'elsewhere'" in message


def test_no_objects_with_a_real_sensor_need_no_files():
    s = LoadScenario(data="station: {objects: [], sensor: !TactipCamera {source: 0}}\nexperiment: {estimator: !PoseNet {}}")
    assert s.station.objects == []


def test_resolve_model_file_keeps_inside_the_package():
    assert resolve_model_file("package://pbts_drake/objects/disk.sdf") == sdf_dir().resolve() / "objects" / "disk.sdf"
    assert resolve_model_file("package://pbts_drake/objects/../objects/disk.sdf").name == "disk.sdf"
    for uri in (ESCAPE, "package://pbts_drake/..", "package://pbts_drake/objects/../../sdf_outside.sdf"):
        with pytest.raises(ValueError, match="outside the package"):
            resolve_model_file(uri)


def test_resolve_model_file_uses_the_given_package_map(tmp_path):
    (tmp_path / "models").mkdir()
    package_map = PackageMap.MakeEmpty()
    package_map.Add("mine", str(tmp_path / "models"))
    assert resolve_model_file("package://mine/a.sdf", package_map) == (tmp_path / "models" / "a.sdf").resolve()
    with pytest.raises(ValueError, match="outside the package 'mine'"):
        resolve_model_file("package://mine/../secret.sdf", package_map)
    with pytest.raises(ValueError, match="'pbts_drake'"):
        resolve_model_file("package://pbts_drake/objects/disk.sdf", package_map)


def test_a_symbolic_link_out_of_the_package_is_refused(tmp_path):
    inside, outside = tmp_path / "package", tmp_path / "outside.sdf"
    inside.mkdir()
    outside.write_text("<sdf/>")
    (inside / "link.sdf").symlink_to(outside)
    package_map = PackageMap.MakeEmpty()
    package_map.Add("mine", str(inside))
    with pytest.raises(ValueError, match="outside the package"):
        resolve_model_file("package://mine/link.sdf", package_map)


@pytest.mark.parametrize("uri, fragment", [
    ("http://example.com/disk.sdf", "package://PACKAGE/PATH or file:///PATH"),
    ("file://relative/disk.sdf", "absolute path"),
    ("", "a path or a package:// URI"),
])
def test_resolve_model_file_refuses_other_uris(uri, fragment):
    with pytest.raises(ValueError, match=fragment):
        resolve_model_file(uri)


def test_add_models_from_refuses_an_escape_before_drake_parses_it():
    plant = MultibodyPlant(0.0)
    parser = Parser(plant)
    with pytest.raises(ValueError) as info:
        AddModelsFrom(parser, ESCAPE, "object 0")
    assert "object 0" in str(info.value) and ESCAPE in str(info.value) and "outside" in str(info.value)
    with pytest.raises(ValueError, match="cannot load the object 0 model .*no such file"):
        AddModelsFrom(parser, "package://pbts_drake/objects/no_such_object.sdf", "object 0")
    (model,) = AddModelsFrom(parser, "package://pbts_drake/objects/disk.sdf", "object 0")
    assert plant.GetModelInstanceName(model) == "disk"


# --- types, ports and ranges ---------------------------------------------------------------------


@pytest.mark.parametrize("change, message", [
    (lambda s: setattr(s.experiment, "steps", 2.5), "scenario: experiment.steps must be an integer, got 2.5"),
    (lambda s: setattr(s.experiment, "steps", True), "scenario: experiment.steps must be an integer, got True"),
    (lambda s: setattr(s.experiment.recording, "contact_force", 1),
     "scenario: experiment.recording.contact_force must be true or false, got 1"),
    (lambda s: setattr(s.station.sensor, "simulate_images", "no"),
     "scenario: station.sensor.simulate_images must be true or false, got 'no'"),
    (lambda s: setattr(s.station.lcm_buses["default"], "lcm_url", "memq://x"),
     "scenario: station.lcm_buses['default'].lcm_url: a memq:// URL must be just 'memq://'"),
    (lambda s: setattr(s.station, "lcm_buses", {3: s.station.lcm_buses["default"]}),
     "scenario: station.lcm_buses key 3 must be a string"),
    (lambda s: setattr(s.experiment, "estimator", PoseNet(mirror_average=1)), "scenario: experiment.estimator.mirror_average must be"),
    (lambda s: setattr(s.station, "start_pose", (375, 0, 207, 0, 0, 0)), "scenario: station.start_pose must be a list"),
    (lambda s: setattr(s.station.objects[0], "pose", [0, 0, "a", 0, 0, 0]),
     "scenario: station.objects[0].pose[2] must be a number, got 'a'"),
    (lambda s: setattr(s.station, "driver", None), "scenario: station.driver must be !Irb120SimDriver or"),
    (lambda s: setattr(s.station.sensor, "pin_rings", 0), "scenario: station.sensor.pin_rings must be an integer in [1, 15]"),
    (lambda s: setattr(s.station.sensor.image_processing, "crop", [0, 0, 700, 100]),
     "scenario: station.sensor.image_processing.crop must be inside the 640x480 camera frame"),
    (lambda s: setattr(s.station.sensor.image_processing, "threshold_block_size", 12),
     "scenario: station.sensor.image_processing.threshold_block_size must be odd"),
    (lambda s: setattr(s.station.plant_config, "penetration_allowance", 0.0),
     "scenario: station.plant_config.penetration_allowance must be a finite positive number, got 0.0"),
    (lambda s: setattr(s.station.plant_config, "discrete_contact_approximation", "fast"),
     "scenario: station.plant_config.discrete_contact_approximation must be one of"),
    (lambda s: setattr(s.station.sensor, "seed", -1), "scenario: station.sensor.seed must be an integer >= 0, got -1"),
    (lambda s: setattr(s.experiment, "estimator", PoseNet(model=" ")), "scenario: experiment.estimator.model must be a PoseNet model folder"),
    (lambda s: setattr(s.experiment.feature, "kp", [1, 1, -1, 1, 1, 1]),
     "scenario: experiment.feature.kp must be non-negative"),
    (lambda s: setattr(s.experiment.feature, "name", "corner"), "scenario: experiment.feature.name: unknown feature"),
    (lambda s: setattr(s.station.mount, "mounting_offset", [0, 0]), "scenario: station.mount.mounting_offset: "),
])
def test_a_python_made_scenario_is_checked_by_its_declared_types(change, message):
    s = Scenario()
    change(s)
    with pytest.raises(ValueError) as info:
        s.validate()
    assert str(info.value).startswith(message), str(info.value)


@pytest.mark.parametrize("driver, message", [
    (Irb120RapidDriver(port=0), "scenario: station.driver.port must be a TCP port in [1, 65535], got 0"),
    (Irb120RapidDriver(port=65536), "scenario: station.driver.port must be a TCP port"),
    (Irb120RapidDriver(port=5000.0), "scenario: station.driver.port must be an integer, got 5000.0"),
    (Irb120RapidDriver(host=""), "scenario: station.driver.host must be a host name or address"),
    (Irb120RapidDriver(safety=SafetyLimits(workspace_min_mm=[0, 0, 500])),
     "scenario: station.driver.safety.workspace_min_mm must be below"),
    (Irb120RapidDriver(safety=SafetyLimits(workspace_max_mm=[1, 2])),
     "scenario: station.driver.safety.workspace_max_mm must be 3 values"),
    (Irb120LcmDriver(lcm_bus="other"), "scenario: station.driver.lcm_bus 'other' is not among station.lcm_buses"),
    (Irb120LcmDriver(status_channel="IRB120_COMMAND"), "scenario: station.driver.status_channel must be other than"),
    (Irb120LcmDriver(max_joint_step_deg=float("nan")), "scenario: station.driver.max_joint_step_deg must be finite"),
])
def test_station_validate_works_on_its_own(driver, message):
    station = StationConfig(driver=driver)
    with pytest.raises(ValueError) as info:
        station.validate()
    assert str(info.value).startswith(message), str(info.value)


def test_a_valid_station_validates_to_itself():
    station = StationConfig(driver=Irb120LcmDriver(), lcm_buses={"default": DrakeLcmParams(lcm_url="memq://")})
    assert station.validate() is station


@pytest.mark.parametrize("sensor, message", [
    (SimTactip(frame_lead_sec=0.2), "frame_lead_sec must be in [0, frame_period_sec)"),
    (SimTactip(noise_std=float("nan")), "noise_std must be a finite number >= 0, got nan"),
    (SimTactip(depth_fov_deg=float("inf")), "depth_fov_deg must be in (0, 170), got inf"),
    (TactipCamera(source=-1), "source must be a device index >= 0"),
    (TactipCamera(source=""), "source must be a device index >= 0"),
    (TactipCamera(exposure=float("nan")), "exposure must be a finite number or null, got nan"),
    (TactipCamera(frame_width=0), "frame_width must be an integer in [1, 4096], got 0"),
    (TactipCamera(contact_min_markers=200), "contact_min_markers must be at most num_markers (127), got 200"),
    (TactipCamera(capture_on_demand="yes"), "capture_on_demand must be true or false, got 'yes'"),
])
def test_sensor_configs_refuse_by_field_name_on_their_own(sensor, message):
    with pytest.raises(ValueError) as info:
        sensor.validate()
    assert str(info.value).startswith(message), str(info.value)


def test_the_finite_walk_runs_before_the_range_checks():
    """A NaN is reported as not finite, not as out of range."""
    s = Scenario()
    s.station.sensor = dataclasses.replace(s.station.sensor, frame_lead_sec=float("nan"))
    with pytest.raises(ValueError, match=r"^scenario: station.sensor.frame_lead_sec must be finite, got nan$"):
        s.validate()


def test_object_validate_works_on_its_own():
    assert ObjectSpec().validate() == ObjectSpec()
    with pytest.raises(ValueError, match=r"^file: .*outside the package"):
        ObjectSpec(file=ESCAPE).validate()


@pytest.mark.parametrize("text", ["?", "{1: 2}", "{null: 3}"])
def test_a_mapping_with_keys_that_are_not_names_is_refused(text):
    """Found by the property test: Drake's loader fails on non-string keys with AttributeError."""
    with pytest.raises(ValueError, match="malformed scenario"):
        LoadScenario(data=text)


@pytest.mark.parametrize("text, key, line", [
    ("experiment:\n  steps: 3\n  steps: 4\n", "steps", 3),
    ("a:\n  station:\n    start_pose: [1, 2, 3, 4, 5, 6]\n    start_pose: [1, 2, 3, 4, 5, 7]\n", "start_pose", 4),
    ("station:\n  driver: !Irb120SimDriver {mode: kinematic, mode: dynamic}\n", "mode", 2),
])
def test_a_key_given_twice_is_refused_by_line(text, key, line):
    from pbts_drake.servo.scenario import LoadScenario

    with pytest.raises(ValueError, match=rf"line {line}: the key '{key}' is given twice"):
        LoadScenario(data=text)


def test_anchors_and_merge_keys_are_not_duplicates():
    from pbts_drake.servo.scenario import LoadScenario

    text = ("base: &base\n  experiment: {steps: 3, estimator: !Oracle {}}\n"
            "run:\n  <<: *base\n  station: {start_pose: [350, 0, 197, 0, 0, 0]}\n")
    assert LoadScenario(data=text, scenario_name="run").experiment.steps == 3
