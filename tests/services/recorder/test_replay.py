"""Replay as a real process publishing to a real zenoh session (loopback)."""

from __future__ import annotations

import signal
import threading

import pytest

from common import messages as m
from services.recorder import mcapio
from services.recorder.replay import ReplaySettings, parse_remap, remap_key, schedule
from tests.conftest import find_free_port, loopback_config, wait_until
from tests.services.recorder import helpers as h
from tests.services.recorder.conftest import endpoint

WRENCH = "slipgrip/rig0/force/wrench"
FRAME = "slipgrip/rig0/camera/frame"
SLIP = "slipgrip/rig0/estimator/slip"


@pytest.fixture
def recording(tmp_path):
    """1 s: wrench at 100 Hz, frames at 20 Hz, slip at 20 Hz; log time 1 ms after stamp."""
    path = tmp_path / "rec.mcap"
    with mcapio.RecordingWriter(path) as writer:
        for i in range(100):
            t = h.T0_NS + i * 10_000_000
            writer.write(WRENCH, m.encode(h.wrench(i, t)), t + 1_000_000, t, i)
            if i % 5 == 0:
                writer.write(FRAME, m.encode(h.frame(i // 5, t)), t + 1_100_000, t, i // 5)
                writer.write(SLIP, m.encode(h.slip(i // 5, t, 0.3)), t + 1_200_000, t, i // 5)
    return path


class Listener:
    """A zenoh session listening on a free port, collecting every sample under slipgrip/**."""

    def __init__(self, session_to_unused=None) -> None:
        import zenoh


        self.port = find_free_port()
        self.session = zenoh.open(loopback_config(listen=(endpoint(self.port),)))
        self.samples: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()
        self._sub = self.session.declare_subscriber("slipgrip/**", self._on_sample)
        # declared after the subscriber: a replay that waits for it misses nothing
        self._token = self.session.liveliness().declare_token("slipgrip/rig0/alive/listener")
        self._token7 = self.session.liveliness().declare_token("slipgrip/rig7/alive/listener")

    def _on_sample(self, sample) -> None:
        key = str(sample.key_expr)
        if key.endswith("/status"):
            return  # the replay's own status
        with self._lock:
            self.samples.append((key, sample.payload.to_bytes()))

    def got(self) -> list[tuple[str, bytes]]:
        with self._lock:
            return list(self.samples)

    def close(self) -> None:
        self._token.undeclare()
        self._token7.undeclare()
        self._sub.undeclare()
        self.session.close()


@pytest.fixture
def listener():
    lst = Listener()
    yield lst
    lst.close()


def _replay(procs, listener, path, *flags: str, rig: str = "rig0"):
    return procs(
        ["-m", "services.recorder.replay", str(path), "--connect",
         f"tcp/127.0.0.1:{listener.port}", "--wait-for", "listener", "--rig", rig, *flags],
        name="replay",
    )


def test_replay_at_rate_10_is_byte_identical_and_in_order(procs, listener, recording):
    proc = _replay(procs, listener, recording, "--rate", "10")
    assert proc.wait(60) == 0, proc.output()
    expected = [(msg.key, msg.payload) for msg in mcapio.iter_messages(recording)]
    assert listener.got() == expected
    assert "replay pass 1" in proc.output()  # the progress line


def test_replay_key_filter_and_remap(procs, listener, recording):
    proc = _replay(procs, listener, recording, "--rate", "20", "--keys", "slipgrip/*/force/**",
                   "--remap", "slipgrip/rig0=slipgrip/rig7", rig="rig7")
    assert proc.wait(60) == 0, proc.output()
    got = listener.got()
    assert {key for key, _ in got} == {"slipgrip/rig7/force/wrench"}
    assert [p for _, p in got] == [msg.payload for msg in mcapio.iter_messages(recording, keys=WRENCH)]


def test_replay_loop_runs_until_sigint(procs, listener, recording):
    proc = _replay(procs, listener, recording, "--rate", "20", "--loop", "--keys", SLIP)
    wait_until(lambda: len(listener.got()) >= 50, 60, what="two and a half passes of 20 messages")
    proc.popen.send_signal(signal.SIGINT)
    assert proc.wait(30) == 0, proc.output()
    seqs = [m.decode(p, m.SlipEstimate).seq for _, p in listener.got()]
    assert seqs[:50] == [i % 20 for i in range(50)]


def test_replay_start_offset_skips_the_beginning(procs, listener, recording):
    proc = _replay(procs, listener, recording, "--rate", "20", "--keys", WRENCH,
                   "--start-offset", "0.5")
    assert proc.wait(60) == 0, proc.output()
    seqs = [m.decode(p, m.Wrench).seq for _, p in listener.got()]
    assert seqs == list(range(50, 100))


def test_replay_missing_file_exits_1(procs, tmp_path):
    proc = procs(["-m", "services.recorder.replay", str(tmp_path / "none.mcap")], name="replay")
    assert proc.wait(30) == 1
    assert "no such recording" in proc.output()


def test_schedule_divides_log_time_by_rate(recording):
    plan = list(schedule(ReplaySettings(path=str(recording), rate=10.0, keys=[WRENCH])))
    assert [msg.seq for _, msg in plan] == list(range(100))
    assert [due for due, _ in plan[:3]] == [0, 1_000_000, 2_000_000]
    late = list(schedule(ReplaySettings(path=str(recording), start_offset_s=0.25)))
    assert late[0][0] == 0 and late[0][1].log_time_ns >= h.T0_NS + 250_000_000 + 1_000_000


def test_motor_commands_are_left_out_unless_allowed(tmp_path):
    path = tmp_path / "cmd.mcap"
    cmd_key = "slipgrip/rig0/motor/current_cmd"
    with mcapio.RecordingWriter(path) as writer:
        writer.write_message(WRENCH, h.wrench(0, h.T0_NS))
        writer.write_message(cmd_key, m.CurrentCommand(seq=0, stamp_ns=h.T0_NS + 1, current_a=0.5,
                                                       grip_force_n=3.0, cause_stamp_ns=h.T0_NS))
    keys_default = [msg.key for _, msg in schedule(ReplaySettings(path=str(path)))]
    assert keys_default == [WRENCH]
    allowed = ReplaySettings(path=str(path), allow_commands=True)
    assert [msg.key for _, msg in schedule(allowed)] == [WRENCH, cmd_key]


def test_remap_replaces_whole_chunks_only():
    rules = [parse_remap("slipgrip/rig0=slipgrip/rig1")]
    assert remap_key("slipgrip/rig0/force/wrench", rules) == "slipgrip/rig1/force/wrench"
    assert remap_key("slipgrip/rig00/force/wrench", rules) == "slipgrip/rig00/force/wrench"
    with pytest.raises(ValueError):
        parse_remap("no-equals-sign")
    with pytest.raises(ValueError):
        parse_remap("slipgrip/*=x")


def test_prefetch_is_bounded_in_bytes():
    from services.recorder.replay import _Prefetch

    stop = threading.Event()
    ahead = _Prefetch(max_items=100, max_bytes=1000)
    assert ahead.put("a", 600, stop) and not ahead.full()
    done: list[bool] = []
    putter = threading.Thread(target=lambda: done.append(ahead.put("b", 600, stop)))
    putter.start()
    putter.join(0.3)
    assert putter.is_alive()  # 1200 bytes would not fit: it waits
    assert ahead.get(1.0) == "a"
    putter.join(5)
    assert done == [True] and ahead.get(1.0) == "b"
    stop.set()
    assert ahead.put("c", 10_000, stop)  # an empty buffer takes any item
    assert ahead.put("d", 1, stop) is False  # full, and stopped: gives up


def test_replay_into_a_recorder_reproduces_the_recording(procs, recording, tmp_path):
    """Two real processes: replay publishes, the recorder writes; same payloads per key."""
    import json

    import zenoh


    port = find_free_port()
    again = tmp_path / "again.mcap"
    recorder = procs(["-m", "services.recorder", "-o", str(again),
                      "--listen", f"tcp/127.0.0.1:{port}"], name="recorder")
    replay = procs(["-m", "services.recorder.replay", str(recording), "--rate", "5", "--quiet",
                    "--connect", f"tcp/127.0.0.1:{port}", "--wait-for", "recorder"],
                   name="replay")
    assert replay.wait(60) == 0, replay.output()
    expected = len(list(mcapio.iter_messages(recording)))

    def recorded() -> int:
        with zenoh.open(loopback_config(connect=(endpoint(port),))) as session:
            for reply in session.get("slipgrip/rig0/recorder/stats", timeout=2.0):
                if reply.ok is not None:
                    counts = json.loads(reply.ok.payload.to_bytes())["messages"]
                    return sum(n for k, n in counts.items() if not k.endswith("/status"))
        return 0

    wait_until(lambda: recorded() == expected, 30, what="the recorder to hold every replayed message")
    recorder.popen.send_signal(signal.SIGINT)
    assert recorder.wait(30) == 0, recorder.output()
    for key in (WRENCH, FRAME, SLIP):
        before = [msg.payload for msg in mcapio.iter_messages(recording, keys=key)]
        after = [msg.payload for msg in mcapio.iter_messages(again, keys=key)]
        assert after == before, key
    assert mcapio.read_metadata(again)["recorder"]["total_gaps"] == "0"


def test_lateness_histogram_percentiles():
    from services.recorder.replay import ReplayProgress

    progress = ReplayProgress()
    for late_ns in [50_000] * 98 + [2_500_000, 50_000_000]:
        progress.add_late(late_ns)
    assert progress.late_percentile_ms(50) == pytest.approx(0.1)
    assert progress.late_percentile_ms(99) == pytest.approx(2.6)
    assert progress.late_percentile_ms(100) == pytest.approx(10.1)  # the open last bin
    assert progress.late_ns_max == 50_000_000
