"""The file camera: frames from a video file, a folder of images or one image.

A folder is read in name order (so ``frame_0001.png`` ... sort as written); a
video is decoded by OpenCV. Colour images are turned grey here, at the edge.
The file has no clock of its own, so a frame is stamped with the time it is read
(the service reads it at the frame's deadline): that is its capture time as far
as the rest of the rig can tell.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import cv2
import numpy as np

from common.errors import DeviceError

from .camera import IMAGE_SUFFIXES, Camera, ClockNs, EndOfStream, FileCameraConfig

logger = logging.getLogger(__name__)


def to_grey(image: np.ndarray, what: str) -> np.ndarray:
    """``image`` as a ``(h, w)`` uint8 grey array: BGR/BGRA are converted, 16-bit
    is scaled down. Raises ``DeviceError`` naming ``what`` for any other shape."""
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    if image.dtype != np.uint8:
        raise DeviceError(f"{what}: pixel type {image.dtype} is not 8- or 16-bit")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    elif image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    elif image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    if image.ndim != 2 or image.size == 0:
        raise DeviceError(f"{what}: image of shape {image.shape} is not a grey or colour picture")
    return np.ascontiguousarray(image)


class FileCamera(Camera):
    """A ``Camera`` over ``FileCameraConfig.path``; see the module docstring."""

    blocking = False

    def __init__(self, config: FileCameraConfig, clock_ns: ClockNs = time.time_ns) -> None:
        super().__init__(config, clock_ns)
        self.config: FileCameraConfig = config
        self._images: list[Path] | None = None  # folder or single image
        self._video: cv2.VideoCapture | None = None
        self._index = 0  # next image of the folder / frames read from the video in this pass
        self.frames_read = 0  # over all passes

    @property
    def is_connected(self) -> bool:
        return self._images is not None or self._video is not None

    def describe(self) -> str:
        what = "video" if self._video is not None else "images"
        loop = ", looped" if self.config.loop else ""
        return f"file {what} {self.config.path} at {self.config.fps:g} fps{loop}"

    def connect(self) -> None:
        if self.is_connected:
            raise DeviceError(f"file camera {self.config.path} is already connected")
        path = Path(self.config.path)
        if not path.exists():
            raise DeviceError(
                f"file camera: {path} does not exist; give a video file, a folder of "
                f"images or an image with --path"
            )
        if path.is_dir():
            images = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not images:
                raise DeviceError(
                    f"file camera: folder {path} holds no images "
                    f"(looked for {', '.join('*' + s for s in IMAGE_SUFFIXES)})"
                )
            # decode the first one now, so a folder of junk fails at start-up
            self._load(images[0])
            self._images = images
            logger.info("file camera: %d images in %s", len(images), path)
        elif path.suffix.lower() in IMAGE_SUFFIXES:
            self._load(path)
            self._images = [path]
        else:
            self._video = self._open_video(path)
            logger.info(
                "file camera: video %s, %s frames", path,
                int(self._video.get(cv2.CAP_PROP_FRAME_COUNT)) or "unknown",
            )
        self._index = 0

    def _open_video(self, path: Path) -> cv2.VideoCapture:
        video = cv2.VideoCapture(str(path))
        if not video.isOpened():
            video.release()
            raise DeviceError(
                f"file camera: OpenCV cannot open {path} as a video; give a video file "
                f"OpenCV can decode (e.g. MJPG in .avi), a folder of images or an image"
            )
        return video

    def _load(self, path: Path) -> np.ndarray:
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise DeviceError(f"file camera: cannot decode image {path}")
        return to_grey(image, str(path))

    def read(self) -> tuple[np.ndarray, int]:
        if not self.is_connected:
            raise DeviceError("file camera is not connected; call connect() first")
        # the frame is taken at the deadline; decoding time is not part of its age
        stamp_ns = self.clock_ns()
        if self._images is not None:
            if self._index >= len(self._images):
                if not self.config.loop:
                    raise EndOfStream(f"end of {self.config.path} after {self.frames_read} frames")
                self._index = 0
            image = self._load(self._images[self._index])
        else:
            image = self._read_video()
        self._index += 1
        self.frames_read += 1
        return image, stamp_ns

    def _read_video(self) -> np.ndarray:
        assert self._video is not None
        ok, image = self._video.read()
        if not ok:
            if self._index == 0:
                raise DeviceError(f"file camera: no frame could be decoded from {self.config.path}")
            expected = int(self._video.get(cv2.CAP_PROP_FRAME_COUNT))
            if expected > 0 and self._index < expected - 1:
                logger.warning(
                    "file camera: %s ended at frame %d of the %d its header announces",
                    self.config.path, self._index, expected,
                )
            if not self.config.loop:
                raise EndOfStream(f"end of {self.config.path} after {self.frames_read} frames")
            # reopen rather than seek: seeking is unreliable for some codecs
            self._video.release()
            self._video = self._open_video(Path(self.config.path))
            self._index = 0
            ok, image = self._video.read()
            if not ok:
                raise DeviceError(f"file camera: {self.config.path} gave no frame when reopened")
        return to_grey(image, f"{self.config.path} frame {self._index}")

    def close(self) -> None:
        if self._video is not None:
            self._video.release()
        self._video = None
        self._images = None
