"""Foxglove export and the paper-style plot, from real recordings (no network)."""

from __future__ import annotations

import base64
import json
import math
import subprocess
import sys

import numpy as np
import pytest
from mcap.reader import make_reader

from common import messages as m
from services.recorder import export, mcapio, plot
from tests.services.recorder import helpers as h

PREFIX = "slipgrip/rig0/"


@pytest.fixture
def recording(tmp_path):
    """A short run: frames, wrench, slip, grip and truth on rig0."""
    path = tmp_path / "run.mcap"
    with mcapio.RecordingWriter(path, metadata={"slipgrip": {"rig": "rig0"}}) as writer:
        for i in range(40):
            t = h.T0_NS + i * 10_000_000
            phi = 0.2 + 0.01 * i
            msgs = [
                ("camera/frame", h.frame(i, t)),
                ("force/wrench", h.wrench(i, t, fx=0.03 * i, fy=0.04 * i)),
                ("estimator/slip", h.slip(i, t, phi)),
                ("controller/grip", h.grip(i, t, 2.0 + 0.1 * i)),
                ("sim/truth", h.truth(i, t, phi + 0.01, 2.0 + 0.1 * i)),
            ]
            for k, (key, msg) in enumerate(msgs):
                writer.write(PREFIX + key, m.encode(msg), t + k, t, i)
    return path


def test_foxglove_export_uses_well_known_schemas(recording, tmp_path):
    out = tmp_path / "fox.mcap"
    report = export.export_foxglove(recording, out)
    assert report.total_written == 200 and not report.skipped
    check = mcapio.check_file(out)  # every CRC of the new file
    assert check.complete
    topic = "/" + PREFIX + "camera/frame"
    assert check.schemas[topic] == ("foxglove.RawImage", "jsonschema")
    assert check.encodings[topic] == "json"
    assert check.schemas["/" + PREFIX + "force/wrench"] == ("slipgrip.Wrench", "jsonschema")
    with open(out, "rb") as f:
        frames = [
            (ch, msg) for _, ch, msg in make_reader(f, validate_crcs=True).iter_messages()
            if ch.topic == topic
        ]
    _, first = frames[0]
    image = json.loads(first.data)
    assert (image["width"], image["height"], image["encoding"], image["step"]) == (32, 24, "mono8", 32)
    pixels = np.frombuffer(base64.b64decode(image["data"]), dtype=np.uint8).reshape(24, 32)
    assert np.array_equal(pixels, h.frame(0, h.T0_NS).image())
    assert image["timestamp"] == {"sec": h.T0_NS // 10**9, "nsec": h.T0_NS % 10**9}
    assert first.log_time == h.T0_NS and first.publish_time == h.T0_NS


def test_foxglove_export_numbers_are_plain_json(recording, tmp_path):
    out = tmp_path / "fox.mcap"
    export.export_foxglove(recording, out, keys="slipgrip/rig0/force/**")
    msgs = list(mcapio.iter_messages(out))
    assert {msg.key for msg in msgs} == {"/" + PREFIX + "force/wrench"}
    last = json.loads(msgs[-1].payload)
    assert last["force_n"] == pytest.approx([0.03 * 39, 0.04 * 39, -2.0])
    assert last["tangential_force_n"] == pytest.approx(0.05 * 39)


def test_export_cli_refuses_missing_input(tmp_path, capsys):
    code = export.main(["--foxglove", str(tmp_path / "nope.mcap"), str(tmp_path / "o.mcap")])
    assert code == 1
    assert "no such recording" in capsys.readouterr().err


def test_plot_collects_every_curve(recording):
    data = plot.collect(recording)
    assert len(data.grip_force_n) == 40 and data.grip_source == "controller/grip"
    assert data.load_force_n.value[-1] == pytest.approx(math.hypot(0.03 * 39, 0.04 * 39))
    assert len(data.phi_estimated) == len(data.phi_true) == len(data.phi_target) == 40
    assert data.phi_target.value[0] == pytest.approx(0.2)
    assert data.grip_force_n.t_s[1] == pytest.approx(0.01, abs=1e-6)


def test_plot_falls_back_to_truth_grip(recording, tmp_path):
    only_truth = tmp_path / "truth.mcap"
    with mcapio.RecordingWriter(only_truth) as writer:
        for msg in mcapio.iter_messages(recording, keys="slipgrip/rig0/sim/truth"):
            writer.write(msg.key, msg.payload, msg.log_time_ns, msg.publish_time_ns, msg.seq)
    data = plot.collect(only_truth)
    assert data.grip_source == "sim/truth" and len(data.grip_force_n) == 40
    assert len(data.phi_estimated) == 0


def test_plot_cli_writes_a_png(recording, tmp_path):
    fig = tmp_path / "fig.png"
    result = subprocess.run(
        [sys.executable, "-m", "services.recorder.plot", str(recording), "-o", str(fig)],
        capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 0, result.stderr
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "f_g 40" in result.stdout


def test_export_writes_nan_as_null_and_the_schema_allows_it(tmp_path):
    src, out = tmp_path / "nan.mcap", tmp_path / "fox.mcap"
    bad = h.slip(0, h.T0_NS, float("nan"))
    bad.valid, bad.reason, bad.gamma = False, "no_contact", float("nan")
    with mcapio.RecordingWriter(src) as writer:
        writer.write_message(PREFIX + "estimator/slip", bad)
    export.export_foxglove(src, out)
    (msg,) = mcapio.iter_messages(out)
    obj = json.loads(msg.payload)
    assert obj["phi"] is None and obj["reason"] == "no_contact"
    with open(out, "rb") as f:
        summary = make_reader(f, validate_crcs=True).get_summary()
    assert summary is not None
    schema = json.loads(next(iter(summary.schemas.values())).data)
    assert schema["properties"]["phi"]["type"] == ["number", "null"]


def test_the_slipgrip_dispatcher_reaches_plot_and_export(recording, tmp_path, capsys):
    from services import cli

    assert cli.main(["plot", str(recording), "-o", str(tmp_path / "f.png")]) == 0
    assert cli.main(["export", "--foxglove", str(recording), str(tmp_path / "f.mcap")]) == 0
    assert "wrote 200 messages" in capsys.readouterr().out
    for name in ("record", "replay", "view"):
        with pytest.raises(SystemExit) as exit_info:
            cli.main([name, "--help"])
        assert exit_info.value.code == 0
