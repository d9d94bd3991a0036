"""The estimator's template on the in-process runtime: a load from the first frame, a
restart under load (the store), the re-registration query, the command-line defaults."""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from common import keys
from common.config import RigSettings
from common.inprocess import InProcessBus
from common.messages import Frame, SlipEstimate, Wrench
from common.physics import contact_radius_m, displacement_m
from common.render import render_contact
from services.estimator import offline
from services.estimator import template as tpl
from services.estimator.__main__ import build_parser
from services.estimator.service import EstimatorService, EstimatorSettings, estimator_settings

T0 = 1_800_000_000_000_000_000
MS = 1_000_000
RIG = RigSettings()
PPM = RIG.vision.pixels_per_m
GRIP_N, MU = 8.0, 0.5
A_PX = contact_radius_m(GRIP_N, RIG.finger) * PPM
WRENCH_EVERY_MS, FRAME_EVERY = 2, 20  # 500 Hz, 25 fps


def true_phi(load_n: float) -> float:
    return load_n / (MU * GRIP_N)


class Rig:
    """An estimator on an in-process bus fed a rendered contact: the load along +y at its
    Cattaneo-Mindlin displacement, the wrench at 500 Hz, a frame every 40 ms."""

    def __init__(self, bus: InProcessBus, **settings: Any) -> None:
        self.bus = bus
        self.est = EstimatorService(EstimatorSettings(**settings))
        bus.add(self.est)
        self.out: list[tuple[SlipEstimate, float]] = []  # (estimate, true phi at its stamp)
        self._truth: dict[int, float] = {}
        bus.runtime("probe").subscribe(keys.SLIP, SlipEstimate,
                                       lambda e: self.out.append((e, self._truth[e.stamp_ns])))
        self.feeder = bus.runtime("feeder")
        self.base_ns = bus.now_ns
        self.tick = 0

    def run(self, seconds: float, load_n: Callable[[float], float]) -> None:
        """Feed ``seconds`` more of the contact; ``load_n(t)``, t from this call's start."""
        start = self.tick
        for _ in range(int(seconds * 1000 / WRENCH_EVERY_MS)):
            self.bus.run_until(self.base_ns + self.tick * WRENCH_EVERY_MS * MS)
            f = load_n((self.tick - start) * WRENCH_EVERY_MS * 1e-3)
            self.feeder.publish(keys.WRENCH, Wrench(stamp_ns=self.bus.now_ns, force_n=(0.0, f, -GRIP_N),
                                                    torque_nm=(0.0, 0.0, 0.0), status=0, valid=True))
            if self.tick % FRAME_EVERY == 0:
                phi = true_phi(f)
                d_px = displacement_m(phi, MU, GRIP_N, RIG.finger) * PPM if phi > 0 else 0.0
                img = render_contact(radius_px=A_PX, offset_px=(0.0, d_px), noise_sigma=2.0, rng=self.tick)
                self._truth[self.bus.now_ns] = phi
                self.feeder.publish(keys.FRAME, Frame.from_image(img, self.bus.now_ns))
            self.tick += 1
        self.bus.run_until(self.base_ns + self.tick * WRENCH_EVERY_MS * MS - 1)

    def stats(self) -> dict:
        return json.loads(self.bus.query("estimator/stats"))

    def errors(self, since: int = 0, min_phi: float = 0.15) -> list[float]:
        """|phi - truth| of the valid estimates from ``since`` on, where phi >= ``min_phi``
        (below it the inversion's conditioning, not the template, sets the error)."""
        return [abs(e.phi - phi) for e, phi in self.out[since:] if e.valid and phi >= min_phi]


def test_a_load_from_the_first_frame_is_registered_below_the_floor_and_compensated():
    with InProcessBus(start_ns=T0) as bus:
        rig = Rig(bus)
        # 0.2 N/s from t = 0 (the 0.1 N floor at frame 12), then 1.2 N/s to phi 0.5
        rig.run(2.2, lambda t: 0.2 * t if t < 0.6 else 0.12 + 1.2 * (t - 0.6))
        assert [e.reason for e, _ in rig.out[:9]] == ["registering_template"] * 9
        t = rig.stats()["template"]
        assert t["state"] == "registered" and t["source"] == tpl.REGISTERED
        assert t["load_n"] == pytest.approx(0.2 * 0.04 * 4.5, rel=0.05) and t["displacement_m"] > 0
        errors = rig.errors()
        assert len(errors) >= 25 and max(errors) < 0.03, errors


def test_a_held_load_waits_then_registers_under_it_compensated():
    with InProcessBus(start_ns=T0) as bus:
        rig = Rig(bus, template_wait_s=0.5)
        rig.run(1.0, lambda t: 0.25)  # phi 0.06 from the first frame
        first = [e.reason for e, _ in rig.out[:12]]
        assert set(first) == {"waiting_for_unloaded_contact"}, first
        t = rig.stats()["template"]
        assert t["source"] == tpl.REGISTERED_UNDER_LOAD and t["load_n"] == pytest.approx(0.25, abs=0.01)
        n = len(rig.out)
        rig.run(2.0, lambda t: 0.25 + 1.2 * t)  # then the load rises to phi 0.66
        # the small-load form leaves about phi0 / 6 of delta0 (1 %): a bias that the
        # inversion's conditioning magnifies below phi 0.3
        errors = rig.errors(since=n, min_phi=0.3)
        assert len(errors) >= 25 and max(errors) < 0.02, errors


