"""The camera device interface: one ABC, one config dataclass per backend, one factory.

In the manner of lerobot's ``cameras/camera.py``: a backend implements
``connect()``, ``read()``, ``close()`` and ``is_connected``; its settings are a
dataclass registered under the backend's name (``opencv``, ``file``, ``sim``);
``make_camera(config)`` imports the backend module only when it is asked for, so
the file and simulated cameras never import a device driver they do not need.

Every backend hands out the same thing: a grey ``(height, width)`` uint8 image
(colour is converted at the edge) and the capture time as CLOCK_REALTIME
nanoseconds. A read that fails raises ``DeviceError``; it never returns a black
or a repeated image in place of a new one.
"""

from __future__ import annotations

import importlib
import math
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar

from common.errors import ConfigError, SlipgripError

if TYPE_CHECKING:
    import numpy as np

    from common.messages import Message

ClockNs = Callable[[], int]
"""A clock returning CLOCK_REALTIME nanoseconds (``time.time_ns`` or ``Runtime.now_ns``)."""


class EndOfStream(SlipgripError):
    """Raised by ``read()`` of a finite source (a file without ``loop``) after its
    last frame. Not a fault: the service ends cleanly on it."""


class FrameNotReady(SlipgripError):
    """Raised by ``read()`` when there is nothing to capture yet and that is not a
    device failure (the simulated camera before its first ``sim/truth``). The
    service skips the tick; the message says what it waits for.

    ``routine``: an expected skip (the world has not changed since the last
    frame), logged at DEBUG only and never reported in the status."""

    def __init__(self, text: str, routine: bool = False) -> None:
        super().__init__(text)
        self.routine = routine


@dataclass(kw_only=True)
class CameraConfig:
    """Settings every backend shares.

    ``fps``: the frame rate asked for, frames per second (> 0, <= 1000).
    """

    fps: float = 30.0

    backend: ClassVar[str] = ""
    _registry: ClassVar[dict[str, tuple[type[CameraConfig], str, str]]] = {}

    def validate(self) -> None:
        """Check the settings once, at start-up; raises ``ConfigError`` naming the
        setting, its value and the accepted range."""
        if not 0.0 < self.fps <= 1000.0:
            raise ConfigError(f"camera fps {self.fps!r} out of range (0, 1000]")


C = TypeVar("C", bound=type[CameraConfig])


def register_camera(name: str, module: str, class_name: str) -> Callable[[C], C]:
    """Class decorator: register a config dataclass as the settings of backend
    ``name``, implemented by ``module.class_name`` (imported lazily by
    ``make_camera``). Raises ``ValueError`` if ``name`` is taken."""

    def register(cls: C) -> C:
        if name in CameraConfig._registry:
            raise ValueError(f"camera backend {name!r} registered twice")
        cls.backend = name
        CameraConfig._registry[name] = (cls, module, class_name)
        return cls

    return register


def camera_backends() -> list[str]:
    """The names of the registered backends, sorted."""
    return sorted(CameraConfig._registry)


def config_class(name: str) -> type[CameraConfig]:
    """The config dataclass of backend ``name``; raises ``ConfigError`` for an
    unknown name, listing the known ones."""
    try:
        return CameraConfig._registry[name][0]
    except KeyError:
        raise ConfigError(
            f"unknown camera source {name!r}; choose one of {', '.join(camera_backends())}"
        ) from None


@register_camera("opencv", "services.camera.opencv_source", "OpenCVCamera")
@dataclass(kw_only=True)
class OpenCVCameraConfig(CameraConfig):
    """A V4L2/USB camera through OpenCV.

    ``device``: a device index ("0") or a path ("/dev/video0").
    ``width``, ``height``: the image size asked for, pixels (read back; a device
    that gives another size is warned about and its size is used).
    ``latency_ms``: capture-to-read delay subtracted from the read time when the
    driver gives no capture stamp, milliseconds (>= 0).
    ``driver_stamp``: use the driver's capture stamp when it gives a plausible one.
    ``fourcc``: pixel format to ask for ("MJPG", "YUYV"), or "" for the default.
    ``open_timeout_s``: how long connect() waits for the first frame, seconds.
    """

    device: str = "0"
    width: int = 320
    height: int = 240
    latency_ms: float = 0.0
    driver_stamp: bool = True
    fourcc: str = ""
    open_timeout_s: float = 5.0

    def validate(self) -> None:
        super().validate()
        if not self.device:
            raise ConfigError("camera device is empty; give an index (0) or a path (/dev/video0)")
        if not (1 <= self.width <= 16384 and 1 <= self.height <= 16384):
            raise ConfigError(
                f"camera size {self.width}x{self.height} out of range [1, 16384] pixels"
            )
        if not 0.0 <= self.latency_ms <= 10_000.0:
            raise ConfigError(f"camera latency_ms {self.latency_ms!r} out of range [0, 10000]")
        if self.fourcc and len(self.fourcc) != 4:
            raise ConfigError(f"camera fourcc {self.fourcc!r} is not four characters (e.g. MJPG)")
        if not self.open_timeout_s > 0.0:
            raise ConfigError(f"camera open_timeout_s {self.open_timeout_s!r} must be > 0")


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp")


@register_camera("file", "services.camera.file_source", "FileCamera")
@dataclass(kw_only=True)
class FileCameraConfig(CameraConfig):
    """Frames from a video file, a folder of images (sorted by name) or one image.

    ``path``: the video file, image folder or image file.
    ``loop``: start again after the last frame instead of ending the stream.
    """

    path: Path = field(default_factory=lambda: Path("."))
    loop: bool = False


