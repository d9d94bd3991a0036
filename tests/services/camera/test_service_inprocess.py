"""The camera service on the in-process bus (simulated clock): pacing, sim rendering,
waiting, decimation of a faster device, faults; and the flags -> config merge."""

from __future__ import annotations

import argparse
import threading
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from common import keys
from common.errors import ConfigError, DeviceError
from common.inprocess import InProcessBus
from common.messages import Frame, SimTruth
from common.runtime import Runtime, Timer
from services.camera import service as service_module
from services.camera.__main__ import build_parser, config_from_args
from services.camera.camera import (
    Camera,
    CameraConfig,
    FileCameraConfig,
    FrameNotReady,
    OpenCVCameraConfig,
    SimCameraConfig,
)
from services.camera.service import CameraService
from services.camera.sim_source import SimCamera
from tests.conftest import wait_until


def collect_frames(bus: InProcessBus) -> list[Frame]:
    frames: list[Frame] = []
    bus.runtime("probe").subscribe(keys.FRAME, Frame, frames.append)
    return frames


def test_file_source_is_paced_on_deadlines_and_ends(tmp_path: Path) -> None:
    for i in range(5):
        cv2.imwrite(str(tmp_path / f"{i}.png"), np.full((8, 8), i * 40, np.uint8))
    with InProcessBus(status_period_s=None) as bus:
        frames = collect_frames(bus)
        start_ns = bus.now_ns
        rt = bus.add(CameraService(FileCameraConfig(path=tmp_path, fps=25.0)))
        bus.run_for(1.0)
        assert rt.stop_requested and rt.exit_code == 0
    assert [f.seq for f in frames] == [0, 1, 2, 3, 4]
    assert [f.image()[0, 0] for f in frames] == [0, 40, 80, 120, 160]
    # capture times one period apart from the first deadline, exactly, on the simulated clock
    assert [f.stamp_ns - start_ns for f in frames] == [40_000_000 * (i + 1) for i in range(5)]


def truth(**overrides: float) -> SimTruth:
    """A SimTruth of a gripped, tangentially loaded finger (unstamped unless given)."""
    values: dict[str, Any] = dict(
        phi=0.3, mu=0.8, grip_force_n=1.0, load_force_n=0.2, contact_radius_m=0.006,
        displacement_m=0.002, gross_slip=False, object_slip_m=0.0,
    )
    values.update(overrides)
    return SimTruth(**values)


def bright_box(image: np.ndarray) -> tuple[float, float, float]:
    """Centre (x, y) and half width of the pixels brighter than mid-grey."""
    ys, xs = np.nonzero(image > 110)
    return (xs.min() + xs.max()) / 2.0, (ys.min() + ys.max()) / 2.0, (xs.max() - xs.min() + 1) / 2.0


def feed_truth(sim: Runtime, period_s: float, **overrides: float) -> Timer:
    """Publish a SimTruth stamped with the simulated clock every ``period_s``."""
    return sim.every(period_s, lambda: sim.publish(keys.SIM_TRUTH, truth(stamp_ns=sim.now_ns(), **overrides)))


def test_sim_renders_truth_with_the_disc_offset_along_the_load() -> None:
    config = SimCameraConfig(fps=30.0, noise_std=0.0, blur_px=0.0, pixels_per_m=3500.0)
    with InProcessBus(status_period_s=None) as bus:
        frames = collect_frames(bus)
        bus.add(CameraService(config))
        sim = bus.runtime("sim")
        bus.run_for(0.5)
        assert frames == []  # no world yet: no frame
        start_ns = bus.now_ns
        feed_truth(sim, 0.01)
        bus.run_for(1.0)
    assert 28 <= len(frames) <= 31
    assert [f.seq for f in frames] == list(range(len(frames)))
    # stamped with the instant each picture shows: a truth's stamp, 10 ms grid
    assert all((f.stamp_ns - start_ns) % 10_000_000 == 0 for f in frames)
    assert (np.diff([f.stamp_ns for f in frames]) > 0).all()
    image = frames[-1].image()
    assert image.shape == (240, 320)
    cx, cy, half_width = bright_box(image)
    # dot at the image centre, disc 0.002 m * 3500 px/m = 7 px down (+y, the default load direction)
    assert cx == pytest.approx(159.5, abs=0.6)
    assert cy == pytest.approx(119.5 + 7.0, abs=0.6)
    assert half_width == pytest.approx(0.006 * 3500.0, abs=0.6)
    assert image[119, 159] < 60 and image[120, 160] < 60  # the dark dot at the centre