def test_a_restarted_estimator_takes_up_the_stored_template_under_load(tmp_path: Path, caplog):
    store = tmp_path / "estimator-template.npz"
    with InProcessBus(start_ns=T0) as bus:
        first = Rig(bus, template_store=str(store))
        first.run(2.0, lambda t: 0.0 if t < 0.6 else min(2.0 * (t - 0.6), 1.6))
        assert first.stats()["template"]["source"] == tpl.REGISTERED
    assert store.exists()
    with InProcessBus(start_ns=T0 + 10 * 10**9) as bus:  # during the hold at 1.6 N (phi 0.4)
        again = Rig(bus, template_store=str(store))
        assert again.est.template is not None and again.est.template.source == tpl.STORED
        again.run(0.5, lambda t: 1.6)
        assert all(e.valid for e, _ in again.out), [e.reason for e, _ in again.out]
        assert max(again.errors()) < 0.03
        t = again.stats()["template"]
        assert t["source"] == tpl.STORED and t["registered_as"] == tpl.REGISTERED and t["age_s"] > 10
    store.write_bytes(b"not a template")
    with caplog.at_level(logging.WARNING), InProcessBus(start_ns=T0) as bus:
        fresh = Rig(bus, template_store=str(store))
        assert fresh.est.template is None
        assert "stored template ignored" in caplog.text
        fresh.run(0.6, lambda t: 0.0)
        assert fresh.stats()["template"]["source"] == tpl.REGISTERED
    assert tpl.load(store, RIG).source == tpl.STORED  # the new one replaced the corrupt file


def test_a_stored_template_of_another_image_size_is_not_used(tmp_path: Path):
    store = tmp_path / "t.npz"
    with InProcessBus(start_ns=T0) as bus:
        Rig(bus, template_store=str(store)).run(0.6, lambda t: 0.0)
    with InProcessBus(start_ns=T0) as bus:
        est = EstimatorService(EstimatorSettings(template_store=str(store)))
        bus.add(est)
        out: list[SlipEstimate] = []
        bus.runtime("probe").subscribe(keys.SLIP, SlipEstimate, out.append)
        feeder = bus.runtime("feeder")
        feeder.publish(keys.WRENCH, Wrench(stamp_ns=bus.now_ns, force_n=(0.0, 0.0, -GRIP_N),
                                           torque_nm=(0.0, 0.0, 0.0), status=0, valid=True))
        img = render_contact(width=300, height=220, radius_px=A_PX, noise_sigma=2.0, rng=1)
        feeder.publish(keys.FRAME, Frame.from_image(img, bus.now_ns))
        bus.run_for(0.01)
        assert [e.reason for e in out] == ["registering_template"]  # not frame_size_changed


def test_re_registration_is_refused_under_load_unless_forced():
    with InProcessBus(start_ns=T0) as bus:
        rig = Rig(bus)
        rig.run(1.0, lambda t: 0.0 if t < 0.6 else 0.25)
        template = rig.est.template
        assert template is not None and template.source == tpl.REGISTERED
        reply = json.loads(bus.query("estimator/template"))
        assert reply["status"] == "refused" and reply["reason"] == "loaded"
        assert reply["load_n"] == pytest.approx(0.25)
        assert rig.est.template is template  # kept
        reply = json.loads(bus.query("estimator/template", b"not json"))  # any other payload: unforced
        assert reply["status"] == "refused"
        n = len(rig.out)
        reply = json.loads(bus.query("estimator/template", json.dumps({"force": True}).encode()))
        assert reply == {"status": "registering", "frames": 10, "forced": True, "load_n": pytest.approx(0.25)}
        rig.run(0.5, lambda t: 0.25)
        reasons = [e.reason for e, _ in rig.out[n:n + 9]]
        assert reasons == ["re_registering_template"] * 9, reasons
        t = rig.stats()["template"]
        assert t["source"] == tpl.REGISTERED_UNDER_LOAD and t["load_n"] == pytest.approx(0.25, abs=0.01)
        rig.run(1.5, lambda t: 0.25 + 1.2 * t)
        errors = rig.errors(since=n, min_phi=0.3)  # as under a held load, above
        assert len(errors) >= 15 and max(errors) < 0.02, errors


def test_the_service_keeps_a_store_by_default_and_a_replay_does_not(monkeypatch, tmp_path: Path):
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path))
    args = build_parser().parse_args(["--rig", "rig7"])
    assert estimator_settings(args, RIG).template_store == str(tmp_path / "slipgrip/rig7/estimator-template.npz")
    args = build_parser().parse_args(["--template-store", "none"])
    assert estimator_settings(args, RIG).template_store is None
    args = offline.build_parser().parse_args(["in.mcap", "-o", "out.mcap"])
    assert estimator_settings(args, RIG).template_store is None
    assert EstimatorSettings().template_store is None  # lockstep runs and tests
