"""Looking at the simulated TacTip: single renders and the README's panel of images."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np

from pbts_drake.core.outputs import RENDER_FILES, PrepareRunFolder, WriteAtomically
from pbts_drake.core.pose import to_transform
from pbts_drake.core.threads import SetComputeThreads
from pbts_drake.station.config import ObjectSpec
from pbts_drake.station.tactip_rig import TactipRig
from pbts_drake.tactip.config import SimTactip
from pbts_drake.tactip.tactip_sensor import TactipFrame


def _png(image: np.ndarray) -> bytes:
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise ValueError("OpenCV could not encode the image as PNG")
    return encoded.tobytes()


def RenderSensor(object_spec: ObjectSpec, pose6: Sequence[float], out_dir: Path, *,
                 slide_from6: Optional[Sequence[float]] = None, seed: int = 0,
                 config: Optional[SimTactip] = None, overwrite: bool = False) -> TactipFrame:
    """Writes raw.png, tactile.png and markers.csv for the sensor at ``pose6`` (mm, deg, in B);
    with ``slide_from6`` it touches down there first and slides in contact to ``pose6``. Earlier
    files in ``out_dir`` are kept (and the render refused) unless ``overwrite``."""
    SetComputeThreads(torch_threads=None)
    out_dir = PrepareRunFolder(out_dir, RENDER_FILES, overwrite)
    config = config or SimTactip()
    config.seed = seed
    rig = TactipRig([object_spec], config)
    if slide_from6 is not None:
        frame = rig.slide(to_transform(slide_from6), to_transform(pose6))
    else:
        frame = rig.press(to_transform(pose6))
    WriteAtomically(out_dir / "raw.png", _png(frame.camera_image))
    WriteAtomically(out_dir / "tactile.png", _png(frame.tactile_image))
    markers = io.StringIO()
    writer = csv.writer(markers)
    writer.writerow(["u_px", "v_px"])
    writer.writerows([[f"{u:.3f}", f"{v:.3f}"] for u, v in frame.marker_px])
    WriteAtomically(out_dir / "markers.csv", markers.getvalue())
    return frame


PANEL = [  # title, sensor pose on the disk (mm, deg; top face at z = 0, rim at r = 55 mm), slide from
    ("rest", [-20, 0, 20, 0, 0, 0], None),
    ("pressed 3 mm", [-20, 0, -3, 0, 0, 0], None),
    ("tilted 12 deg", [-20, 0, -3, 12, 0, 0], None),
    ("edge, yaw 30 deg", [55, 0, -3, 0, 0, 30], None),
    ("slid 4 mm (shear)", [-20, 0, -3, 0, 0, 0], [-16, 0, -3, 0, 0, 0]),
]


def SensorPanel(out_png: Path, seed: int = 0) -> Path:
    """The README figure: raw frames (top) and processed images (bottom) for PANEL's cases."""
    disk = ObjectSpec("package://pbts_drake/objects/disk.sdf", [0, 0, 0, 0, 0, 0])
    config = SimTactip(seed=seed)
    rig = TactipRig([disk], config)
    tiles = []
    for title, pose, slide_from in PANEL:
        if slide_from is None:
            frame = rig.press(to_transform(pose))
        else:
            frame = rig.slide(to_transform(slide_from), to_transform(pose))
        x, y, w, h = config.image_processing.crop
        raw = cv2.resize(frame.camera_image[y:y + h, x:x + w], (256, 256), interpolation=cv2.INTER_AREA)
        tactile = cv2.resize(frame.tactile_image, (256, 256), interpolation=cv2.INTER_NEAREST)
        column = np.vstack([np.full((30, 256), 255, np.uint8), raw, np.full((6, 256), 255, np.uint8), tactile])
        cv2.putText(column, title, (6, 21), cv2.FONT_HERSHEY_SIMPLEX, 0.55, 0, 1, cv2.LINE_AA)
        tiles.append(column)
        tiles.append(np.full((column.shape[0], 6), 255, np.uint8))
    panel = np.hstack(tiles[:-1])
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    return WriteAtomically(out_png, _png(panel))