def test_sim_pictures_each_truth_once() -> None:
    with InProcessBus(status_period_s=None) as bus:
        frames = collect_frames(bus)
        rt = bus.add(CameraService(SimCameraConfig(fps=30.0)))
        feed_truth(bus.runtime("sim"), 0.1)  # the world moves on at 10 Hz only
        bus.run_for(2.05)
    stamps = [f.stamp_ns for f in frames]
    assert 19 <= len(frames) <= 21
    assert len(set(stamps)) == len(stamps)  # no second picture of the same instant
    assert rt.last_error is None  # an expected skip is not an error


def test_sim_follows_the_load_direction_and_object_slip() -> None:
    config = SimCameraConfig(noise_std=0.0, blur_px=0.0)
    camera = SimCamera(config, clock_ns=lambda: 7)
    camera.connect()
    world = truth(displacement_m=0.001, object_slip_m=0.004)  # unstamped
    world.load_direction = (-1.0, 0.0)  # type: ignore[attr-defined]  # a field the contract may add
    camera.on_truth(world)
    image, stamp_ns = camera.read()
    assert stamp_ns == 7  # an unstamped truth: its arrival time
    cx, cy, _ = bright_box(image)
    # dot slid 14 px left with the object, the disc a further 3.5 px left of it
    assert cx == pytest.approx(159.5 - 14.0 - 3.5, abs=0.6)
    assert cy == pytest.approx(119.5, abs=0.6)


def test_sim_noise_is_fresh_per_frame_and_seeded() -> None:
    def two_frames(seed: int) -> tuple[np.ndarray, np.ndarray]:
        camera = SimCamera(SimCameraConfig(seed=seed, noise_std=3.0), clock_ns=lambda: 10)
        camera.connect()
        camera.on_truth(truth(stamp_ns=1))
        first = camera.read()[0]
        with pytest.raises(FrameNotReady):
            camera.read()  # the same instant again
        camera.on_truth(truth(stamp_ns=2))  # the same world, a later instant
        return first, camera.read()[0]

    a1, a2 = two_frames(1)
    b1, _ = two_frames(1)
    assert not np.array_equal(a1, a2)  # a new capture of a still world is not a copy
    np.testing.assert_array_equal(a1, b1)
    assert abs(float(a1.astype(float).mean()) - float(a2.astype(float).mean())) < 1.0


def test_sim_stops_on_stale_truth_and_says_why() -> None:
    with InProcessBus(status_period_s=None) as bus:
        frames = collect_frames(bus)
        rt = bus.add(CameraService(SimCameraConfig(fps=20.0, truth_timeout_s=0.5)))
        sim = bus.runtime("sim")
        feeder = feed_truth(sim, 0.01)
        bus.run_for(0.5)
        feeder.cancel()  # the simulator stops
        bus.run_for(2.0)
        assert 9 <= len(frames) <= 11  # the frames of the 0.5 s it ran, then none
        assert rt.last_error is not None and "sim/truth" in rt.last_error
        feed_truth(sim, 0.01)  # the world comes back: so do the frames
        bus.run_for(0.3)
    assert len(frames) >= 14
    assert [f.seq for f in frames] == list(range(len(frames)))


class ScriptedCamera(Camera):
    """A self-paced (blocking) camera replaying given stamps, then failing."""

    blocking = True

    def __init__(self, stamps_ns: list[int]) -> None:
        super().__init__(CameraConfig(fps=30.0))
        self._stamps = list(stamps_ns)
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        self._connected = True

    def read(self) -> tuple[np.ndarray, int]:
        if not self._stamps:
            raise DeviceError("scripted camera unplugged")
        return np.zeros((4, 4), np.uint8), self._stamps.pop(0)

    def close(self) -> None:
        self._connected = False


