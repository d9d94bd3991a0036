"""``python -m services.camera`` / ``slipgrip run camera``: flags -> CameraService.

Settings come from the backend's config dataclass, then the ``[camera]`` table of
``--config rig.toml``, then the flags (a flag given wins). The camera is opened
before zenoh, so a missing device or file fails at once with one clear line and
exit code 1. Every flag is documented in services/camera/README.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from pathlib import Path
from typing import Any

from common.config import load_rig_toml, rig_settings
from common.errors import ConfigError, DeviceError
from common.runtime import run_service
from common.transport import add_common_args
from common.tuning import add_tuning_args

from .camera import CameraConfig, camera_backends, config_class, make_camera
from .service import CameraService

logger = logging.getLogger("services.camera")

# flag dest -> config field, where they differ
_FIELD_OF_FLAG = {"no_driver_stamp": "driver_stamp"}
# flags that belong to one source or another (warned about when given to the wrong one)
_SOURCE_FLAGS = {
    "width", "height", "device", "latency_ms", "no_driver_stamp", "fourcc", "open_timeout_s",
    "path", "loop", "pixels_per_m", "noise_std", "blur_px", "seed", "truth_timeout_s",
}


def build_parser() -> argparse.ArgumentParser:
    """The camera service's flags (defaults None: 'not given', so rig.toml can fill in)."""
    parser = argparse.ArgumentParser(
        prog="slipgrip run camera",
        description="Publish grey camera frames (Frame, mono8) on slipgrip/<rig>/camera/frame.",
    )
    add_common_args(parser)
    add_tuning_args(parser)
    group = parser.add_argument_group("camera")
    group.add_argument(
        "--source", choices=camera_backends(), default=None,
        help="where frames come from (default opencv)",
    )
    group.add_argument("--fps", type=float, default=None, help="frame rate, frames/s (default 30)")
    group.add_argument("--width", type=int, default=None, help="opencv/sim: image width, px (320)")
    group.add_argument("--height", type=int, default=None, help="opencv/sim: image height, px (240)")

    dev = parser.add_argument_group("opencv source")
    dev.add_argument("--device", default=None, help="device index or path: 0, /dev/video0 (0)")
    dev.add_argument(
        "--latency-ms", type=float, default=None,
        help="capture-to-read delay subtracted from the read time when the driver gives "
        "no capture stamp, ms (0)",
    )
    dev.add_argument(
        "--no-driver-stamp", action="store_const", const=False, default=None,
        help="ignore the driver's capture stamp; stamp with read time - latency",
    )
    dev.add_argument("--fourcc", default=None, help="pixel format to ask for: MJPG, YUYV (device default)")
    dev.add_argument(
        "--open-timeout-s", type=float, default=None,
        help="how long to wait for the device to open and for a frame, s (5)",
    )

    files = parser.add_argument_group("file source")
    files.add_argument("--path", type=Path, default=None, help="video file, folder of images, or image")
    files.add_argument(
        "--loop", action="store_const", const=True, default=None,
        help="start again after the last frame (default: end the service, exit 0)",
    )

    sim = parser.add_argument_group("sim source")
    sim.add_argument(
        "--pixels-per-m", type=float, default=None,
        help="image scale, px/m (3500; also [camera] pixels_per_m in rig.toml)",
    )
    sim.add_argument("--noise-std", type=float, default=None, help="Gaussian noise, grey levels (2)")
    sim.add_argument("--blur-px", type=float, default=None, help="Gaussian blur sigma, px (0.8)")
    sim.add_argument("--seed", type=int, default=None, help="noise seed (0)")
    sim.add_argument(
        "--truth-timeout-s", type=float, default=None,
        help="stop rendering when sim/truth is older than this, s (1)",
    )
    return parser


def config_from_args(args: argparse.Namespace) -> CameraConfig:
    """The camera config of the parsed flags and ``args.config`` (rig.toml ``[camera]``).
    Raises ``ConfigError`` for a bad file, setting or a missing ``--path``."""
    table: dict[str, Any] = {}
    if getattr(args, "config", None):
        raw = load_rig_toml(args.config).get("camera", {})
        if not isinstance(raw, dict):
            raise ConfigError(f"--config {args.config}: [camera] must be a table")
        table = raw
    source = args.source or table.get("source", "opencv")
    cls = config_class(str(source))
    flags = {_FIELD_OF_FLAG.get(k, k): v for k, v in vars(args).items() if v is not None}
    names = {f.name for f in dataclasses.fields(cls)}
    for dest in sorted(_SOURCE_FLAGS & set(vars(args))):
        if getattr(args, dest) is not None and _FIELD_OF_FLAG.get(dest, dest) not in names:
            logger.warning("--%s does not apply to --source %s; ignored", dest.replace("_", "-"), source)
    values: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.name in flags:
            values[f.name] = flags[f.name]
        elif f.name in table:
            values[f.name] = table[f.name]
    if "pixels_per_m" in names:
        # the one camera setting the estimator shares: merged by common.config
        values["pixels_per_m"] = rig_settings(args).vision.pixels_per_m
    if source == "file":
        if "path" not in values:
            raise ConfigError("--source file needs --path (a video file, a folder of images or an image)")
        values["path"] = Path(values["path"])
    try:
        config = cls(**values)
    except TypeError as err:
        raise ConfigError(f"camera settings: {err}") from err
    config.validate()
    return config


def main(argv: list[str] | None = None) -> int:
    """Run the camera service; the exit code (0 clean stop or end of file, 1 camera
    failure, 2 bad flags or settings)."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    try:
        config = config_from_args(args)
    except ConfigError as err:
        logger.error("%s", err)
        return 2
    camera = make_camera(config)
    try:
        camera.connect()
    except DeviceError as err:
        logger.error("%s", err)
        return 1
    service = CameraService(config, camera)
    try:
        return run_service(service, args)
    finally:
        service.close()  # idempotent; releases the camera if zenoh never came up


if __name__ == "__main__":
    sys.exit(main())
