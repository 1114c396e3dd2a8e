"""The paper's pose 6-vector as numbers: its components, reading it from text and checking it.

``(x, y, z [mm]; alpha, beta, gamma [deg])``, extrinsic xyz. Nothing here imports Drake, so the
command line can check a pose argument before it loads the heavy libraries;
:mod:`pbts_drake.core.pose` converts these vectors to Drake transforms and re-exports this module.
"""

from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np

#: Names of the six pose components, in order.
COMPONENTS: tuple[str, ...] = ("x", "y", "z", "alpha", "beta", "gamma")
#: Units of the six components at the user boundary.
UNITS: tuple[str, ...] = ("mm", "mm", "mm", "deg", "deg", "deg")
#: Column suffixes used in CSV files, e.g. ``bs_x_mm``.
COLUMN_SUFFIXES: tuple[str, ...] = tuple(f"{c}_{u}" for c, u in zip(COMPONENTS, UNITS))

#: The pose components a tactile image can determine for each object feature (paper eqs. 4, 5).
PREDICTED_COMPONENTS: dict[str, tuple[str, ...]] = {
    "surface": ("z", "alpha", "beta"),
    "edge": ("x", "z", "alpha", "beta", "gamma"),
}


def as_pose6(pose6: Iterable[float]) -> np.ndarray:
    """Returns ``pose6`` as a float array of shape (6,), raising ValueError otherwise."""
    if isinstance(pose6, (str, bytes)):
        raise ValueError(f"a pose is 6 numbers, not the string {pose6!r} (use parse_pose6)")
    try:
        values = np.asarray(list(pose6) if not isinstance(pose6, np.ndarray) else pose6, dtype=float)
    except (TypeError, ValueError) as e:
        raise ValueError(f"a pose is 6 numbers (x, y, z mm; alpha, beta, gamma deg): {e}") from None
    if values.shape != (6,):
        raise ValueError(f"a pose needs 6 values (x, y, z mm; alpha, beta, gamma deg), got {values.shape}")
    bad = [f"{name} = {value}" for name, value in zip(COMPONENTS, values) if not np.isfinite(value)]
    if bad:
        raise ValueError(f"pose values must be finite, got {values.tolist()} ({', '.join(bad)})")
    return values


def parse_pose6(text: str) -> np.ndarray:
    """Parses ``"x,y,z,alpha,beta,gamma"`` (mm and degrees; commas, semicolons or spaces between) into a
    6-vector; raises ValueError naming ``text`` unless it holds six finite numbers."""
    if not isinstance(text, str):
        raise ValueError(f"cannot read pose {text!r}: expected a string 'x,y,z,alpha,beta,gamma'")
    parts = text.replace(";", ",").replace(",", " ").split()
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"cannot read pose {text!r}: expected 6 numbers 'x,y,z,alpha,beta,gamma'") from None
    if len(values) != 6:
        raise ValueError(f"cannot read pose {text!r}: expected 6 numbers, got {len(values)}")
    bad = [f"{name} = {part}" for name, part, value in zip(COMPONENTS, parts, values) if not np.isfinite(value)]
    if bad:
        raise ValueError(f"cannot read pose {text!r}: values must be finite ({', '.join(bad)})")
    return np.array(values)


def predicted_mask(feature: str) -> np.ndarray:
    """Boolean mask (6,) of the components a tactile image determines for ``feature``."""
    try:
        names = PREDICTED_COMPONENTS[feature]
    except KeyError:
        raise ValueError(f"unknown feature {feature!r}; expected one of {sorted(PREDICTED_COMPONENTS)}") from None
    return np.array([c in names for c in COMPONENTS])


def mask_pose6(pose6: Iterable[float], mask: Sequence[bool]) -> np.ndarray:
    """Sets the components outside ``mask`` to zero (the paper's convention for unpredictable ones)."""
    return np.where(np.asarray(mask, dtype=bool), as_pose6(pose6), 0.0)


def format_pose6(pose6: Iterable[float], precision: int = 3) -> str:
    """Formats a 6-vector as ``"(x, y, z; alpha, beta, gamma)"``."""
    v = as_pose6(pose6)
    head = ", ".join(f"{a:.{precision}f}" for a in v[:3])
    tail = ", ".join(f"{a:.{precision}f}" for a in v[3:])
    return f"({head}; {tail})"
