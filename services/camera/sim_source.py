"""The simulated camera: contact images rendered from the simulated rig's ``sim/truth``.

The world the camera looks at is the latest ``SimTruth``; ``read()`` renders it
with ``common.render.render_contact`` at the camera's scale, with fresh noise,
and stamps the frame with the truth's ``stamp_ns`` (the instant the picture
shows; the arrival time for an unstamped truth). A truth is pictured once: a
tick with no newer truth than the last frame's is skipped (``FrameNotReady``,
routine), so with a truth slower than ``fps`` the frame rate is the truth's.
Following docs/physics.md
("the simulator renders the paper's premise"): the dot is stuck to the plate
while the contact sticks, and the contact disc is offset from it by the
displacement delta along the load; after gross slip the whole finger, dot and
disc, has moved by ``object_slip_m`` along the load.

Geometry (image axes: x right, y down, the wrench's x and y):
- contact radius, pixels = ``contact_radius_m * pixels_per_m``;
- dot = image centre + ``object_slip_m * pixels_per_m * u``;
- contact centre = dot + ``displacement_m * pixels_per_m * u``;
where ``u`` is the unit load direction in the plate plane: from the truth's
``load_direction`` ([ux, uy]) when it has one, else +y (down the image, the
paper's "downward load").

When no truth has arrived yet, or the last one is older than
``truth_timeout_s``, ``read()`` raises ``FrameNotReady``: a stale world is not
passed off as a new capture.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from common import keys
from common.errors import DeviceError
from common.messages import SimTruth
from common.render import render_contact

from .camera import Camera, ClockNs, FrameNotReady, SimCameraConfig

if TYPE_CHECKING:
    from common.messages import Message

logger = logging.getLogger(__name__)

DEFAULT_LOAD_DIRECTION = (0.0, 1.0)


def load_direction(truth: Any) -> tuple[float, float]:
    """The unit load direction (ux, uy) in image axes from a SimTruth: its
    ``load_direction`` field if present and non-zero, else ``DEFAULT_LOAD_DIRECTION``."""
    raw = getattr(truth, "load_direction", None)
    if raw is not None:
        try:
            ux, uy = (float(v) for v in raw)
        except (TypeError, ValueError):
            ux = uy = 0.0
        norm = math.hypot(ux, uy)
        if math.isfinite(norm) and norm > 0.0:
            return ux / norm, uy / norm
    return DEFAULT_LOAD_DIRECTION


def render_truth(truth: Any, config: SimCameraConfig, rng: np.random.Generator) -> np.ndarray:
    """The ``(height, width)`` uint8 image the camera of ``config`` sees of the
    world ``truth`` (a SimTruth, or anything with its fields, in metres).
    Raises ``ValueError`` for a negative or non-finite radius."""
    ppm = config.pixels_per_m
    radius_m = float(truth.contact_radius_m)
    if not (math.isfinite(radius_m) and radius_m >= 0.0):
        raise ValueError(f"sim/truth contact_radius_m {radius_m!r} is not a radius")
    ux, uy = load_direction(truth)
    slip_px = float(getattr(truth, "object_slip_m", 0.0) or 0.0) * ppm
    delta_px = float(truth.displacement_m) * ppm
    centre_x = (config.width - 1) / 2.0
    centre_y = (config.height - 1) / 2.0
    dot = (centre_x + slip_px * ux, centre_y + slip_px * uy)
    # the contact is centred on the apex, the dot drawn dot_offset from it
    d0x, d0y = config.dot_offset_x_m * ppm, config.dot_offset_y_m * ppm
    return render_contact(
        width=config.width,
        height=config.height,
        radius_px=radius_m * ppm,
        offset_px=(delta_px * ux - d0x, delta_px * uy - d0y),
        dot_px=dot,
        blur_sigma_px=config.blur_px,
        noise_sigma=config.noise_std,
        rng=rng,
    )


class SimCamera(Camera):
    """A ``Camera`` rendering ``sim/truth``; see the module docstring.

    The service hands it the reader of the newest truth (``latest_subscriptions``):
    the truth comes at the simulator's 500 Hz and a frame needs one, so a truth is
    decoded only when a frame is rendered from it, and none wakes the service
    between frames. ``on_truth`` takes one directly (tests, other wiring).
    ``read()`` never blocks.
    """

    blocking = False

    def __init__(self, config: SimCameraConfig, clock_ns: ClockNs = time.time_ns) -> None:
        super().__init__(config, clock_ns)
        self.config: SimCameraConfig = config
        self._connected = False
        self._rng = np.random.default_rng(config.seed)
        self._truth: Any = None
        self._truth_ns = 0  # when the latest truth arrived, on clock_ns
        self._latest_truth: Callable[[], tuple[Any, int] | None] | None = None
        self._last_stamp_ns = 0  # of the last frame handed out
        self.truths_received = 0

    @property
    def is_connected(self) -> bool:
        return self._connected

    def describe(self) -> str:
        c = self.config
        return (
            f"sim {c.width}x{c.height}@{c.fps:g} from {keys.SIM_TRUTH}, "
            f"{c.pixels_per_m:g} px/m, noise {c.noise_std:g}, blur {c.blur_px:g} px"
        )

    def connect(self) -> None:
        if self._connected:
            raise DeviceError("sim camera is already connected")
        self._connected = True

    def latest_subscriptions(
        self,
    ) -> list[tuple[str, type[Message], Callable[[Callable[[], Any]], None]]]:
        return [(keys.SIM_TRUTH, SimTruth, self._take_truth_reader)]

    def _take_truth_reader(self, latest: Callable[[], tuple[Any, int] | None]) -> None:
        self._latest_truth = latest

    def on_truth(self, truth: Any) -> None:
        """Take ``truth`` (a SimTruth) as the world the next frames show."""
        self._truth = truth
        self._truth_ns = self.clock_ns()
        self.truths_received += 1

    def read(self) -> tuple[np.ndarray, int]:
        if not self._connected:
            raise DeviceError("sim camera is not connected; call connect() first")
        now_ns = self.clock_ns()
        newest = self._latest_truth() if self._latest_truth is not None else None
        if newest is not None and newest[0] is not self._truth:
            self._truth, self._truth_ns = newest
            self.truths_received += 1
        if self._truth is None:
            raise FrameNotReady(f"no {keys.SIM_TRUTH} yet; is the sim service running?")
        age_s = (now_ns - self._truth_ns) / 1e9
        if age_s > self.config.truth_timeout_s:
            raise FrameNotReady(
                f"last {keys.SIM_TRUTH} is {age_s:.3g} s old (> {self.config.truth_timeout_s:g} s)"
            )
        # The image shows the world as it was at the truth's stamp: that is its
        # capture time. Stamping it "now" instead would pair it with a wrench up
        # to one truth period newer, and the inversion amplifies such a mismatch
        # (a 2 ms lag on a 7 N/s load ramp moved phi by 0.1 near phi = 0.15).
        stamp_ns = int(self._truth.stamp_ns) or self._truth_ns  # unstamped: its arrival
        if stamp_ns <= self._last_stamp_ns:
            # the world has not moved on since the last frame (truth slower than
            # fps): a second picture of the same instant would be a repeated frame
            raise FrameNotReady(f"no new {keys.SIM_TRUTH} since the last frame", routine=True)
        try:
            image = render_truth(self._truth, self.config, self._rng)
        except ValueError as err:
            # a bad truth is the simulator's fault, not the camera's: skip, do not die
            raise FrameNotReady(f"cannot render {keys.SIM_TRUTH}: {err}") from err
        self._last_stamp_ns = stamp_ns
        return image, stamp_ns

    def close(self) -> None:
        self._connected = False
        self._truth = None
