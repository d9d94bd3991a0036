"""The camera service as a real process on zenoh loopback, read by a test subscriber."""

from __future__ import annotations

import signal
import statistics
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import zenoh

from common import keys
from common.messages import Frame, SimTruth, Status, decode, encode
from common.render import render_contact
from tests.conftest import ProcessManager, wait_until

FPS = 30.0
N_IMAGES = 12
SIZE = (96, 72)  # width, height: small, so the test is quick


class Collector:
    """Frames and statuses of one rig, gathered by a zenoh subscriber callback."""

    def __init__(self, session: zenoh.Session, rig: str) -> None:
        self._lock = threading.Lock()
        self.frames: list[Frame] = []
        self.statuses: list[Status] = []
        self._subs = [
            session.declare_subscriber(keys.full_key(rig, keys.FRAME), self._on_frame),
            session.declare_subscriber(keys.full_key(rig, keys.status_key("camera")), self._on_status),
        ]

    def _on_frame(self, sample: zenoh.Sample) -> None:
        frame = decode(sample.payload.to_bytes(), Frame)
        with self._lock:
            self.frames.append(frame)

    def _on_status(self, sample: zenoh.Sample) -> None:
        status = decode(sample.payload.to_bytes(), Status)
        with self._lock:
            self.statuses.append(status)

    def frame_count(self) -> int:
        with self._lock:
            return len(self.frames)

    def last_error(self) -> str | None:
        with self._lock:
            return self.statuses[-1].last_error if self.statuses else None


@pytest.fixture
def listen_endpoint(free_port: int) -> str:
    return f"tcp/127.0.0.1:{free_port}"


@pytest.fixture
def collector(
    open_session: Callable[..., zenoh.Session], listen_endpoint: str, rig_name: str
) -> Iterator[Collector]:
    session = open_session(listen=[listen_endpoint])
    yield Collector(session, rig_name)


def camera_args(rig: str, endpoint: str, *flags: str) -> list[str]:
    return ["-m", "services.camera", "--rig", rig, "--connect", endpoint, *flags]


def contact_images(n: int) -> list[np.ndarray]:
    """``n`` distinct contact images: the disc moves one pixel right per image."""
    width, height = SIZE
    return [
        render_contact(width, height, radius_px=20.0, offset_px=(float(i), 0.0), dot_radius_px=3.0)
        for i in range(n)
    ]


@pytest.fixture
def image_folder(tmp_path: Path) -> tuple[Path, list[np.ndarray]]:
    folder = tmp_path / "frames"
    folder.mkdir()
    images = contact_images(N_IMAGES)
    # written out of order, so only sorting by name gives the sequence
    for i in reversed(range(N_IMAGES)):
        # colour on disk: the service must turn it grey at the edge
        assert cv2.imwrite(str(folder / f"frame_{i:04d}.png"), cv2.cvtColor(images[i], cv2.COLOR_GRAY2BGR))
    (folder / "notes.txt").write_text("not an image; ignored")
    return folder, images


def test_folder_every_frame_in_order_then_exit_0(
    processes: ProcessManager,
    collector: Collector,
    listen_endpoint: str,
    rig_name: str,
    image_folder: tuple[Path, list[np.ndarray]],
) -> None:
    folder, images = image_folder
    proc = processes.python(
        *camera_args(rig_name, listen_endpoint, "--source", "file", "--path", str(folder), "--fps", str(FPS)),
        name="camera",
    )
    assert proc.wait(timeout_s=30) == 0, proc.output()
    wait_until(lambda: collector.frame_count() >= N_IMAGES, 5.0, what="all frames")
    frames = collector.frames
    assert [f.seq for f in frames] == list(range(N_IMAGES)), proc.output()
    for frame, image in zip(frames, images, strict=True):
        assert (frame.width, frame.height, frame.encoding) == (*SIZE, "mono8")
        np.testing.assert_array_equal(frame.image(), image)
    stamps = [f.stamp_ns for f in frames]
    steps_s = np.diff(stamps) / 1e9
    assert (steps_s > 0).all()
    # deadline pacing: the typical step is one period (load may skip a tick, so the median)
    assert statistics.median(steps_s) == pytest.approx(1.0 / FPS, rel=0.3)
    assert "end of" in proc.output()


def test_video_file_is_a_source(
    processes: ProcessManager, collector: Collector, listen_endpoint: str, rig_name: str, tmp_path: Path
) -> None:
    path = tmp_path / "clip.avi"
    images = contact_images(8)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), FPS, SIZE)
    assert writer.isOpened()
    for image in images:
        writer.write(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR))
    writer.release()
    proc = processes.python(
        *camera_args(rig_name, listen_endpoint, "--source", "file", "--path", str(path), "--fps", "60"),
        name="camera",
    )
    assert proc.wait(timeout_s=30) == 0, proc.output()
    wait_until(lambda: collector.frame_count() >= len(images), 5.0, what="all video frames")
    frames = collector.frames
    assert [f.seq for f in frames] == list(range(len(images)))
    for i, frame in enumerate(frames):
        assert (frame.width, frame.height) == SIZE
        # MJPG is lossy: each decoded frame is nearest to its own source image
        errors = [np.abs(frame.image().astype(int) - im.astype(int)).mean() for im in images]
        assert int(np.argmin(errors)) == i
        assert errors[i] < 3.0


