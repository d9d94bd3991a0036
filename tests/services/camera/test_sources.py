"""The camera backends on their own: file, opencv (over a stand-in capture), the factory."""

from __future__ import annotations

import logging
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from common.errors import ConfigError, DeviceError, DeviceTimeoutError
from services.camera import opencv_source
from services.camera.camera import (
    EndOfStream,
    FileCameraConfig,
    OpenCVCameraConfig,
    SimCameraConfig,
    camera_backends,
    config_class,
    make_camera,
)
from services.camera.file_source import FileCamera
from services.camera.opencv_source import OpenCVCamera
from tests.conftest import REPO


def _pattern(i: int, width: int = 40, height: int = 30) -> np.ndarray:
    image = np.full((height, width), 10 * i, np.uint8)
    image[i % height, :] = 255
    return image


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    for i in (2, 0, 1):
        cv2.imwrite(str(tmp_path / f"img{i}.png"), cv2.cvtColor(_pattern(i), cv2.COLOR_GRAY2BGR))
    return tmp_path


def test_factory_knows_the_backends_and_rejects_others() -> None:
    assert camera_backends() == ["file", "opencv", "sim"]
    assert config_class("sim") is SimCameraConfig
    with pytest.raises(ConfigError, match="file, opencv, sim"):
        config_class("usb")


def test_factory_imports_backends_lazily(folder: Path) -> None:
    code = (
        "import sys\n"
        "from pathlib import Path\n"
        "from services.camera.camera import make_camera, FileCameraConfig\n"
        f"cam = make_camera(FileCameraConfig(path=Path({str(folder)!r})))\n"
        "assert type(cam).__name__ == 'FileCamera'\n"
        "loaded = [m for m in ('services.camera.opencv_source', 'services.camera.sim_source') if m in sys.modules]\n"
        "assert not loaded, loaded\n"
    )
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True, timeout=60)


@pytest.mark.parametrize(
    "config",
    [
        FileCameraConfig(fps=0.0),
        OpenCVCameraConfig(width=0),
        OpenCVCameraConfig(latency_ms=-1.0),
        OpenCVCameraConfig(fourcc="MJPEG"),
        SimCameraConfig(pixels_per_m=0.0),
        SimCameraConfig(noise_std=-1.0),
    ],
)
def test_bad_settings_are_refused_at_start(config: Any) -> None:
    with pytest.raises(ConfigError):
        make_camera(config)


def test_folder_is_read_in_name_order_grey_then_ends(folder: Path) -> None:
    clock = iter(range(1000, 2000, 100))
    camera = FileCamera(FileCameraConfig(path=folder), clock_ns=lambda: next(clock))
    with pytest.raises(DeviceError, match="connect"):
        camera.read()
    with camera:
        assert camera.is_connected
        got = [camera.read() for _ in range(3)]
        with pytest.raises(EndOfStream):
            camera.read()
    assert not camera.is_connected
    for i, (image, stamp_ns) in enumerate(got):
        assert image.dtype == np.uint8 and image.ndim == 2
        np.testing.assert_array_equal(image, _pattern(i))
        assert stamp_ns == 1000 + 100 * i


def test_folder_loops(folder: Path) -> None:
    with FileCamera(FileCameraConfig(path=folder, loop=True)) as camera:
        images = [camera.read()[0] for _ in range(7)]
    for i, image in enumerate(images):
        np.testing.assert_array_equal(image, _pattern(i % 3))


def test_one_image_and_16_bit(tmp_path: Path) -> None:
    path = tmp_path / "deep.png"
    cv2.imwrite(str(path), (_pattern(3).astype(np.uint16) << 8) | 0x7F)
    with FileCamera(FileCameraConfig(path=path)) as camera:
        image, _ = camera.read()
        with pytest.raises(EndOfStream):
            camera.read()
    np.testing.assert_array_equal(image, _pattern(3))


def test_video_loops_by_reopening(tmp_path: Path) -> None:
    path = tmp_path / "v.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 30.0, (40, 30))
    for i in range(4):
        writer.write(cv2.cvtColor(_pattern(i * 5), cv2.COLOR_GRAY2BGR))
    writer.release()
    with FileCamera(FileCameraConfig(path=path, loop=True)) as camera:
        images = [camera.read()[0] for _ in range(9)]
    for i, image in enumerate(images):
        assert np.abs(image.astype(int) - _pattern((i % 4) * 5).astype(int)).mean() < 4.0
    with FileCamera(FileCameraConfig(path=path)) as camera:
        for _ in range(4):
            camera.read()
        with pytest.raises(EndOfStream):
            camera.read()


def test_second_connect_is_an_error(folder: Path) -> None:
    with FileCamera(FileCameraConfig(path=folder)) as camera, pytest.raises(DeviceError, match="already"):
        camera.connect()


# ---- opencv over a stand-in for cv2.VideoCapture (this machine has no camera)


