"""Mirror augmentation: the TacTip and the paper's collection set-up are mirror-symmetric.

The dome, its pin layout, the camera and the image pipeline are symmetric under a reflection of
the sensor frame S in its xz-plane (y -> -y) and in its yz-plane (x -> -x). A reflection M maps a
rotation R to M R M, so each Euler factor of the paper's 6-vector keeps or flips its sign:

- y -> -y (the image's rows reversed): y, alpha, gamma change sign;
- x -> -x (the image's columns reversed): x, beta, gamma change sign.

The collection set-up must be symmetric too. The flat disk's top face is symmetric under both
(surface data); the disk's rim is symmetric only along the edge (y -> -y), since x -> -x would put
the object on the other side (edge data). The unlabelled displacement's ranges are symmetric, and
gravity is along the (mirror-invariant) surface normal when the pose is level. A mirrored sample
is therefore a sample the sensor could have produced: flipping the image and the signs of its
label doubles (edge) or quadruples (surface) the data the network sees, at no collection cost.
``tests/posenet/test_augment.py`` checks the symmetry on the simulated sensor itself.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import torch

from pbts_drake.posenet import COMPONENTS


@dataclass(frozen=True)
class Mirror:
    """A reflection of S: the image axis it reverses and the sign it gives each 6-vector component."""

    name: str
    image_dim: int  # dimension of an (N, 1, H, W) batch that it reverses: 2 rows, 3 columns
    signs: tuple[float, float, float, float, float, float]  # (x, y, z, alpha, beta, gamma)


MIRROR_Y = Mirror("y -> -y", image_dim=2, signs=(1, -1, 1, -1, 1, -1))
MIRROR_X = Mirror("x -> -x", image_dim=3, signs=(-1, 1, 1, 1, -1, -1))

#: The reflections under which each feature's collection set-up is symmetric.
FEATURE_MIRRORS: dict[str, tuple[Mirror, ...]] = {
    "surface": (MIRROR_Y, MIRROR_X),
    "edge": (MIRROR_Y,),
}


def mirror_group(feature: str) -> list[tuple[tuple[int, ...], np.ndarray]]:
    """Every composition of the feature's mirrors, identity first: (image dims reversed, signs (6,))."""
    if feature not in FEATURE_MIRRORS:
        raise ValueError(f"mirror group: unknown feature {feature!r}")
    group = []
    mirrors = FEATURE_MIRRORS[feature]
    for chosen in itertools.product((False, True), repeat=len(mirrors)):
        dims = tuple(m.image_dim for m, c in zip(mirrors, chosen) if c)
        signs = np.prod([np.array(m.signs, dtype=np.float64) for m, c in zip(mirrors, chosen) if c] or [np.ones(6)],
                        axis=0)
        group.append((dims, signs))
    return group


class MirrorAugmentation:
    """Applies each of a feature's mirrors to a random half of every training batch.

    Works on scaled targets: the label ranges of the components a mirror negates must be centred
    on zero (as the paper's are), so that negating a component negates its scaled value.
    """

    def __init__(self, feature: str, components: tuple[str, ...], centres: np.ndarray,
                 sign_like: tuple[str, ...] = ()):
        """``sign_like``: for extra target columns after the components (e.g. the skin outputs,
        centred on zero), the component whose sign each takes under a mirror."""
        if feature not in FEATURE_MIRRORS:
            raise ValueError(f"mirror augmentation: unknown feature {feature!r}")
        self.mirrors = FEATURE_MIRRORS[feature]
        self._signs = []
        for mirror in self.mirrors:
            signs = np.array([mirror.signs[COMPONENTS.index(c)] for c in components], dtype=np.float32)
            off_centre = [c for c, s, m in zip(components, signs, centres) if s < 0 and abs(m) > 1e-9]
            if off_centre:
                raise ValueError(f"mirror augmentation ({mirror.name}) needs label ranges centred on zero for "
                                 f"{off_centre}: the mirror negates them")
            extra = np.array([mirror.signs[COMPONENTS.index(c)] for c in sign_like], dtype=np.float32)
            self._signs.append(torch.from_numpy(np.concatenate([signs, extra])))

    def __call__(self, images: torch.Tensor, targets: torch.Tensor,
                 generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, 1, H, W) images and (N, k) scaled targets, each mirror applied to a random half."""
        for mirror, signs in zip(self.mirrors, self._signs):
            chosen = torch.rand(len(images), generator=generator) < 0.5
            chosen_images = chosen.to(images.device).view(-1, 1, 1, 1)
            images = torch.where(chosen_images, images.flip(mirror.image_dim), images)
            chosen_targets = chosen.to(targets.device).view(-1, 1)
            targets = torch.where(chosen_targets, targets * signs.to(targets.device), targets)
        return images, targets
