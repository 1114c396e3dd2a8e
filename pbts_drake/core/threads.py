"""The process's compute threads, which the applications set (a system's constructor does not).

torch's intra-op threads and OpenCV's workers are process-wide. One each is what the servo loop
wants: a frame's OpenCV calls are too small to split, and torch's workers spin between calls and
can starve the renderer on a busy machine (docs/performance.md).
"""

from typing import Optional


def SetComputeThreads(torch_threads: Optional[int] = 1, opencv_threads: Optional[int] = 1) -> None:
    """Sets torch's intra-op threads and OpenCV's worker threads; None leaves one as it is."""
    if opencv_threads is not None:
        import cv2

        cv2.setNumThreads(int(opencv_threads))
    if torch_threads is not None:
        import torch

        torch.set_num_threads(int(torch_threads))