@register_camera("sim", "services.camera.sim_source", "SimCamera")
@dataclass(kw_only=True)
class SimCameraConfig(CameraConfig):
    """Images rendered from the simulated rig's ``sim/truth``.

    ``width``, ``height``: image size, pixels (the paper's camera: 320x240).
    ``pixels_per_m``: image scale at the plate, pixels per metre (> 0).
    ``noise_std``: standard deviation of additive Gaussian noise, grey levels (>= 0).
    ``blur_px``: standard deviation of a Gaussian blur, pixels (>= 0, 0 = none).
    ``seed``: seed of the noise generator, for repeatable runs.
    ``dot_offset_x_m``, ``dot_offset_y_m``: where the finger's dot is drawn from its
    apex, m on the image axes (0: on the apex). A hand-drawn dot is never exactly
    there; the contact grows around the apex, not around the dot.
    ``truth_timeout_s``: after this long without ``sim/truth`` the camera stops
    rendering (a stale world is not passed off as a new capture), seconds (> 0).
    """

    width: int = 320
    height: int = 240
    pixels_per_m: float = 3500.0
    noise_std: float = 2.0
    blur_px: float = 0.8
    seed: int = 0
    truth_timeout_s: float = 1.0
    dot_offset_x_m: float = 0.0
    dot_offset_y_m: float = 0.0

    def validate(self) -> None:
        super().validate()
        if not (8 <= self.width <= 16384 and 8 <= self.height <= 16384):
            raise ConfigError(
                f"sim camera size {self.width}x{self.height} out of range [8, 16384] pixels"
            )
        if not self.pixels_per_m > 0.0:
            raise ConfigError(f"pixels_per_m {self.pixels_per_m!r} must be > 0")
        if not 0.0 <= self.noise_std <= 128.0:
            raise ConfigError(f"noise_std {self.noise_std!r} out of range [0, 128] grey levels")
        if not 0.0 <= self.blur_px <= 50.0:
            raise ConfigError(f"blur_px {self.blur_px!r} out of range [0, 50] pixels")
        if not self.truth_timeout_s > 0.0:
            raise ConfigError(f"truth_timeout_s {self.truth_timeout_s!r} must be > 0")
        for name in ("dot_offset_x_m", "dot_offset_y_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and abs(value) <= 0.01):
                raise ConfigError(f"{name} {value!r} out of range [-0.01, 0.01] m")


class Camera(ABC):
    """A source of grey images stamped with their capture time.

    ``clock_ns`` is the clock stamps are taken from (CLOCK_REALTIME ns); the
    service passes ``Runtime.now_ns`` so a simulated clock stamps simulated frames.

    ``blocking`` says whether ``read()`` waits for the device to deliver the next
    frame (a real camera paces itself; the service reads it on its own thread)
    or returns at once (file, sim: the service paces it with absolute deadlines).

    Use as a context manager, or call ``connect()`` first and ``close()`` last.
    """

    blocking: ClassVar[bool] = False

    def __init__(self, config: CameraConfig, clock_ns: ClockNs = time.time_ns) -> None:
        config.validate()
        self.config = config
        self.clock_ns = clock_ns

    @property
    @abstractmethod
    def is_connected(self) -> bool:
        """True between a successful ``connect()`` and ``close()``."""

    @abstractmethod
    def connect(self) -> None:
        """Open the device or the file. Raises ``DeviceError`` with what failed and
        how to fix it; raises ``DeviceError`` if already connected."""

    @abstractmethod
    def read(self) -> tuple[np.ndarray, int]:
        """Capture one frame: ``(image, stamp_ns)``, image ``(height, width)``
        uint8 grey, ``stamp_ns`` the capture time (CLOCK_REALTIME ns).

        Raises ``DeviceError`` if the read failed or the camera is not connected,
        ``EndOfStream`` after the last frame of a finite source, ``FrameNotReady``
        when there is nothing to capture yet."""

    @abstractmethod
    def close(self) -> None:
        """Release the device. Safe to call twice or without ``connect()``."""

    def subscriptions(self) -> list[tuple[str, type[Message], Callable[[Any], None]]]:
        """Keys this camera needs every message of, as ``(key, message class, handler)``;
        the service subscribes them. None by default."""
        return []

    def latest_subscriptions(
        self,
    ) -> list[tuple[str, type[Message], Callable[[Callable[[], Any]], None]]]:
        """Keys this camera needs only the newest message of, when it captures, as
        ``(key, message class, take)``: the service calls ``take(latest)`` with the
        reader of ``Runtime.subscribe_latest``. Only the simulated camera has any."""
        return []

    def describe(self) -> str:
        """A short human description for the log ("opencv /dev/video0 320x240@30")."""
        return f"{self.config.backend} camera"

    def __enter__(self) -> Camera:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def make_camera(config: CameraConfig, clock_ns: ClockNs = time.time_ns) -> Camera:
    """Build (not connect) the camera ``config`` describes, importing its backend
    module on first use. Raises ``ConfigError`` for an unknown backend or a bad
    setting."""
    try:
        _, module_name, class_name = CameraConfig._registry[config.backend]
    except KeyError:
        raise ConfigError(
            f"camera config {type(config).__name__} is not a registered backend; "
            f"choose one of {', '.join(camera_backends())}"
        ) from None
    module = importlib.import_module(module_name)
    cls: type[Camera] = getattr(module, class_name)
    return cls(config, clock_ns)
