"""Property-based tests of the scenario loader (hypothesis).

- Mutated scenarios (a value replaced by NaN, infinity, a huge, negative or wrong-typed value; a key
  dropped, renamed or repeated; a line re-indented) and random text either load to a validated
  Scenario or raise ValueError whose message starts with ``scenario:`` or ``malformed scenario``:
  never another exception.
- Every number of a valid scenario, set to NaN or infinity, is refused naming its field.
- A valid scenario dumped with ``yaml_dump_typed`` loads back equal.
"""

import re

import pytest
import yaml
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from pydrake.common.yaml import yaml_dump_typed
from pydrake.lcm import DrakeLcmParams
from pydrake.multibody.plant import MultibodyPlantConfig

from pbts_drake.core.features import FeatureConfig
from pbts_drake.core.paths import scenarios_file
from pbts_drake.servo.scenario import (
    DiscretePi,
    Experiment,
    LoadScenario,
    Oracle,
    PoseNet,
    Recording,
    Scenario,
    VelocityPi,
)
from pbts_drake.station.config import (
    Irb120LcmDriver,
    Irb120RapidDriver,
    Irb120SimDriver,
    ObjectSpec,
    SafetyLimits,
    SensorMount,
    StationConfig,
)
from pbts_drake.tactip.config import SimTactip, TactipCamera

PROPERTIES = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
PREFIXES = ("scenario:", "malformed scenario")
OBJECTS = ["sphere", "disk", "ball_r80", "saddle", "wave_edge"]


def _base_scenarios() -> list[str]:
    """Valid scenario texts that between them use every config type, dumped in full."""
    rapid = Scenario()
    rapid.station.driver = Irb120RapidDriver(host="192.168.125.1")
    rapid.station.sensor = TactipCamera(source="/dev/video0", exposure=-6.0)
    rapid.experiment.estimator = PoseNet()
    rapid.experiment.estimator.mirror_average = "pair"
    lcm = Scenario()
    lcm.station.driver = Irb120LcmDriver()
    lcm.station.lcm_buses = {"default": DrakeLcmParams(lcm_url="memq://")}
    lcm.station.objects = [ObjectSpec("package://pbts_drake/objects/disk.sdf", [350, 0, 200, 0, 0, 0])]
    lcm.experiment.feature = FeatureConfig(name="edge", reference=[0, 1, -3, 0, 0, 0], kp=[1] * 6)
    lcm.experiment.edge_probe_depth_mm = 2.0
    lcm.station.lcm_buses["taps"] = DrakeLcmParams(lcm_url="udpm://239.255.76.67:7667?ttl=0")
    lcm.experiment.lcm_bus = "taps"
    lcm.experiment.recording = Recording(contact_force=False)
    velocity = Scenario()
    velocity.experiment.controller = VelocityPi(speed_mm_s=20.0)
    texts = [yaml_dump_typed(s.validate()) for s in (Scenario(), rapid, lcm, velocity)]
    paper = yaml.safe_load(scenarios_file().read_text())
    return texts + [yaml.safe_dump(paper["disk"]), yaml.safe_dump(paper["sphere_dynamic"])]


BASES = _base_scenarios()
VALUE = re.compile(r"^(?P<head>\s*(- )?[A-Za-z_]\w*: )(?P<value>.+)$")
NUMBERS = [".nan", "-.nan", ".inf", "-.inf", "1e999", "-1e999", "1e308", "-1e308", "1.0e-320", "-1", "-1.0", "0",
           "0.0", "-0.0", "2.5", "3", "65536", "99999999999999999999999"]
OTHERS = ["abc", "''", "'package://pbts_drake/../../x'", "/no/such/file.sdf", "bogus://x", "[]", "[1, 2]",
          "[.nan, 0, 0, 0, 0, 0]", "{}", "{a: 1}", "true", "false", "null", "~", "!SimTactip {}",
          "!Irb120RapidDriver {}", "!Nope {}", "&a 1", "*a", "'", "[", "{", ": :", "- x", "!!binary AAAA",
          "!!python/object:os.system {}", "2024-01-01", "0x10", "1_000"]
# (numbers twice: most mutations should reach the validation rather than the YAML reader)
replacements = (st.sampled_from(NUMBERS) | st.sampled_from(NUMBERS) | st.sampled_from(OTHERS)
                | st.text(max_size=12).map(repr))