def test_loop_restarts_and_sigterm_exits_0(
    processes: ProcessManager,
    collector: Collector,
    listen_endpoint: str,
    rig_name: str,
    image_folder: tuple[Path, list[np.ndarray]],
) -> None:
    folder, images = image_folder
    proc = processes.python(
        *camera_args(
            rig_name, listen_endpoint, "--source", "file", "--path", str(folder), "--loop", "--fps", "100"
        ),
        name="camera",
    )
    wait_until(lambda: collector.frame_count() >= N_IMAGES + 3, 20.0, what="frames of a second pass")
    assert proc.stop(signal.SIGTERM, timeout_s=5.0) == 0, proc.output()
    frames = collector.frames
    first = frames[0].seq
    assert [f.seq for f in frames] == list(range(first, first + len(frames)))
    for frame in frames:
        np.testing.assert_array_equal(frame.image(), images[frame.seq % N_IMAGES])


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_stops_a_live_camera_with_exit_0(
    processes: ProcessManager, collector: Collector, listen_endpoint: str, rig_name: str, tmp_path: Path, sig: int
) -> None:
    image = tmp_path / "still.png"
    cv2.imwrite(str(image), contact_images(1)[0])
    proc = processes.python(
        *camera_args(rig_name, listen_endpoint, "--source", "file", "--path", str(image), "--loop"),
        name="camera",
    )
    wait_until(lambda: collector.frame_count() >= 3, 20.0, what="frames")
    assert proc.stop(sig, timeout_s=5.0) == 0, proc.output()


def test_bad_image_mid_folder_is_a_fault_in_the_status(
    processes: ProcessManager, collector: Collector, listen_endpoint: str, rig_name: str, tmp_path: Path
) -> None:
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, image in enumerate(contact_images(3)):
        cv2.imwrite(str(folder / f"a{i}.png"), image)
    (folder / "b_broken.png").write_bytes(b"\x89PNG not really")
    cv2.imwrite(str(folder / "c_after.png"), contact_images(1)[0])
    proc = processes.python(
        *camera_args(rig_name, listen_endpoint, "--source", "file", "--path", str(folder)),
        name="camera",
    )
    error = wait_until(
        lambda: (e := collector.last_error()) and "b_broken.png" in e and e, 20.0, what="the fault in the status"
    )
    assert "cannot decode" in error
    assert proc.alive  # a fault stops publishing, not the service
    assert proc.stop(signal.SIGINT) == 0, proc.output()
    # never a frame passed off as new after the failed read: exactly the three good ones
    assert [f.seq for f in collector.frames] == [0, 1, 2]
    assert "b_broken.png" in proc.output()


@pytest.mark.parametrize(
    ("make_path", "expected"),
    [
        (lambda tmp: tmp / "missing", "does not exist"),
        (lambda tmp: (tmp / "empty").mkdir() or tmp / "empty", "holds no images"),
        (lambda tmp: (tmp / "junk.avi").write_bytes(b"no video here") and tmp / "junk.avi", "cannot open"),
    ],
    ids=["missing", "empty-folder", "not-a-video"],
)
def test_bad_path_fails_clearly(
    processes: ProcessManager, tmp_path: Path, rig_name: str, make_path: Callable[[Path], Path], expected: str
) -> None:
    path = make_path(tmp_path)
    proc = processes.python("-m", "services.camera", "--rig", rig_name, "--source", "file", "--path", str(path))
    assert proc.wait(timeout_s=20) == 1
    out = proc.output()
    assert expected in out and str(path) in out
    assert "Traceback" not in out


def test_file_source_needs_a_path(processes: ProcessManager, rig_name: str) -> None:
    proc = processes.python("-m", "services.camera", "--rig", rig_name, "--source", "file")
    assert proc.wait(timeout_s=20) == 2
    assert "--path" in proc.output()


@pytest.mark.skipif(bool(list(Path("/dev").glob("video*"))), reason="a camera device is present")
@pytest.mark.parametrize(("device", "node"), [("0", "/dev/video0"), ("/dev/video7", "/dev/video7")])
def test_opencv_without_a_device_names_it_and_the_fix(
    processes: ProcessManager, rig_name: str, device: str, node: str
) -> None:
    proc = processes.python("-m", "services.camera", "--rig", rig_name, "--source", "opencv", "--device", device)
    assert proc.wait(timeout_s=20) == 1
    out = proc.output()
    assert node in out
    assert "--device" in out and "--source file" in out  # how to fix it
    assert "Traceback" not in out


def test_sim_source_renders_published_truth(
    processes: ProcessManager, collector: Collector, listen_endpoint: str, rig_name: str,
    open_session: Callable[..., zenoh.Session],
) -> None:
    session = open_session(connect=[listen_endpoint])
    publisher = session.declare_publisher(keys.full_key(rig_name, keys.SIM_TRUTH))
    proc = processes.python(
        *camera_args(
            rig_name, listen_endpoint, "--source", "sim", "--width", "120", "--height", "90",
            "--pixels-per-m", "2000", "--noise-std", "0", "--blur-px", "0",
        ),
        name="camera",
    )
    world = SimTruth(
        phi=0.2, mu=0.8, grip_force_n=1.0, load_force_n=0.1, contact_radius_m=0.01,
        displacement_m=0.0025, gross_slip=False, object_slip_m=0.0,
    )
    stop = threading.Event()

    def feed() -> None:  # the simulator's side, at 50 Hz
        while not stop.wait(0.02):
            publisher.put(encode(world))

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    try:
        wait_until(lambda: collector.frame_count() >= 5, 20.0, what="rendered frames")
    finally:
        stop.set()
        feeder.join(2.0)
    assert proc.stop(signal.SIGINT) == 0, proc.output()
    frame = collector.frames[-1]
    assert (frame.width, frame.height) == (120, 90)
    ys, xs = np.nonzero(frame.image() > 110)
    # radius 0.01 m * 2000 px/m = 20 px; disc 5 px below the dot at the image centre
    assert (xs.max() - xs.min() + 1) / 2.0 == pytest.approx(20.0, abs=0.6)
    assert (ys.min() + ys.max()) / 2.0 == pytest.approx(44.5 + 5.0, abs=0.6)
