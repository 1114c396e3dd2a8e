"""Domain randomisation of ``pbts collect``: per-sample sensor, mount and object variants.

Each enabled parameter is drawn for sample ``index`` from its own stream seeded by (seed, index,
parameter), so the same seed gives the same parameters whatever else is enabled, and any sharding
of the indices gives the same data:

- ``stiffness``: the skin's elastic fall-off width ``SimTactip.falloff_mm`` (the membrane's bending
  length: a stiffer skin spreads an indentation further), one of a few levels;
- ``pins``: the marker layout, 127 or 331 pins (``pin_rings`` 6 or 10 of the same hexagonal
  layout, the markers shrunk to keep the marker area of the dome);
- ``noise``: the camera noise ``SimTactip.noise_std`` (grey levels), one of a few levels;
- ``mounting``: a mounting error of the sensor on the flange (``SensorMount.mounting_offset``),
  uniform within +-mm in position and +-deg in angle, unknown to the arm (the labels are what the
  arm measures);
- ``curvature``: the surface touched, the flat disk (radius 0 here) or a sphere of one of the
  shipped radii (the curved collection's objects).

The sensor parameters are fixed when a station is built, so they take discrete levels: a worker
keeps one station per variant (see :mod:`pbts_drake.apps.collect_workers`). The mounting
error is continuous: it is applied by commanding the arm to the pose that puts the nominally
mounted sensor where the misplaced one would be (exact for everything the sensor senses, see
:func:`MountError`).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import yaml
from pydrake.math import RigidTransform

from pbts_drake.core.pose import COMPONENTS, to_transform
from pbts_drake.tactip.config import MAX_PIN_RINGS, SimTactip

#: The parameters that can be randomised, in the order of their labels.csv columns.
NAMES = ("stiffness", "pins", "noise", "mounting", "curvature")
#: Shipped sphere models by radius (mm); radius 0 is the flat disk.
SPHERE_FILES = {80.0: "package://pbts_drake/objects/ball_r80.sdf", 250.0: "package://pbts_drake/objects/ball_r250.sdf"}
#: Pin counts of the hexagonal layout: 1 + 3 r (r + 1) pins for r rings.
PIN_RINGS = {1 + 3 * r * (r + 1): r for r in range(1, MAX_PIN_RINGS + 1)}
DEFAULTS = {
    "stiffness": [1.5, 2.5, 3.5],  # falloff_mm levels
    "pins": [127, 331],
    "noise": [1.0, 3.0, 6.0],  # noise_std levels (grey levels)
    "mounting": [1.0, 2.0],  # max position error (mm), max angle error (deg)
    "curvature": [0.0, 250.0, 80.0],  # sphere radii (mm), 0: the flat disk
}
_UNITS = {"x": "mm", "y": "mm", "z": "mm", "alpha": "deg", "beta": "deg", "gamma": "deg"}
MOUNT_COLUMNS = tuple(f"dr_mount_{c}_{_UNITS[c]}" for c in COMPONENTS)


@dataclasses.dataclass(frozen=True)
class Randomisation:
    """The randomised parameters and their levels or ranges (None: not randomised)."""

    stiffness: Optional[tuple[float, ...]] = None
    pins: Optional[tuple[int, ...]] = None
    noise: Optional[tuple[float, ...]] = None
    mounting: Optional[tuple[float, float]] = None
    curvature: Optional[tuple[float, ...]] = None

    def __post_init__(self):
        for name in NAMES:
            values = getattr(self, name)
            if values is None:
                continue
            if isinstance(values, (str, bytes)) or not isinstance(values, Sequence) or not values:
                raise ValueError(f"randomisation {name}: expected a list of values, got {values!r}")
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values):
                raise ValueError(f"randomisation {name}: expected numbers, got {list(values)!r}")
            object.__setattr__(self, name, tuple(float(v) if name != "pins" else v for v in values))
        if self.stiffness is not None and min(self.stiffness) <= 0:
            raise ValueError(f"randomisation stiffness: fall-off widths (mm) must be positive, got {list(self.stiffness)}")
        if self.noise is not None and min(self.noise) < 0:
            raise ValueError(f"randomisation noise: noise levels must be >= 0, got {list(self.noise)}")
        if self.pins is not None:
            bad = [p for p in self.pins if p not in PIN_RINGS]
            if bad:
                raise ValueError(f"randomisation pins: {bad} is not a pin count of the hexagonal layout "
                                 f"(1 + 3 r (r + 1): {', '.join(str(n) for n in list(PIN_RINGS)[:10])}, ...)")
            object.__setattr__(self, "pins", tuple(int(p) for p in self.pins))
        if self.mounting is not None and (len(self.mounting) != 2 or min(self.mounting) < 0):
            raise ValueError("randomisation mounting: expected [max position error mm, max angle error deg], "
                             f"both >= 0, got {list(self.mounting)}")
        if self.curvature is not None:
            bad = [r for r in self.curvature if r != 0 and r not in SPHERE_FILES]
            if bad:
                raise ValueError(f"randomisation curvature: no sphere model of radius {bad} mm; the radii are 0 "
                                 f"(the flat disk) and {', '.join(f'{r:g}' for r in SPHERE_FILES)}")

    @property
    def enabled(self) -> tuple[str, ...]:
        return tuple(name for name in NAMES if getattr(self, name) is not None)

    def columns(self) -> list[str]:
        """The labels.csv columns of the enabled parameters (after the measured pose)."""
        names = {"stiffness": ["dr_falloff_mm"], "pins": ["dr_pins"], "noise": ["dr_noise_std"],
                 "mounting": list(MOUNT_COLUMNS), "curvature": ["dr_radius_mm"]}
        return [c for name in self.enabled for c in names[name]]

    def meta(self) -> dict:
        """The ranges, for meta.json."""
        return {name: list(getattr(self, name)) for name in self.enabled}

    def draw(self, seed: int, index: int) -> "SampleVariant":
        """Sample ``index``'s parameters (each from its own stream)."""

        def rng(name: str) -> np.random.Generator:
            return np.random.default_rng([seed, index, 2, NAMES.index(name)])

        values = {}
        for name in ("stiffness", "pins", "noise", "curvature"):
            levels = getattr(self, name)
            if levels is not None:
                values[name] = levels[int(rng(name).integers(len(levels)))]
        if self.mounting is not None:
            mm, deg = self.mounting
            limits = np.array([mm, mm, mm, deg, deg, deg])
            values["mounting"] = tuple(float(v) for v in rng("mounting").uniform(-limits, limits))
        return SampleVariant(**values)


