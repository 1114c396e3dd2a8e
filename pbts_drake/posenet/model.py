"""PoseNet: the paper's CNN from a processed tactile image to the pose components of a feature.

The architecture follows the paper (Table "PoseNet parameters", after Lepora & Lloyd 2020):
``conv_layers`` x [3x3 conv ("same" padding) -> activation -> 2x2 max pool] (computed as
conv -> pool -> activation, which is identical for these monotonic activations), flatten,
dropout, one dense layer -> activation, dropout, linear output of the predicted components
(scaled to [-1, 1] by :class:`~pbts_drake.posenet.dataset.LabelScaler`). No batch norm.
Weights are initialised as Keras does (Glorot-uniform kernels, zero biases) and the L1/L2
weight penalties are Keras' kernel regularisers: ``l1 * sum|W| + l2 * sum W^2`` over the conv and
dense kernels (not the biases), added to the loss (MSE, or MAE) during training.

Two presets, each per feature: :data:`PAPER` (the paper's table; 256 filters; heavy on a CPU)
and :data:`CPU_DEFAULT` (much smaller: 16-16-32-64-64 (surface) or 16-32-64-64-64 (edge, with coordinate channels and
x weighted up in the loss) kernels, the MAE loss, mirror augmentation, a moving average of the weights; 14 minutes on a 2-core CPU,
tuned as docs/posenet_tuning.md records).
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from typing import Any, Mapping

import torch
from torch import nn

from pbts_drake.posenet import COMPONENTS

#: Activations the config may name.
ACTIVATIONS = {"relu": nn.ReLU, "elu": nn.ELU}
#: Devices the config may name (besides explicit "cuda:N").
DEVICES = ("cpu", "cuda", "auto")
#: How a conv layer halves the image: a 2x2 max pool after it (the paper's), or its own stride of 2.
DOWNSAMPLING = ("pool", "stride")
#: Arithmetic of the conv layers: float32, or bfloat16 autocast (the weights stay float32). Which
#: is faster depends on the hardware: measure both (``pbts bench``); float32 is the default.
PRECISIONS = ("float32", "bfloat16")
#: Training losses the config may name, on the labels scaled to [-1, 1]: the mean squared error
#: (the paper's) or the mean absolute error (the metric the accuracy targets are stated in).
LOSSES = {"mse": nn.MSELoss, "l1": nn.L1Loss}


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    """Whether ``value`` is a finite int or float (not a bool)."""
    try:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    except OverflowError:  # an int beyond every float
        return False


class WeightedLoss(nn.Module):
    """One of :data:`LOSSES` with a weight per output column (the mean over all elements)."""

    def __init__(self, loss: str, weights: torch.Tensor):
        super().__init__()
        self.elementwise = LOSSES[loss](reduction="none")
        self.register_buffer("weights", weights.reshape(1, -1))

    def forward(self, predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return (self.elementwise(predicted, target) * self.weights).mean()


@dataclass(frozen=True)
class PoseNetConfig:
    """Network and training hyperparameters of a PoseNet.

    Architecture: ``conv_layers`` conv layers of ``filters`` kernels (one number for all layers, as
    in the paper, or one per layer) of ``kernel_size`` x ``kernel_size`` (one odd size, or one per
    layer), each followed by the activation and a 2x2 max pool; one dense layer of
    ``dense_units``; ``dropout`` before the dense and the output layer. Beyond the paper, for fast
    networks: ``downsample`` "stride" halves the image by a stride-2 convolution instead of the
    pool; ``separable`` makes every conv layer after the first depthwise-separable (a depthwise
    k x k then a pointwise 1 x 1 convolution); ``input_size`` (a divisor of the image size) first
    averages the image down to that many pixels a side.
    Regularisation: ``l1``, ``l2`` kernel penalties (Keras semantics).
    Training: Adam at ``learning_rate`` with ``batch_size``; at most ``max_epochs`` epochs,
    early stopping after ``patience`` epochs without a better validation loss (best weights
    restored); the learning rate is multiplied by ``lr_factor`` after ``lr_patience`` epochs without
    improvement, down to ``min_learning_rate``; ``max_train_time_s`` (optional) stops training
    after the epoch that passes that wall time. ``device``: "cpu" (default), "cuda[:N]", or
    "auto" (CUDA when available). ``precision``: "float32" (default) or "bfloat16" (autocast of
    the conv layers; the dense layers, the loss and the weights stay float32): faster only where
    the hardware computes bfloat16 natively (a GPU, a CPU with AMX), so it is asked for, not
    chosen by this code. ``mirror_augmentation``: train on
    randomly mirrored images with their labels' signs changed (the set-up's symmetries, see
    :mod:`~pbts_drake.posenet.augment`). ``ema_decay``: validate and keep an exponential moving
    average of the weights with this decay per step (0: off; the raw weights). ``cosine_anneal``:
    the learning rate (as the plateau rule leaves it) is also scaled by a cosine from 1 to 0 over
    the training budget, whichever of ``max_epochs`` and ``max_train_time_s`` runs out first, so a
    time-limited run ends at a small learning rate. ``loss``: the training and validation loss,
    "mse" (the paper's) or "l1" (mean absolute error), see :data:`LOSSES`. ``coord_channels``:
    the first conv layer also reads two fixed channels of the pixel's column and row, scaled to
    [-1, 1] ("CoordConv", Liu et al. 2018), so that its features can carry where in the image
    they are, not only what they see (an addition to the paper's network; off in PAPER).
    ``loss_weights``: per-component weights of the loss, e.g. ``{"x": 2.0}`` (components not
    named weigh 1; the weights of the predicted components are normalised to a mean of 1), to
    spend the network's capacity where the accuracy target is tightest. ``skin_aux_weight``: also
    learn the skin's shear and twist (``TactileDataset.skin_targets``) as three auxiliary outputs
    with this loss weight each (0: none). They make the network tell the skin's state apart from
    the pose it resembles (a twisted skin from a yawed edge); they are trained only, and dropped
    from the saved network.
    """

    conv_layers: int = 5
    filters: int | tuple[int, ...] = 32
    kernel_size: int | tuple[int, ...] = 3
    dense_units: int = 128
    activation: str = "relu"
    dropout: float = 0.0
    l1: float = 0.0
    l2: float = 0.0
    batch_size: int = 16
    learning_rate: float = 1e-3
    max_epochs: int = 100
    patience: int = 10
    lr_patience: int = 4
    lr_factor: float = 0.5
    min_learning_rate: float = 1e-6
    max_train_time_s: float | None = None
    seed: int = 0
    device: str = "cpu"
    precision: str = "float32"
    mirror_augmentation: bool = False
    ema_decay: float = 0.0
    cosine_anneal: bool = False
    loss: str = "mse"
    coord_channels: bool = False
    loss_weights: dict[str, float] = field(default_factory=dict, hash=False)  # a dict: not hashed
    skin_aux_weight: float = 0.0
    downsample: str = "pool"
    separable: bool = False
    input_size: int | None = None

    def __post_init__(self):
        for name in ("filters", "kernel_size"):
            if isinstance(getattr(self, name), list):  # from JSON
                object.__setattr__(self, name, tuple(getattr(self, name)))
        self.validate()
        object.__setattr__(self, "loss_weights", {k: float(v) for k, v in self.loss_weights.items()})

    def validate(self) -> None:
        """Raises ValueError naming the first field of the wrong type or out of range, with its value.

        Every config passes here (``__post_init__`` calls it): a preset, ``replace``, a model's
        meta.json, the command line's overrides. Numbers must be finite; integers and flags must
        be ints and bools (not floats, not strings)."""
        def require(ok: bool, name: str, what: str) -> None:
            if not ok:
                raise ValueError(f"PoseNetConfig.{name} must be {what}, got {getattr(self, name)!r}")

        for name in ("conv_layers", "dense_units", "batch_size", "max_epochs"):
            value = getattr(self, name)
            require(_is_int(value) and value > 0, name, "a positive integer")
        for name in ("patience", "lr_patience", "seed"):
            value = getattr(self, name)
            require(_is_int(value) and value >= 0, name, "a non-negative integer")
        widths = self.filters if isinstance(self.filters, tuple) else (self.filters,)
        require(bool(widths) and all(_is_int(f) and f > 0 for f in widths)
                and (not isinstance(self.filters, tuple) or len(self.filters) == self.conv_layers),
                "filters", f"a positive integer or one per conv layer ({self.conv_layers})")
        sizes = self.kernel_size if isinstance(self.kernel_size, tuple) else (self.kernel_size,)
        require(bool(sizes) and all(_is_int(k) and k > 0 and k % 2 == 1 for k in sizes)
                and (not isinstance(self.kernel_size, tuple) or len(self.kernel_size) == self.conv_layers),
                "kernel_size", f"an odd positive integer ('same' padding) or one per conv layer ({self.conv_layers})")
        require(isinstance(self.downsample, str) and self.downsample in DOWNSAMPLING, "downsample",
                f"one of {list(DOWNSAMPLING)}")
        require(self.input_size is None or (_is_int(self.input_size) and self.input_size > 0), "input_size",
                "a positive integer or None")
        require(isinstance(self.activation, str) and self.activation in ACTIVATIONS, "activation",
                f"one of {list(ACTIVATIONS)}")
        require(_is_number(self.dropout) and 0.0 <= self.dropout < 1.0, "dropout", "a number in [0, 1)")
        for name in ("l1", "l2", "min_learning_rate", "skin_aux_weight"):
            value = getattr(self, name)
            require(_is_number(value) and value >= 0.0, name, "a finite number >= 0")
        require(_is_number(self.learning_rate) and self.learning_rate > 0.0, "learning_rate",
                "a finite number > 0")
        require(_is_number(self.lr_factor) and 0.0 < self.lr_factor < 1.0, "lr_factor", "a number in (0, 1)")
        require(self.max_train_time_s is None or (_is_number(self.max_train_time_s) and self.max_train_time_s > 0),
                "max_train_time_s", "a finite number > 0 or None")
        require(_is_number(self.ema_decay) and 0.0 <= self.ema_decay < 1.0, "ema_decay", "a number in [0, 1)")
        for name in ("mirror_augmentation", "cosine_anneal", "coord_channels", "separable"):
            require(isinstance(getattr(self, name), bool), name, "true or false")
        require(isinstance(self.loss, str) and self.loss in LOSSES, "loss", f"one of {list(LOSSES)}")
        require(isinstance(self.loss_weights, Mapping) and all(
                k in COMPONENTS and _is_number(v) and v > 0 for k, v in self.loss_weights.items()),
                "loss_weights", f"a map of components {list(COMPONENTS)} to positive numbers")
        require(isinstance(self.precision, str) and self.precision in PRECISIONS, "precision",
                f"one of {list(PRECISIONS)}")
        require(isinstance(self.device, str) and (self.device in DEVICES or re.fullmatch(r"cuda:\d+", self.device)
                                                  is not None), "device", f"one of {list(DEVICES)} or 'cuda:N'")

    @property
    def layer_filters(self) -> tuple[int, ...]:
        """The number of kernels of each conv layer."""
        if isinstance(self.filters, tuple):
            return self.filters
        return (self.filters,) * self.conv_layers

    @property
    def layer_kernel_sizes(self) -> tuple[int, ...]:
        """The kernel size of each conv layer."""
        if isinstance(self.kernel_size, tuple):
            return self.kernel_size
        return (self.kernel_size,) * self.conv_layers

    def input_side(self, image_size: int) -> int:
        """The side of the image the first conv layer reads (``input_size``, or the image's);
        ValueError if ``input_size`` does not divide ``image_size``."""
        side = image_size if self.input_size is None else self.input_size
        if side > image_size or image_size % side:
            raise ValueError(f"PoseNetConfig.input_size {side} must divide the image size {image_size}")
        return side

    def feature_side(self, image_size: int) -> int:
        """The side of the last conv layer's output for ``image_size`` square images; ValueError if
        the layers halve it to nothing."""
        side = self.input_side(image_size)
        for _ in range(self.conv_layers):
            side = side // 2 if self.downsample == "pool" else (side + 1) // 2
        if side < 1:
            raise ValueError(f"PoseNet: {self.conv_layers} halving conv layers leave nothing of a "
                             f"{self.input_side(image_size)}x{self.input_side(image_size)} image")
        return side

    def component_weights(self, components: tuple[str, ...]) -> torch.Tensor:
        """The loss weight of each of ``components`` (in order), normalised to a mean of 1."""
        weights = torch.tensor([self.loss_weights.get(c, 1.0) for c in components], dtype=torch.float32)
        return weights * (len(components) / weights.sum())

    def replace(self, **changes: Any) -> "PoseNetConfig":
        """A copy with some fields changed (validated)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "PoseNetConfig":
        """The config of a dict (e.g. a model's meta.json); unknown keys raise ValueError."""
        if not isinstance(values, Mapping):
            raise ValueError(f"PoseNetConfig: expected an object of fields, got {type(values).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f"PoseNetConfig: unknown fields {unknown}")
        return cls(**dict(values))


def resolve_device(device: str) -> torch.device:
    """``"auto"`` -> CUDA when available, else CPU; otherwise ``torch.device(device)``."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} requested but CUDA is not available")
    return torch.device(device)


_PAPER_COMMON = dict(conv_layers=5, filters=256, kernel_size=3, dense_units=256, batch_size=16,
                     # Not in the paper's tables: Adam's learning rate and the stopping rules.
                     learning_rate=1e-4, max_epochs=100, patience=10, lr_patience=5, lr_factor=0.5)

#: The paper's PoseNets (Table "PoseNet parameters"), per feature.
PAPER: dict[str, PoseNetConfig] = {
    "surface": PoseNetConfig(**_PAPER_COMMON, activation="elu", dropout=0.0047, l1=1e-4, l2=0.0159),
    "edge": PoseNetConfig(**_PAPER_COMMON, activation="relu", dropout=0.07, l1=1e-4, l2=0.0019),
}

_CPU_COMMON = dict(conv_layers=5, kernel_size=3, batch_size=32, learning_rate=1e-3, max_epochs=200, patience=8,
                   lr_patience=2, lr_factor=0.5, max_train_time_s=14 * 60.0, loss="l1",
                   activation="relu", dropout=0.1, l1=0.0, l2=1e-5, mirror_augmentation=True, ema_decay=0.998)

#: Small PoseNets that train on a 2-core CPU in minutes (docs/posenet_tuning.md), per feature.
CPU_DEFAULT: dict[str, PoseNetConfig] = {
    # The surface's depth weighed twice: the sphere loop's bound (0.2 mm) is its tightest (docs/posenet_tuning.md, fifth round).
    "surface": PoseNetConfig(**_CPU_COMMON, filters=(16, 16, 32, 64, 64), dense_units=128, loss_weights={"z": 2.0}),
    # The edge's x and gamma need more capacity, the learning rate annealed to the budget's end, and
    # x (the tightest target) more of the loss than beta (the loosest), with the pixel coordinates;
    # the skin's shear and twist as auxiliary outputs, and gamma weighed twice, keep the disk loop's
    # yaw reading unbiased (docs/posenet_tuning.md, sixth and seventh rounds).
    "edge": PoseNetConfig(**_CPU_COMMON, filters=(16, 32, 64, 64, 64), dense_units=256, cosine_anneal=True,
                          coord_channels=True, loss_weights={"x": 2.0, "beta": 0.5, "gamma": 2.0},
                          skin_aux_weight=1.0),
}

#: Named presets, for the command line.
PRESETS: dict[str, dict[str, PoseNetConfig]] = {"paper": PAPER, "cpu": CPU_DEFAULT}


def preset(name: str, feature: str) -> PoseNetConfig:
    """The ``"paper"`` or ``"cpu"`` preset of ``feature`` ("surface" or "edge")."""
    if name not in PRESETS:
        raise ValueError(f"unknown PoseNet preset {name!r}; choose from {list(PRESETS)}")
    if feature not in PRESETS[name]:
        raise ValueError(f"unknown feature {feature!r}; choose from {list(PRESETS[name])}")
    return PRESETS[name][feature]


class PoseNet(nn.Module):
    """The PoseNet CNN of ``config`` with ``n_outputs`` outputs for ``image_size`` square images.

    ``forward`` takes (N, 1, H, W) images, either uint8 (0..255, scaled here to [0, 1]) or float
    already in [0, 1], and returns (N, n_outputs) scaled pose components.
    """

    def __init__(self, config: PoseNetConfig, n_outputs: int, image_size: int = 128):
        super().__init__()
        if n_outputs <= 0:
            raise ValueError(f"PoseNet: n_outputs must be positive, got {n_outputs}")
        side = config.feature_side(image_size)
        self.config = config
        self.n_outputs = n_outputs
        self.image_size = image_size
        input_side = config.input_side(image_size)
        self.resize = nn.AvgPool2d(image_size // input_side) if input_side < image_size else None
        act = ACTIVATIONS[config.activation]
        layers: list[nn.Module] = []
        channels = 3 if config.coord_channels else 1
        if config.coord_channels:
            ramp = torch.linspace(-1.0, 1.0, input_side)
            coords = torch.stack([ramp.expand(input_side, input_side), ramp[:, None].expand(input_side, input_side)])
            self.register_buffer("coords", coords[None].contiguous(), persistent=False)  # (1, 2, H, W): column, row
        else:
            self.coords = None
        for k, (width, size) in enumerate(zip(config.layer_filters, config.layer_kernel_sizes)):
            stride = 2 if config.downsample == "stride" else 1
            if config.separable and k > 0:
                conv = nn.Sequential(nn.Conv2d(channels, channels, size, stride=stride, padding=size // 2,
                                               groups=channels), nn.Conv2d(channels, width, 1))
            else:
                conv = nn.Conv2d(channels, width, size, stride=stride, padding=size // 2)
            # conv -> pool -> activation equals the paper's conv -> activation -> pool exactly (a max
            # commutes with a non-decreasing activation) at a quarter of the activation's cost.
            layers += [conv, nn.MaxPool2d(2), act()] if config.downsample == "pool" else [conv, act()]
            channels = width
        self.features = nn.Sequential(*layers)
        self.head = nn.Sequential(
            nn.Flatten(), nn.Dropout(config.dropout),
            nn.Linear(channels * side * side, config.dense_units), act(), nn.Dropout(config.dropout),
            nn.Linear(config.dense_units, n_outputs))
        self.reset_parameters()
        # NHWC is much faster for oneDNN's convolutions with few channels (and the same for 1 channel).
        self.features.to(memory_format=torch.channels_last)

    def reset_parameters(self) -> None:
        """Keras' defaults: Glorot-uniform kernels, zero biases."""
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Linear)):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)

    def kernels(self) -> list[torch.Tensor]:
        """The conv and dense kernels (the regularised weights)."""
        return [m.weight for m in self.modules() if isinstance(m, (nn.Conv2d, nn.Linear))]

    def penalty(self) -> torch.Tensor:
        """Keras' L1/L2 kernel regularisation: ``l1 * sum|W| + l2 * sum W^2``."""
        total = torch.zeros((), device=self.kernels()[0].device)
        if self.config.l1 > 0:
            total = total + self.config.l1 * sum(w.abs().sum() for w in self.kernels())
        if self.config.l2 > 0:
            total = total + self.config.l2 * sum(w.square().sum() for w in self.kernels())
        return total

    def keep_outputs(self, n: int) -> None:
        """Drops every output after the first ``n`` (e.g. the auxiliary ones after training)."""
        last = self.head[-1]
        if not 0 < n <= last.out_features:
            raise ValueError(f"PoseNet.keep_outputs: {n} of {last.out_features} outputs")
        if n == last.out_features:
            return
        kept = nn.Linear(last.in_features, n).to(last.weight.device)
        with torch.no_grad():
            kept.weight.copy_(last.weight[:n])
            kept.bias.copy_(last.bias[:n])
        self.head[-1] = kept
        self.n_outputs = n

    @property
    def first_layer_is_tabulable(self) -> bool:
        """Whether the first layer is the paper's, a 3x3 convolution and a 2x2 pool of the full
        image, which :mod:`~pbts_drake.posenet.binary_input` can look up for binary images."""
        return self.resize is None and self.config.downsample == "pool" and self.config.layer_kernel_sizes[0] == 3

    def with_coords(self, images: torch.Tensor) -> torch.Tensor:
        """(N, 1, H, W) float images -> the first layer's input (averaged down to ``input_size``
        and the coordinate channels appended where the config asks for them), channels-last."""
        if self.resize is not None:
            images = self.resize(images)
        if self.coords is not None:
            images = torch.cat([images, self.coords.expand(images.size(0), -1, -1, -1)], dim=1)  # size(0): traced as dynamic
        return images.contiguous(memory_format=torch.channels_last)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.dtype == torch.uint8:
            images = images.float().mul_(1.0 / 255.0)
        images = self.with_coords(images)
        if self.config.precision == "bfloat16":
            with torch.autocast(images.device.type, dtype=torch.bfloat16):
                features = self.features(images)
            features = features.float()
        else:
            features = self.features(images)
        return self.head(features)