class FakeCapture:
    """Stands in for cv2.VideoCapture: gives 200x100 BGR frames, and as POS_MSEC
    whatever ``driver_ms`` returns at the last read (like V4L2's buffer stamp)."""

    frames_left = 3
    opened = True
    driver_ms: Any = staticmethod(lambda: time.monotonic_ns() / 1e6 - 20.0)  # 20 ms old

    def __init__(self, source: Any, api: int, params: list[int]) -> None:
        self.source = source
        self.props: dict[int, float] = {}
        self.stamp_ms = 0.0
        self.released = False

    def isOpened(self) -> bool:  # noqa: N802 -- OpenCV's name
        return self.opened

    def set(self, prop: int, value: float) -> bool:
        self.props[prop] = value
        return True

    def get(self, prop: int) -> float:
        if prop == cv2.CAP_PROP_POS_MSEC:
            return self.stamp_ms
        if prop == cv2.CAP_PROP_FRAME_WIDTH:
            return 200.0  # not what was asked
        if prop == cv2.CAP_PROP_FRAME_HEIGHT:
            return 100.0
        return self.props.get(prop, 0.0)

    def read(self) -> tuple[bool, np.ndarray | None]:
        if FakeCapture.frames_left <= 0:
            return False, None
        FakeCapture.frames_left -= 1
        self.stamp_ms = float(type(self).driver_ms())
        frame = np.zeros((100, 200, 3), np.uint8)
        frame[:, :, 2] = 255  # pure red in BGR
        return True, frame

    def release(self) -> None:
        self.released = True


@pytest.fixture
def fake_capture(monkeypatch: pytest.MonkeyPatch) -> type[FakeCapture]:
    monkeypatch.setattr(opencv_source.cv2, "VideoCapture", FakeCapture)
    monkeypatch.setattr(OpenCVCamera, "_check_device_node", lambda self: None)
    monkeypatch.setattr(FakeCapture, "frames_left", 3)
    return FakeCapture


def test_opencv_driver_stamp_moves_to_realtime(fake_capture: type[FakeCapture], caplog: Any) -> None:
    caplog.set_level(logging.WARNING)
    camera = OpenCVCamera(OpenCVCameraConfig(device="0", width=320, height=240))
    with camera:
        assert "gives 200x100" in caplog.text  # asked 320x240, warned, used what it gives
        assert (camera.width, camera.height) == (200, 100)
        image, stamp_ns = camera.read()
        read_ns = time.time_ns()
    assert image.shape == (100, 200) and image.dtype == np.uint8
    assert image.mean() == pytest.approx(0.299 * 255, abs=1.0)  # red through BGR->grey
    assert camera.stamp_source == "driver"
    # the frame was 20 ms old at capture; allow for the test's own scheduling
    assert 15e6 < read_ns - stamp_ns < 200e6


def test_opencv_without_driver_stamp_uses_read_time_minus_latency(
    fake_capture: type[FakeCapture], monkeypatch: pytest.MonkeyPatch, caplog: Any
) -> None:
    monkeypatch.setattr(FakeCapture, "driver_ms", staticmethod(lambda: 33.3))  # a frame time, not a clock
    camera = OpenCVCamera(OpenCVCameraConfig(latency_ms=50.0), clock_ns=lambda: 10_000_000_000)
    with camera:
        _, stamp_ns = camera.read()
    assert camera.stamp_source == "read_time"
    assert "not a monotonic capture time" in caplog.text
    assert stamp_ns == 10_000_000_000 - 50_000_000


def test_opencv_failed_read_is_an_error_naming_the_device(fake_capture: type[FakeCapture]) -> None:
    camera = OpenCVCamera(OpenCVCameraConfig(device="/dev/video3"))
    with camera:
        camera.read()  # the first frame, read by connect()
        camera.read()
        camera.read()
        with pytest.raises(DeviceError, match="/dev/video3"):
            camera.read()


def test_opencv_no_first_frame_is_a_timeout(fake_capture: type[FakeCapture], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(FakeCapture, "frames_left", 0)
    camera = OpenCVCamera(OpenCVCameraConfig())
    with pytest.raises(DeviceTimeoutError, match="no frame within"):
        camera.connect()
    assert not camera.is_connected


def test_opencv_repeated_stamp_is_not_a_new_frame(
    fake_capture: type[FakeCapture], monkeypatch: pytest.MonkeyPatch
) -> None:
    fixed_ms = time.monotonic_ns() / 1e6 - 5.0
    monkeypatch.setattr(FakeCapture, "driver_ms", staticmethod(lambda: fixed_ms))
    with OpenCVCamera(OpenCVCameraConfig()) as camera:
        camera.read()
        with pytest.raises(DeviceError, match="not after the previous"):
            camera.read()


def test_opencv_device_that_will_not_open(fake_capture: type[FakeCapture], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(FakeCapture, "opened", False)
    with pytest.raises(DeviceError, match=r"/dev/video2 could not be opened.*--device"):
        OpenCVCamera(OpenCVCameraConfig(device="2")).connect()


@pytest.mark.skipif(bool(list(Path("/dev").glob("video*"))), reason="a camera device is present")
def test_opencv_missing_node_says_so() -> None:
    with pytest.raises(DeviceError, match=r"/dev/video0 does not exist.*no /dev/video\* device"):
        OpenCVCamera(OpenCVCameraConfig()).connect()