@dataclasses.dataclass(frozen=True)
class SampleVariant:
    """One sample's drawn parameters (None: the collection's own)."""

    stiffness: Optional[float] = None
    pins: Optional[int] = None
    noise: Optional[float] = None
    mounting: Optional[tuple[float, ...]] = None
    curvature: Optional[float] = None

    @property
    def sensor_key(self) -> tuple:
        """What needs a station of its own (the sensor's build-time parameters)."""
        return self.stiffness, self.pins, self.noise

    def sensor(self, base: SimTactip) -> SimTactip:
        """The collection's sensor with this variant's parameters."""
        changes = {}
        if self.stiffness is not None:
            changes["falloff_mm"] = self.stiffness
        if self.pins is not None:
            rings = PIN_RINGS[self.pins]
            # Markers shrunk with the spacing: the same share of the dome's area is marker.
            changes["pin_rings"] = rings
            changes["marker_radius_mm"] = base.marker_radius_mm * math.sqrt(_pins(base.pin_rings) / self.pins)
        if self.noise is not None:
            changes["noise_std"] = self.noise
        return dataclasses.replace(base, **changes).validate()

    def values(self) -> list[float]:
        """The labels.csv values of the drawn parameters (in :meth:`Randomisation.columns` order)."""
        out: list[float] = []
        for name in NAMES:
            value = getattr(self, name)
            if value is not None:
                out += list(value) if name == "mounting" else [float(value)]
        return out


def _pins(rings: int) -> int:
    """The pin count of ``rings`` rings."""
    return 1 + 3 * rings * (rings + 1)


def MountError(X_tool0_S: RigidTransform, mounting_offset: Sequence[float]) -> RigidTransform:
    """X_S_Strue: where a sensor mounted with ``mounting_offset`` (the mount frame in tool0, as
    ``SensorMount.mounting_offset``) really is, in the nominal sensor frame.

    Commanding the nominal sensor to X_BS * X_S_Strue puts it where the misplaced sensor is when the
    arm is at X_BS; the arm measures X_BS (it does not know the error)."""
    return X_tool0_S.inverse() @ to_transform(list(mounting_offset)) @ X_tool0_S


def ParseRandomisation(spec: Optional[str]) -> Optional[Randomisation]:
    """``--randomise``: comma-separated names (the default levels, :data:`DEFAULTS`) or a YAML file
    mapping names to their levels (``true``: the defaults)."""
    if spec is None or spec.strip() == "":
        return None
    path = Path(spec)
    if spec.endswith((".yaml", ".yml")) or path.is_file():
        if not path.is_file():
            raise ValueError(f"--randomise: no such file {spec}")
        try:
            data = yaml.safe_load(path.read_text())
        except yaml.YAMLError as e:
            mark = getattr(e, "problem_mark", None)
            where = f" line {mark.line + 1}" if mark is not None else ""
            raise ValueError(f"--randomise {spec}:{where}: not valid YAML ({getattr(e, 'problem', None) or e})") from None
        except (OSError, UnicodeDecodeError) as e:
            raise ValueError(f"--randomise {spec}: cannot read it ({e})") from None
        if not isinstance(data, dict) or not data:
            raise ValueError(f"--randomise {spec}: expected a mapping of {', '.join(NAMES)} to lists of values")
    else:
        data = {name.strip(): True for name in spec.split(",") if name.strip()}
    unknown = [name for name in data if name not in NAMES]
    if unknown:
        raise ValueError(f"--randomise: unknown parameter(s) {', '.join(map(str, unknown))}; "
                         f"expected some of {', '.join(NAMES)}")
    values = {}
    for name, value in data.items():
        if value is False or value is None:
            continue
        values[name] = DEFAULTS[name] if value is True else value
    return Randomisation(**values)
