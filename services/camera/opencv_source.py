"""The OpenCV camera: a V4L2 (USB, CSI) camera by index or device path.

Width, height, fps (and optionally the pixel format) are asked of the device and
read back; a device that gives something else is warned about and what it gives
is used. Colour frames are turned grey here, at the edge.

Stamps: on V4L2, OpenCV's ``CAP_PROP_POS_MSEC`` is the driver's buffer timestamp,
taken when the frame was captured; most drivers (uvcvideo among them) take it on
CLOCK_MONOTONIC. It is moved to CLOCK_REALTIME by the offset between the two
clocks, measured at each read. When the driver gives no such stamp (0, or one
that is not plausibly from the last second), the frame is stamped with the read
time minus ``latency_ms``. ``stamp_source`` says which is in use.
"""

from __future__ import annotations

import glob
import logging
import os
import sys
import time

import cv2
import numpy as np

from common.errors import DeviceError, DeviceTimeoutError

from .camera import Camera, ClockNs, OpenCVCameraConfig
from .file_source import to_grey

logger = logging.getLogger(__name__)

# a driver stamp older than this at read time is not believed (a stamp counted
# from some other epoch, or a frame counter), nanoseconds
_MAX_DRIVER_AGE_NS = 1_000_000_000
# and one this far ahead of the read time is not either (clock skew tolerance)
_MAX_DRIVER_LEAD_NS = 2_000_000

_FIX_HINT = (
    "plug a camera in, or choose another with --device N or --device /dev/videoN "
    "(`v4l2-ctl --list-devices` lists them); without a camera use --source file --path ... "
    "or --source sim"
)


def realtime_offset_ns(tries: int = 3) -> int:
    """CLOCK_REALTIME minus CLOCK_MONOTONIC now, nanoseconds.

    Each try brackets one monotonic reading between two realtime ones; the
    narrowest bracket wins, so a preemption in the middle of one try does not
    put milliseconds of error into a stamp."""
    best_width, best = -1, 0
    for _ in range(tries):
        before = time.time_ns()
        mono = time.monotonic_ns()
        after = time.time_ns()
        if best_width < 0 or after - before < best_width:
            best_width, best = after - before, (before + after) // 2 - mono
    return best


def _video_devices() -> list[str]:
    return sorted(glob.glob("/dev/video*"))


