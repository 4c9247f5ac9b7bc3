"""Opening a serial port the way every RS-232 device of the bench needs it (8N1, any pyserial
URL: ``/dev/ttyUSB0``, ``loop://``, a pty path), and what the device drivers share."""

from __future__ import annotations

from dataclasses import asdict, fields
from typing import TYPE_CHECKING, Any, ClassVar, Self, TypeVar

import serial

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

    from protocols.serial_framing import FrameScanner

#: What pyserial raises from a port that fails (TypeError/AttributeError: a port closed under it).
PORT_ERRORS = (serial.SerialException, OSError, TypeError, AttributeError)
_Counters = TypeVar("_Counters", bound="DataclassInstance")


def open_8n1(url: str, baud_rate: int, timeout_s: float, error: type[Exception]) -> serial.Serial:
    """Open ``url`` at ``baud_rate`` 8N1 with a read timeout; a failure raises ``error`` naming
    the port."""
    try:
        return serial.serial_for_url(
            url,
            baudrate=baud_rate,
            bytesize=serial.EIGHTBITS,
            parity=serial.PARITY_NONE,
            stopbits=serial.STOPBITS_ONE,
            timeout=timeout_s,
        )
    except (serial.SerialException, OSError, ValueError) as exc:
        raise error(f"port {url!r}: cannot open ({exc})") from exc


class SerialDriver:
    """A device's driver on a pyserial port, with the device's frame parser: a driver class
    sets ``BAUD_RATE``, ``OPEN_TIMEOUT_S`` (the port's read timeout as :meth:`open` opens it)
    and ``COMM_ERROR`` (raised if the port cannot be opened); a ``with`` block closes it."""

    BAUD_RATE: ClassVar[int]
    OPEN_TIMEOUT_S: ClassVar[float]
    COMM_ERROR: ClassVar[type[Exception]]
    _port: serial.SerialBase
    _parser: FrameScanner[Any]

    @classmethod
    def open(cls, url: str, **kwargs: object) -> Self:
        """Open ``url`` at ``BAUD_RATE`` 8N1 and return a driver on it (``kwargs``: the
        constructor's); ``COMM_ERROR`` if the port cannot be opened."""
        port = open_8n1(url, cls.BAUD_RATE, cls.OPEN_TIMEOUT_S, cls.COMM_ERROR)
        try:
            return cls(port, **kwargs)  # type: ignore[call-arg]
        except BaseException:
            port.close()
            raise

    def _counters(self, cls: type[_Counters], **counts: int) -> _Counters:
        """``cls`` of the driver's ``counts`` and of the parser's counters ``cls`` has."""
        names = {f.name for f in fields(cls)}
        parsed = {k: v for k, v in asdict(self._parser.counters).items() if k in names}
        return cls(**{**counts, **parsed})

    def close(self) -> None:
        """Close the port (idempotent)."""
        self._port.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