def replace_value(line: str, replacement: str, element: "int | None" = None) -> str:
    """``line`` with its value replaced, or (``element`` given) one item of its flow list value."""
    match = VALUE.match(line)
    if not match:
        return line
    value = match["value"]
    if element is not None and value.startswith("[") and value.endswith("]"):
        items = value[1:-1].split(",")
        items[element % len(items)] = f" {replacement}"
        return match["head"] + "[" + ",".join(items).strip() + "]"
    return match["head"] + replacement


@st.composite
def mutated(draw) -> str:
    lines = draw(st.sampled_from(BASES)).splitlines()
    for _ in range(draw(st.integers(1, 2))):
        i = draw(st.integers(0, len(lines) - 1))
        kind = draw(st.sampled_from(["value", "value", "value", "drop", "rename", "repeat", "indent", "dedent"]))
        if kind == "value":
            replacement = draw(replacements)
            lines[i] = replace_value(lines[i], replacement, draw(st.none() | st.integers(0, 20)))
        elif kind == "drop":
            del lines[i]
        elif kind == "rename":
            lines[i] = re.sub(r"(\w+):", lambda m: m[1] + draw(st.sampled_from(["x", "_", "S"])) + ":", lines[i], 1)
        elif kind == "repeat":
            lines.insert(i, lines[i])
        elif kind == "indent":
            lines[i] = "  " + lines[i]
        else:
            lines[i] = lines[i][2:] if lines[i].startswith("  ") else lines[i]
        if not lines:
            break
    return "\n".join(lines) + "\n"


def loads_or_refuses(text: str) -> None:
    """The loader's contract: a validated Scenario, or ValueError with a recognisable prefix."""
    try:
        scenario = LoadScenario(data=text)
    except ValueError as e:
        assert str(e).startswith(PREFIXES), str(e)
        event("refused: " + ("by field" if str(e).startswith("scenario:") else "malformed"))
    else:
        assert isinstance(scenario, Scenario) and scenario.validate() is scenario
        event("loaded")


@PROPERTIES
@given(mutated())
def test_a_mutated_scenario_loads_or_is_refused_with_a_value_error(text):
    loads_or_refuses(text)


def _number_sites() -> list[tuple[int, int, int]]:
    """(base, line, list item or None) of every number in the base scenarios."""
    sites = []
    for b, text in enumerate(BASES):
        for i, line in enumerate(text.splitlines()):
            match = VALUE.match(line)
            if not match:
                continue
            value = match["value"]
            if value.startswith("[") and value.endswith("]"):
                sites += [(b, i, k) for k, item in enumerate(value[1:-1].split(",")) if NUMBER.fullmatch(item.strip())]
            elif NUMBER.fullmatch(value):
                sites.append((b, i, None))
    return sites


NUMBER = re.compile(r"-?\d+(\.\d*)?(e[+-]?\d+)?")


@pytest.mark.parametrize("bad", [".nan", "-.inf"])
@pytest.mark.parametrize("base, line, element", _number_sites())
def test_every_number_set_non_finite_is_refused_by_its_field(base, line, element, bad):
    lines = BASES[base].splitlines()
    key = VALUE.match(lines[line])["head"].strip(" -:")
    lines[line] = replace_value(lines[line], bad, element)
    with pytest.raises(ValueError) as info:
        LoadScenario(data="\n".join(lines))
    message = str(info.value)
    if key == "rgba":  # a colour of Drake's VisualizationConfig: Drake's reader refuses it, naming the colour
        assert message.startswith("malformed scenario") and "Rgba values must be within the range [0, 1]" in message
    elif message.startswith("scenario:"):  # a float: the generic walk names its path
        assert "must be finite" in message and (f"{key} " if element is None else f"{key}[{element}] ") in message
    else:  # an integer: Drake's reader refuses the float, naming the key (a list item's key is '_' there)
        assert message.startswith("malformed scenario") and f"'{key if element is None else '_'}'" in message


@PROPERTIES
@given(st.text(max_size=200))
def test_random_text_loads_or_is_refused_with_a_value_error(text):
    loads_or_refuses(text)


yaml_leaves = st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=10)
yaml_keys = st.sampled_from(["station", "experiment", "objects", "driver", "sensor", "feature", "pose", "file", "steps",
                             "kp", "plant_config", "lcm_buses", "lcm_url", "lcm_bus", "estimator",
                             "controller", "period_sec", "default", "x"])
yaml_trees = st.recursive(yaml_leaves, lambda children: st.lists(children, max_size=4)
                          | st.dictionaries(yaml_keys, children, max_size=4), max_leaves=20)