class OpenCVCamera(Camera):
    """A ``Camera`` over ``cv2.VideoCapture``; see the module docstring.

    ``read()`` blocks until the device delivers the next frame.
    """

    blocking = True

    def __init__(self, config: OpenCVCameraConfig, clock_ns: ClockNs = time.time_ns) -> None:
        super().__init__(config, clock_ns)
        self.config: OpenCVCameraConfig = config
        self._capture: cv2.VideoCapture | None = None
        self._pending: tuple[np.ndarray, int] | None = None  # first frame, read by connect()
        self._last_stamp_ns = 0
        self._last_driver_ms = 0.0
        self.stamp_source = "driver" if config.driver_stamp else "read_time"
        # what the device actually gives, after connect()
        self.width = 0
        self.height = 0
        self.fps = 0.0

    @property
    def is_connected(self) -> bool:
        return self._capture is not None

    @property
    def device_name(self) -> str:
        """The device as the user would name it: ``/dev/video0`` or ``index 0``."""
        device = self.config.device
        if device.isdigit():
            return f"/dev/video{device}" if sys.platform.startswith("linux") else f"index {device}"
        return device

    def describe(self) -> str:
        return (
            f"opencv {self.device_name} {self.width}x{self.height}@{self.fps:g} "
            f"(stamps: {self.stamp_source})"
        )

    def _check_device_node(self) -> None:
        """On Linux, say plainly that the device node is missing or not ours."""
        if not sys.platform.startswith("linux"):
            return
        path = self.device_name
        if not os.path.exists(path):
            found = _video_devices()
            there = (
                f"the video devices here are {', '.join(found)}"
                if found
                else "this machine has no /dev/video* device"
            )
            raise DeviceError(f"camera device {path} does not exist ({there}); {_FIX_HINT}")
        if not os.access(path, os.R_OK | os.W_OK):
            raise DeviceError(
                f"camera device {path}: permission denied; add yourself to its group "
                f"(`ls -l {path}`, usually `sudo usermod -aG video $USER`, then log in again)"
            )

    def connect(self) -> None:
        if self.is_connected:
            raise DeviceError(f"camera {self.device_name} is already connected")
        self._check_device_node()
        config = self.config
        source: int | str = int(config.device) if config.device.isdigit() else config.device
        api = cv2.CAP_V4L2 if sys.platform.startswith("linux") else cv2.CAP_ANY
        timeout_ms = int(config.open_timeout_s * 1000)
        capture = cv2.VideoCapture(
            source, api, [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, timeout_ms,
                          cv2.CAP_PROP_READ_TIMEOUT_MSEC, timeout_ms]
        )
        if not capture.isOpened():
            capture.release()
            raise DeviceError(
                f"camera device {self.device_name} could not be opened by OpenCV "
                f"(busy in another program, or not a capture device); {_FIX_HINT}"
            )
        try:
            self._configure(capture)
            self._capture = capture
            self._pending = self._grab(first=True)
        except BaseException:
            self._capture = None
            capture.release()
            raise
        logger.info("camera: %s", self.describe())

    def _configure(self, capture: cv2.VideoCapture) -> None:
        config = self.config
        if config.fourcc:
            capture.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*config.fourcc))
        capture.set(cv2.CAP_PROP_FRAME_WIDTH, config.width)
        capture.set(cv2.CAP_PROP_FRAME_HEIGHT, config.height)
        capture.set(cv2.CAP_PROP_FPS, config.fps)
        self.width = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH))
        self.height = int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self.fps = float(capture.get(cv2.CAP_PROP_FPS))
        if (self.width, self.height) != (config.width, config.height):
            logger.warning(
                "camera %s gives %dx%d, not the %dx%d asked for; using what it gives",
                self.device_name, self.width, self.height, config.width, config.height,
            )
        if self.fps > 0 and abs(self.fps - config.fps) > 0.01 * config.fps:
            logger.warning(
                "camera %s runs at %.3g fps, not the %.3g asked for",
                self.device_name, self.fps, config.fps,
            )
        if config.fourcc:
            code = int(capture.get(cv2.CAP_PROP_FOURCC))
            got = "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4))
            if got != config.fourcc:
                logger.warning(
                    "camera %s uses pixel format %r, not the %r asked for",
                    self.device_name, got, config.fourcc,
                )

    def _grab(self, first: bool = False) -> tuple[np.ndarray, int]:
        assert self._capture is not None
        ok, image = self._capture.read()
        read_ns = self.clock_ns()
        if not ok or image is None:
            if first:
                raise DeviceTimeoutError(
                    f"camera {self.device_name} opened but gave no frame within "
                    f"{self.config.open_timeout_s:g} s; {_FIX_HINT}"
                )
            raise DeviceError(
                f"read from camera {self.device_name} failed (unplugged, or the driver "
                f"timed out); check `dmesg`, then restart the camera service"
            )
        stamp_ns = self._stamp(read_ns)
        if stamp_ns <= self._last_stamp_ns:
            # a repeated buffer is caught on the driver's clock in _stamp; here only
            # CLOCK_REALTIME itself can have stepped back (NTP): say so, carry on
            logger.warning(
                "camera %s: stamp %d ns not after the previous %d ns; did the system clock step?",
                self.device_name, stamp_ns, self._last_stamp_ns,
            )
        self._last_stamp_ns = stamp_ns
        return to_grey(image, f"camera {self.device_name}"), stamp_ns

    def _stamp(self, read_ns: int) -> int:
        fallback_ns = read_ns - int(self.config.latency_ms * 1e6)
        if self.stamp_source != "driver":
            return fallback_ns
        assert self._capture is not None
        driver_ms = float(self._capture.get(cv2.CAP_PROP_POS_MSEC))
        if 0.0 < driver_ms <= self._last_driver_ms:
            # compared on the driver's own clock: the realtime offset may step
            raise DeviceError(
                f"camera {self.device_name} gave a frame with driver stamp {driver_ms:.3f} ms, "
                f"not after the previous one ({self._last_driver_ms:.3f} ms)"
            )
        stamp_ns = int(driver_ms * 1e6) + realtime_offset_ns()
        age_ns = read_ns - stamp_ns
        if driver_ms <= 0.0 or not -_MAX_DRIVER_LEAD_NS <= age_ns <= _MAX_DRIVER_AGE_NS:
            logger.warning(
                "camera %s: driver stamp %.3f ms is not a monotonic capture time "
                "(%.3f s from the read time); stamping with read time - %g ms from now on",
                self.device_name, driver_ms, age_ns / 1e9, self.config.latency_ms,
            )
            self.stamp_source = "read_time"
            return fallback_ns
        self._last_driver_ms = driver_ms
        return stamp_ns

    def read(self) -> tuple[np.ndarray, int]:
        if self._capture is None:
            raise DeviceError(f"camera {self.device_name} is not connected; call connect() first")
        if self._pending is not None:
            frame, self._pending = self._pending, None
            return frame
        return self._grab()

    def close(self) -> None:
        if self._capture is not None:
            self._capture.release()
        self._capture = None
        self._pending = None

