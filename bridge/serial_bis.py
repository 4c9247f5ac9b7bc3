"""pyserial driver for the BIS Vista binary stream (PROTOCOL.md section 7).

The wire format is :mod:`protocols.bis_vista`; this module reads a port and turns the stream
into :class:`BisReading` values:

- **Port**: any pyserial URL (``/dev/ttyUSB0``, ``loop://``, a pty path such as the one of
  :class:`bridge.processes.serial_faces.BisVistaFace`), 57600 8N1.
- **Receive loop** (:meth:`BisVistaDriver.poll`): reads what the port has (waiting up to a
  timeout for the first bytes), feeds the resynchronising parser and decodes every DATA packet.
  Nothing stops it: a packet with a bad checksum or structure (parser counters), a message that
  does not decode (``bad_messages``), or a message other than processed variables
  (``other_messages``) is counted and the loop goes on.
- **Values**: :class:`protocols.bis_vista.ProcessedVariables`, in the units of PROTOCOL.md
  section 5 (BIS, SQI and SR in 0.1, SEF95 in 0.01 Hz, EMG and total power in 0.01 dB), each
  ``None`` when the monitor sent its invalid-value sentinel.
- **Silence** (:meth:`BisVistaDriver.is_silent`): no valid processed-variables message for
  ``silence_timeout_s`` (from the driver's creation until the first one).
- **Port failure** (unplugged, closed): :class:`BisCommError`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import serial

from bridge.serial_port import PORT_ERRORS, SerialDriver
from protocols import bis_vista
from protocols.bis_vista import Directive, ProcessedVariables, VistaError, VistaMessage
from protocols.errors import TivaHilError

__all__ = [
    "BisCommError",
    "BisDriverCounters",
    "BisReading",
    "BisVistaDriver",
]

_READ_MAX = 4096


class BisCommError(TivaHilError, TimeoutError):
    """The port failed (unplugged, closed) or cannot be opened."""


@dataclass(frozen=True)
class BisReading:
    """One processed-variables message.

    Attributes
    ----------
    received_s : float
        Driver clock time of reception, s.
    packet_number : int
        L1 packet number.
    sequence : int
        L2 message sequence.
    values : ProcessedVariables
        BIS, SQI, SR, SEF95, EMG, total power (None: invalid), impedance, lead-off, artifact,
        bursts.
    """

    received_s: float
    packet_number: int
    sequence: int
    values: ProcessedVariables


@dataclass(frozen=True)
class BisDriverCounters:
    """Counts since the driver was made.

    Attributes
    ----------
    readings : int
        Processed-variables messages decoded.
    bad_messages : int
        Checksum-valid DATA packets whose message or payload does not decode.
    other_messages : int
        Valid messages of another id, and ACK/NAK packets.
    bad_checksum, bad_frame, truncated, resyncs, discarded_bytes : int
        The packet parser's counters (:class:`protocols.serial_framing.ScannerCounters`).
    """

    readings: int = 0
    bad_messages: int = 0
    other_messages: int = 0
    bad_checksum: int = 0
    bad_frame: int = 0
    truncated: int = 0
    resyncs: int = 0
    discarded_bytes: int = 0


class BisVistaDriver(SerialDriver):
    """A BIS Vista monitor's processed-variables stream on a pyserial port.

    Parameters
    ----------
    port : serial.SerialBase
        An open port (see :meth:`open`: 57600 8N1).
    silence_timeout_s : float
        :meth:`is_silent` is True after this long without a reading, s (> 0).
    clock : callable
        Monotonic time in s.
    """

    BAUD_RATE = bis_vista.BAUD_RATE
    OPEN_TIMEOUT_S = 0.0
    COMM_ERROR = BisCommError

    def __init__(
        self,
        port: serial.SerialBase,
        *,
        silence_timeout_s: float = 3.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not silence_timeout_s > 0:
            raise ValueError(f"silence_timeout_s: {silence_timeout_s} must be > 0 s")
        self._port = port
        self._silence_timeout_s = silence_timeout_s
        self._clock = clock
        self._parser = bis_vista.VistaParser()
        self._readings = 0
        self._bad_messages = 0
        self._other_messages = 0
        self._last_valid_s = clock()

    @property
    def counters(self) -> BisDriverCounters:
        return self._counters(
            BisDriverCounters,
            readings=self._readings,
            bad_messages=self._bad_messages,
            other_messages=self._other_messages,
        )

    @property
    def last_valid_s(self) -> float:
        """Clock time of the last reading (of the driver's creation before the first), s."""
        return self._last_valid_s

    def is_silent(self, now_s: float | None = None) -> bool:
        """True if no reading arrived for ``silence_timeout_s`` before ``now_s`` (clock time;
        None reads the clock)."""
        now = self._clock() if now_s is None else now_s
        return now - self._last_valid_s >= self._silence_timeout_s

    def poll(self, timeout_s: float = 0.0) -> list[BisReading]:
        """Read what has arrived, waiting up to ``timeout_s`` for the first byte; the readings
        completed by it, in stream order.

        Raises
        ------
        BisCommError
            If the port fails.
        """
        try:
            self._port.timeout = timeout_s
            data = self._port.read(1)
            if data:
                data += self._port.read(min(self._port.in_waiting, _READ_MAX))
        except PORT_ERRORS as error:
            raise BisCommError(f"BIS port failed ({error})") from error
        return self.feed(data)

    def feed(self, data: bytes) -> list[BisReading]:
        """Decode received bytes (what :meth:`poll` does with what it reads)."""
        readings = []
        for packet in self._parser.feed(data):
            if packet.directive is not Directive.DATA:
                self._other_messages += 1
                continue
            try:
                message = VistaMessage.decode(packet.data)
                if message.message_id != bis_vista.MSG_PROCESSED_VARS:
                    self._other_messages += 1
                    continue
                values = ProcessedVariables.decode(message.payload)
            except (VistaError, ValueError):
                self._bad_messages += 1
                continue
            self._readings += 1
            self._last_valid_s = self._clock()
            readings.append(
                BisReading(self._last_valid_s, packet.packet_number, message.sequence, values)
            )
        return readings
