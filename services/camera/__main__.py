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

from common.config import config_of, rig_settings
from common.errors import ConfigError, DeviceError
from common.runtime import run_service
from common.settings import (
    Flag,
    add_args,
    argument_group,
    entries,
    from_args,
    nested,
    settings_given,
    table_of,
)
from common.transport import add_common_args
from common.tuning import add_tuning_args

from .camera import CameraConfig, camera_backends, config_class, make_camera
from .service import CameraService

logger = logging.getLogger("services.camera")

_SOURCE_GROUPS = {"opencv": "opencv source", "file": "file source", "sim": "sim source"}
#: the help of the backends' config fields (their classes, in camera.py, carry none)
_FLAGS = {
    "fps": Flag("frame rate, frames/s"),
    "width": Flag("opencv/sim: image width, px"),
    "height": Flag("opencv/sim: image height, px"),
    "device": Flag("device index or path: 0, /dev/video0"),
    "latency_ms": Flag("capture-to-read delay subtracted from the read time when the driver "
                       "gives no capture stamp, ms"),
    "driver_stamp": Flag("ignore the driver's capture stamp; stamp with read time - latency",
                         name="no-driver-stamp"),
    "fourcc": Flag("pixel format to ask for: MJPG, YUYV", show="device default"),
    "open_timeout_s": Flag("how long to wait for the device to open and for a frame, s"),
    "path": Flag("video file, folder of images, or image", show="(required)"),
    "loop": Flag("start again after the last frame (else: end the service, exit 0)"),
    "pixels_per_m": Flag("image scale, px/m (also [camera] pixels_per_m in rig.toml)"),
    "noise_std": Flag("Gaussian noise, grey levels"),
    "blur_px": Flag("Gaussian blur sigma, px"),
    "seed": Flag("noise seed"),
    "truth_timeout_s": Flag("stop rendering when sim/truth is older than this, s"),
    "dot_offset_x_m": Flag("where the finger's dot is drawn from its apex, x, m"),
    "dot_offset_y_m": Flag("where the finger's dot is drawn from its apex, y, m"),
}


def _settings_of(cls: type[CameraConfig], title: str) -> type:
    """A settings class holding backend ``cls``'s config: its flags under ``title``,
    its keys in rig.toml ``[camera]`` (which the estimator shares)."""
    return dataclasses.make_dataclass(
        f"{cls.__name__}Settings",
        [("camera", cls, nested(cls, title=title, section="camera", strict=False, flags=_FLAGS))],
        frozen=True,
    )


def build_parser() -> argparse.ArgumentParser:
    """The camera service's flags: each backend's config fields (a flag given wins
    over rig.toml [camera])."""
    parser = argparse.ArgumentParser(
        prog="slipgrip run camera",
        description="Publish grey camera frames (Frame, mono8) on slipgrip/<rig>/camera/frame.",
    )
    add_common_args(parser)
    add_tuning_args(parser)
    argument_group(parser, "camera").add_argument(
        "--source", choices=camera_backends(), default=None,
        help="where frames come from (default opencv)",
    )
    add_args(parser, _settings_of(CameraConfig, "camera"))
    added = {e.dest for e in entries(_settings_of(CameraConfig, "camera"))}
    for source in camera_backends():
        settings = _settings_of(config_class(source), _SOURCE_GROUPS.get(source, f"{source} source"))
        add_args(parser, settings, skip=tuple(added))
        added |= {e.dest for e in entries(settings)}
    return parser


def config_from_args(args: argparse.Namespace) -> CameraConfig:
    """The camera config of the parsed flags and ``args.config`` (rig.toml ``[camera]``).
    Raises ``ConfigError`` for a bad file, setting or a missing ``--path``."""
    toml = config_of(args)
    table = table_of(toml, "camera")
    source = args.source or table.get("source", "opencv")
    cls = config_class(str(source))
    settings = _settings_of(cls, "")
    own = {e.dest for e in entries(settings)}
    for dest in sorted(_every_dest() - own):
        if settings_given(args, dest):
            logger.warning("--%s does not apply to --source %s; ignored", dest.replace("_", "-"), source)
    if source == "file" and not (settings_given(args, "path") or "path" in table):
        raise ConfigError("--source file needs --path (a video file, a folder of images or an image)")
    config: CameraConfig = from_args(settings, args, toml).camera
    if "pixels_per_m" in own:
        # the one camera setting the estimator shares: checked as the estimator checks it
        # (the same flag over the same key, so the same value)
        rig_settings(args, toml)
    config.validate()
    return config


def _every_dest() -> set[str]:
    return {e.dest for source in camera_backends() for e in entries(_settings_of(config_class(source), ""))}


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