def test_faster_device_is_decimated_then_a_failed_read_is_a_fault() -> None:
    period_60_ns = 1_000_000_000 // 60
    stamps = [5_000_000_000 + i * period_60_ns for i in range(60)]  # one second at 60 fps
    service = CameraService(CameraConfig(fps=30.0), camera=ScriptedCamera(stamps))
    with InProcessBus(status_period_s=None) as bus:
        frames = collect_frames(bus)
        rt = bus.add(service)
        reader = service._reader
        assert reader is not None
        reader.join(5.0)
        wait_until(lambda: not reader.is_alive(), 5.0, what="the reader to stop")
        bus.run_for(0.1)
        assert service.fault is not None and "unplugged" in service.fault
        assert rt.last_error == service.fault
    assert len(frames) == 30 and service.frames_dropped == 30
    assert [f.seq for f in frames] == list(range(30))
    assert set(np.diff([f.stamp_ns for f in frames])) == {2 * period_60_ns}


def test_service_close_releases_the_camera(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((4, 4), np.uint8))
    service = CameraService(FileCameraConfig(path=tmp_path, loop=True))
    with InProcessBus(status_period_s=None) as bus:
        bus.add(service)
        bus.run_for(0.2)
        assert service.camera is not None and service.camera.is_connected
    assert not service.camera.is_connected
    service.close()  # twice is fine


def parse(*argv: str) -> argparse.Namespace:
    return build_parser().parse_args(list(argv))


def test_flags_win_over_rig_toml_which_wins_over_defaults(tmp_path: Path) -> None:
    toml = tmp_path / "rig.toml"
    toml.write_text(
        '[camera]\nsource = "sim"\nfps = 15\nnoise_std = 0.5\npixels_per_m = 4000\nthreshold = "auto"\n'
    )
    config = config_from_args(parse("--config", str(toml), "--fps", "20"))
    assert isinstance(config, SimCameraConfig)
    assert (config.fps, config.noise_std, config.pixels_per_m, config.blur_px) == (20.0, 0.5, 4000.0, 0.8)
    config = config_from_args(parse("--config", str(toml), "--pixels-per-m", "5000"))
    assert isinstance(config, SimCameraConfig) and config.pixels_per_m == 5000.0


def test_flags_map_onto_the_opencv_config() -> None:
    config = config_from_args(parse("--device", "/dev/video2", "--latency-ms", "12", "--no-driver-stamp"))
    assert config.backend == "opencv" and isinstance(config, OpenCVCameraConfig)
    assert (config.device, config.latency_ms, config.driver_stamp) == ("/dev/video2", 12.0, False)


def test_bad_flag_values_are_config_errors() -> None:
    with pytest.raises(ConfigError, match="fps"):
        config_from_args(parse("--source", "sim", "--fps", "-3"))
    with pytest.raises(ConfigError, match="--path"):
        config_from_args(parse("--source", "file"))


class StuckCamera(ScriptedCamera):
    """A self-paced camera whose read() hangs until released, then fails."""

    def __init__(self) -> None:
        super().__init__([])
        self.release = threading.Event()

    def read(self) -> tuple[np.ndarray, int]:
        self.release.wait(10.0)
        raise DeviceError("stuck camera gave up")


def test_stalled_device_is_reported_while_the_read_hangs(monkeypatch: pytest.MonkeyPatch) -> None:
    fake_mono_s = [100.0]
    monkeypatch.setattr(service_module.time, "monotonic", lambda: fake_mono_s[0])
    camera = StuckCamera()
    service = CameraService(CameraConfig(fps=30.0), camera=camera)
    with InProcessBus(status_period_s=None) as bus:
        rt = bus.add(service)
        bus.run_for(0.5)
        assert rt.last_error is None  # silent for no time at all yet
        fake_mono_s[0] += 1.5
        bus.run_for(0.5)
        assert rt.last_error is not None and "no frame from" in rt.last_error
        assert service.fault is None  # a stall is reported, the driver's timeout makes it a fault
        camera.release.set()
        assert service._reader is not None
        service._reader.join(5.0)
        bus.run_for(0.1)
        assert service.fault == "stuck camera gave up"


def test_a_flag_of_another_source_is_warned_about(caplog: pytest.LogCaptureFixture, tmp_path: Path) -> None:
    config = config_from_args(parse("--source", "file", "--path", str(tmp_path), "--device", "1", "--loop"))
    assert isinstance(config, FileCameraConfig) and config.loop
    assert "--device does not apply to --source file" in caplog.text
    assert "--loop" not in caplog.text
