"""``slipgrip view``: a live Foxglove WebSocket server relaying the rig's keys.

Open the Foxglove app, "Open connection", ``ws://127.0.0.1:8765``. Frames come
as ``foxglove.RawImage`` (with the contact outline and the dot drawn in when
``common.vision.analyze_contact`` finds them), every other message as a JSON
object with a JSON schema (the Plot panel plots its fields, e.g.
``/slipgrip/rig0/force/wrench.tangential_force_n``). Frames are thinned to
``--image-rate-hz`` and numbers to ``--max-rate-hz`` per key, so a browser keeps up.
"""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from common import keys
from common.errors import DeviceError
from common.runtime import run_service
from common.settings import add_args, from_args, setting
from common.transport import add_common_args
from services.recorder import foxglove_json
from services.recorder.mcapio import key_filter

log = logging.getLogger(__name__)

SERVICE = "view"
DEFAULT_PORT = 8765


def overlay_contact(image: np.ndarray) -> tuple[np.ndarray, str]:
    """The frame as RGB with the contact circle (green) and the dot (red) drawn in.

    Returns (image, encoding): ``(H, W, 3) rgb8`` with the overlay, or the
    mono8 image unchanged when the contact is not found or common.vision is
    not available.
    """
    try:
        import cv2

        # late: importing common.vision compiles its numba kernels (about 2 s), paid only
        # by a view that overlays a frame
        from common.errors import ContactImageError
        from common.vision import analyze_contact
    except ImportError:
        return image, "mono8"
    try:
        found = analyze_contact(image, method="binary")
    except (ContactImageError, ValueError):
        return image, "mono8"
    rgb = cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    cx, cy = found.centroid_px
    dx, dy = found.dot_px
    shift = 4  # cv2 draws at 1/16 px with shift=4
    scale = 1 << shift
    cv2.circle(rgb, (round(cx * scale), round(cy * scale)),
               max(1, round(found.contact_radius_px * scale)), (0, 255, 0), 1, cv2.LINE_AA, shift)
    cv2.circle(rgb, (round(dx * scale), round(dy * scale)), 2 * scale, (255, 0, 0), -1,
               cv2.LINE_AA, shift)
    return rgb, "rgb8"


@dataclass(frozen=True)
class ViewSettings:
    """The settings of ``slipgrip view``. Raises ValueError for a rate not > 0."""

    host: str = setting("127.0.0.1", "address to serve on")
    port: int = setting(DEFAULT_PORT, "port")
    keys: str | None = setting(None, "zenoh key expression to relay", metavar="EXPR",
                               show="slipgrip/<rig>/**")
    image_rate_hz: float = setting(15.0, "frames per second relayed")
    max_rate_hz: float = setting(100.0, "messages per second relayed per key")
    no_overlay: bool = setting(False, "do not draw the contact and dot on frames")

    def __post_init__(self) -> None:
        if not (self.image_rate_hz > 0 and self.max_rate_hz > 0):
            raise ValueError(f"--image-rate-hz {self.image_rate_hz} and --max-rate-hz "
                             f"{self.max_rate_hz} must be > 0")


