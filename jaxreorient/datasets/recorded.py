"""A :class:`jaxreorient.world.World` that replays recorded frames (image files or a video), so the
loop's perception runs on real images. It has no robot: :meth:`RecordedWorld.execute` refuses,
in one line. A lab with a camera and a robot implements ``render`` with its camera and
``execute`` with its arm instead (README, "Bring your camera and robot")."""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np

from jaxreorient.geometry import check_rigid
from jaxreorient.perception.estimator import check_camera_matrix
from jaxreorient.world import Frame

__all__ = ["RecordedWorld", "RecordedWorldCannotExecute", "video_frames"]


class RecordedWorldCannotExecute(RuntimeError):
    """A recorded world was asked to move the object."""


def video_frames(path: str | os.PathLike, every: int = 1) -> Iterator[tuple[int, np.ndarray]]:
    """``(frame index, (H, W, 3) uint8 RGB)`` of every ``every``-th frame of a video (OpenCV
    ``VideoCapture``), or ValueError naming the file when it cannot be opened."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such video file")
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise ValueError(f"{path}: OpenCV cannot open the video")
        i = 0
        while True:
            ok, bgr = cap.read()
            if not ok:
                return
            if i % max(1, int(every)) == 0:
                yield i, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            i += 1
    finally:
        cap.release()


class RecordedWorld:
    """Frames from image files or a video, one per :meth:`render`, with a fixed camera.

    Args:
      K: (3, 3) the camera's intrinsics.
      images: image files, in order; or
      video: a video file (read frame by frame, every ``every``-th).
      T_world_cam: (4, 4) the camera's pose in the world (the loop's goal is ``R_world_cam R_CN``,
        so it must be the camera the database was taken with); default the identity.
    """

    def __init__(self, K, images: Sequence[str | os.PathLike] | None = None, video: str | os.PathLike | None = None,
                 T_world_cam=None, every: int = 1):
        if (images is None) == (video is None):
            raise ValueError("RecordedWorld takes images or a video, one of them")
        self.K = check_camera_matrix(K)
        self.T_world_cam = np.eye(4) if T_world_cam is None else check_rigid(T_world_cam, "T_world_cam")
        if images is not None:
            paths = [Path(p) for p in images]
            if not paths:
                raise ValueError("RecordedWorld: no images given")
            for p in paths:
                if not p.is_file():
                    raise ValueError(f"{p}: no such image file")
            self._frames = ((i, p) for i, p in enumerate(paths))
        else:
            self._frames = video_frames(video, every)
        self.index = -1
        """Index of the frame last rendered (the video's frame number, or the image's position)."""

    def render(self) -> Frame:
        """The next recorded frame; ``StopIteration`` when there are no more."""
        from jaxreorient.datasets.views import read_rgb

        i, item = next(self._frames)
        rgb = read_rgb(item, f"image {i}") if isinstance(item, Path) else item
        self.index = i
        return Frame(rgb=rgb, K=self.K.copy(), T_world_cam=self.T_world_cam.copy(), time=float(i))

    def execute(self, plan, spec) -> dict:
        """Refuses: recorded frames cannot move the object."""
        raise RecordedWorldCannotExecute("RecordedWorld replays recorded frames and cannot execute motions; "
                                         "implement World.execute with your robot to run the plan")
