"""Which frames the estimator answers when more than one publisher is on camera/frame.

The rule of ``EstimatorService._drop_frame`` on its own (no runtime, no image work):
the estimator follows one run of ``seq``; repeats and older frames of it, and another
publisher's frames while it goes on, are dropped and counted; a run stamped
``PUBLISHER_SILENT_S`` after the followed one's newest frame (a restarted camera) is
taken up. The whole-rig flood is tests/services/test_up_faults_more.py.
"""

from __future__ import annotations

import numpy as np

from common.messages import Frame
from services.estimator.service import PUBLISHER_SILENT_S, EstimatorService, EstimatorSettings

PERIOD_NS = 40_000_000  # 25 fps
IMAGE = np.zeros((2, 2), np.uint8)


def _answered(service: EstimatorService, frames: list[tuple[int, int]]) -> list[int]:
    """The seqs of ``frames`` ((seq, stamp_ns), in arrival order) the service would answer."""
    kept = []
    for seq, stamp_ns in frames:
        if not service._drop_frame(Frame.from_image(IMAGE, stamp_ns, seq=seq)):
            service._last_frame = (seq, stamp_ns)  # what on_frame does with a kept frame
            kept.append(seq)
    return kept


def test_a_second_publisher_is_dropped_and_counted_while_the_camera_goes_on() -> None:
    service = EstimatorService(EstimatorSettings())
    camera = [(100 + i, i * PERIOD_NS) for i in range(20)]
    flood = [(10**9 + i, i * PERIOD_NS // 10 + 1) for i in range(200)]  # 10x, stamped between
    arrivals = sorted(camera + flood, key=lambda f: f[1])
    assert _answered(service, arrivals) == [seq for seq, _ in camera]
    assert service.dropped_other_publisher == 200  # the camera spoke first: followed
    assert service.dropped_duplicate == 0


def test_repeats_and_older_frames_of_the_camera_are_duplicates() -> None:
    service = EstimatorService(EstimatorSettings())
    frames = [(0, 0), (1, PERIOD_NS), (1, PERIOD_NS), (2, PERIOD_NS // 2), (3, 3 * PERIOD_NS)]
    assert _answered(service, frames) == [0, 1, 3]
    assert (service.dropped_duplicate, service.dropped_other_publisher) == (2, 0)


def test_a_restarted_camera_is_followed_once_the_old_run_is_silent() -> None:
    service = EstimatorService(EstimatorSettings())
    silent_ns = int(PUBLISHER_SILENT_S * 1e9)
    frames = [(500, 0), (501, PERIOD_NS), (0, PERIOD_NS + silent_ns), (1, 2 * PERIOD_NS + silent_ns)]
    assert _answered(service, frames) == [500, 501, 0, 1]
    # a new run sooner than that, with the old one going on, is another publisher
    service = EstimatorService(EstimatorSettings())
    frames = [(500, 0), (0, PERIOD_NS), (501, 2 * PERIOD_NS)]
    assert _answered(service, frames) == [500, 501]
    assert service.dropped_other_publisher == 1