class ViewService:
    """Relays ``key_expr`` to a Foxglove WebSocket server on ``settings.host:port``."""

    def __init__(self, key_expr: str, settings: ViewSettings | None = None) -> None:
        settings = settings or ViewSettings()
        self.key_expr = key_expr
        self.host = settings.host
        self.port = settings.port
        self._min_gap_ns = {True: round(1e9 / settings.image_rate_hz),
                            False: round(1e9 / settings.max_rate_hz)}
        self._overlay = not settings.no_overlay
        self._last_ns: dict[str, int] = {}
        self._channels: dict[str, Any] = {}
        self._server: Any = None
        self._context: Any = None
        self.relayed = 0
        self.skipped_bad = 0

    def attach(self, rt: Any) -> None:
        """Start the WebSocket server and subscribe. Raises DeviceError if the port is taken."""
        import foxglove

        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(
                name=f"slipgrip {rt.rig}", host=self.host, port=self.port, context=self._context
            )
        except RuntimeError as err:  # FoxgloveError: bind failed
            raise DeviceError(
                f"cannot serve Foxglove on {self.host}:{self.port}: {err}; "
                "is another `slipgrip view` running? try --port"
            ) from err
        self.port = self._server.port
        # the contract's keys get their channels now, so a client that connects
        # finds them in its first advertisement (a channel made while a client is
        # connected can race that client's subscribe)
        relayed = key_filter(self.key_expr)
        for key in (keys.FRAME, keys.WRENCH, keys.SLIP, keys.GRIP, keys.CURRENT_CMD,
                    keys.MOTOR_STATE, keys.SIM_TRUTH, keys.ESTOP):
            full = keys.full_key(rt.rig, key)
            if relayed(full):
                self._channel(full)
        log.info("Foxglove WebSocket server on ws://%s:%s relaying %s",
                 self.host, self.port, self.key_expr)
        rt.subscribe_raw(self.key_expr, self.on_sample)

    def _channel(self, full_key: str) -> Any:
        channel = self._channels.get(full_key)
        if channel is not None:
            return channel
        import foxglove
        from foxglove.channels import RawImageChannel

        topic = foxglove_json.foxglove_topic(full_key)
        if foxglove_json.is_frame_key(full_key):
            channel = RawImageChannel(topic, context=self._context)
        else:
            name, schema = foxglove_json.schema_of(full_key)
            schema = dict(schema)
            schema.setdefault("title", name or full_key)
            schema.pop("$schema", None)
            channel = foxglove.Channel(topic, schema=schema, context=self._context)
        self._channels[full_key] = channel
        return channel

    def on_sample(self, full_key: str, payload: bytes, recv_ns: int) -> None:
        """One sample: thinned per key, converted, logged to the server."""
        is_frame = foxglove_json.is_frame_key(full_key)
        last = self._last_ns.get(full_key)
        if last is not None and recv_ns - last < self._min_gap_ns[is_frame]:
            return
        self._last_ns[full_key] = recv_ns
        try:
            if is_frame:
                self._log_frame(full_key, payload, recv_ns)
            else:
                obj = foxglove_json.json_message_of(full_key, payload)
                self._channel(full_key).log(obj, log_time=recv_ns)
        except ValueError as err:
            self.skipped_bad += 1
            log.debug("%s: not relayed: %s", full_key, err)
            return
        self.relayed += 1

    def _log_frame(self, full_key: str, payload: bytes, recv_ns: int) -> None:
        from foxglove.messages import RawImage, Timestamp

        try:
            fields = msgpack.unpackb(payload, raw=False)
            width, height = int(fields["width"]), int(fields["height"])
            data = bytes(fields["data"])
            stamp_ns = int(fields.get("stamp_ns", recv_ns))
        except (msgpack.UnpackException, KeyError, TypeError, ValueError) as err:
            raise ValueError(f"not a frame: {err}") from err
        if len(data) != width * height:
            raise ValueError(f"{width}x{height} frame with {len(data)} bytes")
        image = np.frombuffer(data, dtype=np.uint8).reshape(height, width)
        encoding, step = "mono8", width
        if self._overlay:
            drawn, encoding = overlay_contact(image)
            if encoding == "rgb8":
                data, step = drawn.tobytes(), width * 3
        sec, nsec = divmod(stamp_ns, 1_000_000_000)
        msg = RawImage(timestamp=Timestamp(sec, nsec), frame_id="camera", width=width,
                       height=height, encoding=encoding, step=step, data=data)
        self._channel(full_key).log(msg, log_time=recv_ns)

    def close(self) -> None:
        if self._server is not None:
            self._server.stop()
            self._server = None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="slipgrip view", description="Live Foxglove WebSocket server relaying the rig's keys."
    )
    add_args(parser, ViewSettings)
    add_common_args(parser)
    return parser


def main(argv: list[str]) -> int:
    """Entry point of ``slipgrip view``; returns the exit code."""
    args = build_parser().parse_args(argv)
    try:
        settings = from_args(ViewSettings, args)
        service = ViewService(settings.keys or f"{keys.prefix(args.rig)}/**", settings)
    except ValueError as err:
        print(f"slipgrip view: {err}", file=sys.stderr)
        return 2
    return run_service(service, args, name=SERVICE)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
