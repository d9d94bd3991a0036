"""The camera service: frames from a ``Camera`` published as ``Frame`` on ``camera/frame``.

Pacing:
- a source that paces itself (``Camera.blocking``: a real camera) is read on a
  thread of its own; each frame is handed to the service thread with
  ``call_soon``. If the device runs faster than ``fps``, frames are dropped to
  keep the configured rate (a frame is kept when its stamp reaches the next
  deadline, deadlines one period apart);
- a source that does not (file, sim) is read on the service thread by a
  periodic timer at ``fps`` (``Runtime.every``, absolute deadlines).

Failure behaviour (the README has the table):
- a failed read (``DeviceError``) is logged, put in the status
  (``report_error``) and is a fault: nothing more is published; the service
  stays up, showing the fault in its status, until it is stopped;
- ``EndOfStream`` (the end of a file without ``loop``) ends the service cleanly,
  after the last frame has been published;
- ``FrameNotReady`` (the sim camera without a recent ``sim/truth``) skips the
  tick; after ``WAIT_REPORT_S`` of it, the reason goes in the status;
- no frame from a self-paced device for ``max(STALL_MIN_S, STALL_PERIODS / fps)``
  is reported in the status (the driver's read timeout then makes it a fault).
"""

from __future__ import annotations

import logging
import threading
import time
from functools import partial
from typing import TYPE_CHECKING

import numpy as np

from common import keys
from common.errors import DeviceError
from common.messages import Frame

from .camera import Camera, CameraConfig, EndOfStream, FrameNotReady, make_camera

if TYPE_CHECKING:
    from common.runtime import Runtime, Timer

logger = logging.getLogger(__name__)

SERVICE = "camera"
WAIT_REPORT_S = 1.0
STALL_MIN_S = 1.0
STALL_PERIODS = 5.0
WATCHDOG_PERIOD_S = 0.25
THREAD_JOIN_S = 1.0


