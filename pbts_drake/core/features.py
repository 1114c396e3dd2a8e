"""Object features (surface, edge): what can be predicted, how they are explored, and the gains.

The defaults are the paper's Table "Pose-based servo control parameters" (units mm, mm, mm; deg,
deg, deg). Every value can be overridden from a scenario YAML through :class:`FeatureConfig`.

- *predicted* components are those a tactile image determines (paper eqs. 4, 5, red);
- *invariant* components leave the contact unchanged (blue) and are used for exploration.

An edge can also be followed in the paper's *vertical* (2D) mode: the sensor is kept vertical and
only x, y, z and yaw move, which traces sharp planar corners where full 3D control tips over.
"""


import dataclasses
from dataclasses import dataclass
from typing import Optional

import numpy as np

from pbts_drake.core.pose import COMPONENTS, PREDICTED_COMPONENTS, as_pose6, predicted_mask

#: How far the TacTip's skin may be pressed in (mm): a reference deeper than this is refused. 40 %
#: of the 20 mm dome's radius: past it the real skin bottoms out on the inner lens, and PoseNet is
#: trained on 1 to 5 mm. (A run fails once the sensor is deeper than its dome: servo/run.py.)
SKIN_TRAVEL_MM = 8.0

#: The components the sensor moves in when it is kept vertical: all but roll and pitch.
VERTICAL_COMPONENTS: tuple[str, ...] = ("x", "y", "z", "gamma")


@dataclass(frozen=True, eq=False)
class Feature:
    """A resolved object feature: component masks, reference and PI gains (paper units)."""

    name: str
    reference: np.ndarray  # F_P_R, mm/deg
    kp: np.ndarray  # diagonal of K_P
    ki: np.ndarray  # diagonal of K_I
    integral_bounds: np.ndarray  # f[.] clips the integrated error to +-bounds, mm/deg
    vertical: bool = False  # keep the sensor vertical: no roll or pitch (module docstring)

    def __post_init__(self):
        for name in ("reference", "kp", "ki", "integral_bounds"):
            value = np.array(getattr(self, name), dtype=float)  # a private, read-only copy
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def predicted(self) -> np.ndarray:
        """Boolean mask of the components PoseNet predicts for this feature."""
        return predicted_mask(self.name)

    @property
    def invariant(self) -> np.ndarray:
        """Boolean mask of the exploration (invariant) components."""
        return ~self.predicted

    @property
    def free(self) -> np.ndarray:
        """Boolean mask of the components the controller may move: all six, or x, y, z and yaw
        when the sensor is kept vertical."""
        if self.vertical:
            return np.array([c in VERTICAL_COMPONENTS for c in COMPONENTS])
        return np.ones(len(COMPONENTS), dtype=bool)

    @property
    def predicted_components(self) -> tuple[str, ...]:
        return PREDICTED_COMPONENTS[self.name]

    @property
    def invariant_components(self) -> tuple[str, ...]:
        return tuple(c for c in COMPONENTS if c not in PREDICTED_COMPONENTS[self.name])


def _vec(*values: float) -> np.ndarray:
    return np.array(values, dtype=float)


#: The paper's controller table.
PAPER_FEATURES: dict[str, Feature] = {
    "surface": Feature(
        name="surface",
        reference=_vec(0, 1, -3, 0, 0, 0),
        kp=_vec(1, 1, 1 / 2, 1 / 2, 1 / 2, 1),
        ki=_vec(0, 0, 3 / 10, 1 / 10, 1 / 10, 0),
        integral_bounds=_vec(0, 0, 5, 15, 15, 0),
    ),
    "edge": Feature(
        name="edge",
        reference=_vec(0, 1, -3, 0, 0, 0),
        kp=_vec(1 / 2, 1, 1 / 2, 1 / 2, 1 / 2, 1 / 2),
        ki=_vec(3 / 10, 0, 3 / 10, 1 / 10, 1 / 10, 1 / 10),
        integral_bounds=_vec(5, 0, 5, 15, 15, 45),
    ),
}


_OVERRIDES = ("reference", "kp", "ki", "integral_bounds")  # the FeatureConfig fields that replace a paper value


@dataclass
class FeatureConfig:
    """Scenario-level choice of feature; any field left None takes the paper's value."""

    name: str = "surface"
    reference: Optional[list[float]] = None
    kp: Optional[list[float]] = None
    ki: Optional[list[float]] = None
    integral_bounds: Optional[list[float]] = None
    vertical: bool = False  # keep the sensor vertical (edge only): control x, z and yaw, as in 2D

    def validate(self) -> "FeatureConfig":
        """Raises ValueError whose message starts with the bad field's name; returns self."""
        if self.name not in PAPER_FEATURES:
            raise ValueError(f"name: unknown feature {self.name!r}; expected one of {sorted(PAPER_FEATURES)}")
        for name in _OVERRIDES:
            value = getattr(self, name)
            if value is not None:
                try:
                    as_pose6(value)
                except ValueError as e:
                    raise ValueError(f"{name}: {e}") from None
        if self.reference is not None:
            depth = -as_pose6(self.reference)[2]
            if not 0 < depth <= SKIN_TRAVEL_MM:
                raise ValueError(f"reference: its z ({-depth:g} mm) must press into the surface by at most the "
                                 f"skin's travel, in [-{SKIN_TRAVEL_MM:g}, 0) mm, got {list(self.reference)}")
        for name in ("kp", "ki", "integral_bounds"):  # a negative gain or bound drives the error up
            value = getattr(self, name)
            if value is not None and np.any(as_pose6(value) < 0):
                raise ValueError(f"{name} must be non-negative, got {list(value)}")
        if not isinstance(self.vertical, bool):
            raise ValueError(f"vertical must be true or false, got {self.vertical!r}")
        if self.vertical and self.name != "edge":
            raise ValueError(f"vertical: the vertical mode is for the edge feature only, not {self.name!r}")
        if self.vertical and self.reference is not None and np.any(as_pose6(self.reference)[3:5] != 0):
            raise ValueError(f"vertical: the sensor is kept vertical, so the reference's alpha and beta must "
                             f"be 0, got {list(self.reference)}")
        return self


def resolve_feature(config: "FeatureConfig | str") -> Feature:
    """Merges a :class:`FeatureConfig` (or a feature name) over the paper's defaults."""
    if isinstance(config, str):
        config = FeatureConfig(name=config)
    config.validate()
    overrides = {name: as_pose6(getattr(config, name)) for name in _OVERRIDES if getattr(config, name) is not None}
    return dataclasses.replace(PAPER_FEATURES[config.name], vertical=config.vertical, **overrides)
