"""The live Foxglove server as a real process: a WebSocket client subscribes and gets a frame."""

from __future__ import annotations

import json
import struct
import threading
import time

import pytest

from common import messages as m
from common.render import render_contact
from common.settings import from_args
from services.recorder.view import ViewSettings, build_parser, main, overlay_contact
from tests.conftest import find_free_port, wait_until
from tests.services.recorder import helpers as h
from tests.services.recorder.conftest import wait_matching
from tests.services.recorder.wsclient import BINARY, TEXT, WebSocketClient

FRAME = "slipgrip/rig0/camera/frame"
WRENCH = "slipgrip/rig0/force/wrench"


def _connect(port: int) -> WebSocketClient:
    holder: list[WebSocketClient] = []

    def try_connect() -> bool:
        try:
            holder.append(WebSocketClient("127.0.0.1", port,
                                          ["foxglove.sdk.v1", "foxglove.websocket.v1"]))
        except OSError:
            return False
        return True

    wait_until(try_connect, 30, what="the Foxglove server to accept connections")
    return holder[0]


def test_websocket_client_subscribes_and_receives_a_frame(procs, session_to):
    zport, wport = find_free_port(), find_free_port()
    view = procs(["-m", "services.recorder.view", "--listen", f"tcp/127.0.0.1:{zport}",
           "--port", str(wport), "--image-rate-hz", "100"], name="view")
    session = session_to(zport)
    frame_pub = session.declare_publisher(FRAME)
    wrench_pub = session.declare_publisher(WRENCH)
    wait_matching(frame_pub)
    client = _connect(wport)
    image = render_contact(width=160, height=120, radius_px=30, dot_px=(80, 60))
    stop = threading.Event()

    def publish() -> None:  # until the test has what it waits for
        seq = 0
        while not stop.is_set():
            frame_pub.put(m.encode(m.Frame.from_image(image, time.time_ns(), seq=seq)))
            wrench_pub.put(m.encode(h.wrench(seq, time.time_ns())))
            seq += 1
            stop.wait(0.05)

    publisher = threading.Thread(target=publish, daemon=True)
    publisher.start()
    try:
        channels: dict[int, dict] = {}
        subscribed: dict[int, str] = {}
        got: dict[str, bytes] = {}
        deadline = time.monotonic() + 30
        wanted = ("/" + FRAME, "/" + WRENCH)

        def subscribe(channel_ids: list[int]) -> None:
            new = []
            for channel_id in channel_ids:
                sub_id = len(subscribed) + 1
                subscribed[sub_id] = channels[channel_id]["topic"]
                new.append({"id": sub_id, "channelId": channel_id})
            client.send(json.dumps({"op": "subscribe", "subscriptions": new}).encode())
            last_subscribe[0] = time.monotonic()

        last_subscribe = [time.monotonic()]
        while len(got) < 2 and time.monotonic() < deadline:
            opcode, data = client.recv()
            if opcode == TEXT:
                msg = json.loads(data)
                if msg.get("op") == "advertise":
                    for ch in msg["channels"]:
                        channels[ch["id"]] = ch
                    subscribe([ch["id"] for ch in msg["channels"] if ch["topic"] in wanted])
            missing = [cid for cid, ch in channels.items()
                       if ch["topic"] in wanted and ch["topic"] not in got]
            if missing and time.monotonic() - last_subscribe[0] > 3.0:
                # foxglove-sdk can refuse a subscribe that races the channel's
                # advertisement ("unknown channel"): ask again, as the app would
                subscribe(missing)
            elif opcode == BINARY and data[0] == 1:  # message data
                sub_id, log_time = struct.unpack_from("<IQ", data, 1)
                got.setdefault(subscribed[sub_id], data[13:])
        assert set(got) == {"/" + FRAME, "/" + WRENCH}, channels
    finally:
        stop.set()
        publisher.join(5)
        client.close()
    assert view.stop() == 0, view.output()
    frame_channel = next(c for c in channels.values() if c["topic"] == "/" + FRAME)
    assert frame_channel["schemaName"] == "foxglove.RawImage"
    # the frame arrives with the overlay: rgb8, the pixels of the contact inside
    drawn, encoding = overlay_contact(image)
    assert encoding == "rgb8"
    assert drawn.tobytes() in got["/" + FRAME]
    assert image.tobytes() not in got["/" + FRAME]
    wrench = json.loads(got["/" + WRENCH])
    assert wrench["tangential_force_n"] == pytest.approx(0.5)
    wrench_channel = next(c for c in channels.values() if c["topic"] == "/" + WRENCH)
    assert wrench_channel["encoding"] == "json"
    assert wrench_channel["schemaName"] == "slipgrip.Wrench"


def test_overlay_leaves_an_image_without_contact_alone():
    blank = render_contact(width=64, height=48, radius_px=0)
    same, encoding = overlay_contact(blank)
    assert encoding == "mono8" and same is blank


def test_port_in_use_is_a_clear_error_and_exit_1(procs):
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        view = procs(["-m", "services.recorder.view", "--listen", f"tcp/127.0.0.1:{find_free_port()}",
                      "--port", str(port)], name="view")
        assert view.wait(30) == 1
    assert "is another `slipgrip view` running?" in view.output()


def test_the_flags_are_the_view_settings(capsys: pytest.CaptureFixture[str]) -> None:
    parse = build_parser().parse_args
    assert from_args(ViewSettings, parse([])) == ViewSettings()
    assert ViewSettings().host == "127.0.0.1" and ViewSettings().port == 8765
    given = from_args(ViewSettings, parse(["--port", "9000", "--keys", "a/**", "--image-rate-hz", "5",
                                           "--no-overlay"]))
    assert given == ViewSettings(port=9000, keys="a/**", image_rate_hz=5.0, no_overlay=True)
    assert main(["--max-rate-hz", "0"]) == 2
    assert "--max-rate-hz 0.0" in capsys.readouterr().err
