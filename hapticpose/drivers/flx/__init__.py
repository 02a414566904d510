"""The FlX-finger sensor: Arduino line protocol, pyserial reader thread, calibration."""

from hapticpose.drivers.flx.protocol import (
    FlxError,
    FlxFrame,
    FlxFrameError,
    FlxStatus,
    encode_frame,
    encode_status,
    parse_line,
)

__all__ = ["FlxError", "FlxFrame", "FlxFrameError", "FlxStatus", "encode_frame", "encode_status",
           "parse_line"]