@PROPERTIES
@given(yaml_trees)
def test_random_yaml_loads_or_is_refused_with_a_value_error(tree):
    loads_or_refuses(yaml.safe_dump(tree))


# --- dump / load round trip ----------------------------------------------------------------------

finite = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)
positive = st.floats(1e-3, 1e4, allow_nan=False, allow_infinity=False)
pose6 = st.lists(finite, min_size=6, max_size=6)
references = st.tuples(finite, finite, st.floats(-8, -1e-3), finite, finite, finite).map(list)  # within the skin
names = st.text(st.characters(codec="utf-8", categories=["L", "N", "P", "S", "Zs"]), min_size=1, max_size=16)
objects = st.builds(ObjectSpec, file=st.sampled_from(OBJECTS).map(lambda n: f"package://pbts_drake/objects/{n}.sdf"),
                    pose=pose6)
sim_drivers = st.builds(Irb120SimDriver, mode=st.sampled_from(["kinematic", "dynamic"]), tcp_speed_mm_s=positive,
                        joint_damping=positive, initial_joint_guess_deg=pose6)
rapid_drivers = st.builds(Irb120RapidDriver, host=names.filter(lambda h: h.strip() and not any(c.isspace() for c in h)),
                          port=st.integers(1, 65535), safety=st.builds(SafetyLimits, max_step_mm=positive),
                          move_timeout_sec=positive)
lcm_drivers = st.builds(Irb120LcmDriver, period_sec=st.floats(1e-3, 10), command_channel=names.filter(str.strip),
                        status_channel=st.just("STATUS"))
sim_sensors = st.builds(SimTactip, noise_std=st.floats(0, 50), seed=st.integers(0, 2**31),
                        simulate_images=st.booleans())
# (frame_width stays a number: yaml_dump_typed leaves out a None, which then loads as the default 640)
cameras = st.builds(TactipCamera, source=st.integers(0, 9) | names.filter(str.strip),
                    exposure=st.none() | finite, frame_width=st.integers(1, 4096))
lcm_urls = st.sampled_from(["memq://", "udpm://239.255.76.67:7667?ttl=0", "udpm://224.0.0.251:1"])
features = st.builds(FeatureConfig, name=st.sampled_from(["surface", "edge"]), reference=st.none() | references,
                     kp=st.none() | st.lists(st.floats(0, 10), min_size=6, max_size=6))


@st.composite
def valid_scenarios(draw) -> Scenario:
    sensor = draw(sim_sensors | cameras)
    real = isinstance(sensor, TactipCamera)
    station = StationConfig(
        objects=draw(st.lists(objects, min_size=0 if real else 1, max_size=3)),
        mount=SensorMount(mounting_offset=draw(pose6)), sensor=sensor,
        driver=draw(sim_drivers | rapid_drivers | lcm_drivers), start_pose=draw(pose6),
        plant_config=MultibodyPlantConfig(time_step=draw(st.floats(1e-4, 0.1)),
                                          discrete_contact_approximation=draw(st.sampled_from(["sap", "lagged"]))),
        lcm_buses={"default": DrakeLcmParams(lcm_url=draw(lcm_urls))})
    posenet = PoseNet(model=draw(st.none() | names.filter(str.strip)),
                      mirror_average=draw(st.sampled_from([None, False, True, "pair"])), threads=draw(st.integers(1, 8)))
    experiment = Experiment(
        feature=draw(features), controller=DiscretePi(period_sec=draw(st.floats(1e-3, 10))),
        steps=draw(st.integers(0, 10**6)),
        estimator=posenet if real or not station.objects else draw(st.sampled_from([Oracle(), posenet])),
        edge_probe_depth_mm=draw(st.none() | positive), lcm_bus=draw(st.none() | st.just("default")))
    return Scenario(station=station, experiment=experiment).validate()


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(valid_scenarios())
def test_a_dumped_scenario_loads_back_equal(scenario):
    text = yaml_dump_typed(scenario)
    loaded = LoadScenario(data=text)
    assert loaded == scenario
    assert yaml_dump_typed(loaded) == text


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(valid_scenarios(), st.sampled_from(["mine", "run 2", "é"]))
def test_a_scenario_dumped_under_a_name_loads_back_by_that_name(scenario, name):
    text = yaml_dump_typed(scenario, child_name=name)
    assert LoadScenario(data=text, scenario_name=name) == scenario
