"""``pbts replay``: re-run the estimator and controller on a recorded LCM log.

A servo run with ``--lcm URL`` publishes, at every control step k (message ``utime`` = k T):
``TACTIP_IMAGE`` (the processed tactile image the estimator read), ``PBTS_X_BS_MEASURED``,
``PBTS_X_FS_ESTIMATED`` and ``PBTS_X_BS_COMMAND`` (the command held since the previous update).
``lcm-logger`` records them. The replay feeds each recorded image to a ``PoseEstimator`` and the
estimate and recorded measured pose to a ``PbtsController``, stepping its update as the run did,
and compares what it gets with what was recorded: the same model gives the same estimates.
"""

from __future__ import annotations

import csv
from collections import defaultdict
from pathlib import Path

import numpy as np
from drake import lcmt_drake_signal, lcmt_image
from pydrake.systems.sensors import ImageGrey8U

from pbts_drake.core.features import resolve_feature
from pbts_drake.core.outputs import OpenNew, PrepareRunFolder
from pbts_drake.core.pose import COLUMN_SUFFIXES, from_transform
from pbts_drake.core.threads import SetComputeThreads
from pbts_drake.servo.pbts_controller import PbtsController
from pbts_drake.servo.pose_estimator import PoseEstimator
from pbts_drake.servo.scenario import Scenario
from pbts_drake.station.lcm_driver import (
    IMAGE_CHANNEL,
    X_BS_COMMAND_CHANNEL,
    X_BS_MEASURED_CHANNEL,
    X_FS_ESTIMATED_CHANNEL,
    DecodeImageMessage,
    DecodePoseSignal,
)

_TYPES = {IMAGE_CHANNEL: lcmt_image, X_BS_MEASURED_CHANNEL: lcmt_drake_signal,
          X_FS_ESTIMATED_CHANNEL: lcmt_drake_signal, X_BS_COMMAND_CHANNEL: lcmt_drake_signal}


def ReadLog(log_file: Path) -> dict[int, dict[str, object]]:
    """The log's messages of our channels, keyed by message utime (the run's clock), then channel."""
    import lcm

    if not Path(log_file).is_file():
        raise ValueError(f"the LCM log {log_file} does not exist (or is not a file)")
    steps: dict[int, dict[str, object]] = defaultdict(dict)
    try:
        events = list(lcm.EventLog(str(log_file), "r"))
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot read the LCM log {log_file}: {e}") from None
    for event in events:
        kind = _TYPES.get(event.channel)
        if kind is None:
            continue
        message = kind.decode(event.data)
        utime = message.header.utime if kind is lcmt_image else message.timestamp
        steps[int(utime)][event.channel] = message
    return dict(sorted(steps.items()))


def ReplayLog(log_file: Path, scenario: Scenario, model_dir: Path, out_dir: Path, overwrite: bool = False) -> dict:
    """Replays ``log_file`` through a fresh estimator and controller; writes replay.csv (an earlier
    one is kept, and the replay refused, unless ``overwrite``)."""
    out_dir = PrepareRunFolder(out_dir, ["replay.csv"], overwrite)
    steps = ReadLog(log_file)
    complete = [t for t, m in steps.items() if len(m) == len(_TYPES)]
    if not complete:
        raise ValueError(f"{log_file} holds no complete control step (channels {sorted(_TYPES)})")
    feature = resolve_feature(scenario.experiment.feature)
    SetComputeThreads(torch_threads=scenario.experiment.estimator.threads)
    estimator = PoseEstimator(model_dir, feature.name, scenario.station.sensor,
                              mirror_average=scenario.experiment.estimator.mirror_average)
    e_context = estimator.CreateDefaultContext()
    estimator.GetInputPort("in_contact").FixValue(e_context, [1.0])
    first = steps[complete[0]]
    controller = PbtsController(feature, scenario.experiment.period_sec,
                                DecodePoseSignal(first[X_BS_COMMAND_CHANNEL]))
    c_context = controller.CreateDefaultContext()
    rows, est_diff, cmd_diff = [], [], []
    for k, t in enumerate(complete):
        messages = steps[t]
        image_array = DecodeImageMessage(messages[IMAGE_CHANNEL])
        image = ImageGrey8U(image_array.shape[1], image_array.shape[0])
        image.mutable_data[:, :, 0] = image_array
        estimator.GetInputPort("tactile_image").FixValue(e_context, image)
        X_FS = estimator.GetOutputPort("X_FS_estimated").Eval(e_context)
        recorded_estimate = from_transform(DecodePoseSignal(messages[X_FS_ESTIMATED_CHANNEL]))
        replayed_estimate = from_transform(X_FS)
        # The command recorded at this step is the one the previous update made.
        replayed_command = from_transform(controller.GetOutputPort("X_BS_command").Eval(c_context))
        recorded_command = from_transform(DecodePoseSignal(messages[X_BS_COMMAND_CHANNEL]))
        if k > 0:
            cmd_diff.append(np.abs(replayed_command - recorded_command).max())
        est_diff.append(np.abs(replayed_estimate - recorded_estimate).max())
        rows.append([k, t * 1e-6, *recorded_estimate, *replayed_estimate, *recorded_command, *replayed_command])
        controller.GetInputPort("X_FS_estimated").FixValue(c_context, X_FS)
        controller.GetInputPort("X_BS_measured").FixValue(c_context, DecodePoseSignal(messages[X_BS_MEASURED_CHANNEL]))
        c_context.SetDiscreteState(controller.EvalUniquePeriodicDiscreteUpdate(c_context))
    with OpenNew(out_dir / "replay.csv") as f:
        writer = csv.writer(f)
        writer.writerow(["step", "t_s"] + [f"{p}_{s}" for p in ("logged_est", "replayed_est", "logged_cmd",
                                                                 "replayed_cmd") for s in COLUMN_SUFFIXES])
        writer.writerows(rows)
    return {"steps": len(complete), "max_estimate_difference": float(max(est_diff)),
            "max_command_difference": float(max(cmd_diff)) if cmd_diff else 0.0}
