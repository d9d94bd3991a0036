"""The exceptions slipgrip raises on purpose.

A small hierarchy in the manner of python-can's: each class says when it is
raised, so a caller can catch exactly the failure it knows how to handle.
"""

from __future__ import annotations


class SlipgripError(Exception):
    """Root of every error slipgrip raises on purpose."""


class ConfigError(SlipgripError, ValueError):
    """A setting is out of range or malformed; the message names the setting,
    the value and the accepted range."""


class MessageError(SlipgripError, ValueError):
    """A payload was rejected by ``common.messages.decode``.

    ``reason`` is a short machine-readable text (for the status and the log).
    """

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class ContactImageError(SlipgripError):
    """The contact image could not be measured.

    ``reason`` is one of ``REASONS``; the message says what was seen.
    """

    REASONS = (
        "bad_image",
        "no_contact",
        "contact_at_border",
        "no_dot",
        "several_dots",
        "dot_outside_contact",
    )

    def __init__(self, reason: str, detail: str = "") -> None:
        if reason not in self.REASONS:
            raise ValueError(f"unknown contact-image error reason {reason!r}")
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


class DeviceError(SlipgripError):
    """A device (camera, CAN sensor, motor drive) misbehaved or is unreachable."""


class DeviceTimeoutError(DeviceError):
    """A device did not reply within its timeout."""


class DeviceFaultError(DeviceError):
    """A device reports a fault (status bits, EMCY, a failed read)."""