class CameraService:
    """Publishes the frames of the camera ``config`` describes.

    ``camera``: an already built (not connected) camera to use instead of
    ``make_camera(config, rt.now_ns)``; for tests and in-process rigs.

    ``attach`` connects the camera (unless it already is) and raises
    ``DeviceError`` (with how to fix it) if that fails; ``close`` releases it.
    """

    name = SERVICE

    def __init__(self, config: CameraConfig, camera: Camera | None = None) -> None:
        config.validate()
        self.config = config
        self.camera = camera
        self.period_s = 1.0 / config.fps
        self.frames_published = 0
        self.frames_dropped = 0  # by rate decimation of a faster device
        self.fault: str | None = None
        self.ended = False
        self._rt: Runtime | None = None
        self._stop = threading.Event()
        self._closed = False
        self._reader: threading.Thread | None = None
        self._timer: Timer | None = None
        self._next_due_ns = 0
        self._last_frame_mono = time.monotonic()
        self._stalled = False
        self._waiting_since_ns: int | None = None
        self._wait_reported = False

    # ---- wiring ---------------------------------------------------------
    def attach(self, rt: Runtime) -> None:
        """Connect the camera and start publishing on ``rt``; raises ``DeviceError``
        if the camera cannot be opened."""
        self._rt = rt
        if self.camera is None:
            self.camera = make_camera(self.config, rt.now_ns)
        if not self.camera.is_connected:  # __main__ connects first, to fail before zenoh
            self.camera.connect()
        logger.info("camera: publishing %s on %s", self.camera.describe(), keys.FRAME)
        for key, cls, handler in self.camera.subscriptions():
            rt.subscribe(key, cls, handler)
        for key, cls, take in self.camera.latest_subscriptions():
            take(rt.subscribe_latest(key, cls))
        self._last_frame_mono = time.monotonic()
        if self.camera.blocking:
            self._reader = threading.Thread(
                target=self._read_loop, name="camera-reader", daemon=True
            )
            self._reader.start()
            self._timer = rt.every(WATCHDOG_PERIOD_S, self._watchdog)
        else:
            self._timer = rt.every(self.period_s, self._tick)

    def close(self) -> None:
        """Stop reading and release the camera. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        reader, self._reader = self._reader, None
        if reader is not None and reader is not threading.current_thread():
            reader.join(THREAD_JOIN_S)
            if reader.is_alive():
                # releasing a capture another thread is blocked in is not safe;
                # the daemon thread goes with the process
                logger.warning("camera: reader still blocked in read(); not releasing the device")
                return
        if self.camera is not None:
            self.camera.close()

    # ---- the service thread ---------------------------------------------
    def _tick(self) -> None:
        """One frame deadline of a source the service paces."""
        if self._stop.is_set() or self.fault is not None or self.ended:
            return
        assert self.camera is not None
        try:
            image, stamp_ns = self.camera.read()
        except EndOfStream as end:
            self._end(str(end))
        except FrameNotReady as wait:
            if wait.routine:
                logger.debug("camera: tick skipped: %s", wait)
            else:
                self._not_ready(str(wait))
        except DeviceError as err:
            self._fail(str(err))
        else:
            self._publish(image, stamp_ns)

    def _publish(self, image: np.ndarray, stamp_ns: int) -> None:
        if self.fault is not None or self.ended:
            return
        assert self._rt is not None
        self._waiting_since_ns = None
        self._wait_reported = False
        self._last_frame_mono = time.monotonic()
        if self._stalled:
            self._stalled = False
            logger.info("camera: frames again")
        self._rt.publish(keys.FRAME, Frame.from_image(image, stamp_ns))
        self.frames_published += 1

    def _offer(self, image: np.ndarray, stamp_ns: int) -> None:
        """A frame from a self-paced device: keep it if it reaches the next deadline."""
        period_ns = int(self.period_s * 1e9)
        if self._next_due_ns and stamp_ns < self._next_due_ns - period_ns // 4:
            self.frames_dropped += 1
            return
        self._next_due_ns = (
            self._next_due_ns + period_ns
            if self._next_due_ns and stamp_ns < self._next_due_ns + period_ns
            else stamp_ns + period_ns
        )
        self._publish(image, stamp_ns)

    def _end(self, text: str) -> None:
        assert self._rt is not None
        self.ended = True
        self._cancel_timer()
        logger.info("camera: %s; stopping", text)
        self._rt.request_stop()

    def _fail(self, text: str) -> None:
        if self.fault is not None:
            return
        assert self._rt is not None
        self.fault = text
        self._cancel_timer()
        logger.error("camera fault, publishing stopped: %s", text)
        self._rt.report_error(text)
        self._stop.set()

    def _cancel_timer(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    def _not_ready(self, text: str) -> None:
        assert self._rt is not None
        now_ns = self._rt.now_ns()
        if self._waiting_since_ns is None:
            self._waiting_since_ns = now_ns
            logger.info("camera: waiting: %s", text)
        elif not self._wait_reported and now_ns - self._waiting_since_ns > WAIT_REPORT_S * 1e9:
            self._wait_reported = True
            logger.warning("camera: no frame for %.3g s: %s", WAIT_REPORT_S, text)
            self._rt.report_error(text)

    def _watchdog(self) -> None:
        if self.fault is not None or self.ended or self._stalled:
            return
        silent_s = time.monotonic() - self._last_frame_mono
        if silent_s > max(STALL_MIN_S, STALL_PERIODS * self.period_s):
            assert self._rt is not None and self.camera is not None
            self._stalled = True
            text = f"no frame from {self.camera.describe()} for {silent_s:.2g} s"
            logger.warning("camera: %s", text)
            self._rt.report_error(text)

    # ---- the reader thread (self-paced devices) ---------------------------
    def _read_loop(self) -> None:
        assert self._rt is not None and self.camera is not None
        rt, camera = self._rt, self.camera
        while not self._stop.is_set():
            try:
                image, stamp_ns = camera.read()
            except EndOfStream as end:
                rt.call_soon(partial(self._end, str(end)))
                return
            except FrameNotReady:
                # a self-paced source that is not ready yet: ask again shortly
                self._stop.wait(self.period_s)
                continue
            except DeviceError as err:
                rt.call_soon(partial(self._fail, str(err)))
                return
            except Exception as err:  # a driver bug must still end up in the status
                logger.exception("camera: unexpected error in read()")
                rt.call_soon(partial(self._fail, f"camera read crashed: {err!r}"))
                return
            rt.call_soon(partial(self._offer, image, stamp_ns))
