"""Every exception the RPLIDAR driver raises — nothing else escapes it.

All inherit from :class:`RPLidarError`, so ``except RPLidarError`` catches every driver
failure and nothing else. The decoders (``rplidar_driver.decode``) never raise on any byte
input at all: garbage is skipped and counted, because a lidar stream that dies on one bad
byte is the failure mode this driver exists to fix. The protocol core raises only
:class:`ProtocolError` (API misuse, e.g. an invalid request argument); the transports raise
the connection errors below; capture files raise :class:`CaptureFormatError`.
"""

from __future__ import annotations


class RPLidarError(Exception):
    """Base class of every error raised by :mod:`rplidar_driver`."""


class ProtocolError(RPLidarError):
    """A request could not be built (bad argument) or a reply made no sense.

    Raised for caller mistakes such as a PWM outside 0..1023, an EXPRESS_SCAN working
    mode outside 0..255, or a GET_LIDAR_CONF reply whose echoed type differs from the
    request (the Slamtec SDK rejects those too).
    """


class LidarTimeout(RPLidarError):
    """The device did not answer a request in time (wrong baud, no power, busy port)."""


class LidarNotResponding(LidarTimeout):
    """The connect sequence found no RPLIDAR at any probed baud rate.

    The message lists the bauds tried; typical causes are a wrong port, an unpowered
    device (the A2 needs up to 2.5 A at spin-up), or a cable with TX/RX swapped.
    """


class LidarHealthError(RPLidarError):
    """GET_HEALTH reported status 2 (Protection Stop) even after a RESET.

    ``status`` and ``error_code`` (decoded little-endian, unlike every other Python
    driver) are attributes. Repeated protection stops suggest hardware damage.
    """

    def __init__(self, message: str, status: int, error_code: int) -> None:
        super().__init__(message)
        self.status = status
        self.error_code = error_code


class UnsupportedMode(RPLidarError):
    """A scan mode was requested by a name or id the device does not have and no
    fallback was allowed (``fallback=False``)."""


class LidarDisconnected(RPLidarError):
    """The serial device went away mid-session (USB unplugged, pty closed, I/O error).

    Raised by ``Lidar.iter_scans()`` / ``AsyncLidar.scans()`` unless they were asked to
    reconnect; ``reconnect()`` then re-opens the port with exponential backoff.
    """


class PortError(RPLidarError):
    """The serial port could not be opened (missing, permission denied, held by another
    process). The message names the port and the operating-system reason."""


class CaptureFormatError(RPLidarError):
    """A capture file is not in the documented format (bad magic, version, truncated
    record). The message names the file and the byte offset."""
